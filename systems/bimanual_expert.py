"""BimanualExpert: a privileged two-arm pick-and-place policy for the ALOHA station.

Each arm has its own objects (`ArmTarget`s: the bussing task gives the left arm the tableware and
the right arm the trash) and its own plan, the ScriptedExpert's subtasks for a 6-joint arm with
an opening: joint-space approach, straight top-down descent, close, lift, check the grasp,
joint-space transit, set down or drop, retreat. It reads ground-truth object poses and solves
each arm's IK in its own base frame (divla_drake/aloha_kinematics.py).

The arms work at once but take turns in the middle of the table, where the objects are: an arm
claims it before approaching an object, only while the other arm is parked (first thing, each
arm moves from home to its park point over its own destination), and gives it up once its
transit has carried the object out, so two grippers are never over the objects together. An arm
waiting for its turn holds still over its own destination.

The reasoning is the working arms' phrases joined by "and" ("putting the white cup on the panel
and throwing the green can into the bin"); once both are done, `done_phrase`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform

from divla_drake.systems.policy_system import AdapterState, PolicyAdapterBase
from divla_drake.systems.scripted_expert import min_jerk

N = 7  # per-arm action: 6 joints and the opening
# The fingertips reach 9 mm below the TCP: grasps keep them 2 mm over the table.
MIN_TCP_HEIGHT = 0.011
PREGRASP_HEIGHT = 0.08
LIFT_TO = 0.17  # world z of the TCP after the lift: clears the tallest object (a 9.5 cm can)
MAX_ATTEMPTS = 3
CLOSE_TIME = 0.6  # s; the interpolator limits the opening to 0.2 m/s


@dataclass(frozen=True)
class ArmTarget:
    """One object an arm moves (fixed for the episode)."""

    body_index: int
    grasp_xyz: tuple[float, float, float]  # grasp point in the object frame
    width: float  # the object's size across the fingers, m
    place_xyz: tuple[float, float, float]  # world TCP point where the gripper opens
    carry_z: float  # world TCP height of the approach above place_xyz
    grab_phrase: str
    place_phrase: str
    place_yaw: float = 0.0  # world yaw of the TCP x axis when placing


@dataclass(frozen=True)
class ArmMemory:
    """One arm's plan. queue: ((action (7,), reasoning), ...) left in the current subtask."""

    queue: tuple = ()
    phase: str = "select"
    current: int = -1
    attempts: tuple = ()
    finished: tuple = ()
    z_before_lift: float = 0.0
    parked: bool = False  # out of the middle: at its park point, or over its destination


@dataclass(frozen=True)
class BimanualMemory:
    arms: tuple = (ArmMemory(), ArmMemory())
    middle: int = -1  # the arm holding the middle of the table, or -1


@dataclass(frozen=True)
class GripperRange:
    """The gripper geometry the expert plans with (the robot's: robots/aloha.py for the ViperX)."""

    closed: float  # the opening at the closed limit, m
    max_open: float  # the widest opening, m
    pad_inset: float  # opening minus the finger pads' gap, m

    def opening(self, width: float, margin: float) -> float:
        """The opening whose pad gap is `width + margin`, within the gripper's range."""
        return float(np.clip(width + margin + self.pad_inset, self.closed, self.max_open))


class BimanualExpert(PolicyAdapterBase):
    """Privileged two-arm expert with the policy adapter's ports plus a `body_poses` input.

    .. pydrake_system::

        name: BimanualExpert
        input_ports:
        - <camera>_image (one per camera, unused)
        - joint_state
        - instruction
        - body_poses
        output_ports:
        - reasoning
        - action

    `action` is [left q (6), left opening, right q (6), right opening].
    """

    def __init__(self, *, kinematics, gripper: GripperRange, targets: Sequence[Sequence[ArmTarget]],
                 park: Sequence[tuple[float, float, float, float]],
                 region_at: Callable[[RigidTransform], str | None], done_phrase: str,
                 v_nominal: float = 1.4, cartesian_speed: float = 0.2, **kwargs):
        """
        Args:
            kinematics: a BimanualKinematics (robots/rig.py): per arm its IK and base pose.
            gripper: the range of each arm's gripper (both arms have the same), from the robot.
            targets: (left arm's, right arm's) objects.
            park: per arm, the world TCP point (x, y, z) and yaw where it waits, out of the
                middle of the table.
            region_at: the task's goal region holding an object pose, or None; an object in any
                region is not picked again.
            done_phrase: the reasoning once both arms are done.
        """
        super().__init__(**kwargs)
        self._kin = tuple(kinematics.arms)
        self._gripper_range = gripper
        self._X_BW = tuple(X.inverse() for X in kinematics.X_WB)
        self._base_yaw = tuple(float(np.arctan2(X.rotation().matrix()[1, 0], X.rotation().matrix()[0, 0]))
                               for X in kinematics.X_WB)
        self._targets = tuple(list(t) for t in targets)
        if len(self._targets) != 2:
            raise ValueError(f"need the targets of two arms, got {len(self._targets)}")
        self._park = tuple(tuple(float(v) for v in p) for p in park)
        self._region_at = region_at
        self._done_phrase = done_phrase
        self._v_nominal = float(v_nominal)
        self._cart_speed = float(cartesian_speed)
        self.body_poses_port = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))

    # -- geometry (per arm k) ---------------------------------------------------------------------
    def _ik(self, k: int, p_W, yaw_W: float, q_seed) -> np.ndarray | None:
        p_B = self._X_BW[k].multiply(np.asarray(p_W, float))
        q, ok = self._kin[k].ik_top_down(p_B, yaw_W - self._base_yaw[k], q_seed)
        return q if ok else None

    def _tcp(self, k: int, q) -> tuple[np.ndarray, float]:
        """World TCP position and yaw (of its x axis)."""
        X = self._kin[k].fk(q)
        p = self._X_BW[k].inverse().multiply(X[:3, 3])
        return np.asarray(p), float(np.arctan2(X[1, 0], X[0, 0])) + self._base_yaw[k]

    # -- trajectory pieces ------------------------------------------------------------------------
    def _ticks(self, duration: float) -> np.ndarray:
        n = max(2, int(np.ceil(duration / self._period)))
        return min_jerk(np.arange(1, n + 1) / n)

    def _joint_move(self, q0, q1, w0, w1, text, min_duration=0.6):
        q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
        duration = max(min_duration, float(np.abs(q1 - q0).max()) / self._v_nominal * 1.4)
        return tuple((np.append(q0 + s * (q1 - q0), w0 + s * (w1 - w0)), text) for s in self._ticks(duration))

    def _line(self, k, q0, p0, p1, yaw, w, text):
        """Straight TCP line p0 -> p1 (world), top-down at world `yaw`; None if IK fails."""
        p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
        duration = max(0.4, float(np.linalg.norm(p1 - p0)) / self._cart_speed * 1.4)
        steps, q = [], np.asarray(q0, float)
        for s in self._ticks(duration):
            q = self._ik(k, p0 + s * (p1 - p0), yaw, q)
            if q is None:
                return None
            steps.append((np.append(q, w), text))
        return tuple(steps)

    def _gripper(self, q, w0, w1, text, duration=0.5):
        return tuple((np.append(q, w0 + s * (w1 - w0)), text) for s in self._ticks(duration))

    # -- one arm's state machine --------------------------------------------------------------------
    def _select(self, k, poses, mem: ArmMemory) -> int:
        """Next object: nearest its destination first (the arm reaches over fewer others);
        objects whose grasp failed go last."""
        best, best_key = -1, None
        for i, t in enumerate(self._targets[k]):
            X = poses[t.body_index]
            if mem.finished[i] or self._region_at(X) is not None or X.translation()[2] < -0.05:
                continue
            key = (mem.attempts[i], abs(X.translation()[0] - t.place_xyz[0]))
            if best_key is None or key < best_key:
                best, best_key = i, key
        return best

    def _plan(self, k, poses, mem: ArmMemory, middle: int, other_parked: bool, q, w) -> tuple[ArmMemory, int]:
        """Plans arm k's next subtask into mem.queue; returns it and the new middle claim."""
        targets = self._targets[k]
        if not mem.attempts:
            mem = dataclasses.replace(mem, attempts=(0,) * len(targets), finished=(False,) * len(targets))
        hold = ((np.append(q, w), ""),)
        if mem.phase == "select":
            if not mem.parked:
                *p, yaw = self._park[k]
                q_park = self._ik(k, p, yaw, q)
                if q_park is None:
                    raise RuntimeError(f"BimanualExpert: park point {self._park[k]} of arm {k} is unreachable")
                return dataclasses.replace(mem, queue=self._joint_move(q, q_park, w, w, ""), parked=True), middle
            i = self._select(k, poses, mem)
            if i < 0:
                return dataclasses.replace(mem, queue=hold, phase="done"), middle
            if middle not in (-1, k) or not other_parked:  # the other arm is in the way: wait a tick
                return dataclasses.replace(mem, queue=hold), middle
            t = targets[i]
            X = poses[t.body_index]
            p = X.multiply(np.asarray(t.grasp_xyz, float))
            p[2] = max(p[2], MIN_TCP_HEIGHT)
            y = X.rotation().matrix()[:, 1]  # the fingers close along the object's y axis
            yaw = float(np.arctan2(y[1], y[0])) - np.pi / 2
            w_open = self._gripper_range.opening(t.width, 0.03)
            q_pre = self._ik(k, p + [0, 0, PREGRASP_HEIGHT], yaw, q)
            descend = None if q_pre is None else self._line(
                k, q_pre, p + [0, 0, PREGRASP_HEIGHT], p, yaw, w_open, t.grab_phrase)
            if descend is None:
                return self._give_up(mem, i, q, w), (-1 if middle == k else middle)
            approach = self._joint_move(q, q_pre, w, w_open, t.grab_phrase)
            close = self._gripper(descend[-1][0][:6], w_open, self._gripper_range.closed, t.grab_phrase,
                                  CLOSE_TIME)
            return dataclasses.replace(mem, queue=approach + descend + close + close[-1:] * 3, phase="lift",
                                       current=i, z_before_lift=float(X.translation()[2]), parked=False), k
        if mem.phase == "done":
            return dataclasses.replace(mem, queue=hold), middle
        t = targets[mem.current]
        p_tcp, yaw = self._tcp(k, q)
        if mem.phase == "lift":
            lift = self._line(k, q, p_tcp, [p_tcp[0], p_tcp[1], max(LIFT_TO, p_tcp[2] + 0.1)], yaw, w,
                              t.grab_phrase)
            if lift is None:
                return self._give_up(mem, mem.current, q, w), -1
            return dataclasses.replace(mem, queue=lift, phase="check"), middle
        if mem.phase == "check":
            if poses[t.body_index].translation()[2] < mem.z_before_lift + 0.5 * (LIFT_TO - 0.05):
                # The grasp slipped: open, and try it again (or another one) later.
                return self._retry(mem, q, w, t.grab_phrase), -1
            c = np.asarray(t.place_xyz, float)
            above = np.array([c[0], c[1], t.carry_z])
            q_above = self._ik(k, above, t.place_yaw, q)
            if q_above is None:
                return self._give_up(mem, mem.current, q, w), -1
            transit = self._joint_move(q, q_above, w, w, t.place_phrase)
            return dataclasses.replace(mem, queue=transit, phase="place"), middle
        if mem.phase == "place":
            # Out of the middle, over its destination: the other arm may go in.
            lower = self._line(k, q, p_tcp, t.place_xyz, t.place_yaw, w, t.place_phrase)
            if lower is None:
                return self._give_up(mem, mem.current, q, w), -1
            release = self._gripper(lower[-1][0][:6], w, self._gripper_range.opening(t.width, 0.02),
                                    t.place_phrase, 0.4)
            return dataclasses.replace(mem, queue=lower + release, phase="retreat"), -1
        if mem.phase == "retreat":
            up = self._line(k, q, p_tcp, p_tcp + [0, 0, 0.08], yaw, w, t.place_phrase)
            return dataclasses.replace(mem, queue=up or hold, phase="placed", parked=True), middle
        if mem.phase == "placed":
            # Done with it only once it rests in its region; one that bounced out is retried.
            placed = self._region_at(poses[t.body_index]) is not None
            if not placed:
                return self._retry(mem, q, w, t.place_phrase), middle
            finished = list(mem.finished)
            finished[mem.current] = True
            return dataclasses.replace(mem, queue=hold, phase="select", finished=tuple(finished)), middle
        raise AssertionError(f"unknown expert phase {mem.phase!r}")

    def _retry(self, mem: ArmMemory, q, w, text) -> ArmMemory:
        attempts, finished = list(mem.attempts), list(mem.finished)
        attempts[mem.current] += 1
        finished[mem.current] = attempts[mem.current] >= MAX_ATTEMPTS
        queue = self._gripper(q, w, self._gripper_range.max_open, text, 0.3)
        return dataclasses.replace(mem, queue=queue, phase="select",
                                   attempts=tuple(attempts), finished=tuple(finished))

    def _give_up(self, mem: ArmMemory, i: int, q, w) -> ArmMemory:
        finished = list(mem.finished)
        finished[i] = True
        return dataclasses.replace(mem, queue=((np.append(q, w), "skipping an unreachable item"),),
                                   phase="select", current=-1, finished=tuple(finished))

    def _step(self, context, state: AdapterState):
        mem = state.memory or BimanualMemory()
        previous = context.get_discrete_state(self._action_state).get_value()
        poses = self.body_poses_port.Eval(context)
        arms, middle = list(mem.arms), mem.middle
        actions, texts = [], []
        for k in range(2):
            arm = arms[k]
            part = previous[N * k:N * (k + 1)]
            guard = 0
            while not arm.queue:
                arm, middle = self._plan(k, poses, arm, middle, arms[1 - k].parked, part[:6].copy(),
                                         float(part[6]))
                guard += 1
                if guard > 8:
                    raise RuntimeError("BimanualExpert planned 8 empty subtasks in a row; this is a bug")
            (action, text), arms[k] = arm.queue[0], dataclasses.replace(arm, queue=arm.queue[1:])
            actions.append(action)
            if text:
                texts.append(text)
        if all(a.phase == "done" for a in arms):
            texts = [self._done_phrase]
        reasoning = " and ".join(texts) if texts else state.reasoning
        # Interpolated openings can land an ulp past the closed limit (0.114 + (0.042 - 0.114)):
        # the adapter would clip them to the same value, and count each as a clipped action.
        action = np.clip(np.concatenate(actions), self._lower, self._upper)
        return action, dataclasses.replace(
            state, reasoning=reasoning, memory=BimanualMemory(tuple(arms), middle))

"""ScriptedExpert: a privileged pick-and-place policy behind the policy adapter's ports.

It reads ground-truth object poses, plans top-down grasps with pinocchio IK, and streams joint
targets at the policy rate, with one reasoning phrase per subtask (sorting: "grabbing the red toy
car", then "placing the red toy car in the toy car sector"). What to pick, where to put it and
what to say are the task's (`ExpertTarget`); a task with other motions (opening a lid, flipping a
pot) subclasses it and adds phases. Its targets follow minimum-jerk profiles
(joint space for transit, straight Cartesian lines near objects), so demonstrations are smooth.
Each subtask is planned when the previous one ends, from the objects' poses at that moment, so
the expert reacts to objects that moved (clutter, a slipped grasp).

`lead_with(policy, handover_time)` makes it a recovery demonstrator (DAgger-style data): a
learned policy drives until `handover_time`, then the expert takes over from wherever that left
the arm, so the recorded demonstration starts in a state the learner reaches and the expert
does not.

`hover_error=(lo, hi)` makes it a corrective demonstrator: each grasp's approach ends a seeded
lo..hi metres off in the table plane, descends part of the way there, and then corrects along a
straight line to the grasp, as a learner that misjudged the object would have to. The ticks of
the deliberate error are listed by `unlabelled_times()`, so that training never learns them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform

from divla_drake.systems.policy_system import AdapterState, PolicyAdapterBase, play_chunk
from divla_drake.systems.privileged_policy_system import object_poses

OPEN_WIDTH = 0.08
CLOSED_WIDTH = 0.0
# The fingertips reach ~1 cm below the TCP: grasps never put the TCP lower than this above the
# table, so thin objects (hex keys) are pinched by the pads without hitting the table.
MIN_TCP_HEIGHT = 0.011
PREGRASP_HEIGHT = 0.08
LIFT_HEIGHT = 0.13
MAX_ATTEMPTS = 3
CLOSE_TIME = 0.9  # s; the Franka Hand closes 8 cm at 0.1 m/s
# At a handover, an object this close to the TCP, between fingers that stopped short of closing,
# counts as held: the expert carries it on rather than dropping it where the learner left it.
HELD_DISTANCE = 0.05
HELD_WIDTH = (0.003, 0.075)
ORDERS = ("highest", "nearest", "listed")


@dataclass(frozen=True)
class ExpertTarget:
    """What the expert knows about one object (fixed for the episode)."""

    body_index: int
    grasp_xyz: tuple[float, float, float]  # grasp point in the object frame
    place_xyz: tuple[float, float, float]  # world TCP point where the gripper opens
    carry_z: float  # world TCP height of the approach above place_xyz
    grab_phrase: str  # reasoning while picking, e.g. "grabbing the red toy car"
    place_phrase: str  # reasoning while placing, e.g. "placing the red toy car in the toy car sector"
    place_yaw: float = 0.0  # yaw of the closing axis when placing; 0 keeps joint 7 near its middle


@dataclass(frozen=True)
class ExpertMemory:
    """The expert's plan, kept in the adapter's abstract state."""

    queue: tuple = ()  # ((action (8,), reasoning), ...) left in the current subtask
    phase: str = "select"
    current: int = -1  # index of the object being handled
    attempts: tuple = ()  # per object
    finished: tuple = ()  # per object: True once placed or given up
    z_before_lift: float = 0.0
    unlabelled: int = 0  # leading queue items that are a deliberate error (hover_error), not labels


def min_jerk(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk time scaling of s in [0, 1]: zero velocity and acceleration at both ends."""
    return 10 * s**3 - 15 * s**4 + 6 * s**5


class ScriptedExpert(PolicyAdapterBase):
    """Privileged expert with the policy adapter's ports plus a `body_poses` input.

    .. pydrake_system::

        name: ScriptedExpert
        input_ports:
        - <camera>_image (one per camera, unused)
        - joint_state
        - instruction
        - body_poses
        output_ports:
        - reasoning
        - action
    """

    def __init__(self, *, kinematics, targets: Sequence[ExpertTarget],
                 region_at: Callable[[RigidTransform], str | None], order: str = "highest",
                 done_phrase: str = "all items are sorted", X_WBase: RigidTransform | None = None,
                 v_nominal: float = 1.0, cartesian_speed: float = 0.2,
                 hover_error: tuple[float, float] = (0.0, 0.0), error_share: float = 1.0, error_seed: int = 0,
                 **kwargs):
        """
        Args:
            targets: the objects to move, each with where it goes and what to say.
            region_at: the task's goal region holding an object pose, or None; an object in
                any region is not picked again.
            order: "highest" picks the highest object left first (piles come apart from the
                top); "nearest" the one whose grasp point is nearest the TCP (in the table
                plane), for objects spread apart: the choice is then one a camera policy can
                read off its views, and approaching an object keeps it the nearest, so a learner
                that drifts towards another object sees a state the rule explains; "listed"
                keeps the order of `targets` (sequential instructions).
            done_phrase: the reasoning once nothing is left.
            hover_error: (lo, hi) metres; > 0 makes each approach hover that far off in a seeded
                direction and descend up to half way before correcting (module docstring).
            error_share: with hover_error, the seeded share of grasps that err (the others'
                approaches stay labels).
            error_seed: the episode's seed, from which each grasp's error is drawn.
        """
        super().__init__(**kwargs)
        if order not in ORDERS:
            raise ValueError(f"{order=} must be one of {ORDERS}")
        self._kin = kinematics
        self._targets = list(targets)
        self._region_at = region_at
        self._order = order
        self._done_phrase = done_phrase
        self._X_BaseW = (X_WBase or RigidTransform()).inverse()
        self._v_nominal = float(v_nominal)
        self._cart_speed = float(cartesian_speed)
        lo, hi = (float(v) for v in hover_error)
        if not 0.0 <= lo <= hi <= 0.1:
            raise ValueError(f"hover_error={hover_error!r} must be (lo, hi) metres with 0 <= lo <= hi <= 0.1")
        if not 0.0 <= error_share <= 1.0:
            raise ValueError(f"error_share={error_share!r} must be in [0, 1]")
        self._hover_error, self._error_share, self._error_seed = (lo, hi), float(error_share), int(error_seed)
        self._unlabelled_times: set[float] = set()
        self.body_poses_port = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._lead = None
        self._lead_bodies: list[tuple[int, str]] = []
        self._handover_time = np.inf
        self._lead_steps = 8

    def lead_with(self, policy, handover_time: float, n_action_steps: int = 8,
                  bodies: Sequence[tuple[int, str]] = ()) -> None:
        """Lets `policy` (anything with ``infer(obs)``) drive until `handover_time` (s, sim time).

        Until then the outputs are the policy's chunks and reasoning, played like PolicySystem's;
        from the first tick at or after it, the expert plans from the last commanded target,
        carrying on with an object the learner holds (`takeover_memory`). A policy that
        ``observes_object_poses`` (the privileged one) also gets ``obs["object_poses"]`` of
        `bodies` ((plant BodyIndex as int, name) pairs), as PrivilegedPolicySystem gives it.
        """
        if n_action_steps < 1:
            raise ValueError(f"{n_action_steps=} must be >= 1")
        if getattr(policy, "observes_object_poses", False) and not bodies:
            raise ValueError("a lead policy that observes object poses needs the bodies to observe")
        self._lead, self._handover_time, self._lead_steps = policy, float(handover_time), int(n_action_steps)
        self._lead_bodies = [(int(i), str(name)) for i, name in bodies]

    def observation(self, context, *, images: bool = True) -> dict:
        obs = super().observation(context, images=images)
        if getattr(self._lead, "observes_object_poses", False):
            obs["object_poses"] = object_poses(self._poses(context), self._lead_bodies)
        return obs

    # -- geometry ---------------------------------------------------------------------------------
    def _poses(self, context):
        return self.body_poses_port.Eval(context)

    def _grasp(self, X_WO: RigidTransform, target: ExpertTarget) -> tuple[np.ndarray, float]:
        """Grasp point (world) and yaw of the gripper's closing axis for a top-down grasp."""
        p = X_WO.multiply(np.asarray(target.grasp_xyz))
        # The closing axis is the object's y axis, projected on the table plane (objects in a pile
        # may be tilted).
        y = X_WO.rotation().matrix()[:, 1]
        yaw = float(np.arctan2(y[1], y[0])) - np.pi / 2
        p = p.copy()
        p[2] = max(p[2], MIN_TCP_HEIGHT)
        return p, yaw

    def _ik(self, p_W: np.ndarray, yaw: float, q_seed: np.ndarray) -> np.ndarray | None:
        p_B = self._X_BaseW.multiply(np.asarray(p_W, float))
        q, ok = self._kin.ik_top_down(p_B, yaw, q_seed)
        return q if ok else None

    def _hand_yaw(self, q: np.ndarray) -> float:
        X = self._kin.fk(q)
        x = X[:3, 1]  # the TCP's y axis is the fingers' closing axis
        return float(np.arctan2(x[1], x[0])) - np.pi / 2

    # -- trajectory pieces ------------------------------------------------------------------------
    def _ticks(self, duration: float) -> np.ndarray:
        n = max(2, int(np.ceil(duration / self._period)))
        return min_jerk(np.arange(1, n + 1) / n)

    def _joint_move(self, q0, q1, width0, width1, reasoning, min_duration=0.6):
        dq = np.abs(np.asarray(q1) - np.asarray(q0))
        duration = max(min_duration, float(dq.max()) / self._v_nominal * 1.4)
        return tuple((np.append(q0 + s * (q1 - q0), width0 + s * (width1 - width0)), reasoning)
                     for s in self._ticks(duration))

    def _cartesian_move(self, q0, p0, p1, yaw, width, reasoning):
        """Straight TCP line p0 -> p1 (world), IK solved at each tick from the previous one."""
        duration = max(0.4, float(np.linalg.norm(np.asarray(p1) - p0)) / self._cart_speed * 1.4)
        steps, q = [], np.asarray(q0, float)
        for s in self._ticks(duration):
            qi = self._ik(p0 + s * (np.asarray(p1) - p0), yaw, q)
            if qi is None:
                return None
            q = qi
            steps.append((np.append(q, width), reasoning))
        return tuple(steps)

    def _gripper(self, q, width0, width1, reasoning, duration=0.5):
        return tuple((np.append(q, width0 + s * (width1 - width0)), reasoning) for s in self._ticks(duration))

    # -- the state machine ------------------------------------------------------------------------
    def _select(self, poses, mem: ExpertMemory, q: np.ndarray) -> int:
        """Next object by `order` among those left on the table ("highest": the top of a pile
        comes off first; "nearest": the one nearest the TCP at joint positions `q`).

        Objects whose grasp already failed go last: what blocked them is usually gone by then.
        """
        if self._order == "nearest":
            p_tcp = self._X_BaseW.inverse().multiply(self._kin.fk(q)[:3, 3])
        best, best_key = -1, None
        for i, t in enumerate(self._targets):
            if mem.finished[i]:
                continue
            X = poses[t.body_index]
            p = X.translation()
            if self._region_at(X) is not None or p[2] < -0.05:
                continue
            if self._order == "listed":
                key = (i,)  # retry a slipped object before the next: the order is the task
            elif self._order == "nearest":
                g = X.multiply(np.asarray(t.grasp_xyz))
                key = (mem.attempts[i], round(float(np.hypot(*(g[:2] - p_tcp[:2]))), 3), i)
            else:
                key = (mem.attempts[i], -round(float(p[2]), 3), float(p[0]), float(p[1]))
            if best_key is None or key < best_key:
                best, best_key = i, key
        return best

    def _plan(self, context, mem: ExpertMemory, q: np.ndarray, width: float) -> ExpertMemory:
        """Plans the next subtask into mem.queue."""
        poses = self._poses(context)
        n = len(self._targets)
        if not mem.attempts:
            mem = dataclasses.replace(mem, attempts=(0,) * n, finished=(False,) * n)
        if mem.phase == "select":
            i = self._select(poses, mem, q)
            if i < 0:
                return dataclasses.replace(mem, queue=((np.append(q, width), self._done_phrase),),
                                           phase="select", current=-1)
            t = self._targets[i]
            p, yaw = self._grasp(poses[t.body_index], t)
            reasoning = t.grab_phrase
            q_pre = self._ik(p + [0, 0, PREGRASP_HEIGHT], yaw, q)
            q_grasp = None if q_pre is None else self._ik(p, yaw, q_pre)
            if q_pre is None or q_grasp is None:
                return self._give_up(mem, i, q, width)
            approach = self._joint_move(q, q_pre, width, OPEN_WIDTH, reasoning)
            descend = self._cartesian_move(q_pre, p + [0, 0, PREGRASP_HEIGHT], p, yaw, OPEN_WIDTH, reasoning)
            if descend is None:
                return self._give_up(mem, i, q, width)
            wrong = self._erroneous_approach(q, width, p, yaw, reasoning, (i, mem.attempts[i]))
            if wrong is not None:
                approach, descend = wrong
            # The interpolator limits the finger gap to the Franka Hand's speed, so the close takes
            # as long as the hand needs; then hold while the grip force builds up.
            close = self._gripper(descend[-1][0][:7], OPEN_WIDTH, CLOSED_WIDTH, reasoning, CLOSE_TIME)
            hold = close[-1:] * 3
            return dataclasses.replace(mem, queue=approach + descend + close + hold, phase="lift", current=i,
                                       z_before_lift=float(poses[t.body_index].translation()[2]),
                                       unlabelled=len(approach) if wrong is not None else 0)
        t = self._targets[mem.current]
        X_obj = poses[t.body_index]
        p_obj = X_obj.translation()
        X_tcp = self._kin.fk(q)
        p_tcp = np.asarray(self._X_BaseW.inverse().multiply(X_tcp[:3, 3]))
        yaw = self._hand_yaw(q)
        grab, place = t.grab_phrase, t.place_phrase
        if mem.phase == "lift":
            lift = self._cartesian_move(q, p_tcp, p_tcp + [0, 0, LIFT_HEIGHT], yaw, CLOSED_WIDTH, grab)
            if lift is None:
                return self._give_up(mem, mem.current, q, width)
            return dataclasses.replace(mem, queue=lift, phase="check")
        if mem.phase == "check":
            if p_obj[2] < mem.z_before_lift + 0.5 * LIFT_HEIGHT:
                # The grasp slipped: open, and try this object again (or another one).
                attempts = list(mem.attempts)
                attempts[mem.current] += 1
                finished = list(mem.finished)
                finished[mem.current] = attempts[mem.current] >= MAX_ATTEMPTS
                return dataclasses.replace(mem, queue=self._gripper(q, width, OPEN_WIDTH, grab, 0.3),
                                           phase="select", attempts=tuple(attempts), finished=tuple(finished))
            c = np.asarray(t.place_xyz, float)
            above = np.array([c[0], c[1], t.carry_z])
            q_above = self._ik(above, t.place_yaw, q)
            if q_above is None:
                return self._give_up(mem, mem.current, q, width)
            transit = self._joint_move(q, q_above, CLOSED_WIDTH, CLOSED_WIDTH, place)
            lower = self._cartesian_move(q_above, above, c, t.place_yaw, CLOSED_WIDTH, place)
            if lower is None:
                return self._give_up(mem, mem.current, q, width)
            release = self._gripper(lower[-1][0][:7], CLOSED_WIDTH, OPEN_WIDTH, place, 0.4)
            return dataclasses.replace(mem, queue=transit + lower + release, phase="retreat")
        if mem.phase == "retreat":
            up = self._cartesian_move(q, p_tcp, p_tcp + [0, 0, 0.08], yaw, OPEN_WIDTH, place)
            return dataclasses.replace(mem, queue=up or (), phase="placed")
        if mem.phase == "placed":
            # Done with it only once it rests in the box; an object that bounced out is retried.
            attempts, finished = list(mem.attempts), list(mem.finished)
            placed = self._region_at(X_obj) is not None
            if not placed:
                attempts[mem.current] += 1
            finished[mem.current] = placed or attempts[mem.current] >= MAX_ATTEMPTS
            return dataclasses.replace(mem, queue=((np.append(q, width), place),), phase="select",
                                       attempts=tuple(attempts), finished=tuple(finished))
        raise AssertionError(f"unknown expert phase {mem.phase!r}")

    def _erroneous_approach(self, q, width, p, yaw, reasoning, key) -> tuple[tuple, tuple] | None:
        """(approach, descend) of a corrective demonstration, or None (no hover_error, or the
        erroneous hover is out of reach): the approach goes to a hover off by a seeded error and
        down a seeded share of the way (the deliberate error), the descent corrects from there
        straight to the grasp point `p`."""
        lo, hi = self._hover_error
        if hi <= 0.0:
            return None
        rng = np.random.default_rng([self._error_seed, *key, 29])
        r, angle, down = rng.uniform(lo, hi), rng.uniform(0.0, 2 * np.pi), rng.uniform(0.0, 0.5)
        if rng.random() >= self._error_share:  # drawn last: a share of 1 errs as before it existed
            return None
        hover = p + [r * np.cos(angle), r * np.sin(angle), PREGRASP_HEIGHT]
        low = hover - [0.0, 0.0, down * PREGRASP_HEIGHT]
        q_hover = self._ik(hover, yaw, q)
        drop = None if q_hover is None else self._cartesian_move(q_hover, hover, low, yaw, OPEN_WIDTH, reasoning)
        if drop is None:
            return None
        correct = self._cartesian_move(drop[-1][0][:7], low, p, yaw, OPEN_WIDTH, reasoning)
        if correct is None:
            return None
        return self._joint_move(q, q_hover, width, OPEN_WIDTH, reasoning) + drop, correct

    def unlabelled_times(self) -> list[float]:
        """Sim times (s) of the ticks whose outputs were a deliberate error (hover_error), sorted."""
        return sorted(self._unlabelled_times)

    def _give_up(self, mem: ExpertMemory, i: int, q, width) -> ExpertMemory:
        finished = list(mem.finished)
        finished[i] = True
        return dataclasses.replace(mem, queue=((np.append(q, width), "skipping an unreachable item"),),
                                   phase="select", current=-1, finished=tuple(finished))

    def takeover_memory(self, context, action: np.ndarray) -> ExpertMemory:
        """The expert's memory when it takes over at a handover (learner-led start).

        An object the learner holds (within HELD_DISTANCE of the TCP, fingers stopped in
        HELD_WIDTH while commanded to close) is carried on: lifted first if still low, then placed. Otherwise the expert
        starts from "select", like at the start of an episode.
        """
        n = len(self._targets)
        mem = ExpertMemory(attempts=(0,) * n, finished=(False,) * n)
        action = np.asarray(action, float)
        q = action[:7]
        width = float(np.asarray(self.joint_state_port.Eval(context))[7])
        if not (HELD_WIDTH[0] < width < HELD_WIDTH[1] and action[7] < 0.5 * OPEN_WIDTH):
            return mem
        poses = self._poses(context)
        p_tcp = np.asarray(self._X_BaseW.inverse().multiply(self._kin.fk(q)[:3, 3]))
        best, best_d = -1, HELD_DISTANCE
        for i, t in enumerate(self._targets):
            X = poses[t.body_index]
            d = float(np.linalg.norm(X.translation() - p_tcp))
            if d < best_d and self._region_at(X) is None:
                best, best_d = i, d
        if best < 0:
            return mem
        z = float(poses[self._targets[best].body_index].translation()[2])
        if p_tcp[2] < LIFT_HEIGHT:
            # Low: lift it and check that it came up, as after the expert's own grasp.
            return dataclasses.replace(mem, phase="lift", current=best, z_before_lift=z)
        return dataclasses.replace(mem, phase="check", current=best, z_before_lift=z - LIFT_HEIGHT)

    def _step(self, context, state: AdapterState):
        if self._lead is not None and state.memory is None:
            if context.get_time() < self._handover_time - 1e-9:
                return play_chunk(self, self._lead, self._lead_steps, context, state)
            last = context.get_discrete_state(self._action_state).get_value()
            state = dataclasses.replace(state, memory=self.takeover_memory(context, last),
                                        chunk=None, index=0)
        mem = state.memory or ExpertMemory()
        previous = context.get_discrete_state(self._action_state).get_value()
        q, width = previous[:7].copy(), float(previous[7])
        guard = 0
        while not mem.queue:
            mem = self._plan(context, mem, q, width)
            guard += 1
            if guard > 8:
                raise RuntimeError("ScriptedExpert planned 8 empty subtasks in a row; this is a bug")
        (action, reasoning), rest = mem.queue[0], mem.queue[1:]
        if mem.unlabelled > 0:
            # A log beside the context, not in it: it only names ticks; it never changes an output.
            self._unlabelled_times.add(round(float(context.get_time()), 6))
        mem = dataclasses.replace(mem, queue=rest, unlabelled=max(0, mem.unlabelled - 1))
        return action, dataclasses.replace(state, reasoning=reasoning, memory=mem)

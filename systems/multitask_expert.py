"""ManeuverExpert: the ScriptedExpert plus pivot maneuvers (flipping a pot, opening a hinged lid).

A *pivot maneuver* grasps a point of a body top-down and then moves the TCP along a circular arc
about a line fixed in the world (the lid's hinge, the pot's lower bottom edge), with the hand
staying top-down. This works because a top-down pinch is a pivot: under point contact each
finger pad touches a box in one point, so the grasped handle turns freely about the line
through the two contacts (the fingers' closing axis), and the body follows the arc turning
about its own hinge or edge. The closing axis is set parallel to the arc's axis, so the hand
never has to rotate with the body (no non-top-down IK, no wrist limits, no torque through the
pinch). The arc is planned from the measured pose of the body and the commanded TCP, so its
radius matches the real grasp.

After its maneuvers the expert runs the ScriptedExpert's pick-and-place over its `targets`
(none for the pot; the cube for the lidded box), optionally lifting objects higher.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RigidTransform

from divla_drake.systems.scripted_expert import (
    CLOSE_TIME,
    CLOSED_WIDTH,
    LIFT_HEIGHT,
    OPEN_WIDTH,
    PREGRASP_HEIGHT,
    ExpertMemory,
    ScriptedExpert,
)

MANEUVER_ATTEMPTS = 3


@dataclass(frozen=True)
class Maneuver:
    """One pivot maneuver: grasp `grasp_xyz` top-down, turn `remaining(X_WB)` rad about the axis.

    All points and directions are in the frame of body `body_index`, read each time the maneuver
    is planned, so a retry starts from wherever the body is.
    """

    body_index: int
    grasp_xyz: tuple[float, float, float]  # TCP target in the body frame
    closing_axis: tuple[float, float, float]  # body direction the fingers close along (|| axis)
    pivot_xyz: tuple[float, float, float]  # a point on the turning line, body frame
    axis: tuple[float, float, float]  # the turning line's direction, body frame (positive = on)
    remaining: Callable[[RigidTransform], float]  # angle still to turn, rad, from the body pose
    done: Callable[[RigidTransform], bool]  # whether the maneuver achieved its end
    retreat: Callable[[RigidTransform], np.ndarray]  # world TCP offset after opening the hand
    grab_phrase: str  # reasoning while grasping
    move_phrase: str  # reasoning while turning
    speed: float = 0.1  # TCP speed along the arc, m/s
    clear_z: float = 0.0  # world z the TCP rises to before moving on (clears an opened lid)
    # Then a straight line at that height to this world (x, y): the next subtask's joint-space
    # transit could dip into the lid from where the arc ended.
    leave_xy: tuple[float, float] | None = None


@dataclass(frozen=True)
class ManeuverMemory(ExpertMemory):
    maneuver: int = 0  # index of the maneuver in progress; len(maneuvers) once all are done
    maneuver_attempts: int = 0


def _rotation(axis_W: np.ndarray, angle: float) -> np.ndarray:
    return AngleAxis(float(angle), np.asarray(axis_W, float) / np.linalg.norm(axis_W)).rotation()


class ManeuverExpert(ScriptedExpert):
    """ScriptedExpert that first performs `maneuvers` (in order), then picks and places `targets`.

    .. pydrake_system::

        name: ManeuverExpert
        input_ports:
        - <camera>_image (one per camera, unused)
        - joint_state
        - instruction
        - body_poses
        output_ports:
        - reasoning
        - action
    """

    def __init__(self, *, maneuvers: Sequence[Maneuver] = (), lift_height: float = LIFT_HEIGHT, **kwargs):
        """
        Args:
            maneuvers: done first, in order.
            lift_height: how far a picked object is lifted before the transit (the
                ScriptedExpert's LIFT_HEIGHT by default): higher clears tall neighbours.
            kwargs: the ScriptedExpert's.
        """
        super().__init__(**kwargs)
        self._maneuvers = list(maneuvers)
        self._lift_height = float(lift_height)

    def _tcp(self, q) -> np.ndarray:
        return np.asarray(self._X_BaseW.inverse().multiply(self._kin.fk(q)[:3, 3]))

    def _arc_move(self, q0, p0, pivot, axis, angle, yaw, width, reasoning, speed):
        """TCP along the circle of p0 about the line (pivot, axis) by `angle`, top-down at `yaw`."""
        r = np.asarray(p0, float) - pivot
        a = axis / np.linalg.norm(axis)
        radius = np.linalg.norm(r - a * (a @ r))
        duration = max(1.0, abs(angle) * radius / speed * 1.4)
        steps, q = [], np.asarray(q0, float)
        for s in self._ticks(duration):
            qi = self._ik(pivot + _rotation(a, angle * s) @ r, yaw, q)
            if qi is None:
                return None
            q = qi
            steps.append((np.append(q, width), reasoning))
        return tuple(steps)

    def _plan(self, context, mem: ExpertMemory, q: np.ndarray, width: float) -> ExpertMemory:
        if not isinstance(mem, ManeuverMemory):
            mem = ManeuverMemory(queue=mem.queue, phase="m_grasp" if self._maneuvers else mem.phase)
        if mem.phase == "lift" and self._lift_height != LIFT_HEIGHT:
            p = self._tcp(q)
            t = self._targets[mem.current]
            lift = self._cartesian_move(q, p, p + [0, 0, self._lift_height], self._hand_yaw(q), CLOSED_WIDTH,
                                        t.grab_phrase)
            if lift is None:
                return self._give_up(mem, mem.current, q, width)
            return dataclasses.replace(mem, queue=lift, phase="check")
        if not mem.phase.startswith("m_"):
            return super()._plan(context, mem, q, width)
        m = self._maneuvers[mem.maneuver]
        X = self._poses(context)[m.body_index]
        R = X.rotation().matrix()
        if mem.phase == "m_grasp":
            p = X.multiply(np.asarray(m.grasp_xyz, float))
            c = R @ np.asarray(m.closing_axis, float)
            # The TCP's y axis is the closing axis: yaw is its heading minus 90 degrees.
            yaw = float(np.arctan2(c[1], c[0])) - np.pi / 2
            q_pre = self._ik(p + [0, 0, PREGRASP_HEIGHT], yaw, q)
            q_grasp = None if q_pre is None else self._ik(p, yaw, q_pre)
            descend = None if q_grasp is None else self._cartesian_move(
                q_pre, p + [0, 0, PREGRASP_HEIGHT], p, yaw, OPEN_WIDTH, m.grab_phrase)
            if descend is None:
                return self._next_maneuver(mem, q, width, "skipping an unreachable maneuver")
            approach = self._joint_move(q, q_pre, width, OPEN_WIDTH, m.grab_phrase)
            close = self._gripper(descend[-1][0][:7], OPEN_WIDTH, CLOSED_WIDTH, m.grab_phrase, CLOSE_TIME)
            return dataclasses.replace(mem, queue=approach + descend + close + close[-1:] * 3, phase="m_turn")
        if mem.phase == "m_turn":
            pivot = X.multiply(np.asarray(m.pivot_xyz, float))
            axis = R @ np.asarray(m.axis, float)
            arc = self._arc_move(q, self._tcp(q), pivot, axis, m.remaining(X), self._hand_yaw(q),
                                 CLOSED_WIDTH, m.move_phrase, m.speed)
            if arc is None:  # let go where it is; the check decides whether to try again
                arc = ((np.append(q, width), m.move_phrase),)
            return dataclasses.replace(mem, queue=arc + arc[-1:] * 2, phase="m_release")
        if mem.phase == "m_release":
            release = self._gripper(q, width, OPEN_WIDTH, m.move_phrase, 0.4)
            p0 = self._tcp(q)
            p1 = p0 + np.asarray(m.retreat(X), float)
            yaw = self._hand_yaw(q)
            back = self._cartesian_move(q, p0, p1, yaw, OPEN_WIDTH, m.move_phrase) or ()
            q1 = back[-1][0][:7] if back else q
            p2 = np.array([p1[0], p1[1], max(p1[2] + 0.08, m.clear_z)])
            up = self._cartesian_move(q1, p1, p2, yaw, OPEN_WIDTH, m.move_phrase) or ()
            leave = ()
            if m.leave_xy is not None and up:
                p3 = np.array([m.leave_xy[0], m.leave_xy[1], p2[2]])
                leave = self._cartesian_move(up[-1][0][:7], p2, p3, yaw, OPEN_WIDTH, m.move_phrase) or ()
            return dataclasses.replace(mem, queue=release + back + up + leave, phase="m_check")
        if mem.phase == "m_check":
            if m.done(X):
                return self._next_maneuver(mem, q, width, m.move_phrase)
            attempts = mem.maneuver_attempts + 1
            if attempts >= MANEUVER_ATTEMPTS:
                return self._next_maneuver(mem, q, width, m.move_phrase)
            return dataclasses.replace(mem, queue=((np.append(q, width), m.grab_phrase),), phase="m_grasp",
                                       maneuver_attempts=attempts)
        raise AssertionError(f"unknown expert phase {mem.phase!r}")

    def _next_maneuver(self, mem: ManeuverMemory, q, width, reasoning) -> ManeuverMemory:
        k = mem.maneuver + 1
        phase = "m_grasp" if k < len(self._maneuvers) else "select"
        return dataclasses.replace(mem, queue=((np.append(q, width), reasoning),), phase=phase,
                                   maneuver=k, maneuver_attempts=0)


"""Panda arm forward and inverse kinematics with pinocchio (no pydrake on this path).

The model is parsed from the same converted URDF that :func:`divla_drake.robots.panda.add_panda`
loads into Drake, with the fingers locked (the TCP sits on the hand, so they do not move it) and
a ``panda_tcp`` frame added at the same offset as Drake's. Poses are 4x4 homogeneous matrices
``X_BT`` of the TCP in the robot *base* frame ``panda_link0``; this is the world frame when the
robot is welded at the identity, else use ``X_WB^-1 @ X_WT``.

Pinocchio is used instead of Drake's IK because it is cheap enough to call often from Python
(measured on the loaded 2-core box: FK ~5 us, top-down IK ~0.6 ms, IK to a random reachable pose
from Q_HOME ~1.5 ms median at ~11 iterations) and needs no plant or context.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from divla_drake.robots.panda import (
    ARM_JOINTS,
    FINGER_JOINTS,
    HAND_BODY,
    PANDA_LIMITS,
    Q_HOME,
    TCP_FRAME,
    TCP_OFFSET,
    panda_urdf,
)

# z down: the TCP frame rotated by pi about base x (TCP x stays along base x at yaw 0).
_R_DOWN = np.diag([1.0, -1.0, -1.0])


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _wrap(a: float) -> float:
    return (a + np.pi) % (2 * np.pi) - np.pi


def top_down_ik(kin, p_target: np.ndarray, yaw: float, q_init: np.ndarray,
                **kwargs) -> tuple[np.ndarray, bool]:
    """``kin.ik`` for a TCP at ``p_target``, z down, at ``yaw`` or ``yaw + pi`` (the nearer to the
    TCP's yaw at ``q_init`` first): a parallel grasp is symmetric under a half turn. ``kin`` has
    ``fk(q) -> 4x4`` and ``ik(X, q_init, **kwargs) -> (q, ok)``."""
    R0 = kin.fk(q_init)[:3, :3]
    yaw0 = np.arctan2(R0[1, 0], R0[0, 0])  # Heading of the TCP x axis in the base xy plane.
    near = yaw if abs(_wrap(yaw - yaw0)) <= np.pi / 2 else yaw + np.pi
    X = np.eye(4)
    X[:3, 3] = p_target
    best = None
    for y in (near, near + np.pi):
        X[:3, :3] = _rot_z(y) @ _R_DOWN
        q, ok = kin.ik(X, q_init, **kwargs)
        if ok:
            return q, True
        best = q if best is None else best
    return best, False


class PandaKinematics:
    """FK and damped-least-squares IK of ``panda_tcp`` in the ``panda_link0`` frame.

    Args:
        damping: DLS damping lambda; keeps steps bounded near singularities.
        max_step: largest joint change per iteration, rad (avoids overshooting far targets).
        nullspace_gain: pull toward the rest posture (``q_init`` blended with ``Q_HOME``) in the
            Jacobian null space, per iteration; resolves the arm's redundancy repeatably.
    """

    def __init__(self, *, damping: float = 1e-3, max_step: float = 1.0,
                 nullspace_gain: float = 0.05):
        full = pin.buildModelFromUrdf(str(panda_urdf()))
        locked = [full.getJointId(name) for name in FINGER_JOINTS]
        model = pin.buildReducedModel(full, locked, pin.neutral(full))
        names = [model.names[i] for i in range(1, model.njoints)]
        if tuple(names) != ARM_JOINTS:
            raise RuntimeError(f"unexpected pinocchio joint order {names=}")
        hand = model.getFrameId(HAND_BODY)
        f_hand = model.frames[hand]
        self.tcp_id = model.addFrame(pin.Frame(
            TCP_FRAME, f_hand.parentJoint, hand,
            f_hand.placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, TCP_OFFSET])),
            pin.FrameType.OP_FRAME))
        self.model, self.data = model, model.createData()
        # The datasheet limits equal the URDF's; use ours so Drake, Ruckig and IK agree.
        self.q_lower, self.q_upper = PANDA_LIMITS.q_lower.copy(), PANDA_LIMITS.q_upper.copy()
        self.damping, self.max_step, self.nullspace_gain = damping, max_step, nullspace_gain

    def fk(self, q_arm: np.ndarray) -> np.ndarray:
        """Returns X_BT (4, 4) for arm joint positions ``q_arm`` (7,)."""
        self._update(np.asarray(q_arm, float))
        return self.data.oMf[self.tcp_id].homogeneous.copy()

    def jacobian(self, q_arm: np.ndarray) -> np.ndarray:
        """(6, 7) TCP Jacobian [linear; angular], expressed in the base frame."""
        q = np.asarray(q_arm, float)
        self._update(q)
        return pin.computeFrameJacobian(self.model, self.data, q, self.tcp_id,
                                        pin.LOCAL_WORLD_ALIGNED)

    def ik(self, X_target: np.ndarray, q_init: np.ndarray, *, max_iters: int = 200,
           tol_pos: float = 1e-4, tol_rot: float = 1e-3) -> tuple[np.ndarray, bool]:
        """Solves fk(q) = X_target by damped least squares, starting at ``q_init``.

        Deterministic, and every iterate is within the joint limits. Most failures of plain DLS
        are joint 7 running into a limit because the shortest wrist rotation goes the wrong way
        round, or the arm heading off on the wrong side of the base; so if the solve from
        ``q_init`` fails, it is retried (``max_iters`` each, stopped early when it stalls) from
        ``q_init`` with joint 7 turned by -/+ pi, from Q_HOME, and from Q_HOME turned toward the
        target (joint 1) with the wrist (joint 5) straight or bent either way.

        Args:
            X_target: (4, 4) desired X_BT.
            q_init: (7,) start, also the null-space rest posture (blended with Q_HOME).
            max_iters: iteration cap per attempt.
            tol_pos: position tolerance, m.
            tol_rot: rotation tolerance, rad (angle of the residual rotation).

        Returns:
            (q (7,), success). On failure q is the first attempt's last iterate.
        """
        X_target = np.asarray(X_target, float)
        q_init = np.clip(np.asarray(q_init, float).reshape(7), self.q_lower, self.q_upper)
        q_rest = 0.5 * (q_init + Q_HOME)
        first = None
        for q0 in self._seeds(q_init, X_target[:3, 3]):
            q, ok = self._solve(X_target[:3, 3], X_target[:3, :3], q0, q_rest,
                                max_iters, tol_pos, tol_rot)
            if ok:
                return q, True
            first = q if first is None else first
        return first, False

    def _seeds(self, q_init: np.ndarray, p_target: np.ndarray):
        yield q_init
        for turn in (-np.pi, np.pi):
            q = q_init.copy()
            q[6] += turn
            if self.q_lower[6] <= q[6] <= self.q_upper[6]:
                yield q
        yield Q_HOME
        q = Q_HOME.copy()
        q[0] = np.clip(np.arctan2(p_target[1], p_target[0]), self.q_lower[0], self.q_upper[0])
        for q5 in (0.0, -1.5, 1.5):
            q[4] = q5
            yield q.copy()

    def _solve(self, p_des, R_des, q, q_rest, max_iters, tol_pos, tol_rot):
        q = np.array(q, float)  # Never hand back a seed (Q_HOME is read-only and shared).
        lam2I = self.damping ** 2 * np.eye(6)
        stall_check = np.inf
        for it in range(max_iters + 1):
            self._update(q)
            X = self.data.oMf[self.tcp_id]
            # Base-frame residual at the TCP point: matches LOCAL_WORLD_ALIGNED Jacobian rows.
            err = np.concatenate([p_des - X.translation, pin.log3(R_des @ X.rotation.T)])
            if np.linalg.norm(err[:3]) < tol_pos and np.linalg.norm(err[3:]) < tol_rot:
                return q, True
            if it % 25 == 24:  # Stuck in a local minimum (e.g. on a limit): try the next seed.
                e = np.linalg.norm(err)
                if e > 0.9 * stall_check:
                    break
                stall_check = e
            J = pin.computeFrameJacobian(self.model, self.data, q, self.tcp_id,
                                         pin.LOCAL_WORLD_ALIGNED)
            z = self.nullspace_gain * (q_rest - q)
            for _ in range(2):  # Second pass only if a joint sits on a limit it pushes into.
                JJt = J @ J.T + lam2I
                # DLS task step plus the null-space pull (I - J^+ J) z (damped pseudo-inverse).
                dq = J.T @ np.linalg.solve(JJt, err - J @ z) + z
                blocked = ((q <= self.q_lower) & (dq < 0)) | ((q >= self.q_upper) & (dq > 0))
                if not blocked.any():
                    break
                J, z = J * ~blocked, z * ~blocked  # Let the free joints do that share.
            step = np.max(np.abs(dq))
            if step > self.max_step:
                dq *= self.max_step / step
            q = np.clip(q + dq, self.q_lower, self.q_upper)
        return q, False

    def ik_top_down(self, p_target: np.ndarray, yaw: float, q_init: np.ndarray,
                    **kwargs) -> tuple[np.ndarray, bool]:
        """IK for a TCP at ``p_target`` (3,), z pointing down (-z base), rotated ``yaw`` about z.

        The parallel gripper is symmetric, so yaw and yaw + pi grasp alike: take the one nearer
        the hand yaw at ``q_init`` (so joint 7 does not swing half a turn), and fall back to the
        other if that fails (e.g. joint 7 at its limit). Keyword args go to :meth:`ik`.

        Returns:
            (q (7,), success).
        """
        return top_down_ik(self, p_target, yaw, q_init, **kwargs)

    def _update(self, q: np.ndarray) -> None:
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.tcp_id)

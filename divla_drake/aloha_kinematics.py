"""ViperX vx300s (one ALOHA arm) forward and inverse kinematics with pinocchio.

The model is parsed from the same converted MJCF that :func:`divla_drake.robots.aloha.add_aloha`
loads into Drake, with the fingers locked (the TCP sits on the gripper link, so they do not move
it) and a ``tcp`` frame added at the same pose as Drake's. Poses are 4x4 matrices ``X_BT`` of the
TCP in the arm's base frame; the interface is :class:`divla_drake.kinematics.PandaKinematics`'s
(``fk``, ``ik``, ``ik_top_down``), so the experts use either.

The arm has 6 joints, so a top-down TCP pose (position, z down, yaw) fixes them: no null space,
and the yaw of a parallel grasp is free up to pi, which is where the solver has a choice.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from divla_drake.kinematics import top_down_ik
from divla_drake.robots.aloha import (
    ALOHA_LIMITS,
    ARM_JOINTS,
    FINGER_JOINTS,
    GRIPPER_BODY,
    Q_HOME,
    R_GRIPPER_TCP,
    TCP_FRAME,
    TCP_OFFSET,
    aloha_mjcf,
)


class AlohaKinematics:
    """FK and damped-least-squares IK of one vx300s's ``tcp`` in its base frame.

    Args:
        damping: DLS damping lambda; keeps steps bounded near singularities.
        max_step: largest joint change per iteration, rad.
    """

    n = len(ARM_JOINTS)

    def __init__(self, *, damping: float = 1e-3, max_step: float = 0.5):
        full = pin.buildModelFromMJCF(str(aloha_mjcf()))
        locked = [full.getJointId(name) for name in FINGER_JOINTS]
        model = pin.buildReducedModel(full, locked, pin.neutral(full))
        names = [model.names[i] for i in range(1, model.njoints)]
        if tuple(names) != ARM_JOINTS:
            raise RuntimeError(f"unexpected pinocchio joint order {names=}")
        g = model.getFrameId(GRIPPER_BODY)
        f_g = model.frames[g]
        self.tcp_id = model.addFrame(pin.Frame(
            TCP_FRAME, f_g.parentJoint, g,
            f_g.placement * pin.SE3(R_GRIPPER_TCP, np.array([TCP_OFFSET, 0.0, 0.0])),
            pin.FrameType.OP_FRAME))
        self.model, self.data = model, model.createData()
        self.q_lower, self.q_upper = ALOHA_LIMITS.q_lower.copy(), ALOHA_LIMITS.q_upper.copy()
        self.damping, self.max_step = damping, max_step

    def fk(self, q_arm: np.ndarray) -> np.ndarray:
        """Returns X_BT (4, 4) for arm joint positions ``q_arm`` (6,)."""
        self._update(np.asarray(q_arm, float))
        return self.data.oMf[self.tcp_id].homogeneous.copy()

    def ik(self, X_target: np.ndarray, q_init: np.ndarray, *, max_iters: int = 150,
           tol_pos: float = 1e-4, tol_rot: float = 1e-3) -> tuple[np.ndarray, bool]:
        """Solves fk(q) = X_target by damped least squares from ``q_init``, then from seeds.

        The seeds after ``q_init``: Q_HOME turned toward the target (waist), with the wrist
        rotate and forearm roll at their home values. Every iterate stays within the limits.

        Returns:
            (q (6,), success). On failure q is the first attempt's last iterate.
        """
        X_target = np.asarray(X_target, float)
        q_init = np.clip(np.asarray(q_init, float).reshape(self.n), self.q_lower, self.q_upper)
        p = X_target[:3, 3]
        seeds = [q_init]
        q = Q_HOME.copy()
        q[0] = np.arctan2(p[1], p[0])
        seeds.append(q)
        first = None
        for q0 in seeds:
            q, ok = self._solve(p, X_target[:3, :3], q0, max_iters, tol_pos, tol_rot)
            if ok:
                return q, True
            first = q if first is None else first
        return first, False

    def _solve(self, p_des, R_des, q, max_iters, tol_pos, tol_rot):
        q = np.array(q, float)
        lam2I = self.damping ** 2 * np.eye(6)
        stall_check = np.inf
        for it in range(max_iters + 1):
            self._update(q)
            X = self.data.oMf[self.tcp_id]
            err = np.concatenate([p_des - X.translation, pin.log3(R_des @ X.rotation.T)])
            if np.linalg.norm(err[:3]) < tol_pos and np.linalg.norm(err[3:]) < tol_rot:
                return q, True
            if it % 25 == 24:
                e = np.linalg.norm(err)
                if e > 0.9 * stall_check:
                    break
                stall_check = e
            J = pin.computeFrameJacobian(self.model, self.data, q, self.tcp_id,
                                         pin.LOCAL_WORLD_ALIGNED)
            dq = J.T @ np.linalg.solve(J @ J.T + lam2I, err)
            step = np.max(np.abs(dq))
            if step > self.max_step:
                dq *= self.max_step / step
            q = np.clip(q + dq, self.q_lower, self.q_upper)
        return q, False

    def ik_top_down(self, p_target: np.ndarray, yaw: float, q_init: np.ndarray,
                    **kwargs) -> tuple[np.ndarray, bool]:
        """IK for a TCP at ``p_target`` (3,), z pointing down, rotated ``yaw`` about z.

        yaw and yaw + pi grasp alike: the one nearer the TCP's yaw at ``q_init`` is tried
        first, so the wrist does not turn half a round.
        """
        return top_down_ik(self, p_target, yaw, q_init, **kwargs)

    def _update(self, q: np.ndarray) -> None:
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self.tcp_id)

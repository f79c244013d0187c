"""Pinocchio kinematics of the Panda TCP, checked against Drake's model of the same URDF."""

import time

import numpy as np
import pytest
from pydrake.multibody.plant import DiscreteContactApproximation, MultibodyPlant

from divla_drake.kinematics import PandaKinematics
from divla_drake.robots.panda import PANDA_LIMITS, Q_HOME, add_panda, set_panda_positions

L = PANDA_LIMITS


@pytest.fixture(scope="module")
def kin():
    return PandaKinematics()


def _rot_err(R_a, R_b):
    return np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1) / 2, -1, 1))


def test_fk_matches_drake(kin):
    plant = MultibodyPlant(time_step=0.002)
    plant.set_discrete_contact_approximation(DiscreteContactApproximation.kSap)
    instance = add_panda(plant)
    plant.Finalize()
    context = plant.CreateDefaultContext()
    base, tcp = plant.GetFrameByName("panda_link0"), plant.GetFrameByName("panda_tcp")
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(L.q_lower, L.q_upper)
        set_panda_positions(plant, context, instance, q, rng.uniform(0, 0.08))
        X_drake = plant.CalcRelativeTransform(context, base, tcp).GetAsMatrix4()
        np.testing.assert_allclose(kin.fk(q), X_drake, atol=1e-9)


def test_home_points_down_in_front(kin):
    X = kin.fk(Q_HOME)
    np.testing.assert_allclose(X[:3, 2], [0, 0, -1], atol=1e-6)
    np.testing.assert_allclose(X[:3, 0], [1, 0, 0], atol=1e-6)  # Yaw 0.
    assert 0.25 < X[0, 3] < 0.4 and abs(X[1, 3]) < 1e-6 and 0.4 < X[2, 3] < 0.6


def test_ik_reaches_random_reachable_poses(kin):
    rng = np.random.default_rng(1)
    n, successes, times = 100, 0, []
    for _ in range(n):
        X = kin.fk(rng.uniform(L.q_lower, L.q_upper))
        t = time.perf_counter()
        q, ok = kin.ik(X, Q_HOME)
        times.append(time.perf_counter() - t)
        assert np.all(q >= L.q_lower) and np.all(q <= L.q_upper)
        if ok:
            successes += 1
            X_q = kin.fk(q)
            assert np.linalg.norm(X_q[:3, 3] - X[:3, 3]) < 1e-4
            assert _rot_err(X_q[:3, :3], X[:3, :3]) < 1e-3
    print(f"IK success {successes / n:.2f}, median {np.median(times) * 1e3:.2f} ms")
    assert successes >= 0.9 * n


def test_ik_is_deterministic(kin):
    X = kin.fk(Q_HOME + np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.4]))
    q1, ok1 = kin.ik(X, Q_HOME)
    q2, ok2 = kin.ik(X, Q_HOME)
    assert ok1 and ok2
    np.testing.assert_array_equal(q1, q2)


@pytest.mark.parametrize("yaw", [0.0, 0.7, -1.2, 2.5, np.pi])
def test_ik_top_down(kin, yaw):
    p = np.array([0.5, -0.15, 0.1])
    q, ok = kin.ik_top_down(p, yaw, Q_HOME)
    assert ok
    X = kin.fk(q)
    np.testing.assert_allclose(X[:3, 3], p, atol=1e-4)
    np.testing.assert_allclose(X[:3, 2], [0, 0, -1], atol=1e-3)
    # The TCP x axis is along yaw, up to the gripper's pi symmetry ...
    heading = np.arctan2(X[1, 0], X[0, 0])
    assert abs(np.sin(heading - yaw)) < 1e-3
    # ... taken on the side nearer the start's heading (0 at Q_HOME): no half turn of joint 7.
    assert np.cos(heading) > 0
    assert abs(q[6] - Q_HOME[6]) < np.pi / 2 + 0.5

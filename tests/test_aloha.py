"""The offline bimanual ALOHA (ViperX vx300s from gym-aloha): conversion, plant, 14-D mapping."""

import hashlib
import time

import numpy as np
import pytest
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    DiscreteContactApproximation,
    MultibodyPlant,
    MultibodyPlantConfig,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, MatrixGain

from divla_drake.robots import aloha
from divla_drake.robots.aloha import (
    ACTION_DIM,
    ALOHA_LIMITS,
    FINGER_JOINTS,
    JOINTS,
    OPENING_HOME,
    Q_HOME,
    add_aloha,
    aloha_action_adapters,
    aloha_mjcf,
    home_action,
    normalize_opening,
    set_aloha_positions,
    unnormalize_opening,
)


def _plant(builder=None, gravity=False):
    builder = builder or DiagramBuilder()
    plant, _ = AddMultibodyPlant(MultibodyPlantConfig(
        time_step=0.002, discrete_contact_approximation="sap"), builder)
    left, right = add_aloha(plant, gravity=gravity)
    plant.Finalize()
    return builder, plant, (left, right)


def _hold(action, *, gravity, t=1.0):
    """Simulates both arms for ``t`` s commanded to the constant 14-D ``action``, starting at
    home. Returns (14-D observed state at the end, plant, arms, context, wall time)."""
    builder, plant, (left, right) = _plant(gravity=gravity)
    m = aloha_action_adapters()
    src = builder.AddSystem(ConstantVectorSource(np.asarray(action, float)))
    for inst, M in ((left, m.action_to_left), (right, m.action_to_right)):
        gain = builder.AddSystem(MatrixGain(M))
        builder.Connect(src.get_output_port(), gain.get_input_port())
        builder.Connect(gain.get_output_port(), plant.get_desired_state_input_port(inst))
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = plant.GetMyMutableContextFromRoot(sim.get_mutable_context())
    for inst in (left, right):
        set_aloha_positions(plant, ctx, inst, Q_HOME, OPENING_HOME)
    sim.Initialize()
    t0 = time.perf_counter()
    sim.AdvanceTo(t)
    wall = time.perf_counter() - t0
    x = np.concatenate([plant.GetPositionsAndVelocities(ctx, i) for i in (left, right)])
    return m.state_to_obs @ x, plant, (left, right), ctx, wall


@pytest.fixture(scope="module")
def aloha_plant():
    _, plant, arms = _plant()
    return plant, arms


def test_plant_counts_and_actuator_order(aloha_plant):
    plant, (left, right) = aloha_plant
    # world + 2 x (base, shoulder, upper_arm, upper_forearm, lower_forearm, wrist, gripper,
    # camera_focus, gripper_prop, left_finger, right_finger).
    assert plant.num_bodies() == 1 + 2 * 11
    assert plant.num_actuators() == 16
    assert [plant.GetModelInstanceName(i) for i in (left, right)] == ["aloha_left", "aloha_right"]
    for inst in (left, right):
        acts = [plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices(inst)]
        assert [a.joint().name() for a in acts] == list(JOINTS)
        # Positions are in the same order, so the desired state lines up with the state.
        assert [a.joint().position_start() for a in acts] == sorted(
            a.joint().position_start() for a in acts)
        assert plant.get_desired_state_input_port(inst).size() == 16
        assert plant.get_state_output_port(inst).size() == 16
        # The forcerange fix: effort limits are torques/forces, not the joints' ctrlrange.
        assert [a.effort_limit() for a in acts[:6]] == list(ALOHA_LIMITS.tau_max)
        assert [a.effort_limit() for a in acts[6:]] == [ALOHA_LIMITS.gripper_force] * 2
        assert all(a.get_controller_gains().p > 0 and a.get_controller_gains().d > 0
                   for a in acts)
        assert not plant.is_gravity_enabled(inst)
        for j, lo, hi in zip(JOINTS[:6], ALOHA_LIMITS.q_lower, ALOHA_LIMITS.q_upper):
            joint = plant.GetJointByName(j, inst)
            assert joint.position_lower_limits()[0] == pytest.approx(lo)
            assert joint.position_upper_limits()[0] == pytest.approx(hi)
        lf, rf = (plant.GetJointByName(j, inst) for j in FINGER_JOINTS)
        assert lf.position_lower_limits()[0] == pytest.approx(ALOHA_LIMITS.gripper_min_opening / 2)
        assert rf.position_lower_limits()[0] == pytest.approx(-ALOHA_LIMITS.gripper_max_opening / 2)


def test_arms_face_each_other(aloha_plant):
    plant, (left, right) = aloha_plant
    ctx = plant.CreateDefaultContext()
    for inst in (left, right):
        set_aloha_positions(plant, ctx, inst, Q_HOME, OPENING_HOME)
    pl, pr = (plant.EvalBodyPoseInWorld(ctx, plant.GetBodyByName("gripper_link", i))
              .translation() for i in (left, right))
    np.testing.assert_allclose(pl * [-1, 1, 1], pr, atol=1e-4)  # Mirror images about x = 0.
    assert -0.469 < pl[0] < -0.2 and pl[1] == pytest.approx(0.5) and pl[2] > 0.2


def test_action_mapping_round_trip():
    m = aloha_action_adapters()
    assert m.action_to_left.shape == m.action_to_right.shape == (16, ACTION_DIM)
    assert m.state_to_obs.shape == (ACTION_DIM, 32)
    assert m.action_to_desired.shape == (32, ACTION_DIM)
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, ACTION_DIM)
    a[[6, 13]] = [0.05, 0.1]
    xl, xr = m.action_to_left @ a, m.action_to_right @ a
    np.testing.assert_array_equal(xl[:6], a[:6])
    np.testing.assert_allclose(xl[6:8], [0.025, -0.025])  # One opening -> two fingers.
    np.testing.assert_array_equal(xr[:6], a[7:13])
    np.testing.assert_allclose(xr[6:8], [0.05, -0.05])
    np.testing.assert_array_equal(np.concatenate([xl[8:], xr[8:]]), 0)  # Zero desired velocity.
    np.testing.assert_allclose(m.action_to_desired @ a, np.concatenate([xl, xr]))
    # Inverse: plant states -> 14-D observation, the velocities dropped.
    np.testing.assert_allclose(m.left_to_obs @ xl + m.right_to_obs @ xr, a)
    np.testing.assert_allclose(m.state_to_obs @ m.action_to_desired, np.eye(ACTION_DIM),
                               atol=1e-15)
    # A measured state with unequal fingers reads as their separation.
    x = np.zeros(32)
    x[6:8], x[16 + 6:16 + 8], x[8:16] = [0.03, -0.02], [0.04, -0.04], 7.0
    np.testing.assert_allclose((m.state_to_obs @ x)[[6, 13]], [0.05, 0.08])
    np.testing.assert_allclose(home_action()[[6, 13]], OPENING_HOME)
    with pytest.raises(ValueError):
        m.state_to_obs[0, 0] = 1.0  # Read-only.
    np.testing.assert_allclose(normalize_opening(unnormalize_opening([0.0, 0.3, 1.0])),
                               [0.0, 0.3, 1.0])
    assert normalize_opening(2 * 0.058) == pytest.approx(1.0)


@pytest.mark.parametrize("gravity", [False, True])
def test_holds_home_under_pd(gravity):
    obs, *_, wall = _hold(home_action(), gravity=gravity)
    err = np.degrees(np.abs(obs - home_action())[np.r_[0:6, 7:13]])
    assert err.max() < 1.0, f"joint error {err} deg (gravity={gravity}, wall {wall:.2f} s)"
    np.testing.assert_allclose(obs[[6, 13]], OPENING_HOME, atol=1e-3)


def test_fingers_follow_commanded_opening():
    for opening in (ALOHA_LIMITS.gripper_max_opening - 0.004,
                    ALOHA_LIMITS.gripper_min_opening + 0.002):
        a = home_action()
        a[6], a[13] = opening, 0.07
        obs, plant, (left, _), ctx, _ = _hold(a, gravity=True, t=0.5)
        np.testing.assert_allclose(obs[[6, 13]], [opening, 0.07], atol=1e-3)
        q = plant.GetPositions(ctx, left)
        np.testing.assert_allclose(q[6:8], [opening / 2, -opening / 2], atol=1e-3)


def test_self_collision_filtered_and_arms_collide():
    builder, plant, (left, right) = _plant()
    diagram = builder.Build()
    ctx = plant.GetMyContextFromRoot(diagram.CreateDefaultContext())
    for inst in (left, right):
        set_aloha_positions(plant, ctx, inst, Q_HOME, ALOHA_LIMITS.gripper_min_opening)
    query = plant.get_geometry_query_input_port().Eval(ctx)
    assert query.ComputePointPairPenetration() == []
    inspector = query.inspector()
    n = {i: len([g for g in inspector.GetAllGeometryIds()
                 if inspector.GetProximityProperties(g) is not None
                 and plant.GetBodyFromFrameId(inspector.GetFrameId(g)).model_instance() == i])
         for i in (left, right)}
    # Only left-right pairs remain candidates (the bases have no collision geometry).
    assert len(inspector.GetCollisionCandidates()) == n[left] * n[right] > 0


def test_requires_sap():
    plant = MultibodyPlant(time_step=0.002)
    plant.set_discrete_contact_approximation(DiscreteContactApproximation.kTamsi)
    with pytest.raises(ValueError, match="SAP"):
        add_aloha(plant)


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_conversion_cached_and_deterministic(tmp_path, monkeypatch):
    calls = []
    convert = aloha._convert
    monkeypatch.setattr(aloha, "_convert", lambda src, out: (calls.append(out), convert(src, out)))
    digests = []
    for name in ("a", "b"):
        monkeypatch.setenv("DIVLA_DRAKE_CACHE", str(tmp_path / name))
        mjcf = aloha_mjcf()
        assert mjcf.is_relative_to(tmp_path / name)
        assert aloha_mjcf() == mjcf  # Second call: cached, no rebuild.
        digests.append(_digest(mjcf.parent))
    assert len(calls) == 2
    assert digests[0] == digests[1]
    assert len(digests[0]) == 1 + 1 + 11  # MJCF, manifest, 11 OBJ.
    text = mjcf.read_text()
    assert '<mujoco model="vx300s">' in text and "ctrlrange" not in text
    assert ".stl" not in text and "vx300s_left/" not in text
    obj = next((mjcf.parent / "meshes").glob("*.obj")).read_text()
    assert "\nvn " in obj  # Normals: Drake rejects OBJ without them.
    assert not list(tmp_path.glob("*/robots/.*tmp*"))


def test_tcp_frame_and_pinocchio_kinematics_agree(aloha_plant):
    from divla_drake.aloha_kinematics import AlohaKinematics

    plant, (left, right) = aloha_plant
    kin = AlohaKinematics()
    ctx = plant.CreateDefaultContext()
    rng = np.random.default_rng(1)
    for inst, X_WB in ((left, aloha.X_W_LEFT), (right, aloha.X_W_RIGHT)):
        q = rng.uniform(-1.0, 1.0, 6)
        set_aloha_positions(plant, ctx, inst, q, 0.08)
        X_WT = plant.CalcRelativeTransform(ctx, plant.world_frame(), plant.GetFrameByName(aloha.TCP_FRAME, inst))
        np.testing.assert_allclose((X_WB.inverse() @ X_WT).GetAsMatrix4(), kin.fk(q), atol=1e-12)
    # The TCP sits between the pads: 9 mm short of the fingertips, on the gripper's axis.
    set_aloha_positions(plant, ctx, left, Q_HOME, ALOHA_LIMITS.gripper_max_opening)
    X_GT = plant.CalcRelativeTransform(ctx, plant.GetBodyByName("gripper_link", left).body_frame(),
                                       plant.GetFrameByName(aloha.TCP_FRAME, left))
    np.testing.assert_allclose(X_GT.translation(), [aloha.TCP_OFFSET, 0, 0], atol=1e-12)
    np.testing.assert_allclose(X_GT.rotation().matrix()[:, 1], [0, 1, 0], atol=1e-12)  # y: closing axis


def test_top_down_ik_round_trip():
    from divla_drake.aloha_kinematics import AlohaKinematics

    kin = AlohaKinematics()
    for p, yaw in (([0.35, 0.0, 0.02], 0.0), ([0.4, 0.15, 0.1], 1.0), ([0.25, -0.1, 0.2], -2.0)):
        q, ok = kin.ik_top_down(np.array(p), yaw, Q_HOME)
        assert ok and np.all(q >= ALOHA_LIMITS.q_lower) and np.all(q <= ALOHA_LIMITS.q_upper)
        X = kin.fk(q)
        np.testing.assert_allclose(X[:3, 3], p, atol=2e-4)
        np.testing.assert_allclose(X[:3, 2], [0, 0, -1], atol=2e-3)  # pointing down
        # yaw or yaw + pi: a parallel grasp is the same either way.
        assert abs(np.sin(np.arctan2(X[1, 0], X[0, 0]) - yaw)) < 2e-3
    assert not kin.ik_top_down(np.array([0.9, 0.0, 0.02]), 0.0, Q_HOME)[1]  # out of reach

"""The offline Panda: conversion into the cache, and the PD-actuated Drake model."""

import hashlib
import json

import numpy as np
import pytest
from pydrake.math import RigidTransform
from pydrake.multibody.plant import (
    AddMultibodyPlantSceneGraph,
    DiscreteContactApproximation,
    MultibodyPlant,
)
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from divla_drake.robots.panda import (
    ARM_JOINTS,
    FINGER_JOINTS,
    PANDA_LIMITS,
    Q_HOME,
    TCP_OFFSET,
    add_panda,
    desired_state,
    panda_source_dir,
    panda_urdf,
    set_panda_positions,
)


def _make_plant(n_robots=1):
    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlantSceneGraph(builder, time_step=0.002)
    plant.set_discrete_contact_approximation(DiscreteContactApproximation.kSap)
    names = ["panda"] if n_robots == 1 else [f"panda_{i}" for i in range(n_robots)]
    instances = [add_panda(plant, name=n, X_WB=RigidTransform([0.0, 0.8 * i, 0.0]))
                 for i, n in enumerate(names)]
    plant.Finalize()
    return builder, plant, instances


@pytest.fixture(scope="module")
def panda_plant():
    builder, plant, (instance,) = _make_plant()
    return plant, instance, builder.Build()


def test_plant_has_pd_actuators_and_18_desired_state(panda_plant):
    plant, instance, _ = panda_plant
    assert plant.num_actuators(instance) == 9
    assert plant.get_desired_state_input_port(instance).size() == 18
    actuators = [plant.get_joint_actuator(i) for i in plant.GetJointActuatorIndices(instance)]
    # Actuator order defines the desired-state layout.
    assert [a.joint().name() for a in actuators] == list(ARM_JOINTS + FINGER_JOINTS)
    kp = [a.get_controller_gains().p for a in actuators]
    assert kp == [800.0] * 4 + [300.0] * 3 + [1000.0] * 2
    assert all(a.get_controller_gains().d > 0 for a in actuators)
    assert [a.effort_limit() for a in actuators[:7]] == list(PANDA_LIMITS.tau_max)
    assert not plant.is_gravity_enabled(instance)
    assert plant.num_constraints() == 0  # No mimic coupler: each finger has its own PD.


def test_tcp_frame_on_hand(panda_plant):
    plant, instance, _ = panda_plant
    tcp = plant.GetFrameByName("panda_tcp", instance)
    assert tcp.body().name() == "panda_hand"
    X_HT = tcp.GetFixedPoseInBodyFrame()
    np.testing.assert_allclose(X_HT.translation(), [0, 0, TCP_OFFSET])
    np.testing.assert_allclose(X_HT.rotation().matrix(), np.eye(3))


def test_self_collision_filtered(panda_plant):
    plant, instance, diagram = panda_plant
    context = plant.GetMyContextFromRoot(diagram.CreateDefaultContext())
    set_panda_positions(plant, context, instance, Q_HOME, 0.0)  # Fingers closed: hulls touch.
    query = plant.get_geometry_query_input_port().Eval(context)
    assert query.ComputePointPairPenetration() == []


def test_desired_state_layout():
    x = desired_state(Q_HOME, 0.06, v_arm=np.arange(7.0), gripper_speed=-0.02)
    np.testing.assert_array_equal(x[:7], Q_HOME)
    np.testing.assert_allclose(x[7:9], [0.03, 0.03])
    np.testing.assert_array_equal(x[9:16], np.arange(7.0))
    np.testing.assert_allclose(x[16:], [-0.01, -0.01])
    np.testing.assert_allclose(desired_state(Q_HOME, 0.5)[7:9], [0.04, 0.04])  # Clipped.


def test_requires_sap():
    plant = MultibodyPlant(time_step=0.002)
    plant.set_discrete_contact_approximation(DiscreteContactApproximation.kTamsi)
    with pytest.raises(ValueError, match="SAP"):
        add_panda(plant)


def test_two_pandas():
    _, plant, instances = _make_plant(n_robots=2)
    assert [plant.GetModelInstanceName(i) for i in instances] == ["panda_0", "panda_1"]
    assert plant.num_actuators() == 18


def _digest(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_conversion_is_deterministic(tmp_path, monkeypatch):
    digests = []
    for name in ("a", "b"):
        monkeypatch.setenv("DIVLA_DRAKE_CACHE", str(tmp_path / name))
        urdf = panda_urdf()
        assert urdf.is_relative_to(tmp_path / name)
        digests.append(_digest(urdf.parent))
    assert digests[0] == digests[1]
    assert len(digests[0]) == 1 + 1 + 10 + 10  # urdf, manifest, 10 glTF, 10 OBJ.
    assert not list(tmp_path.glob("*/robots/.*tmp*"))  # No leftover temporary directories.


def _gltf_triangles(path):
    gltf = json.loads(path.read_text())
    return sum(gltf["accessors"][prim["indices"]]["count"] // 3
               for mesh in gltf["meshes"] for prim in mesh["primitives"])


def test_visuals_decimated_and_aligned():
    import trimesh

    out = panda_urdf().parent
    src = panda_source_dir() / "meshes"
    n_src = n_out = 0
    R = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])  # Drake's y-up -> z-up.
    for gltf in sorted((out / "meshes" / "visual").glob("*.gltf")):
        dae = trimesh.load(src / "visual" / f"{gltf.stem}.dae", force="scene")
        n_src += sum(len(g.faces) for g in dae.geometry.values())
        n_out += _gltf_triangles(gltf)
        # As Drake will see it, the visual mesh must fill the collision hull (within ~1 cm).
        scene = trimesh.load(gltf, force="scene")
        v = np.vstack([trimesh.transform_points(scene.geometry[g].vertices, T)
                       for T, g in (scene.graph[n] for n in scene.graph.nodes_geometry)])
        v = trimesh.transform_points(v, R)
        hull = trimesh.load(out / "meshes" / "collision" / f"{gltf.stem}.obj")
        np.testing.assert_allclose(v.min(0), hull.bounds[0], atol=0.01, err_msg=gltf.stem)
        np.testing.assert_allclose(v.max(0), hull.bounds[1], atol=0.01, err_msg=gltf.stem)
    assert n_src > 100_000
    assert n_out < 0.2 * n_src


def test_holds_home_pose():
    builder, plant, (instance,) = _make_plant()
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = plant.GetMyContextFromRoot(simulator.get_mutable_context())
    set_panda_positions(plant, context, instance, Q_HOME + 0.02, 0.02)
    plant.get_desired_state_input_port(instance).FixValue(context, desired_state(Q_HOME, 0.08))
    simulator.AdvanceTo(1.0)
    q = plant.GetPositions(context, instance)
    np.testing.assert_allclose(q[:7], Q_HOME, atol=1e-2)
    np.testing.assert_allclose(q[7:], [0.04, 0.04], atol=1e-3)


def test_grasps_box():
    """Closing on a free 5 cm box holds it against gravity (the lead tests full pick-and-place)."""
    from pydrake.geometry import Box
    from pydrake.multibody.plant import CoulombFriction
    from pydrake.multibody.tree import SpatialInertia

    builder = DiagramBuilder()
    plant, _ = AddMultibodyPlantSceneGraph(builder, time_step=0.002)
    plant.set_discrete_contact_approximation(DiscreteContactApproximation.kSap)
    instance = add_panda(plant)
    box = plant.AddRigidBody("box", plant.AddModelInstance("box"),
                             SpatialInertia.SolidBoxWithMass(0.1, 0.05, 0.05, 0.05))
    plant.RegisterCollisionGeometry(box, RigidTransform(), Box(0.05, 0.05, 0.05), "box",
                                    CoulombFriction(1.0, 1.0))
    plant.Finalize()
    simulator = Simulator(builder.Build())
    context = plant.GetMyContextFromRoot(simulator.get_mutable_context())
    set_panda_positions(plant, context, instance, Q_HOME, 0.08)
    p_WT = plant.CalcRelativeTransform(
        context, plant.world_frame(), plant.GetFrameByName("panda_tcp")).translation()
    plant.SetFreeBodyPose(context, box, RigidTransform(p_WT))
    plant.get_desired_state_input_port(instance).FixValue(context, desired_state(Q_HOME, 0.0))
    simulator.AdvanceTo(1.0)
    q = plant.GetPositions(context, instance)
    # Default SAP lets the fingers sink ~6 mm into the box; sap_near_rigid_threshold=0.1 fixes it.
    assert 0.035 < q[7] + q[8] < 0.051
    assert abs(plant.GetFreeBodyPose(context, box).translation()[2] - p_WT[2]) < 0.01


def _build_in_worker(target):
    import os
    import time

    from divla_drake.cache import build_once

    def build(tmp):
        with open(target.parent / "calls.log", "a") as log:
            log.write(f"{os.getpid()}\n")
        time.sleep(0.2)  # Wide window for the other workers to race.
        (tmp / "data.txt").write_text("complete")

    return (build_once(target, build) / "data.txt").read_text()


def test_cache_builds_once_under_concurrency(tmp_path):
    import multiprocessing

    target = tmp_path / "entry"
    # fork: spawned workers would re-import this module, pydrake included (seconds each).
    with multiprocessing.get_context("fork").Pool(4) as pool:
        results = pool.map(_build_in_worker, [target] * 4)
    assert results == ["complete"] * 4
    assert len((tmp_path / "calls.log").read_text().split()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [".entry.lock", "calls.log", "entry"]

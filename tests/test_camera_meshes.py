"""Merged camera meshes (divla_drake/scene/camera_meshes.py): the tessellations are closed and
true to their shapes, only the perception role changes, and what the cameras and the shipped
frozen encoder see stays within a few pixel levels and a fraction of a pixel of Drake's parts."""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from pydrake.geometry import Box, Cylinder, Ellipsoid, ProximityProperties, Role, Sphere
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.framework import DiagramBuilder

from divla_drake.scenario import ScenarioError, load_scenario
from divla_drake.scene.camera_meshes import (
    RenderSpec,
    merge_camera_meshes,
    segments_for,
    tessellate,
)
from divla_drake.scene.visual_geometry import register_visual
from divla_drake.sorting_scene import sample_layout
from divla_drake.station import make_sorting_diagram

ENCODER = Path(__file__).resolve().parents[1] / "divla_drake" / "checkpoints" / "divla_tiny" / "encoder"


@pytest.mark.parametrize("shape, volume", [
    (Box(0.1, 0.2, 0.3), 0.006),
    (Cylinder(0.011, 0.008), np.pi * 0.011 ** 2 * 0.008),
    (Sphere(0.019), 4 / 3 * np.pi * 0.019 ** 3),
    (Ellipsoid(0.031, 0.025, 0.0225), 4 / 3 * np.pi * 0.031 * 0.025 * 0.0225),
])
def test_tessellation_is_closed_outward_and_true_to_the_shape(shape, volume):
    v, n, t = tessellate(shape, 2.5e-4)
    mesh = trimesh.Trimesh(v, t, process=False)
    assert trimesh.Trimesh(v, t).is_watertight  # merged copies of corners close the seams
    assert np.all(np.einsum("ij,ij->i", mesh.face_normals, mesh.triangles_center) > 0)  # outward
    assert np.allclose(np.linalg.norm(n, axis=1), 1)
    assert np.all(np.einsum("ij,ij->i", n[t].mean(1), mesh.face_normals) > 0.5)  # normals agree
    assert mesh.volume == pytest.approx(volume, rel=0.05)  # inscribed: 0.25 mm in 19 mm is ~4% of volume


def test_segments_meet_the_chord_error():
    for r in (0.003, 0.019, 0.05):
        n = segments_for(r, 2.5e-4)
        assert n % 2 == 0 and 8 <= n <= 50
        assert r * (1 - np.cos(np.pi / n)) <= 2.5e-4 or n in (8, 50)
    assert segments_for(1.0, 2.5e-4) == 50  # never finer than Drake's own cylinder
    with pytest.raises(ScenarioError, match="max_chord_error"):
        RenderSpec(max_chord_error=0.0)


def _plant(spec):
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    body = plant.AddRigidBody("toy", SpatialInertia.SolidBoxWithMass(0.1, 0.05, 0.05, 0.05))
    brown, black = (0.5, 0.3, 0.1, 1.0), (0.0, 0.0, 0.0, 1.0)
    parts = [(Sphere(0.02), brown, (0, 0, 0.05)), (Box(0.05, 0.04, 0.03), brown, (0, 0, 0)),
             (Sphere(0.003), black, (0.01, 0.015, 0.06)), (Sphere(0.003), black, (-0.01, 0.015, 0.06))]
    for k, (shape, rgba, xyz) in enumerate(parts):
        X = RigidTransform(xyz)
        plant.RegisterVisualGeometry(body, X, shape, f"v{k}", np.asarray(rgba))
        plant.RegisterCollisionGeometry(body, X, shape, f"c{k}", ProximityProperties())
    world = plant.world_body()
    plant.RegisterVisualGeometry(world, RigidTransform(), Box(1, 1, 0.05), "table", np.array([0.7, 0.6, 0.5, 1]))
    register_visual(plant, world, RigidTransform([0, 0, 1]), Box(1, 1, 0.05), "textured", (1, 1, 1, 1), "tex.png")
    removed = merge_camera_meshes(plant, scene_graph, spec)
    plant.Finalize()
    return removed, scene_graph.model_inspector()


def test_only_the_perception_role_changes():
    removed, merged = _plant(RenderSpec())
    kept, parts = _plant(RenderSpec(merge_meshes=False))
    assert (removed, kept) == (4, 0)
    for role in (Role.kProximity, Role.kIllustration):
        assert merged.NumGeometriesWithRole(role) == parts.NumGeometriesWithRole(role)
    # 4 toy parts -> one mesh per colour (brown, black); the lone table box and the textured box stay.
    assert parts.NumGeometriesWithRole(Role.kPerception) == 6
    names = sorted(merged.GetName(g) for g in merged.GetAllGeometryIds(Role.kPerception))
    assert names == ["table", "textured", "v0_camera_mesh", "v2_camera_mesh"]


def _render(scenario, layout):
    """{camera: (H, W, 3) uint8} of the sorting station at its initial state."""
    from pydrake.systems.analysis import Simulator

    station = make_sorting_diagram(scenario, layout, "expert")
    simulator = Simulator(station.diagram)
    station.initialize(simulator.get_mutable_context())
    simulator.Initialize()
    ctx = simulator.get_context()
    return {c.name: np.array(station.diagram.GetOutputPort(f"{c.name}_image").Eval(ctx).data)[..., :3]
            for c in scenario.cameras}


@pytest.fixture(scope="module")
def both_renders():
    """Layout seed 0 of `seen`: a teddy bear (an ellipsoid and five spheres), two toy cars (boxes
    and cylinder wheels) and a hex key, rendered with Drake's parts and with merged meshes."""
    scenario = load_scenario("sorting").replace(setting="seen")
    layout = sample_layout(scenario, 0)
    return (_render(scenario.replace(render=RenderSpec(merge_meshes=False)), layout),
            _render(scenario, layout))


def test_cameras_see_the_same_picture(both_renders):
    parts, merged = both_renders
    for name in parts:
        diff = np.abs(parts[name].astype(int) - merged[name].astype(int))
        # Measured on seeds 0-2: <= 0.012 levels mean, <= 0.04% of pixels off by more than 10 (edges).
        assert diff.mean() < 0.1, (name, diff.mean())
        assert (diff.max(-1) > 10).mean() < 0.002, name


@pytest.mark.slow  # loads the shipped encoder and runs it twice (a few seconds)
def test_frozen_encoder_tokens_do_not_move(both_renders):
    from divla_drake.perception.category_encoder import FrozenEncoder

    encoder = FrozenEncoder.load(ENCODER)
    parts, merged = (encoder(images) for images in both_renders)  # (V, K, 3 + C + F) each
    width = np.array([c.width for c in encoder.cameras])[:, None]
    confident = parts[..., 2] > 0.3  # the encoder's detections (uv, score, categories, feature)
    assert confident.sum() >= 4
    for v, k in zip(*np.nonzero(confident)):
        # The same detection in the other render: the nearest token of that view.
        near = np.argmin(np.linalg.norm(merged[v, :, :2] - parts[v, k, :2], axis=1))
        shift_px = np.linalg.norm(merged[v, near, :2] - parts[v, k, :2]) * width[v, 0]
        assert shift_px < 0.5, (encoder.camera_names[v], k, shift_px)
        # Measured on seeds 0-2: <= 0.09 px, score <= 0.04, categories and feature <= 0.075.
        assert abs(merged[v, near, 2] - parts[v, k, 2]) < 0.1
        assert np.abs(merged[v, near, 3:] - parts[v, k, 3:]).max() < 0.25


def test_scenario_file_turns_merging_off_and_rejects_bad_values(tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text("parts:\n  task: sorting\n  render: {merge_meshes: false, max_chord_error: 0.001}\n"
                    "typo:\n  task: sorting\n  render: {merge_mesh: false}\n"
                    "coarse:\n  task: sorting\n  render: {max_chord_error: 5.0}\n")
    assert load_scenario("sorting", filename=path, name="parts").render == RenderSpec(False, 0.001)
    with pytest.raises(ScenarioError, match="did you mean 'merge_meshes'"):
        load_scenario("sorting", filename=path, name="typo")
    with pytest.raises(ScenarioError, match=r"render.max_chord_error must be in \[1e-6, 1e-2\] m, got 5.0"):
        load_scenario("sorting", filename=path, name="coarse")

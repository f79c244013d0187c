"""Visual-generalization variants (paper §4.2): seeded sampling, and what the camera sees."""

import dataclasses
import os
import shutil

import numpy as np
import pytest
from pydrake.common.yaml import yaml_load_typed
from pydrake.geometry import (
    Box,
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    ProximityProperties,
    RenderCameraCore,
    Role,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from divla_drake.scenario import VISUAL_MODES, ScenarioError, VisualSpec
from divla_drake.scene.visual_geometry import register_visual
from divla_drake.visual import (
    VisualVariant,
    add_distractors,
    render_engine_params,
    sample_visual,
    texture_png,
)

TABLE_RGBA = (0.55, 0.45, 0.35, 1.0)
FLOOR_RGBA = (0.3, 0.3, 0.32, 1.0)
KEEPOUT = (((0.52, 0.15), 0.18), ((0.47, -0.33), 0.26), ((0.0, 0.0), 0.2))


@pytest.fixture(autouse=True)
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("DIVLA_DRAKE_CACHE", str(tmp_path / "cache"))


def _look_at(p_WC, p_WT) -> RigidTransform:
    z = np.subtract(p_WT, p_WC) / np.linalg.norm(np.subtract(p_WT, p_WC))
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    return RigidTransform(RotationMatrix(np.column_stack([x, np.cross(z, x), z])), p_WC)


def _scene(variant: VisualVariant, *, table_rgba=None, texture=None, plain_api=False):
    """A table and floor (with collision geometry), the variant's distractors and one camera."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
    world = plant.world_body()
    boxes = [("table", (1.3, 1.5, 0.05), (0.4, 0.0, -0.025),
              table_rgba or variant.table_rgba or TABLE_RGBA, texture or variant.table_texture),
             ("floor", (4.0, 4.0, 0.1), (0.4, 0.0, -0.8), variant.floor_rgba or FLOOR_RGBA,
              variant.floor_texture)]
    for name, size, xyz, rgba, tex in boxes:
        X = RigidTransform(xyz)
        if plain_api:  # what the scene builder does without this module
            plant.RegisterVisualGeometry(world, X, Box(*size), name, np.asarray(rgba))
        else:
            register_visual(plant, world, X, Box(*size), name, rgba, tex)
        plant.RegisterCollisionGeometry(world, X, Box(*size), f"{name}_c", ProximityProperties())
    add_distractors(plant, variant)
    plant.Finalize()
    scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(render_engine_params(variant)))
    core = RenderCameraCore("vtk", CameraInfo(128, 96, np.deg2rad(60.0)), ClippingRange(0.01, 5.0),
                            RigidTransform())
    sensor = builder.AddSystem(RgbdSensor(
        scene_graph.world_frame_id(), _look_at([1.45, 0.0, 0.75], [0.5, 0.0, 0.0]),
        ColorRenderCamera(core, False), DepthRenderCamera(core, DepthRange(0.02, 4.5))))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    return builder.Build(), scene_graph, sensor


def _render(variant: VisualVariant, **kwargs) -> np.ndarray:
    diagram, _, sensor = _scene(variant, **kwargs)
    context = diagram.CreateDefaultContext()
    image = sensor.color_image_output_port().Eval(sensor.GetMyContextFromRoot(context))
    return np.array(image.data[:, :, :3], dtype=int)


@pytest.fixture(scope="module")
def plain_image():
    return _render(VisualVariant("none"), plain_api=True)


@pytest.mark.parametrize("mode", VISUAL_MODES)
def test_seed_decides_the_variant(mode):
    spec = VisualSpec(mode=mode)
    variants = [sample_visual(spec, seed, keepout=KEEPOUT) for seed in range(6)]
    assert variants == [sample_visual(spec, seed, keepout=KEEPOUT) for seed in range(6)]
    assert all(v.mode == mode for v in variants)
    if mode == "none":
        assert set(variants) == {VisualVariant("none")}
    else:
        assert len(set(variants)) == len(variants)


def test_none_changes_nothing(plain_image):
    variant = sample_visual(VisualSpec(), 3)
    assert variant == VisualVariant("none")
    assert render_engine_params(variant).lights == []  # Drake's default headlight
    # register_visual + add_distractors with "none" renders exactly like the plain plant API.
    np.testing.assert_array_equal(_render(variant), plain_image)


@pytest.mark.parametrize("mode, seed", [("distractors", 0), ("background", 1), ("lighting", 0)])
def test_every_mode_changes_the_image(mode, seed, plain_image):
    image = _render(sample_visual(VisualSpec(mode=mode), seed, keepout=KEEPOUT))
    changed = (np.abs(image - plain_image).max(axis=2) > 10).mean()
    # Table and floor fill ~3/4 of the view; the distractors are a few small objects.
    assert changed > (0.005 if mode == "distractors" else 0.6), f"{mode}: {changed=:.3f}"
    if mode != "distractors":
        assert np.abs(image - plain_image).mean() > 8


def test_lights_are_coloured_and_replace_the_headlight():
    spec = VisualSpec(mode="lighting")
    for seed in range(30):
        v = sample_visual(spec, seed)
        assert spec.n_lights[0] <= len(v.lights) <= spec.n_lights[1]
        assert v.lights[0].type == "directional"
        assert spec.light_intensity[0] - 1e-3 <= sum(li.intensity for li in v.lights) <= spec.light_intensity[1] + 1e-3
        for li in v.lights:
            assert max(li.color) - min(li.color) >= 0.39  # HSV saturation >= 0.4: not white
        params = render_engine_params(v)
        assert [p.type for p in params.lights] == [li.type for li in v.lights]


def test_distractors_respect_keepout_and_are_visual_only():
    spec = VisualSpec(mode="distractors")
    for seed in range(40):
        ds = sample_visual(spec, seed, keepout=KEEPOUT).distractors
        assert spec.n_distractors[0] <= len(ds) <= spec.n_distractors[1]
        for i, d in enumerate(ds):
            xy = np.array(d.xyz[:2])
            assert spec.distractor_area_x[0] <= xy[0] <= spec.distractor_area_x[1]
            assert spec.distractor_area_y[0] <= xy[1] <= spec.distractor_area_y[1]
            for q, r in KEEPOUT:
                assert np.linalg.norm(xy - q) > r + d.radius
            for e in ds[:i]:
                assert np.linalg.norm(xy - np.array(e.xyz[:2])) > d.radius + e.radius
            for p in d.parts:
                assert not p.collide and p.shape in ("box", "cylinder", "sphere")
                extents = p.size if p.shape == "box" else [2 * p.size[0], *p.size[1:]]
                assert all(0.02 - 1e-4 <= s <= 0.08 + 1e-4 for s in extents)
    variant = sample_visual(spec, 0, keepout=KEEPOUT)
    n_parts = sum(len(d.parts) for d in variant.distractors)

    def counts(v):
        inspector = _scene(v)[1].model_inspector()
        return [inspector.NumGeometriesWithRole(r) for r in
                (Role.kProximity, Role.kPerception, Role.kIllustration)]

    base, with_distractors = counts(VisualVariant("none")), counts(variant)
    assert with_distractors == [base[0], base[1] + n_parts, base[2] + n_parts]


def test_texture_files_are_deterministic(tmp_path):
    args = dict(period=16, angle_deg=30, noise_seed=5, size=64)
    path = texture_png("wood", (0.8, 0.6, 0.4), (0.3, 0.2, 0.1), **args)
    assert path.startswith(str(tmp_path / "cache")) and path.endswith(".png")
    data, mtime = open(path, "rb").read(), os.stat(path).st_mtime_ns
    assert texture_png("wood", (0.8, 0.6, 0.4), (0.3, 0.2, 0.1), **args) == path
    assert os.stat(path).st_mtime_ns == mtime  # reused, not rewritten
    other = texture_png("wood", (0.8, 0.6, 0.4), (0.3, 0.2, 0.1), **{**args, "noise_seed": 6})
    assert other != path and open(other, "rb").read() != data
    # Same file name and bytes after the cache is wiped, as in a fresh worker.
    shutil.rmtree(tmp_path / "cache")
    assert texture_png("wood", (0.8, 0.6, 0.4), (0.3, 0.2, 0.1), **args) == path
    assert open(path, "rb").read() == data
    # About half of the background episodes get a table texture, from a bounded pool.
    spec = VisualSpec(mode="background", n_textures=8)
    textured = [v.table_texture for v in (sample_visual(spec, s) for s in range(40)) if v.table_texture]
    assert 8 <= len(textured) <= 32 and len(set(textured)) <= 8
    assert all(os.path.isfile(t) for t in textured)


def test_texture_shows_on_the_table():
    white = (1.0, 1.0, 1.0, 1.0)
    checker = texture_png("checker", (0.95, 0.9, 0.2), (0.1, 0.2, 0.7), period=32, size=256)
    plain = _render(VisualVariant("none"), table_rgba=white)
    textured = _render(VisualVariant("none"), table_rgba=white, texture=checker)
    assert np.abs(textured - plain).mean() > 20
    # Both checker colours show: blue-dominant and yellow-dominant pixels.
    assert ((textured[..., 2] - textured[..., 0]) > 60).mean() > 0.1
    assert ((textured[..., 0] - textured[..., 2]) > 60).mean() > 0.1


@pytest.mark.parametrize("changes, fragments", [
    ({"mode": "distractor"}, ["visual.mode", "did you mean 'distractors'"]),
    ({"n_distractors": [5, 2]}, ["visual.n_distractors", "min <= max"]),
    ({"n_lights": [0, 2]}, ["visual.n_lights"]),
    ({"light_saturation": [0.0, 0.2]}, ["visual.light_saturation"]),
    ({"distractor_area_x": [0.5]}, ["visual.distractor_area_x", "[min, max]"]),
    ({"texture_probability": 1.5}, ["visual.texture_probability", "[0.0, 1.0]"]),
])
def test_bad_fields_name_the_field(changes, fragments):
    with pytest.raises(ScenarioError) as e:
        VisualSpec(**changes)
    for fragment in fragments:
        assert fragment in str(e.value)
    # A field loaded from YAML is only checked by an explicit validate(), as scenario.py does.
    spec = dataclasses.replace(VisualSpec())
    for k, v in changes.items():
        setattr(spec, k, v)
    with pytest.raises(ScenarioError):
        spec.validate()


def test_loads_from_yaml():
    spec = yaml_load_typed(schema=VisualSpec, data="mode: lighting\nn_lights: [2, 3]\n"
                                                   "light_intensity: [0.8, 1.2]\n")
    spec.validate()
    assert spec.mode == "lighting" and spec.n_lights == [2, 3] and spec.n_distractors == [3, 6]
    assert 2 <= len(sample_visual(spec, 0).lights) <= 3

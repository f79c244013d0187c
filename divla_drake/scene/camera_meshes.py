"""What the cameras draw: each body's primitive visual parts merged into one mesh per colour.

RenderEngineVtk runs on Mesa's software rasterizer here, where a camera frame costs a fixed
~4.6 ms at 224 px (clear, FXAA, read-back), ~0.11 ms per visible actor (one per geometry) and
~0.9 ms per `Sphere` or `Ellipsoid`, which Drake tessellates at 50 x 50 (~4.9k triangles, more
than a whole decimated Panda link; docs/stack_facts.md, "Rendering"). A sorting object is 2 to 8
such parts (a teddy bear: a body, a head, two ears and two 3 mm eyes, all spheres), so the objects,
box and table cost far more than the robot. :func:`merge_camera_meshes` gives the cameras one
in-memory OBJ per (body, colour, render label) instead: boxes with the 12 triangles and flat
normals Drake's own box has, round parts (spheres, ellipsoids, cylinders) with as many segments
as `RenderSpec.max_chord_error` needs, at most Drake's 50.

Only the perception role changes. Collision geometry (physics) and illustration geometry
(meshcat, Foxglove) stay the parts they were, so an episode's physics is the same either way.
Textured, translucent or mesh geometry is left alone, and so is a body's single box of a colour
(nothing to merge or save). tests/test_camera_meshes.py bounds the pixel difference and the frozen
encoder's response to it.
"""

# No `from __future__ import annotations`: yaml_load_typed reads RenderSpec's field types.
import io
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from divla_drake.errors import ScenarioError

# Drake's RenderEngineVtk tessellation of a Cylinder (vtkCylinderSource resolution 50): the most a
# merged round part gets.
CYLINDER_SEGMENTS = 50


@dataclass
class RenderSpec:
    # Cameras draw each body's untextured primitive parts as one merged mesh per colour (one VTK
    # actor each, not one per part). Off: the parts as Drake tessellates them. Physics and
    # meshcat are the same either way.
    merge_meshes: bool = True
    # Largest gap, metres, between a merged sphere, ellipsoid or cylinder and its true surface;
    # sets their segment counts (at most Drake's 50). 2.5e-4 is < 0.4 px at 10 cm from the wrist
    # camera, and gives a 3 mm teddy-bear eye 8 segments and its 19 mm head 20, where Drake
    # spends 50 x 50 (~4.9k triangles) on each.
    max_chord_error: float = 2.5e-4

    def __post_init__(self):
        self.validate()

    def validate(self):
        if not isinstance(self.merge_meshes, bool):
            raise ScenarioError(f"render.merge_meshes must be true or false, got {self.merge_meshes!r}")
        if not (isinstance(self.max_chord_error, (int, float)) and 1e-6 <= self.max_chord_error <= 1e-2):
            raise ScenarioError(f"render.max_chord_error must be in [1e-6, 1e-2] m, got "
                                f"{self.max_chord_error!r}")


def segments_for(radius: float, max_chord_error: float) -> int:
    """Even segment count, in [8, 50], whose polygon stays within max_chord_error of the circle."""
    if max_chord_error >= radius:
        return 8
    n = int(np.ceil(np.pi / np.arccos(1.0 - max_chord_error / radius)))
    return int(min(CYLINDER_SEGMENTS, max(8, n + n % 2)))


# ----------------------------------------------------------------------------- tessellation
# Each returns (vertices (V, 3), normals (V, 3), triangles (T, 3)) in the shape's own frame.


def _box(size):
    """Four corners and one normal per face, as Drake's box source: flat shading, crisp edges."""
    half, axes = np.asarray(size, float) / 2, np.eye(3)
    verts, normals, tris = [], [], []
    for k in range(3):
        for sign in (1.0, -1.0):
            u, v = axes[(k + 1) % 3], axes[(k + 2) % 3]
            if sign < 0:
                u, v = v, u  # u x v along the outward normal: counter-clockwise seen from outside.
            first = len(verts)
            verts += [half * (sign * axes[k] + a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            normals += [sign * axes[k]] * 4
            tris += [(first, first + 1, first + 2), (first, first + 2, first + 3)]
    return np.array(verts), np.array(normals), np.array(tris)


def _cylinder(radius, length, segments):
    """Smooth side, flat caps (fans about their centres), along z like Drake's Cylinder."""
    t = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(t), np.sin(t), np.zeros(segments)], 1)
    h = length / 2
    side = np.vstack([radius * ring + [0, 0, -h], radius * ring + [0, 0, h]])
    i = np.arange(segments)
    j = (i + 1) % segments
    side_tris = np.vstack([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
    verts, normals, tris = [side], [np.vstack([ring, ring])], [side_tris]
    for z, sign in ((h, 1.0), (-h, -1.0)):
        k = sum(len(v) for v in verts)
        cap = np.vstack([[0, 0, z], radius * ring + [0, 0, z]])
        verts.append(cap)
        normals.append(np.tile([0, 0, sign], (segments + 1, 1)))
        fan = np.stack([np.zeros(segments, int), 1 + i, 1 + j], 1)
        tris.append(k + (fan if sign > 0 else fan[:, ::-1]))
    return np.vstack(verts), np.vstack(normals), np.vstack(tris)


def _ellipsoid(a, b, c, segments):
    """A latitude-longitude sphere scaled to half-axes (a, b, c), with the ellipsoid's normals."""
    rings = segments // 2
    theta = 2 * np.pi * np.arange(segments) / segments
    phi = np.pi * np.arange(1, rings) / rings  # Latitudes between the poles.
    unit = np.stack([np.outer(np.sin(phi), np.cos(theta)), np.outer(np.sin(phi), np.sin(theta)),
                     np.outer(np.cos(phi), np.ones(segments))], -1).reshape(-1, 3)
    unit = np.vstack([[0, 0, 1], unit, [0, 0, -1]])
    axes = np.array([a, b, c], float)
    normals = unit / axes  # Gradient of sum((x / axes)^2) at x = axes * unit.
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    i = np.arange(segments)
    j = (i + 1) % segments
    tris = [np.stack([np.zeros(segments, int), 1 + i, 1 + j], 1)]  # North cap.
    for r in range(rings - 2):
        top, bottom = 1 + r * segments, 1 + (r + 1) * segments
        tris += [np.stack([top + i, bottom + i, bottom + j], 1), np.stack([top + i, bottom + j, top + j], 1)]
    south, last = len(unit) - 1, 1 + (rings - 2) * segments
    tris.append(np.stack([np.full(segments, south), last + j, last + i], 1))
    return unit * axes, normals, np.vstack(tris)


def tessellate(shape, max_chord_error: float):
    """(vertices, normals, triangles) of a pydrake Box, Cylinder, Sphere or Ellipsoid, or None."""
    kind = type(shape).__name__
    if kind == "Box":
        return _box((shape.width(), shape.depth(), shape.height()))
    if kind == "Cylinder":
        return _cylinder(shape.radius(), shape.length(), segments_for(shape.radius(), max_chord_error))
    if kind == "Sphere":
        r = shape.radius()
        return _ellipsoid(r, r, r, segments_for(r, max_chord_error))
    if kind == "Ellipsoid":
        axes = (shape.a(), shape.b(), shape.c())
        return _ellipsoid(*axes, segments_for(max(axes), max_chord_error))
    return None


def obj_text(verts, normals, tris) -> str:
    """Wavefront OBJ with one normal per vertex (Drake's OBJ reader requires normals)."""
    out = io.StringIO()
    np.savetxt(out, verts, fmt="v %.9g %.9g %.9g")
    np.savetxt(out, normals, fmt="vn %.7g %.7g %.7g")
    f = np.repeat(tris + 1, 2, axis=1)  # "f a//a b//b c//c"
    np.savetxt(out, f, fmt="f %d//%d %d//%d %d//%d")
    return out.getvalue()


# ----------------------------------------------------------------------------- SceneGraph


def merge_camera_meshes(plant, scene_graph, spec: RenderSpec | None = None) -> int:
    """Gives the cameras merged meshes in place of `plant`'s primitive perception geometry.

    Call before ``plant.Finalize()``, after every visual geometry is registered. Per (frame,
    diffuse colour, render label) group of untextured, opaque Box/Cylinder/Sphere/Ellipsoid
    parts, it removes their perception role and registers one perception-only in-memory mesh.

    Returns:
        The number of perception geometries removed (0 when `spec.merge_meshes` is off).
    """
    from pydrake.common import MemoryFile
    from pydrake.geometry import GeometryInstance, InMemoryMesh, Mesh, PerceptionProperties, Role
    from pydrake.math import RigidTransform

    spec = spec or RenderSpec()
    if not spec.merge_meshes:
        return 0
    source = plant.get_source_id()
    inspector = scene_graph.model_inspector()
    groups = defaultdict(list)
    for gid in inspector.GetAllGeometryIds(Role.kPerception):
        props = inspector.GetPerceptionProperties(gid)
        if (not inspector.BelongsToSource(gid, source) or props.HasProperty("phong", "diffuse_map")
                or not props.HasProperty("phong", "diffuse")):
            continue
        rgba = props.GetProperty("phong", "diffuse")
        shape = inspector.GetShape(gid)
        if rgba.a() < 1 or type(shape).__name__ not in ("Box", "Cylinder", "Sphere", "Ellipsoid"):
            continue
        label = props.GetPropertyOrDefault("label", "id", None)
        key = (inspector.GetFrameId(gid), tuple(rgba.rgba), None if label is None else int(label))
        groups[key].append(gid)
    removed = 0
    for (frame, _, _), gids in groups.items():
        if len(gids) == 1 and type(inspector.GetShape(gids[0])).__name__ == "Box":
            continue  # One box: already one actor of 12 triangles, as Drake draws it.
        verts, normals, tris, n = [], [], [], 0
        for g in gids:
            v, nv, t = tessellate(inspector.GetShape(g), spec.max_chord_error)
            X_FG = inspector.GetPoseInFrame(g)
            R = X_FG.rotation().matrix()
            verts.append(v @ R.T + X_FG.translation())
            normals.append(nv @ R.T)
            tris.append(t + n)
            n += len(v)
        name = f"{inspector.GetName(gids[0])}_camera_mesh"
        mesh = Mesh(InMemoryMesh(mesh_file=MemoryFile(
            obj_text(np.vstack(verts), np.vstack(normals), np.vstack(tris)), ".obj", name)))
        props = PerceptionProperties()
        for group, prop_name in (("phong", "diffuse"), ("label", "id")):
            template = inspector.GetPerceptionProperties(gids[0])
            if template.HasProperty(group, prop_name):
                props.AddProperty(group, prop_name, template.GetProperty(group, prop_name))
        instance = GeometryInstance(RigidTransform(), mesh, name)
        instance.set_perception_properties(props)
        for g in gids:
            scene_graph.RemoveRole(source, g, Role.kPerception)
        if frame == scene_graph.world_frame_id():
            scene_graph.RegisterAnchoredGeometry(source, instance)
        else:
            scene_graph.RegisterGeometry(source, frame, instance)
        removed += len(gids)
    return removed

"""A station's frames, cameras and geometry as Foxglove's 3D panel reads them from the MCAP.

:func:`recorder_scene` turns the finalized plant, its scene graph and the cameras into what
``McapRecorder`` writes beside the episode: a /tf frame per body that is not a scored object
(robot links, fixtures, distractors) relative to its parent in the kinematic tree, a frame per
camera on its mount (Drake's camera frame is already the optical one Foxglove expects: +x right,
+y down, +z forward), each camera's pinhole calibration from its ``CameraInfo``, and one
``SceneEntity`` per body with geometry: the illustration role, the one Meshcat shows. Boxes,
spheres, cylinders, capsules and ellipsoids become Foxglove primitives; meshes are embedded as
triangle lists (the file is self-contained, and no file URL has to resolve on the viewer's disk).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from pydrake.geometry import Box, Capsule, Convex, Cylinder, Ellipsoid, Mesh, Role, Sphere
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.sensors import CameraInfo

from divla_drake.perception.camera import camera_pose
from divla_drake.systems.mcap_recorder import WORLD_FRAME, CameraIntrinsics, TfFrame

# Where a mesh or its material gives no colour (Drake's default illustration grey).
DEFAULT_RGBA = (0.9, 0.9, 0.9, 1.0)
# Drake reads glTF as y-up and turns it z-up (+90 deg about x); trimesh keeps the file's axes.
_GLTF_TO_DRAKE = RotationMatrix.MakeXRotation(np.pi / 2).matrix()


def recorder_scene(plant, scene_graph, cameras: Sequence, object_bodies: Sequence) -> dict:
    """The ``frames``, ``calibrations`` and ``scene`` arguments of McapRecorder for a station.

    Args:
        plant: the finalized MultibodyPlant.
        scene_graph: its SceneGraph.
        cameras: the scenario's CameraSpecs (name, parent, pose, width, height, fov_y_deg).
        object_bodies: (body, frame name) of the scored objects, whose poses /objects/poses
            carries (child of the world); they get geometry here but no /tf frame.
    """
    names = body_frame_names(plant, object_bodies)
    objects = {int(body.index()) for body, _ in object_bodies}
    frames = [TfFrame(names[b], _parent_frame(plant, b, names, objects), b)
              for b in range(1, plant.num_bodies()) if b not in objects]
    for spec in cameras:
        body = camera_parent_body(plant, spec.parent)
        frames.append(TfFrame(spec.name, names[body], None if body == 0 else body, camera_pose(spec)))
    return {"frames": frames, "calibrations": camera_intrinsics(cameras),
            "scene": scene_entities(plant, scene_graph, names)}


def body_frame_names(plant, object_bodies: Sequence = ()) -> dict[int, str]:
    """Body index -> frame name: the body's name where it is unique, else "instance/body"
    (ALOHA's two arms share link names); objects keep the names given with them."""
    bodies = [plant.get_body(BodyIndex(b)) for b in range(plant.num_bodies())]
    count: dict[str, int] = {}
    for body in bodies:
        count[body.name()] = count.get(body.name(), 0) + 1
    names = {int(b.index()): b.name() if count[b.name()] == 1
             else f"{plant.GetModelInstanceName(b.model_instance())}/{b.name()}" for b in bodies}
    names[0] = WORLD_FRAME
    names.update({int(body.index()): name for body, name in object_bodies})
    return names


def camera_parent_body(plant, parent: str) -> int:
    """The body index a CameraSpec's ``parent`` names ("world", "body" or "instance/body")."""
    if parent == "world":
        return 0
    if "/" in parent:
        instance, body = parent.split("/", 1)
        return int(plant.GetBodyByName(body, plant.GetModelInstanceByName(instance)).index())
    return int(plant.GetBodyByName(parent).index())


def camera_intrinsics(cameras: Sequence) -> dict[str, CameraIntrinsics]:
    """Each camera's pinhole model, from the same CameraInfo the station renders with."""
    out = {}
    for spec in cameras:
        info = CameraInfo(spec.width, spec.height, np.deg2rad(spec.fov_y_deg))
        out[spec.name] = CameraIntrinsics(info.width(), info.height(), info.focal_x(),
                                          info.focal_y(), info.center_x(), info.center_y())
    return out


def _parent_frame(plant, body: int, names: dict[int, str], objects: set[int]) -> str:
    """The frame of the body's inboard body, or the world for a free body (or one jointed to a
    scored object, whose frame is on another topic and may be absent from /tf)."""
    for j in plant.GetJointIndices():
        joint = plant.get_joint(j)
        if int(joint.child_body().index()) == body:
            parent = int(joint.parent_body().index())
            return WORLD_FRAME if parent in objects else names[parent]
    return WORLD_FRAME


def scene_entities(plant, scene_graph, names: dict[int, str]) -> list[SceneEntity]:
    """One frame-locked entity per body with illustration geometry, id and frame its frame name."""
    inspector = scene_graph.model_inspector()
    entities = []
    for b, name in names.items():
        frame_id = plant.GetBodyFrameIdIfExists(BodyIndex(b))
        geometries = [] if frame_id is None else inspector.GetGeometries(frame_id, Role.kIllustration)
        if not geometries:
            continue
        entity = SceneEntity(frame_id=name, id=name, frame_locked=True)
        for g in geometries:
            props = inspector.GetIllustrationProperties(g)
            rgba = props.GetPropertyOrDefault("phong", "diffuse", None) if props is not None else None
            _add_shape(entity, inspector.GetShape(g), inspector.GetPoseInFrame(g),
                       None if rgba is None else (rgba.r(), rgba.g(), rgba.b(), rgba.a()))
        entities.append(entity)
    return entities


def _add_shape(entity: SceneEntity, shape, X_FG: RigidTransform, rgba) -> None:
    """Appends one Drake shape, posed X_FG in the entity's frame, to ``entity``'s primitives."""
    color = rgba or DEFAULT_RGBA
    if isinstance(shape, Box):
        _fill(entity.cubes.add(), X_FG, (shape.width(), shape.depth(), shape.height()), color)
    elif isinstance(shape, Sphere):
        _fill(entity.spheres.add(), X_FG, (2 * shape.radius(),) * 3, color)
    elif isinstance(shape, Ellipsoid):
        _fill(entity.spheres.add(), X_FG, (2 * shape.a(), 2 * shape.b(), 2 * shape.c()), color)
    elif isinstance(shape, Cylinder | Capsule):  # both along their z axis, as Foxglove's cylinder
        r, length = shape.radius(), shape.length()
        cylinder = entity.cylinders.add(bottom_scale=1.0, top_scale=1.0)
        _fill(cylinder, X_FG, (2 * r, 2 * r, length), color)
        if isinstance(shape, Capsule):
            for z in (-length / 2, length / 2):
                _fill(entity.spheres.add(), X_FG @ RigidTransform([0, 0, z]), (2 * r,) * 3, color)
    elif isinstance(shape, Mesh | Convex):
        source = shape.source()
        if not source.is_path():
            return  # an in-memory mesh: no file to read (none in this project's scenes)
        for part in _mesh_triangles(str(source.path()), tuple(shape.scale3()), rgba):
            triangles = entity.triangles.add()
            triangles.CopyFrom(part)
            _set_pose(triangles.pose, X_FG)
    # HalfSpace and the like: infinite, nothing a 3D panel could frame; none in these scenes.


def _fill(primitive, X_FG: RigidTransform, size, rgba) -> None:
    _set_pose(primitive.pose, X_FG)
    primitive.size.x, primitive.size.y, primitive.size.z = (float(s) for s in size)
    _set_color(primitive.color, rgba)


def _set_pose(pose, X: RigidTransform) -> None:
    pose.position.x, pose.position.y, pose.position.z = X.translation()
    q = X.rotation().ToQuaternion()
    pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = (
        q.w(), q.x(), q.y(), q.z())


def _set_color(color, rgba) -> None:
    color.r, color.g, color.b, color.a = (float(c) for c in rgba)


@functools.lru_cache(maxsize=512)
def _mesh_triangles(path: str, scale: tuple, rgba) -> tuple[TriangleListPrimitive, ...]:
    """The triangle lists of a mesh file, one per part; cached, since filling 20k points into
    protobuf messages one by one takes most of a second and every episode embeds them again."""
    out = []
    for vertices, faces, part_rgba in _mesh_parts(path):
        triangles = TriangleListPrimitive()
        _set_color(triangles.color, rgba or part_rgba or DEFAULT_RGBA)
        for x, y, z in vertices * np.asarray(scale):
            point = triangles.points.add()
            point.x, point.y, point.z = float(x), float(y), float(z)
        triangles.indices.extend(faces.ravel().tolist())
        out.append(triangles)
    return tuple(out)


@functools.lru_cache(maxsize=512)
def _mesh_parts(path: str) -> tuple:
    """(vertices (N, 3) in Drake's mesh frame, faces (M, 3), rgba or None) per part of a mesh file."""
    import trimesh

    scene = trimesh.load(path, force="scene", process=False)
    to_drake = _GLTF_TO_DRAKE if Path(path).suffix.lower() in (".gltf", ".glb") else np.eye(3)
    parts = []
    for node in scene.graph.nodes_geometry:
        transform, geometry_name = scene.graph[node]
        mesh = scene.geometry[geometry_name]
        if not hasattr(mesh, "faces") or len(mesh.faces) == 0:
            continue
        vertices = trimesh.transform_points(np.asarray(mesh.vertices), transform) @ to_drake.T
        parts.append((np.asarray(vertices, np.float64), np.asarray(mesh.faces, np.int64),
                      _material_rgba(mesh)))
    return tuple(parts)


def _material_rgba(mesh):
    """The part's material colour (glTF base colour, OBJ/MTL diffuse), or None."""
    material = getattr(getattr(mesh, "visual", None), "material", None)
    for attribute in ("baseColorFactor", "diffuse"):
        value = getattr(material, attribute, None)
        if value is not None:
            raw = np.asarray(value).ravel()
            value = raw / 255.0 if np.issubdtype(raw.dtype, np.integer) else raw.astype(float)
            return tuple(value[:4]) if len(value) >= 4 else (*value[:3], 1.0)
    return None

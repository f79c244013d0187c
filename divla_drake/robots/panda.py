"""Franka Panda for Drake, built offline from the ``example-robot-data`` pip package.

Drake 1.51 reads neither the package's ``.dae`` visuals nor its ``.stl`` collision meshes, and
``package://drake_models`` would need the internet. So on first use :func:`panda_urdf` converts
the package's Panda into the cache (:mod:`divla_drake.cache`), deterministically:

* visuals: each DAE's parts are merged per colour (fewer render actors), decimated with
  fast-simplification to ``decimate`` of the triangles (render cost is in the geometry:
  43 ms -> 15 ms per 3-camera tick, docs/stack_facts.md, "Rendering") and written as glTF, pre-rotated -90 deg
  about X because Drake reads glTF as y-up;
* collisions: the links' STL (already 200-300 triangles) become OBJ with normals, declared
  convex (``drake:declare_convex``) so point contact and hydroelastic both see the convex hull;
  the fingers keep the URDF's four boxes each, which give flat, stable grasp contacts;
* the URDF gets relative mesh paths (so the bytes do not depend on the cache root), one
  ``<transmission>`` per actuated joint (else Drake makes no actuators), no finger ``<mimic>``
  (each finger has its own PD actuator instead of a coupler), a ``panda_tcp`` frame and a
  collision filter group that removes all robot self-collision (the hulls of neighbours overlap).

Desired-state layout of the Panda model instance (the plant's ``desired_state`` input, size 18)::

    [q_joint1..7, q_finger1, q_finger2, v_joint1..7, v_finger1, v_finger2]

with both finger positions equal to ``gripper_width / 2`` (see :func:`desired_state`).
"""

from __future__ import annotations

import importlib.metadata
import json
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import DiscreteContactApproximation, MultibodyPlant
from pydrake.multibody.tree import ModelInstanceIndex, PdControllerGains

from divla_drake.cache import build_once, cache_dir
from divla_drake.scene.meshes import crease_shaded

ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS: tuple[str, ...] = ("panda_finger_joint1", "panda_finger_joint2")
BASE_FRAME = "panda_link0"
HAND_BODY = "panda_hand"
TCP_FRAME = "panda_tcp"
# Fingertip centre on the hand's z axis: 0.0584 (finger joint origin) + 0.045 (pad centre).
# Same value as the package's ``panda_hand_tcp`` link, which the converted URDF replaces.
TCP_OFFSET = 0.1034

# Bump when the conversion changes, so old cache entries are not reused.
_CONVERTER_VERSION = 2
_DRAKE_NS = "http://drake.mit.edu"


@dataclass(frozen=True)
class PandaLimits:
    """Franka Emika Panda limits (datasheet / libfranka "robot and interface specifications").

    Arrays are per arm joint (7,), in rad, rad/s, rad/s^2, rad/s^3 and N*m.
    """

    q_lower: np.ndarray = field(default_factory=lambda: np.array(
        [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973]))
    q_upper: np.ndarray = field(default_factory=lambda: np.array(
        [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973]))
    v_max: np.ndarray = field(default_factory=lambda: np.array(
        [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]))
    a_max: np.ndarray = field(default_factory=lambda: np.array(
        [15.0, 7.5, 10.0, 12.5, 15.0, 20.0, 20.0]))
    j_max: np.ndarray = field(default_factory=lambda: np.array(
        [7500.0, 3750.0, 5000.0, 6250.0, 7500.0, 10000.0, 10000.0]))
    tau_max: np.ndarray = field(default_factory=lambda: np.array(
        [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]))
    gripper_max_width: float = 0.08  # m, fingers fully open (0.04 each).
    gripper_v_max: float = 0.1  # m/s of width change: Franka Hand moves each finger at 50 mm/s.
    gripper_force: float = 70.0  # N, Franka Hand continuous grasp force; the per-finger effort cap.

    def __post_init__(self):
        for name in ("q_lower", "q_upper", "v_max", "a_max", "j_max", "tau_max"):
            v = np.array(getattr(self, name), float)  # Own, read-only copy: frozen means frozen.
            if v.shape != (7,):
                raise ValueError(f"PandaLimits.{name} must have shape (7,), got {v.shape=}")
            v.flags.writeable = False
            object.__setattr__(self, name, v)
        if not np.all(self.q_lower < self.q_upper):
            raise ValueError(f"{self.q_lower=} must be below {self.q_upper=}")


PANDA_LIMITS = PandaLimits()

# Franka's "ready" pose: TCP pointing straight down at about (0.31, 0, 0.49) m in the base frame,
# hand x axis along base x (yaw 0), elbow up, every joint well inside its limits.
Q_HOME = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
Q_HOME.flags.writeable = False  # A shared constant: copy it to modify.

# PD gains on the joint actuators (docs/stack_facts.md, "Physics": these worked with robot gravity off).
ARM_KP = (800.0,) * 4 + (300.0,) * 3
ARM_KD = (80.0,) * 4 + (30.0,) * 3
FINGER_KP, FINGER_KD = 1000.0, 20.0


# ----------------------------------------------------------------------------- conversion


def panda_source_dir() -> Path:
    """The Panda inside the installed ``example-robot-data`` cmeel prefix (no download)."""
    from cmeel.consts import CMEEL_PREFIX

    dist = importlib.metadata.distribution("example-robot-data")
    path = Path(dist.locate_file(
        f"{CMEEL_PREFIX}/share/example-robot-data/robots/panda_description"))
    if not (path / "urdf" / "panda.urdf").is_file():
        raise FileNotFoundError(f"example-robot-data has no Panda URDF at {path}")
    return path


def panda_urdf(*, decimate: float = 0.1) -> Path:
    """Path of the Drake-loadable Panda URDF, converting it into the cache on first use.

    Args:
        decimate: fraction of visual triangles to keep, in (0, 1]; 1 keeps the full meshes.
            Colour groups keep at least 200 triangles, so 0.1 gives ~10.6% (14.2k of 134k).
    """
    if not 0.0 < decimate <= 1.0:
        raise ValueError(f"decimate must be in (0, 1], got {decimate=}")
    erd = importlib.metadata.version("example-robot-data")
    key = f"panda_v{_CONVERTER_VERSION}_erd{erd}_dec{decimate:g}"
    return build_once(cache_dir("robots", key),
                      lambda out: _convert(panda_source_dir(), out, decimate)) / "panda.urdf"


def _convert(src: Path, out: Path, decimate: float) -> None:
    """Writes panda.urdf, meshes/{visual,collision}/* and manifest.json into ``out``."""
    (out / "meshes" / "visual").mkdir(parents=True)
    (out / "meshes" / "collision").mkdir(parents=True)
    tris = {}
    for dae in sorted((src / "meshes" / "visual").glob("*.dae")):
        tris[dae.stem] = _convert_visual(dae, out / "meshes" / "visual" / f"{dae.stem}.gltf",
                                         decimate)
    for stl in sorted((src / "meshes" / "collision").glob("*.stl")):
        _convert_collision(stl, out / "meshes" / "collision" / f"{stl.stem}.obj")
    (out / "panda.urdf").write_text(_convert_urdf((src / "urdf" / "panda.urdf").read_text()))
    manifest = {"decimate": decimate, "visual_triangles": tris,
                "original_triangles": sum(t[0] for t in tris.values()),
                "decimated_triangles": sum(t[1] for t in tris.values())}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")


def _convert_visual(dae: Path, gltf: Path, decimate: float) -> tuple[int, int]:
    """DAE -> glTF, one decimated mesh per colour. Returns (triangles in, triangles out)."""
    import fast_simplification
    import trimesh

    scene = trimesh.load(dae, force="scene")
    by_colour: dict[tuple[int, ...], list] = {}
    n_in = 0
    for node in sorted(scene.graph.nodes_geometry):  # Sorted: dict order must not leak in.
        T, geom = scene.graph[node]
        mesh = scene.geometry[geom]
        colour = tuple(int(c) for c in mesh.visual.material.baseColorFactor)
        by_colour.setdefault(colour, []).append(
            (trimesh.transform_points(mesh.vertices, T), np.asarray(mesh.faces)))
        n_in += len(mesh.faces)
    # Drake rotates glTF from y-up to z-up (+90 deg about X); undo it so link frames match.
    R = trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0])
    out = trimesh.Scene()
    n_out = 0
    for i, (colour, parts) in enumerate(sorted(by_colour.items())):
        offsets = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
        v = np.vstack([v for v, _ in parts])
        f = np.vstack([f + o for (_, f), o in zip(parts, offsets, strict=True)])
        mesh = trimesh.Trimesh(v, f, process=True)  # Merges the DAE's split vertices.
        # Keep small parts (finger pads, logos) recognisable: they matter in the hand camera.
        target = max(round(decimate * len(mesh.faces)), min(len(mesh.faces), 200))
        if target < len(mesh.faces):
            v, f = fast_simplification.simplify(mesh.vertices, mesh.faces, target_count=target)
            mesh = trimesh.Trimesh(v, f, process=True)
        mesh.apply_transform(R)
        mesh = crease_shaded(mesh)
        # metallic 0 explicitly (glTF defaults to 1, bare metal): the Panda is painted plastic.
        mesh.visual = trimesh.visual.TextureVisuals(material=trimesh.visual.material.PBRMaterial(
            name=f"c{i}", baseColorFactor=colour, metallicFactor=0.0, roughnessFactor=0.6))
        out.add_geometry(mesh, node_name=f"{dae.stem}_c{i}", geom_name=f"{dae.stem}_c{i}")
        n_out += len(mesh.faces)
    files = trimesh.exchange.gltf.export_gltf(out, include_normals=True, embed_buffers=True)
    gltf.write_bytes(files["model.gltf"])
    return n_in, n_out


def _convert_collision(stl: Path, obj: Path) -> None:
    """STL -> OBJ with normals (Drake rejects OBJ without them; Convex ignores them anyway)."""
    import trimesh

    mesh = crease_shaded(trimesh.load(stl, process=True))
    obj.write_text(trimesh.exchange.obj.export_obj(
        mesh, include_normals=True, include_color=False, include_texture=False))


def _convert_urdf(text: str) -> str:
    """Rewrites the package's URDF for Drake (see module docstring)."""
    ET.register_namespace("drake", _DRAKE_NS)
    robot = ET.fromstring(text)
    for mesh in robot.iter("mesh"):
        stem = Path(mesh.get("filename")).stem
        if "/visual/" in mesh.get("filename"):
            mesh.set("filename", f"meshes/visual/{stem}.gltf")
        else:
            mesh.set("filename", f"meshes/collision/{stem}.obj")
            ET.SubElement(mesh, f"{{{_DRAKE_NS}}}declare_convex")
    for joint in robot.findall("joint"):
        for child in list(joint):
            if child.tag in ("mimic", "safety_controller"):  # Coupler not wanted; ROS only.
                joint.remove(child)
            elif child.tag == "dynamics":  # Drake uses damping only; the rest is ROS/Gazebo.
                child.attrib = {"damping": child.get("damping", "0")}
        if joint.get("name") in FINGER_JOINTS:
            joint.find("limit").set("effort", f"{PANDA_LIMITS.gripper_force:g}")
    # Replace the massless panda_hand_tcp link by a plain frame on the hand.
    for elem in list(robot):
        if elem.get("name") in ("panda_hand_tcp", "panda_hand_tcp_joint"):
            robot.remove(elem)
    ET.SubElement(robot, "frame", name=TCP_FRAME, link=HAND_BODY,
                  xyz=f"0 0 {TCP_OFFSET}", rpy="0 0 0")
    for name in ARM_JOINTS + FINGER_JOINTS:  # Actuator order = desired-state order.
        tr = ET.SubElement(robot, "transmission", name=f"{name}_tr")
        ET.SubElement(tr, "type").text = "transmission_interface/SimpleTransmission"
        j = ET.SubElement(tr, "joint", name=name)
        ET.SubElement(j, "hardwareInterface").text = "hardware_interface/EffortJointInterface"
        ET.SubElement(tr, "actuator", name=f"{name}_act")
    group = ET.SubElement(robot, f"{{{_DRAKE_NS}}}collision_filter_group", name="panda_self")
    for link in robot.findall("link"):
        ET.SubElement(group, f"{{{_DRAKE_NS}}}member", link=link.get("name"))
    ET.SubElement(group, f"{{{_DRAKE_NS}}}ignored_collision_filter_group", name="panda_self")
    ET.indent(robot, space="  ")
    header = "<!-- Generated by divla_drake.robots.panda from example-robot-data. -->\n"
    return '<?xml version="1.0"?>\n' + header + ET.tostring(robot, encoding="unicode") + "\n"


# ----------------------------------------------------------------------------- Drake


def add_panda(
    plant: MultibodyPlant,
    *,
    X_WB: RigidTransform | None = None,
    name: str = "panda",
    arm_gains: tuple[Sequence[float], Sequence[float]] = (ARM_KP, ARM_KD),
    finger_gains: tuple[float, float] = (FINGER_KP, FINGER_KD),
    decimate: float = 0.1,
) -> ModelInstanceIndex:
    """Adds a PD-actuated Panda with ``panda_link0`` welded at ``X_WB``. Call before Finalize().

    The robot's gravity is disabled as a stand-in for Franka's own gravity compensation, and its
    self-collisions are filtered. The 9 actuators (arm joints 1-7, then fingers 1, 2) carry
    ``PdControllerGains``, so drive the robot through
    ``plant.get_desired_state_input_port(instance)`` (layout in the module docstring).

    Args:
        plant: a discrete plant whose contact approximation uses the SAP solver (kSap, as
            docs/stack_facts.md; kLagged and kSimilar work too, kTamsi raises): PD actuators need
            it. Register it with a SceneGraph first, or no geometry is added.
        X_WB: pose of the robot base in the world; None for the identity.
        name: model instance name (use distinct names for several robots).
        arm_gains: (kp, kd), each a sequence of 7 values for joints 1-7.
        finger_gains: (kp, kd) applied to each finger.
        decimate: visual triangle fraction, see :func:`panda_urdf`.
    """
    if plant.time_step() <= 0 or (
            plant.get_discrete_contact_approximation() == DiscreteContactApproximation.kTamsi):
        raise ValueError("add_panda needs a discrete plant with a SAP contact approximation "
                         "(plant.set_discrete_contact_approximation(DiscreteContactApproximation"
                         ".kSap)): PD-controlled actuators are not supported otherwise")
    kp, kd = (np.broadcast_to(np.asarray(g, float), (7,)) for g in arm_gains)
    parser = Parser(plant)
    parser.SetAutoRenaming(True)  # A second Panda would otherwise clash on "panda".
    (instance,) = parser.AddModels(str(panda_urdf(decimate=decimate)))
    plant.RenameModelInstance(instance, name)
    plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(BASE_FRAME, instance),
                     RigidTransform() if X_WB is None else X_WB)
    # By name: pre-Finalize, GetJointActuatorIndices(instance) is empty in drake 1.51.
    gains = list(zip(kp, kd, strict=True)) + [tuple(finger_gains)] * len(FINGER_JOINTS)
    for joint, (p, d) in zip(ARM_JOINTS + FINGER_JOINTS, gains, strict=True):
        plant.GetJointActuatorByName(f"{joint}_act", instance).set_controller_gains(
            PdControllerGains(p=float(p), d=float(d)))
    plant.set_gravity_enabled(instance, False)
    return instance


def desired_state(
    q_arm: np.ndarray,
    gripper_width: float,
    v_arm: np.ndarray | None = None,
    gripper_speed: float = 0.0,
) -> np.ndarray:
    """The (18,) desired state ``[q_arm(7), w/2, w/2, v_arm(7), s/2, s/2]``.

    Args:
        q_arm: (7,) arm joint positions, rad.
        gripper_width: finger gap w in m, clipped to [0, 0.08].
        v_arm: (7,) arm joint velocities, rad/s; zeros if None.
        gripper_speed: rate of change of the width s, m/s.
    """
    q_arm = np.asarray(q_arm, float).reshape(7)
    v_arm = np.zeros(7) if v_arm is None else np.asarray(v_arm, float).reshape(7)
    half = 0.5 * float(np.clip(gripper_width, 0.0, PANDA_LIMITS.gripper_max_width))
    s = 0.5 * float(gripper_speed)
    return np.concatenate([q_arm, [half, half], v_arm, [s, s]])


def set_panda_positions(plant: MultibodyPlant, plant_context, instance: ModelInstanceIndex,
                        q_arm: np.ndarray, gripper_width: float) -> None:
    """Sets the Panda's joint positions (and zero velocities) in ``plant_context``."""
    q_arm = np.asarray(q_arm, float).reshape(7)
    for name, q in zip(ARM_JOINTS, q_arm, strict=True):
        plant.GetJointByName(name, instance).set_angle(plant_context, q)
    half = 0.5 * float(np.clip(gripper_width, 0.0, PANDA_LIMITS.gripper_max_width))
    for name in FINGER_JOINTS:
        plant.GetJointByName(name, instance).set_translation(plant_context, half)
    plant.SetVelocities(plant_context, instance, np.zeros(plant.num_velocities(instance)))

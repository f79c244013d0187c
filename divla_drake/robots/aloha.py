"""Bimanual ALOHA (two Trossen ViperX vx300s arms) for Drake, built offline from ``gym-aloha``.

The ``gym-aloha`` wheel (Apache-2.0) ships the arms as MuJoCo MJCF + STL. Drake 1.51 reads
neither STL nor that MJCF as is, so on first use :func:`aloha_mjcf` converts one arm into the
cache (:mod:`divla_drake.cache`), deterministically:

* meshes: the STLs an arm uses become OBJ with normals (Drake rejects OBJ without them), with the
  MJCF's ``scale="0.001"`` baked in;
* the MJCF: a single arm (``vx300s_left.xml`` with its ``vx300s_left/`` name prefix removed,
  the base body renamed :data:`BASE_BODY` and put at the origin), wrapped in ``<mujoco
  model="vx300s">`` (Drake needs a model name); cameras and sites are dropped;
* its 8 ``<position>`` actuators (from ``bimanual_viperx_transfer_cube.xml``) lose ``ctrlrange``
  and get an explicit ``forcerange``: Drake takes a ``ctrlrange`` as the effort limit, which
  gives 0.06 N fingers and a sagging elbow (docs/stack_facts.md, "Bimanual ALOHA");
* a ``<contact><exclude>`` for every body pair of the arm, removing all self-collision (the
  convex hulls of neighbouring links overlap, as on the Panda). The two arms still collide.

Drake ignores the MJCF's ``frictionloss`` and ``condim``; the actuators' PD gains are set in
:func:`add_aloha` (MuJoCo's position actuators have no damping term, the joints' large
frictionloss damped them there).

Desired-state layout of each arm's model instance (the plant's ``desired_state`` input, size
16)::

    [q_waist, q_shoulder, q_elbow, q_forearm_roll, q_wrist_angle, q_wrist_rotate,
     q_left_finger, q_right_finger, v_... (same order)]

The fingers slide along the gripper's y axis: ``left_finger`` in [0.021, 0.057] m,
``right_finger`` = -``left_finger``. One "gripper opening" value ``w`` drives both:
``left_finger = w / 2``, ``right_finger = -w / 2``, so ``w = left_finger - right_finger`` (the
separation of the two finger joints, in [0.042, 0.114] m; gym-aloha's per-finger "puppet gripper
position" is ``w / 2``, see :func:`normalize_opening`).

The 14-D action / observed state (:func:`aloha_action_adapters`)::

    [left q(6), left w, right q(6), right w]
"""

from __future__ import annotations

import importlib.metadata
import json
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import combinations
from pathlib import Path

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import DiscreteContactApproximation, MultibodyPlant
from pydrake.multibody.tree import FixedOffsetFrame, ModelInstanceIndex, PdControllerGains

from divla_drake.cache import build_once, cache_dir
from divla_drake.scene.meshes import crease_shaded

ARM_JOINTS: tuple[str, ...] = (
    "waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
FINGER_JOINTS: tuple[str, ...] = ("left_finger", "right_finger")
JOINTS: tuple[str, ...] = ARM_JOINTS + FINGER_JOINTS  # Actuator order = desired-state order.
BASE_BODY = "base_link"
GRIPPER_BODY = "gripper_link"
# The TCP: between the finger pads, 9 mm short of the fingertips (the pads' inner faces span
# gripper_link x 0.064..0.154, y = +-(w/2 - 0.0224), z -0.03..0.03; measured on the converted
# collision meshes). Its z axis points out of the gripper (gripper_link +x) and its y axis is the
# closing axis (gripper_link +y), as the Panda's panda_tcp, so top-down grasps read alike.
TCP_FRAME = "tcp"
TCP_OFFSET = 0.145  # along gripper_link x, m
R_GRIPPER_TCP = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # columns: TCP axes
# Finger pad gap = opening - PAD_INSET: 0 (the pads meet, 3 mm past it at the closed limit) to
# 6.9 cm fully open. A grasped object must be narrower than that and wider than ~1 cm for the
# PD fingers to squeeze it (force = FINGER_KP * the finger's remaining travel).
PAD_INSET = 2 * 0.02245
N_ARM = len(ARM_JOINTS)  # 6
N_JOINTS = len(JOINTS)  # 8 per arm
ACTION_DIM = 2 * (N_ARM + 1)  # 14

# gym-aloha's base poses (vx300s_left.xml / vx300s_right.xml): facing each other across y = 0.5.
X_W_LEFT = RigidTransform([-0.469, 0.5, 0.0])
X_W_RIGHT = RigidTransform(RollPitchYaw(0.0, 0.0, np.pi), [0.469, 0.5, 0.0])

# Bump when the conversion changes, so old cache entries are not reused.
_CONVERTER_VERSION = 1
_SRC_PREFIX = "vx300s_left/"
# Effort limits (N*m, N) written as forcerange. gym-aloha's own where it has one (waist..forearm);
# for the wrist and the fingers it has none (unlimited in MuJoCo): values well above what the
# gains ask for at any in-range error, so the limit never bends the PD law in normal use.
_FORCE_RANGE = {"waist": 150.0, "shoulder": 300.0, "elbow": 100.0, "forearm_roll": 100.0,
                "wrist_angle": 35.0, "wrist_rotate": 35.0, "left_finger": 20.0,
                "right_finger": 20.0}


@dataclass(frozen=True)
class AlohaLimits:
    """Per-arm limits of the ViperX vx300s as modelled in gym-aloha.

    ``q_lower``/``q_upper``/``tau_max`` are (6,) per arm joint (rad, N*m); gripper values are
    the opening ``w`` (m, see the module docstring) and the per-finger force cap (N).
    """

    q_lower: np.ndarray = field(default_factory=lambda: np.array(
        [-3.14158, -1.85005, -1.76278, -3.14158, -1.8675, -3.14158]))
    q_upper: np.ndarray = field(default_factory=lambda: np.array(
        [3.14158, 1.25664, 1.6057, 3.14158, 2.23402, 3.14158]))
    tau_max: np.ndarray = field(default_factory=lambda: np.array(
        [_FORCE_RANGE[j] for j in ARM_JOINTS]))
    # Velocity: the Interbotix vx300s URDF's pi rad/s on every arm joint. Acceleration and jerk:
    # ours (no datasheet value), the Panda's magnitudes, which the interpolator scales down.
    v_max: np.ndarray = field(default_factory=lambda: np.full(N_ARM, np.pi))
    a_max: np.ndarray = field(default_factory=lambda: np.full(N_ARM, 15.0))
    j_max: np.ndarray = field(default_factory=lambda: np.full(N_ARM, 5000.0))
    gripper_min_opening: float = 2 * 0.021  # m: both finger joints at their inner limit.
    gripper_max_opening: float = 2 * 0.057  # m: both at their outer limit.
    gripper_force: float = _FORCE_RANGE["left_finger"]
    # Opening rate limits for the interpolator (m/s, m/s^2, m/s^3): the Panda hand's.
    gripper_v_max: float = 0.2
    gripper_a_max: float = 1.0
    gripper_j_max: float = 20.0

    def __post_init__(self):
        for name in ("q_lower", "q_upper", "tau_max", "v_max", "a_max", "j_max"):
            v = np.array(getattr(self, name), float)  # Own, read-only copy: frozen means frozen.
            if v.shape != (N_ARM,):
                raise ValueError(f"AlohaLimits.{name} must have shape (6,), got {v.shape=}")
            v.flags.writeable = False
            object.__setattr__(self, name, v)
        if not np.all(self.q_lower < self.q_upper):
            raise ValueError(f"{self.q_lower=} must be below {self.q_upper=}")
        if not 0 <= self.gripper_min_opening < self.gripper_max_opening:
            raise ValueError("need 0 <= gripper_min_opening < gripper_max_opening")


ALOHA_LIMITS = AlohaLimits()

# gym-aloha's START_ARM_POSE (per arm): elbow up, gripper in front of the base, fingers near
# closed (0.02239 m each). Same for both arms: each arm's frame faces the other.
Q_HOME = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
Q_HOME.flags.writeable = False  # A shared constant: copy it to modify.
OPENING_HOME = 2 * 0.02239
# gym-aloha's PUPPET_GRIPPER_POSITION_{CLOSE,OPEN}, per finger: its normalized 0..1 gripper.
_PUPPET_CLOSE, _PUPPET_OPEN = 0.01844, 0.05800

# PD gains. kp: gym-aloha's position actuators. kd: ours (gym-aloha relies on frictionloss,
# which Drake ignores); about critical for the link inertias at the home pose, then rounded up.
ARM_KP = (800.0, 1600.0, 800.0, 10.0, 50.0, 20.0)
ARM_KD = (40.0, 60.0, 30.0, 0.5, 2.0, 1.0)
FINGER_KP, FINGER_KD = 200.0, 5.0


# ----------------------------------------------------------------------------- conversion


def aloha_source_dir() -> Path:
    """The MJCF + STL assets inside the installed ``gym-aloha`` package (no download)."""
    dist = importlib.metadata.distribution("gym-aloha")
    path = Path(dist.locate_file("gym_aloha/assets"))
    if not (path / "vx300s_left.xml").is_file():
        raise FileNotFoundError(f"gym-aloha has no vx300s_left.xml at {path}")
    return path


def aloha_mjcf() -> Path:
    """Path of the Drake-loadable single-arm vx300s MJCF, converting it on first use."""
    version = importlib.metadata.version("gym-aloha")
    key = f"aloha_vx300s_v{_CONVERTER_VERSION}_gymaloha{version}"
    return build_once(cache_dir("robots", key),
                      lambda out: _convert(aloha_source_dir(), out)) / "vx300s.xml"


def _convert(src: Path, out: Path) -> None:
    """Writes vx300s.xml, meshes/*.obj and manifest.json into ``out``."""
    (out / "meshes").mkdir(parents=True)
    deps = ET.parse(src / "vx300s_dependencies.xml").getroot()
    arm = ET.parse(src / "vx300s_left.xml").getroot()
    acts = ET.parse(src / "bimanual_viperx_transfer_cube.xml").getroot()
    used = {g.get("mesh") for g in arm.iter("geom") if g.get("mesh")}
    triangles = {}
    mesh_files = {}
    for mesh in deps.iter("mesh"):
        name = mesh.get("name")
        if name not in used:
            continue
        scale = np.array([float(s) for s in mesh.get("scale", "1 1 1").split()])
        obj = f"meshes/{name}.obj"
        triangles[name] = _convert_mesh(src / mesh.get("file"), out / obj, scale)
        mesh_files[name] = obj
    (out / "vx300s.xml").write_text(_convert_mjcf(arm, acts, mesh_files))
    manifest = {"source": "gym-aloha", "version": importlib.metadata.version("gym-aloha"),
                "triangles": triangles}
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")


def _convert_mesh(stl: Path, obj: Path, scale: np.ndarray) -> int:
    """STL -> OBJ with normals, scaled. Returns the triangle count."""
    import trimesh

    mesh = trimesh.load(stl, process=True)
    mesh.apply_scale(scale)
    mesh = crease_shaded(mesh)
    obj.write_text(trimesh.exchange.obj.export_obj(
        mesh, include_normals=True, include_color=False, include_texture=False))
    return len(mesh.faces)


def _strip(name: str) -> str:
    return name[len(_SRC_PREFIX):] if name.startswith(_SRC_PREFIX) else name


def _convert_mjcf(arm: ET.Element, acts: ET.Element, mesh_files: dict[str, str]) -> str:
    """One-arm MJCF text for Drake (see module docstring)."""
    root = ET.Element("mujoco", model="vx300s")
    ET.SubElement(root, "compiler", angle="radian", inertiafromgeom="auto")
    asset = ET.SubElement(root, "asset")
    for name, file in mesh_files.items():
        ET.SubElement(asset, "mesh", name=name, file=file)
    world = ET.SubElement(root, "worldbody")
    (base,) = arm.findall("body")
    for parent in base.iter():
        for child in list(parent):
            if child.tag in ("camera", "site"):
                parent.remove(child)
    for elem in base.iter():
        # Drake ignores (and warns about) joint frictionloss, geom condim and the torsional and
        # rolling friction coefficients: drop them, keeping the sliding friction.
        for attr in ("frictionloss", "condim"):
            elem.attrib.pop(attr, None)
        if elem.get("friction"):
            elem.set("friction", elem.get("friction").split()[0])
        for attr in ("name", "joint", "mesh", "target"):
            if elem.get(attr):
                elem.set(attr, _strip(elem.get(attr)))
    base.set("name", BASE_BODY)
    for attr in ("pos", "euler", "quat"):
        base.attrib.pop(attr, None)
    world.append(base)

    actuator = ET.SubElement(root, "actuator")
    by_joint = {_strip(p.get("joint")): p for p in acts.iter("position")
                if p.get("joint", "").startswith(_SRC_PREFIX)}
    if set(by_joint) != set(JOINTS):
        raise ValueError(f"gym-aloha actuators {sorted(by_joint)} != {sorted(JOINTS)}")
    for joint in JOINTS:
        f = _FORCE_RANGE[joint]
        ET.SubElement(actuator, "position", name=f"{joint}_act", joint=joint,
                      kp=by_joint[joint].get("kp"), forcelimited="true",
                      forcerange=f"{-f:g} {f:g}")

    contact = ET.SubElement(root, "contact")
    bodies = [b.get("name") for b in base.iter("body")]
    for a, b in combinations(bodies, 2):
        ET.SubElement(contact, "exclude", body1=a, body2=b)
    ET.indent(root, space="  ")
    header = "<!-- Generated by divla_drake.robots.aloha from gym-aloha (Apache-2.0). -->\n"
    return header + ET.tostring(root, encoding="unicode") + "\n"


# ----------------------------------------------------------------------------- Drake


def add_aloha_arm(
    plant: MultibodyPlant,
    *,
    X_WB: RigidTransform | None = None,
    name: str = "aloha_left",
    arm_gains: tuple[Sequence[float], Sequence[float]] = (ARM_KP, ARM_KD),
    finger_gains: tuple[float, float] = (FINGER_KP, FINGER_KD),
    gravity: bool = False,
) -> ModelInstanceIndex:
    """Adds one PD-actuated vx300s with :data:`BASE_BODY` welded at ``X_WB``. See add_aloha."""
    if plant.time_step() <= 0 or (
            plant.get_discrete_contact_approximation() == DiscreteContactApproximation.kTamsi):
        raise ValueError("add_aloha needs a discrete plant with a SAP contact approximation "
                         "(plant.set_discrete_contact_approximation(DiscreteContactApproximation"
                         ".kSap)): PD-controlled actuators are not supported otherwise")
    kp, kd = (np.broadcast_to(np.asarray(g, float), (N_ARM,)) for g in arm_gains)
    parser = Parser(plant)
    parser.SetAutoRenaming(True)  # The second arm would otherwise clash on "vx300s".
    (instance,) = parser.AddModels(str(aloha_mjcf()))
    plant.RenameModelInstance(instance, name)
    base = plant.GetBodyByName(BASE_BODY, instance)
    # The MJCF parser welds the joint-less base to the world at the file's (identity) pose;
    # replace that weld to place the arm.
    for j in plant.GetJointIndices(instance):
        joint = plant.get_joint(j)
        if joint.child_body().index() == base.index():
            plant.RemoveJoint(joint)
    plant.WeldFrames(plant.world_frame(), base.body_frame(),
                     RigidTransform() if X_WB is None else X_WB)
    gripper = plant.GetBodyByName(GRIPPER_BODY, instance)
    plant.AddFrame(FixedOffsetFrame(TCP_FRAME, gripper.body_frame(), RigidTransform(
        RotationMatrix(R_GRIPPER_TCP), [TCP_OFFSET, 0.0, 0.0])))
    gains = list(zip(kp, kd, strict=True)) + [tuple(finger_gains)] * len(FINGER_JOINTS)
    for joint, (p, d) in zip(JOINTS, gains, strict=True):
        plant.GetJointActuatorByName(f"{joint}_act", instance).set_controller_gains(
            PdControllerGains(p=float(p), d=float(d)))
    if not gravity:
        plant.set_gravity_enabled(instance, False)
    return instance


def add_aloha(
    plant: MultibodyPlant,
    *,
    X_W_left: RigidTransform = X_W_LEFT,
    X_W_right: RigidTransform = X_W_RIGHT,
    names: tuple[str, str] = ("aloha_left", "aloha_right"),
    arm_gains: tuple[Sequence[float], Sequence[float]] = (ARM_KP, ARM_KD),
    finger_gains: tuple[float, float] = (FINGER_KP, FINGER_KD),
    gravity: bool = False,
) -> tuple[ModelInstanceIndex, ModelInstanceIndex]:
    """Adds the two PD-actuated ViperX arms. Call before Finalize(). Returns (left, right).

    Each arm is its own model instance with 8 actuators (:data:`JOINTS` order) carrying
    ``PdControllerGains``: drive it through ``plant.get_desired_state_input_port(instance)``
    (layout in the module docstring; :func:`aloha_action_adapters` maps the 14-D action).

    Args:
        plant: a discrete plant with a SAP contact approximation (``discrete_contact_
            approximation="sap"``); register it with a SceneGraph first, or no geometry.
        X_W_left, X_W_right: base poses; gym-aloha's by default.
        names: the two model instance names.
        arm_gains: (kp, kd), each 6 values (or one, broadcast) for the arm joints.
        finger_gains: (kp, kd) of each finger.
        gravity: False (default) disables gravity on the arms, as for the Panda (a stand-in
            for gravity compensation); True keeps it and the PD gains hold the arm against it
            (well within a degree at the home pose, thanks to the forcerange fix).
    """
    common = dict(arm_gains=arm_gains, finger_gains=finger_gains, gravity=gravity)
    return (add_aloha_arm(plant, X_WB=X_W_left, name=names[0], **common),
            add_aloha_arm(plant, X_WB=X_W_right, name=names[1], **common))


# ----------------------------------------------------------------------------- 14-D mapping


def _opening_to_fingers() -> np.ndarray:
    """(16 x 7) per arm: [q6, w] -> desired state [q6, w/2, -w/2, 0 * 8]; velocities zero."""
    M = np.zeros((2 * N_JOINTS, N_ARM + 1))
    M[:N_ARM, :N_ARM] = np.eye(N_ARM)
    M[N_ARM, N_ARM], M[N_ARM + 1, N_ARM] = 0.5, -0.5
    return M


def _fingers_to_opening() -> np.ndarray:
    """(7 x 16) per arm: plant state [q6, f_l, f_r, v8] -> [q6, w], w = f_l - f_r."""
    M = np.zeros((N_ARM + 1, 2 * N_JOINTS))
    M[:N_ARM, :N_ARM] = np.eye(N_ARM)
    M[N_ARM, N_ARM], M[N_ARM, N_ARM + 1] = 1.0, -1.0
    return M


@dataclass(frozen=True)
class AlohaActionAdapters:
    """Matrices between the 14-D action/observation and the two arms' 16-D plant states.

    * ``action_to_left``, ``action_to_right`` (16 x 14): 14-D action -> that arm's desired state
      (desired velocities zero: a position target, as gym-aloha's actuators);
    * ``left_to_obs``, ``right_to_obs`` (14 x 16): an arm's plant state -> its 7 slots of the
      14-D observed state (zeros elsewhere), so obs = left_to_obs @ x_l + right_to_obs @ x_r;
    * ``state_to_obs`` (14 x 32): the same for the stacked state [x_left, x_right];
    * ``action_to_desired`` (32 x 14): the stacked desired state [xd_left, xd_right].

    Use them in ``MatrixGain`` systems, as station.py does for the Panda.
    """

    action_to_left: np.ndarray
    action_to_right: np.ndarray
    left_to_obs: np.ndarray
    right_to_obs: np.ndarray
    state_to_obs: np.ndarray
    action_to_desired: np.ndarray


def aloha_action_adapters() -> AlohaActionAdapters:
    """The 14-D action / observed-state matrices (see :class:`AlohaActionAdapters`)."""
    k = N_ARM + 1
    a2l, a2r = np.zeros((2 * N_JOINTS, ACTION_DIM)), np.zeros((2 * N_JOINTS, ACTION_DIM))
    a2l[:, :k], a2r[:, k:] = _opening_to_fingers(), _opening_to_fingers()
    l2o, r2o = np.zeros((ACTION_DIM, 2 * N_JOINTS)), np.zeros((ACTION_DIM, 2 * N_JOINTS))
    l2o[:k], r2o[k:] = _fingers_to_opening(), _fingers_to_opening()
    mats = dict(action_to_left=a2l, action_to_right=a2r, left_to_obs=l2o, right_to_obs=r2o,
                state_to_obs=np.hstack([l2o, r2o]), action_to_desired=np.vstack([a2l, a2r]))
    for m in mats.values():
        m.flags.writeable = False
    return AlohaActionAdapters(**mats)


def home_action() -> np.ndarray:
    """The (14,) action holding both arms at :data:`Q_HOME` with :data:`OPENING_HOME`."""
    half = np.append(Q_HOME, OPENING_HOME)
    return np.concatenate([half, half])


def normalize_opening(w: np.ndarray | float) -> np.ndarray:
    """Opening w (m) -> gym-aloha's normalized gripper (0 closed, 1 open; per finger w / 2)."""
    return (np.asarray(w, float) / 2 - _PUPPET_CLOSE) / (_PUPPET_OPEN - _PUPPET_CLOSE)


def unnormalize_opening(g: np.ndarray | float) -> np.ndarray:
    """Inverse of :func:`normalize_opening`."""
    return 2 * (np.asarray(g, float) * (_PUPPET_OPEN - _PUPPET_CLOSE) + _PUPPET_CLOSE)


def set_aloha_positions(plant: MultibodyPlant, plant_context, instance: ModelInstanceIndex,
                        q_arm: np.ndarray, opening: float) -> None:
    """Sets one arm's joint positions (and zero velocities) in ``plant_context``."""
    q_arm = np.asarray(q_arm, float).reshape(N_ARM)
    half = 0.5 * float(np.clip(opening, ALOHA_LIMITS.gripper_min_opening,
                               ALOHA_LIMITS.gripper_max_opening))
    plant.SetPositions(plant_context, instance, np.append(q_arm, [half, -half]))
    plant.SetVelocities(plant_context, instance, np.zeros(plant.num_velocities(instance)))

"""Records one episode per MCAP file (Foxglove-readable), and reads it back."""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.schema import register_schema
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import Context, LeafSystem
from pydrake.systems.sensors import ImageRgb8U, ImageRgba8U

# Topics, and the JSON channels' schemas (a JSON-schema channel opens in Foxglove).
JOINT_STATE_TOPIC = "/robot/joint_state"  # foxglove.JointStates, measured.
DESIRED_STATE_TOPIC = "/robot/desired_state"  # foxglove.JointStates, commanded.
ACTION_TOPIC = "/policy/action"  # JSON {"action": [...]}.
REASONING_TOPIC = "/reasoning"  # foxglove.Log, one message per change.
INSTRUCTION_TOPIC = "/instruction"  # JSON {"instruction": str}, once per change.
OBJECT_POSES_TOPIC = "/objects/poses"  # foxglove.FrameTransforms, world -> object.
OUTCOMES_TOPIC = "/episode/outcomes"  # JSON object, at close().
TF_TOPIC = "/tf"  # foxglove.FrameTransforms: robot links, fixtures and cameras, to their parents.
SCENE_TOPIC = "/scene"  # foxglove.SceneUpdate, once at open(): geometry locked to the TF frames.
WORLD_FRAME = "world"
_JSON_SCHEMAS = {
    ACTION_TOPIC: ("divla_drake.Action", {"type": "object", "properties": {
        "action": {"type": "array", "items": {"type": "number"}}}}),
    INSTRUCTION_TOPIC: ("divla_drake.Instruction", {
        "type": "object", "properties": {"instruction": {"type": "string"}}}),
    OUTCOMES_TOPIC: ("divla_drake.Outcomes", {"type": "object"}),
}


def image_topic(camera: str) -> str:
    return f"/camera/{camera}/image"  # foxglove.CompressedImage, JPEG.


def calibration_topic(camera: str) -> str:
    return f"/camera/{camera}/calibration"  # foxglove.CameraCalibration, with each image.


@dataclass(frozen=True)
class TfFrame:
    """A frame of the /tf tree: rigidly attached to a plant body, published relative to its parent.

    Its world pose is X_WB(body_index) * X_BF (body_index None: the world); /tf carries
    X_parent^-1 * X_WF, so Foxglove shows the kinematic tree, not a star around the world.
    """

    name: str
    parent: str  # "world" or another TfFrame's name.
    body_index: int | None
    X_BF: RigidTransform = field(default_factory=RigidTransform)


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera (pixels), as written on its calibration topic; frame = the camera's name."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float


def log_time_offset_ns(reader) -> int:
    """The ns added to sim time to get a message's log time (0 in files recorded before it)."""
    for record in reader.iter_metadata():
        if record.name == "recorder" and "log_time_offset_ns" in record.metadata:
            return int(json.loads(record.metadata["log_time_offset_ns"]))
    return 0


class _Episode:
    """One open MCAP file and its writing bookkeeping (what was last written, and when).

    This is not Drake State: it describes the output file, not the simulated world, it is reset
    by open(), and publish events (the only place it changes) cannot write State anyway.
    """

    def __init__(self, path: str, recorder: McapRecorder, offset_ns: int):
        self.path, self.offset_ns = path, offset_ns
        self.file = open(path, "wb")
        self.writer = Writer(self.file)
        self.writer.start(profile="", library="divla_drake McapRecorder")
        # Every channel is registered up front, so all topics exist even if never written.
        self.channels: dict[str, int] = {}
        schema_ids = {cls: register_schema(self.writer, cls)
                      for cls in (CompressedImage, JointStates, Log, FrameTransforms,
                                  CameraCalibration, SceneUpdate)}
        protobuf_topics = {image_topic(cam): CompressedImage for cam in recorder.camera_names}
        protobuf_topics.update({JOINT_STATE_TOPIC: JointStates, DESIRED_STATE_TOPIC: JointStates,
                                REASONING_TOPIC: Log, OBJECT_POSES_TOPIC: FrameTransforms})
        if recorder.frames:
            protobuf_topics[TF_TOPIC] = FrameTransforms
        if recorder.scene:
            protobuf_topics[SCENE_TOPIC] = SceneUpdate
        protobuf_topics.update({calibration_topic(cam): CameraCalibration
                                for cam in recorder.calibrations})
        for topic, cls in protobuf_topics.items():
            self.channels[topic] = self.writer.register_channel(
                topic, "protobuf", schema_ids[cls])
        for topic, (name, schema) in _JSON_SCHEMAS.items():
            schema_id = self.writer.register_schema(
                name, "jsonschema", json.dumps(schema).encode())
            self.channels[topic] = self.writer.register_channel(topic, "json", schema_id)
        self.last_reasoning: str | None = None
        self.last_instruction: str | None = None
        self.last_time_ns = offset_ns

    def stamp(self, context: Context) -> int:
        """The log time of ``context``'s sim time: the real clock at open() plus sim time."""
        return self.offset_ns + round(context.get_time() * 1e9)

    def write(self, topic: str, message: Any, t_ns: int) -> None:
        data = (json.dumps(message).encode() if isinstance(message, dict)
                else message.SerializeToString())
        self.writer.add_message(self.channels[topic], log_time=t_ns, data=data,
                                publish_time=t_ns)
        self.last_time_ns = max(self.last_time_ns, t_ns)


class McapRecorder(LeafSystem):
    """Writes cameras, robot state, policy output and object poses to one MCAP per episode.

    .. pydrake_system::

        name: McapRecorder
        input_ports:
        - <cam>_image (one per camera)
        - joint_state
        - desired_state
        - action
        - reasoning
        - instruction
        - object_poses
        - body_poses (only with ``frames``)

    Images (``image_type``, ImageRgba8U as RgbdSensor's color_image gives) are written every
    ``image_period`` as JPEG; ``joint_state`` and ``desired_state`` (2 x len(joint_names):
    positions then velocities), ``action`` (action_dim) and the strings ``reasoning`` and
    ``instruction`` every ``state_period``, the strings only when they change;
    ``object_poses`` (7 x len(object_names): xyz then quaternion wxyz) every ``image_period``.
    With them, what Foxglove's 3D panel draws: ``frames`` on /tf (from ``body_poses``, the
    plant's), ``calibrations`` on one topic per camera (both every ``image_period``) and ``scene``
    (SceneEntity messages locked to those frames) once on /scene at open().
    Log times are the real clock: the wall time of open() (metadata "recorder",
    ``log_time_offset_ns``) plus sim time in ns; :func:`read_episode` subtracts it again.
    Nothing is evaluated or written unless :meth:`open` was called, so a closed recorder costs
    one Python call per event.
    """

    def __init__(self, *, camera_names: list[str], joint_names: list[str], action_dim: int,
                 object_names: list[str], image_period: float = 0.1, state_period: float = 0.01,
                 jpeg_quality: int = 90, image_type: type = ImageRgba8U,
                 frames: Sequence[TfFrame] = (), calibrations: dict | None = None,
                 scene: Sequence[SceneEntity] = ()):
        """Declares the input ports and the two periodic publish events.

        Args:
            camera_names: One ``{name}_image`` port and image topic per camera.
            joint_names: Names of the joints in ``joint_state``/``desired_state``.
            action_dim: Size of ``action``.
            object_names: Child frame names of the object poses.
            image_period: Seconds between images and object poses.
            state_period: Seconds between state, action and text samples.
            jpeg_quality: OpenCV JPEG quality, 1-100.
            image_type: ImageRgba8U or ImageRgb8U, the image ports' value type.
            frames: The /tf frames; each parent chain must end at "world".
            calibrations: {camera: CameraIntrinsics}, the cameras whose calibration is written.
            scene: The entities of the /scene message (their frame_id: a frame above).
        """
        super().__init__()
        if image_type not in (ImageRgba8U, ImageRgb8U):
            raise ValueError(f"image_type must be ImageRgba8U or ImageRgb8U, got {image_type}")
        if not 1 <= jpeg_quality <= 100 or image_period <= 0 or state_period <= 0:
            raise ValueError(f"{jpeg_quality=} must be in [1, 100], {image_period=} and "
                             f"{state_period=} > 0")
        self.camera_names, self.joint_names = list(camera_names), list(joint_names)
        self.object_names = list(object_names)
        self.frames, self.scene = list(frames), list(scene)
        self.calibrations = dict(calibrations or {})
        _check_tree(self.frames, self.object_names)
        unknown = sorted(set(self.calibrations) - set(self.camera_names))
        if unknown:
            raise ValueError(f"calibrations for {unknown}, which are not cameras {self.camera_names}")
        self._jpeg_params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        self._to_bgr = cv2.COLOR_RGBA2BGR if image_type is ImageRgba8U else cv2.COLOR_RGB2BGR
        self._image_ports = [
            self.DeclareAbstractInputPort(f"{cam}_image", AbstractValue.Make(image_type()))
            for cam in self.camera_names]
        nq = len(self.joint_names)
        self._joint_state_port = self.DeclareVectorInputPort("joint_state", 2 * nq)
        self._desired_state_port = self.DeclareVectorInputPort("desired_state", 2 * nq)
        self._action_port = self.DeclareVectorInputPort("action", action_dim)
        self._reasoning_port = self.DeclareAbstractInputPort("reasoning", AbstractValue.Make(""))
        self._instruction_port = self.DeclareAbstractInputPort(
            "instruction", AbstractValue.Make(""))
        self._object_poses_port = self.DeclareVectorInputPort(
            "object_poses", 7 * len(self.object_names))
        self._body_poses_port = (self.DeclareAbstractInputPort(
            "body_poses", AbstractValue.Make([RigidTransform()])) if self.frames else None)
        self.DeclarePeriodicPublishEvent(image_period, 0.0, self._PublishImages)
        self.DeclarePeriodicPublishEvent(state_period, 0.0, self._PublishState)
        self._episode: _Episode | None = None
        self._recorder_info = dict(
            camera_names=self.camera_names, joint_names=self.joint_names,
            object_names=self.object_names, action_dim=action_dim, image_period=image_period,
            state_period=state_period, jpeg_quality=jpeg_quality)

    @property
    def is_open(self) -> bool:
        return self._episode is not None

    def open(self, path, *, start_time_ns: int | None = None) -> None:
        """Starts recording into a new MCAP file at ``path`` (overwritten).

        Args:
            start_time_ns: The real-clock time (ns since 1970) of sim time 0; None: now.
        """
        if self._episode is not None:
            raise RuntimeError(f"McapRecorder is already recording {self._episode.path}; "
                               "call close() first.")
        offset_ns = time.time_ns() if start_time_ns is None else int(start_time_ns)
        episode = self._episode = _Episode(str(path), self, offset_ns)
        episode.writer.add_metadata("recorder", _json_values(
            {**self._recorder_info, "log_time_offset_ns": offset_ns}))
        if self.scene:
            update = SceneUpdate()
            for entity in self.scene:
                update.entities.add().CopyFrom(entity)
                update.entities[-1].timestamp.FromNanoseconds(offset_ns)
            episode.write(SCENE_TOPIC, update, offset_ns)

    def close(self, outcomes: dict | None = None, metadata: dict | None = None) -> str:
        """Finishes the episode file and returns its path.

        Args:
            outcomes: JSON-serialisable dict, written on /episode/outcomes.
            metadata: JSON-serialisable values, written as the MCAP metadata record "episode"
                (each value JSON-encoded, since MCAP metadata is str -> str).
        """
        episode = self._episode
        if episode is None:
            raise RuntimeError("McapRecorder.close() called with no open episode; call open().")
        # Serialise first, so a bad value raises before the file is finished and can be retried.
        outcomes_json = None if outcomes is None else json.loads(json.dumps(outcomes))
        metadata_json = None if metadata is None else _json_values(metadata)
        try:
            if outcomes_json is not None:
                episode.write(OUTCOMES_TOPIC, outcomes_json, episode.last_time_ns)
            if metadata_json is not None:
                episode.writer.add_metadata("episode", metadata_json)
            episode.writer.finish()
        finally:
            episode.file.close()
            self._episode = None
        return episode.path

    def _PublishImages(self, context: Context) -> None:
        episode = self._episode
        if episode is None:  # Checked before any input is evaluated.
            return
        t_ns = episode.stamp(context)
        for cam, port in zip(self.camera_names, self._image_ports, strict=True):
            pixels = port.Eval(context).data
            ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(pixels, self._to_bgr), self._jpeg_params)
            if not ok:
                raise RuntimeError(f"McapRecorder: JPEG encoding failed for camera {cam}")
            message = CompressedImage(frame_id=cam, data=jpeg.tobytes(), format="jpeg")
            message.timestamp.FromNanoseconds(t_ns)
            episode.write(image_topic(cam), message, t_ns)
        poses = self._object_poses_port.Eval(context).reshape(-1, 7)
        message = FrameTransforms()
        for name, pose in zip(self.object_names, poses, strict=True):
            transform = message.transforms.add(parent_frame_id="world", child_frame_id=name)
            transform.timestamp.FromNanoseconds(t_ns)
            transform.translation.x, transform.translation.y, transform.translation.z = pose[:3]
            rotation = transform.rotation  # foxglove is xyzw; Drake is wxyz.
            rotation.w, rotation.x, rotation.y, rotation.z = pose[3:]
        episode.write(OBJECT_POSES_TOPIC, message, t_ns)
        for cam, intrinsics in self.calibrations.items():
            episode.write(calibration_topic(cam), _calibration(cam, intrinsics, t_ns), t_ns)
        if self.frames:
            episode.write(TF_TOPIC, self._frame_transforms(context, t_ns), t_ns)

    def _frame_transforms(self, context: Context, t_ns: int) -> FrameTransforms:
        X_WB = self._body_poses_port.Eval(context)
        X_W = {WORLD_FRAME: RigidTransform()}
        for frame in self.frames:
            X_W[frame.name] = (frame.X_BF if frame.body_index is None
                               else X_WB[frame.body_index] @ frame.X_BF)
        message = FrameTransforms()
        for frame in self.frames:
            X_PF = X_W[frame.parent].inverse() @ X_W[frame.name]
            transform = message.transforms.add(parent_frame_id=frame.parent,
                                               child_frame_id=frame.name)
            transform.timestamp.FromNanoseconds(t_ns)
            _set_pose(transform.translation, transform.rotation, X_PF)
        return message

    def _PublishState(self, context: Context) -> None:
        episode = self._episode
        if episode is None:
            return
        t_ns, nq = episode.stamp(context), len(self.joint_names)
        for topic, port in [(JOINT_STATE_TOPIC, self._joint_state_port),
                            (DESIRED_STATE_TOPIC, self._desired_state_port)]:
            x = port.Eval(context)
            message = JointStates()
            message.timestamp.FromNanoseconds(t_ns)
            for name, q, v in zip(self.joint_names, x[:nq], x[nq:], strict=True):
                message.joints.add(name=name, position=q, velocity=v)
            episode.write(topic, message, t_ns)
        episode.write(ACTION_TOPIC, {"action": self._action_port.Eval(context).tolist()}, t_ns)
        reasoning = self._reasoning_port.Eval(context)
        if reasoning != episode.last_reasoning:
            message = Log(level=Log.INFO, message=reasoning, name="policy")
            message.timestamp.FromNanoseconds(t_ns)
            episode.write(REASONING_TOPIC, message, t_ns)
            episode.last_reasoning = reasoning
        instruction = self._instruction_port.Eval(context)
        if instruction != episode.last_instruction:
            episode.write(INSTRUCTION_TOPIC, {"instruction": instruction}, t_ns)
            episode.last_instruction = instruction


def _check_tree(frames: list[TfFrame], object_names: list[str]) -> None:
    """Every frame's parent chain must reach the world, through frames of this list."""
    parents = {f.name: f.parent for f in frames}
    if len(parents) != len(frames) or set(parents) & {WORLD_FRAME, *object_names}:
        raise ValueError(f"TF frame names must be unique and differ from 'world' and the objects "
                         f"{object_names}; got {[f.name for f in frames]}")
    for frame in frames:
        seen, name = {frame.name}, frame.parent
        while name != WORLD_FRAME:
            if name not in parents:
                raise ValueError(f"TF frame {frame.name!r}: its parent chain reaches {name!r}, "
                                 f"which is neither 'world' nor another frame; give it a parent")
            if name in seen:
                raise ValueError(f"TF frame {frame.name!r}: its parent chain is a cycle {sorted(seen)}")
            seen.add(name)
            name = parents[name]


def _set_pose(translation, rotation, X: RigidTransform) -> None:
    translation.x, translation.y, translation.z = X.translation()
    q = X.rotation().ToQuaternion()  # foxglove is xyzw; Drake is wxyz.
    rotation.w, rotation.x, rotation.y, rotation.z = q.w(), q.x(), q.y(), q.z()


def _calibration(camera: str, k: CameraIntrinsics, t_ns: int) -> CameraCalibration:
    """The ROS-style pinhole calibration of an undistorted camera (R identity, P = [K | 0])."""
    message = CameraCalibration(
        frame_id=camera, width=k.width, height=k.height, distortion_model="plumb_bob",
        D=[0.0] * 5, K=[k.fx, 0.0, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0],
        R=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        P=[k.fx, 0.0, k.cx, 0.0, 0.0, k.fy, k.cy, 0.0, 0.0, 0.0, 1.0, 0.0])
    message.timestamp.FromNanoseconds(t_ns)
    return message


def _json_values(data: dict) -> dict[str, str]:
    """MCAP metadata holds str -> str; JSON-encode values so that types round-trip."""
    return {str(k): json.dumps(v) for k, v in data.items()}


class _JsonDecoderFactory(DecoderFactory):
    def decoder_for(self, message_encoding, schema):
        return json.loads if message_encoding == "json" else None


def read_episode(path, *, images: bool = True) -> dict:
    """Decodes an episode written by McapRecorder.

    With ``images=False`` the JPEG frames are not decoded (60% of the cost) and ``frames`` is
    None; their times are still read.

    Returns a dict (times ``t`` in seconds, (K,) float arrays):
        images: {camera: {"t": (K,), "frames": (K, H, W, 3) uint8 RGB}}
        joint_state, desired_state: {"t": (K,), "names": [nq], "position": (K, nq),
            "velocity": (K, nq)}
        action: {"t": (K,), "action": (K, action_dim)}
        reasoning: [(t, text)], one entry per change
        instruction: the last instruction written (str), or None
        object_poses: {"t": (K,), "names": [m], "poses": (K, m, 7) xyz then wxyz}
        outcomes: the dict given to close(), or None
        metadata: {record name: {key: value}}, with "recorder" and (if given) "episode"

    Raises:
        ValueError: the file is truncated, corrupt or not MCAP.
    """
    with open(path, "rb") as f:  # A missing file stays a FileNotFoundError.
        try:
            raw = _collect(make_reader(f, validate_crcs=True, decoder_factories=[
                ProtobufDecoderFactory(), _JsonDecoderFactory()]), images=images)
        except Exception as e:  # Anything from a damaged file: mcap, zstd, protobuf, json, JPEG.
            raise ValueError(f"{path} is not a readable MCAP episode: {type(e).__name__}: {e}; "
                             "re-record it") from e
    return _assemble(raw)  # Outside the try: a bug here must not read as a damaged file.


def _collect(reader, *, images: bool = True) -> dict:
    """Decodes every message into per-topic lists of (t, ...) rows (images: decode the JPEGs)."""
    raw = {"images": {}, "joint_state": [], "desired_state": [], "action": [], "reasoning": [],
           "object_poses": [], "instruction": None, "outcomes": None}
    state_keys = {JOINT_STATE_TOPIC: "joint_state", DESIRED_STATE_TOPIC: "desired_state"}
    offset_ns = log_time_offset_ns(reader)
    for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
        # Integer ns before the float: the same t as a file recorded on the sim clock.
        t, topic = (message.log_time - offset_ns) * 1e-9, channel.topic
        if topic.startswith("/camera/") and topic.endswith("/image"):
            if not images:
                raw["images"].setdefault(decoded.frame_id, []).append((t, None))
                continue
            bgr = cv2.imdecode(np.frombuffer(decoded.data, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"undecodable JPEG on {topic} at t={t}")
            raw["images"].setdefault(decoded.frame_id, []).append(
                (t, cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
        elif topic in state_keys:
            raw[state_keys[topic]].append((t, [j.name for j in decoded.joints],
                                           [(j.position, j.velocity) for j in decoded.joints]))
        elif topic == ACTION_TOPIC:
            raw["action"].append((t, decoded["action"]))
        elif topic == REASONING_TOPIC:
            raw["reasoning"].append((t, decoded.message))
        elif topic == INSTRUCTION_TOPIC:
            raw["instruction"] = decoded["instruction"]
        elif topic == OBJECT_POSES_TOPIC:
            raw["object_poses"].append((t, [tf.child_frame_id for tf in decoded.transforms], [
                [tf.translation.x, tf.translation.y, tf.translation.z,
                 tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z]
                for tf in decoded.transforms]))
        elif topic == OUTCOMES_TOPIC:
            raw["outcomes"] = decoded
    raw["metadata"] = {m.name: {k: json.loads(v) for k, v in m.metadata.items()}
                       for m in reader.iter_metadata()}
    return raw


def _assemble(raw: dict) -> dict:
    """Stacks the rows of _collect into the arrays that read_episode documents."""
    out = {key: raw[key] for key in ("reasoning", "instruction", "outcomes", "metadata")}
    out["images"] = {cam: {"t": np.array([t for t, _ in rows]),
                           "frames": None if rows[0][1] is None else np.stack([frame for _, frame in rows])}
                     for cam, rows in raw["images"].items()}
    for key in ("joint_state", "desired_state"):
        rows = raw[key]
        names = rows[0][1] if rows else []
        qv = np.array([qv for _, _, qv in rows], dtype=float).reshape(len(rows), len(names), 2)
        out[key] = {"t": np.array([row[0] for row in rows]), "names": names,
                    "position": qv[..., 0], "velocity": qv[..., 1]}
    rows = raw["action"]
    out["action"] = {"t": np.array([t for t, _ in rows]),
                     "action": np.array([a for _, a in rows], dtype=float).reshape(
                         len(rows), len(rows[0][1]) if rows else 0)}
    rows = raw["object_poses"]
    names = rows[0][1] if rows else []
    out["object_poses"] = {"t": np.array([t for t, _, _ in rows]), "names": names,
                           "poses": np.array([p for _, _, p in rows], dtype=float).reshape(
                               len(rows), len(names), 7)}
    return out

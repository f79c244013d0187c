"""Records one episode per MCAP file (Foxglove-readable), and reads it back."""

from __future__ import annotations

import json
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.decoder import DecoderFactory
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_protobuf.schema import register_schema
from pydrake.common.value import AbstractValue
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
_JSON_SCHEMAS = {
    ACTION_TOPIC: ("divla_drake.Action", {"type": "object", "properties": {
        "action": {"type": "array", "items": {"type": "number"}}}}),
    INSTRUCTION_TOPIC: ("divla_drake.Instruction", {
        "type": "object", "properties": {"instruction": {"type": "string"}}}),
    OUTCOMES_TOPIC: ("divla_drake.Outcomes", {"type": "object"}),
}


def image_topic(camera: str) -> str:
    return f"/camera/{camera}/image"  # foxglove.CompressedImage, JPEG.


class _Episode:
    """One open MCAP file and its writing bookkeeping (what was last written, and when).

    This is not Drake State: it describes the output file, not the simulated world, it is reset
    by open(), and publish events (the only place it changes) cannot write State anyway.
    """

    def __init__(self, path: str, recorder: McapRecorder):
        self.path = path
        self.file = open(path, "wb")
        self.writer = Writer(self.file)
        self.writer.start(profile="", library="divla_drake McapRecorder")
        # Every channel is registered up front, so all topics exist even if never written.
        self.channels: dict[str, int] = {}
        schema_ids = {cls: register_schema(self.writer, cls)
                      for cls in (CompressedImage, JointStates, Log, FrameTransforms)}
        protobuf_topics = {image_topic(cam): CompressedImage for cam in recorder.camera_names}
        protobuf_topics.update({JOINT_STATE_TOPIC: JointStates, DESIRED_STATE_TOPIC: JointStates,
                                REASONING_TOPIC: Log, OBJECT_POSES_TOPIC: FrameTransforms})
        for topic, cls in protobuf_topics.items():
            self.channels[topic] = self.writer.register_channel(
                topic, "protobuf", schema_ids[cls])
        for topic, (name, schema) in _JSON_SCHEMAS.items():
            schema_id = self.writer.register_schema(
                name, "jsonschema", json.dumps(schema).encode())
            self.channels[topic] = self.writer.register_channel(topic, "json", schema_id)
        self.last_reasoning: str | None = None
        self.last_instruction: str | None = None
        self.last_time_ns = 0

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

    Images (``image_type``, ImageRgba8U as RgbdSensor's color_image gives) are written every
    ``image_period`` as JPEG; ``joint_state`` and ``desired_state`` (2 x len(joint_names):
    positions then velocities), ``action`` (action_dim) and the strings ``reasoning`` and
    ``instruction`` every ``state_period``, the strings only when they change;
    ``object_poses`` (7 x len(object_names): xyz then quaternion wxyz) every ``image_period``.
    Times are simulated time in ns. Nothing is evaluated or written unless :meth:`open` was
    called, so a closed recorder costs one Python call per event.
    """

    def __init__(self, *, camera_names: list[str], joint_names: list[str], action_dim: int,
                 object_names: list[str], image_period: float = 0.1, state_period: float = 0.01,
                 jpeg_quality: int = 90, image_type: type = ImageRgba8U):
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
        """
        super().__init__()
        if image_type not in (ImageRgba8U, ImageRgb8U):
            raise ValueError(f"image_type must be ImageRgba8U or ImageRgb8U, got {image_type}")
        if not 1 <= jpeg_quality <= 100 or image_period <= 0 or state_period <= 0:
            raise ValueError(f"{jpeg_quality=} must be in [1, 100], {image_period=} and "
                             f"{state_period=} > 0")
        self.camera_names, self.joint_names = list(camera_names), list(joint_names)
        self.object_names = list(object_names)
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

    def open(self, path) -> None:
        """Starts recording into a new MCAP file at ``path`` (overwritten)."""
        if self._episode is not None:
            raise RuntimeError(f"McapRecorder is already recording {self._episode.path}; "
                               "call close() first.")
        self._episode = _Episode(str(path), self)
        self._episode.writer.add_metadata("recorder", _json_values(self._recorder_info))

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
        t_ns = round(context.get_time() * 1e9)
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

    def _PublishState(self, context: Context) -> None:
        episode = self._episode
        if episode is None:
            return
        t_ns, nq = round(context.get_time() * 1e9), len(self.joint_names)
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
    for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
        t, topic = message.log_time * 1e-9, channel.topic
        if topic.startswith("/camera/"):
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

"""Tests for McapRecorder: fixed inputs, a 1 s simulation, then read the file back."""

import numpy as np
import pytest
from mcap.reader import make_reader
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageRgb8U, ImageRgba8U

from divla_drake.systems.mcap_recorder import McapRecorder, read_episode

CAMERAS = ["front", "wrist"]
JOINTS = ["j1", "j2", "j3"]
OBJECTS = ["red_box", "blue_can"]
ACTION_DIM = 4
H, W = 48, 64
# Top half / bottom half colours per camera, so a transposed or flipped image would fail.
COLOURS = {"front": ([200, 30, 40], [20, 180, 60]), "wrist": ([10, 20, 220], [240, 240, 240])}
JOINT_STATE = np.array([0.1, 0.2, 0.3, -1.0, -2.0, -3.0])
DESIRED_STATE = JOINT_STATE + 0.5
ACTION = np.array([1.0, 2.0, 3.0, 4.0])
POSES = np.array([0.4, 0.1, 0.05, 1.0, 0.0, 0.0, 0.0,
                  0.5, -0.2, 0.07, 0.5, 0.5, 0.5, 0.5])


def make_image(camera, image_type=ImageRgba8U):
    image = image_type(W, H)
    top, bottom = COLOURS[camera]
    channels = image.data.shape[2]
    image.mutable_data[: H // 2] = (top + [255])[:channels]
    image.mutable_data[H // 2:] = (bottom + [255])[:channels]
    return image


def make_recorder(image_type=ImageRgba8U):
    recorder = McapRecorder(camera_names=CAMERAS, joint_names=JOINTS, action_dim=ACTION_DIM,
                            object_names=OBJECTS, image_type=image_type)
    context = recorder.CreateDefaultContext()
    for camera in CAMERAS:
        recorder.GetInputPort(f"{camera}_image").FixValue(context, make_image(camera, image_type))
    recorder.GetInputPort("joint_state").FixValue(context, JOINT_STATE)
    recorder.GetInputPort("desired_state").FixValue(context, DESIRED_STATE)
    recorder.GetInputPort("action").FixValue(context, ACTION)
    recorder.GetInputPort("instruction").FixValue(context, AbstractValue.Make("sort the objects"))
    recorder.GetInputPort("object_poses").FixValue(context, POSES)
    reasoning = recorder.GetInputPort("reasoning").FixValue(context, AbstractValue.Make("reach"))
    return recorder, context, reasoning


def record_episode(path, image_type=ImageRgba8U, start_time_ns=None):
    """1 s episode; the reasoning changes once, after 0.5 s."""
    recorder, context, reasoning = make_recorder(image_type)
    simulator = Simulator(recorder, context)
    recorder.open(path, start_time_ns=start_time_ns)
    simulator.AdvanceTo(0.5)
    reasoning.GetMutableData().set_value("grasp the red box")
    simulator.AdvanceTo(1.0)
    return recorder.close(outcomes={"success": True, "sorted": ["red_box"], "time": 0.93},
                          metadata={"scenario": "sort_two", "seed": 7})


@pytest.fixture(scope="module")
def episode_path(tmp_path_factory):
    return record_episode(str(tmp_path_factory.mktemp("mcap") / "episode.mcap"))


def test_topics_schemas_and_counts(episode_path):
    with open(episode_path, "rb") as f:
        summary = make_reader(f).get_summary()
    channels = {c.topic: c for c in summary.channels.values()}
    counts = dict.fromkeys(channels, 0)
    for channel_id, count in summary.statistics.channel_message_counts.items():
        counts[summary.channels[channel_id].topic] = count
    schema_of = {t: summary.schemas[c.schema_id].name for t, c in channels.items()}
    for camera in CAMERAS:
        assert schema_of[f"/camera/{camera}/image"] == "foxglove.CompressedImage"
        assert counts[f"/camera/{camera}/image"] in (10, 11)
    assert schema_of["/robot/joint_state"] == "foxglove.JointStates"
    assert schema_of["/reasoning"] == "foxglove.Log"
    assert schema_of["/objects/poses"] == "foxglove.FrameTransforms"
    assert channels["/policy/action"].message_encoding == "json"
    assert counts["/robot/joint_state"] in (100, 101)
    assert counts["/robot/desired_state"] == counts["/robot/joint_state"]
    assert counts["/policy/action"] == counts["/robot/joint_state"]
    assert counts["/objects/poses"] == counts["/camera/front/image"]
    assert counts["/reasoning"] == 2  # Once at the start, once per change.
    assert counts["/instruction"] == 1
    assert counts["/episode/outcomes"] == 1


def test_read_episode_round_trips(episode_path):
    episode = read_episode(episode_path)
    for camera in CAMERAS:
        images = episode["images"][camera]
        assert images["frames"].shape[1:] == (H, W, 3)
        assert images["frames"].dtype == np.uint8
        np.testing.assert_allclose(images["t"][:3], [0.0, 0.1, 0.2])
        top, bottom = COLOURS[camera]
        frame = images["frames"][-1].astype(int)
        assert np.abs(frame[: H // 2 - 8] - top).max() <= 6  # JPEG: close, away from the edge.
        assert np.abs(frame[H // 2 + 8:] - bottom).max() <= 6
    for key, expected in [("joint_state", JOINT_STATE), ("desired_state", DESIRED_STATE)]:
        state = episode[key]
        assert state["names"] == JOINTS
        np.testing.assert_array_equal(state["position"][-1], expected[:3])
        np.testing.assert_array_equal(state["velocity"][0], expected[3:])
        np.testing.assert_allclose(np.diff(state["t"]), 0.01, atol=1e-9)
    np.testing.assert_array_equal(episode["action"]["action"][-1], ACTION)
    assert episode["object_poses"]["names"] == OBJECTS
    np.testing.assert_array_equal(episode["object_poses"]["poses"][0], POSES.reshape(2, 7))
    (t0, text0), (t1, text1) = episode["reasoning"]
    assert (t0, text0) == (0.0, "reach") and text1 == "grasp the red box"
    assert 0.5 <= t1 <= 0.52
    assert episode["instruction"] == "sort the objects"
    assert episode["outcomes"] == {"success": True, "sorted": ["red_box"], "time": 0.93}
    assert episode["metadata"]["episode"] == {"scenario": "sort_two", "seed": 7}
    assert episode["metadata"]["recorder"]["camera_names"] == CAMERAS


def test_log_times_are_the_real_clock_and_reading_gives_sim_time(tmp_path):
    """Foxglove shows the date of the run; every reader still gets the sim time it got before."""
    start = 1_766_000_000_123_456_789
    path = record_episode(str(tmp_path / "clock.mcap"), start_time_ns=start)
    with open(path, "rb") as f:
        log_times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
    assert min(log_times) == start and max(log_times) == start + 10**9
    on_sim_clock = read_episode(record_episode(str(tmp_path / "sim.mcap"), start_time_ns=0))
    episode = read_episode(path)
    assert episode["metadata"]["recorder"]["log_time_offset_ns"] == start
    for key in ("joint_state", "action", "object_poses"):
        np.testing.assert_array_equal(episode[key]["t"], on_sim_clock[key]["t"])
    np.testing.assert_array_equal(episode["images"]["front"]["t"], on_sim_clock["images"]["front"]["t"])
    assert episode["reasoning"] == on_sim_clock["reasoning"]


def test_rgb_images(tmp_path):
    episode = read_episode(record_episode(str(tmp_path / "rgb.mcap"), image_type=ImageRgb8U))
    frame = episode["images"]["front"]["frames"][0].astype(int)
    assert np.abs(frame[0] - COLOURS["front"][0]).max() <= 6


def test_closed_recorder_evaluates_nothing(tmp_path):
    recorder = McapRecorder(camera_names=CAMERAS, joint_names=JOINTS, action_dim=ACTION_DIM,
                            object_names=OBJECTS)
    # No input is connected or fixed: evaluating any of them would raise.
    Simulator(recorder).AdvanceTo(1.0)
    assert not recorder.is_open


def test_open_close_misuse(tmp_path):
    recorder, context, _ = make_recorder()
    with pytest.raises(RuntimeError, match="no open episode"):
        recorder.close()
    recorder.open(tmp_path / "a.mcap")
    with pytest.raises(RuntimeError, match="already recording"):
        recorder.open(tmp_path / "b.mcap")
    with pytest.raises(TypeError):
        recorder.close(outcomes={"bad": object()})
    assert recorder.is_open  # Still open: the caller can retry with clean outcomes.
    recorder.close(outcomes={"success": False})
    assert read_episode(tmp_path / "a.mcap")["outcomes"] == {"success": False}


@pytest.mark.parametrize("damage", ["truncate", "flip_chunk_byte", "garbage", "empty"])
def test_damaged_file_raises_clearly(episode_path, tmp_path, damage):
    data = bytearray(open(episode_path, "rb").read())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip_chunk_byte":
        data[1000] ^= 0xFF  # Inside the first (compressed, CRC-checked) chunk.
    elif damage == "garbage":
        data = b"not an mcap file" * 10
    else:
        data = b""
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"damaged\.mcap is not a readable MCAP episode: .*"
                                         r"re-record it"):
        read_episode(path)

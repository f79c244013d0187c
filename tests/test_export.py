"""`export lerobot`: a real recorded episode as a LeRobotDataset v3.0, read back per the format's
written spec (meta/info.json, tasks, episodes, data parquet, videos) and checked against the MCAP.

The `lerobot` package cannot be installed beside this project (docs/training.md says why), so its
loader runs only where it is importable, or in the interpreter that $DIVLA_LEROBOT_PYTHON names.
"""

import json
import os

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from divla_drake import export
from divla_drake.systems.mcap_recorder import read_episode

ONE_OBJECT_SEED = 100_001  # see tests/test_collect.py
CAMERAS = ("front", "side", "wrist")
FPS = 10  # the recording's camera rate


def _at(times, values, t):
    """The last recorded value at or before t."""
    return values[np.searchsorted(times, t + 1e-9, side="right") - 1]


@pytest.fixture(scope="module")
def recorded(expert_dir):
    return read_episode(expert_dir / f"seen_seed{ONE_OBJECT_SEED}.mcap") | {"data_dir": expert_dir}


@pytest.fixture(scope="module", params=["video", "image"])
def exported(request, expert_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / request.param
    info = export.run("lerobot", data=str(expert_dir), out=str(out), images=request.param,
                      language_columns=True, robot_type="franka_panda", progress=False, quiet=True)
    return request.param, out, info


def _frames(out):
    return pq.read_table(out / "data/chunk-000/file-000.parquet").to_pylist()


def test_info_json_follows_the_v3_layout(exported):
    mode, out, info = exported
    assert json.loads((out / "meta/info.json").read_text()) == info
    assert info["codebase_version"] == "v3.0" and info["fps"] == FPS and info["robot_type"] == "franka_panda"
    assert (info["total_episodes"], info["total_tasks"]) == (1, 1)
    features = info["features"]
    for cam in CAMERAS:
        ft = features[f"observation.images.{cam}"]
        assert ft["dtype"] == mode and ft["shape"] == [224, 224, 3]
    assert features["observation.state"]["shape"] == features["action"]["shape"] == [8]
    assert features["observation.state"]["names"][:1] == ["panda_joint1"]
    assert features["reasoning"]["dtype"] == "string" and features["language_persistent"]["dtype"] == "language"
    assert {"timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(features)
    assert (info["video_path"] is None) == (mode == "image")
    assert (out / info["data_path"].format(chunk_index=0, file_index=0)).is_file()
    # Every per-frame feature but the videos is a column of the data file.
    columns = set(pq.read_schema(out / "data/chunk-000/file-000.parquet").names)
    assert columns == {k for k, ft in features.items() if ft["dtype"] != "video"}


def test_frames_state_action_and_strings_are_the_recordings(exported, recorded):
    mode, out, info = exported
    rows = _frames(out)
    image_t = recorded["images"]["front"]["t"]
    # The settle period's 6 ticks are skipped, as the training dataset does; the rest are frames.
    assert len(rows) == info["total_frames"] == len(image_t) - 6
    (episode,) = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    t0 = episode["source/t0"]
    assert t0 == pytest.approx(0.6) and episode["source/seed"] == ONE_OBJECT_SEED
    js, act = recorded["joint_state"], recorded["action"]
    r_t = np.array([t for t, _ in recorded["reasoning"]])
    r_text = [text for _, text in recorded["reasoning"]]
    for k, row in enumerate(rows):
        assert (row["frame_index"], row["index"], row["episode_index"], row["task_index"]) == (k, k, 0, 0)
        assert row["timestamp"] == pytest.approx(k / FPS, abs=1e-6)
        t = t0 + k / FPS
        assert image_t[6 + k] == pytest.approx(t)
        np.testing.assert_array_equal(row["observation.state"],
                                      _at(js["t"], js["position"], t).astype(np.float32))
        # What the policy output at tick t is logged from t + 10 ms: read it half a period later.
        np.testing.assert_array_equal(row["action"], _at(act["t"], act["action"], t + 0.05).astype(np.float32))
        assert row["reasoning"] == _at(r_t, r_text, t + 0.05)
    assert rows[0]["reasoning"] == "grabbing the red toy car"
    # language_persistent: the episode's phrases as subtask rows, each from the frame it starts at.
    phrases = rows[0]["language_persistent"]
    assert all(row["language_persistent"] == phrases for row in rows)
    starts = [k for k in range(len(rows)) if k == 0 or rows[k]["reasoning"] != rows[k - 1]["reasoning"]]
    assert [(p["content"], p["style"], p["role"]) for p in phrases] == [
        (rows[k]["reasoning"], "subtask", "assistant") for k in starts]
    assert [p["timestamp"] for p in phrases] == pytest.approx([k / FPS for k in starts])


def test_tasks_and_episodes_metadata(exported, recorded):
    mode, out, info = exported
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert tasks.to_pylist() == [{"task_index": 0, "task": recorded["instruction"]}]
    # pandas (what LeRobot reads it with) restores "task" as the index from the schema's metadata.
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    (episode,) = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    n = info["total_frames"]
    assert (episode["episode_index"], episode["length"], episode["tasks"]) == (0, n, [recorded["instruction"]])
    assert (episode["dataset_from_index"], episode["dataset_to_index"]) == (0, n)
    assert (episode["data/chunk_index"], episode["data/file_index"]) == (0, 0)
    for cam in CAMERAS if mode == "video" else ():
        key = f"videos/observation.images.{cam}"
        assert (episode[f"{key}/from_timestamp"], episode[f"{key}/to_timestamp"]) == pytest.approx((0, n / FPS))
    stats = json.loads((out / "meta/stats.json").read_text())
    actions = np.array([row["action"] for row in _frames(out)], np.float64)
    np.testing.assert_allclose(stats["action"]["mean"], actions.mean(0), rtol=1e-9)
    assert stats["action"]["count"] == [n] and stats["observation.images.front"]["count"] == [n]
    # Image statistics per channel in [0, 1], shaped (3, 1, 1), over the exported frames' pixels.
    pixels = recorded["images"]["front"]["frames"][6:6 + n].reshape(-1, 3) / 255.0
    for key, value in (("mean", pixels.mean(0)), ("std", pixels.std(0)), ("max", pixels.max(0))):
        np.testing.assert_allclose(np.array(stats["observation.images.front"][key]), value.reshape(3, 1, 1))


def test_images_are_the_recorded_frames(exported, recorded):
    mode, out, info = exported
    n = info["total_frames"]
    for cam in CAMERAS:
        source = recorded["images"][cam]["frames"][6:6 + n]
        if mode == "image":  # PNG: lossless, the decoded recording exactly
            got = np.stack([cv2.cvtColor(cv2.imdecode(np.frombuffer(row[f"observation.images.{cam}"]["bytes"],
                                                                    np.uint8), cv2.IMREAD_COLOR),
                                         cv2.COLOR_BGR2RGB) for row in _frames(out)])
            np.testing.assert_array_equal(got, source)
            continue
        import imageio_ffmpeg

        path = out / info["video_path"].format(video_key=f"observation.images.{cam}", chunk_index=0, file_index=0)
        reader = imageio_ffmpeg.read_frames(str(path))
        meta = next(reader)
        assert tuple(meta["size"]) == (224, 224) and meta["fps"] == pytest.approx(FPS)
        got = np.stack([np.frombuffer(f, np.uint8).reshape(224, 224, 3) for f in reader])
        assert got.shape == source.shape  # one video frame per data row
        err = np.abs(got.astype(np.int16) - source).mean(axis=(1, 2, 3))
        # AV1 at CRF 30 is lossy (measured: about 2 grey levels per pixel on average, 2.6 at worst).
        assert err.max() < 4.0, err.max()
        # The video is aligned with the rows: shifted by a frame either way, it fits worse.
        for shift in (1, -1):
            other = np.abs(np.roll(got, shift, axis=0)[1:-1].astype(np.int16) - source[1:-1]).mean()
            assert err[1:-1].mean() < other, (shift, err[1:-1].mean(), other)


# Loads a dataset with LeRobot's own LeRobotDataset (lerobot, or its standalone copy lerobot-dataset,
# imported as ledataset) and saves every item's arrays and strings: run by the interpreter under test.
LOADER = """
import sys
import numpy as np
try:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
except ImportError:
    from ledataset.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("local/divla_export", root=sys.argv[1])
items = [ds[k] for k in range(len(ds))]
arrays = {key: np.stack([item[key].numpy() for item in items]) for key in items[0]
          if key.startswith("observation") or key in ("action", "timestamp", "index")}
np.savez(sys.argv[2], fps=ds.fps, task=[item["task"] for item in items],
         reasoning=[item["reasoning"] for item in items], **arrays)
"""


def _lerobot_python() -> str:
    """An interpreter that has lerobot: this one, or $DIVLA_LEROBOT_PYTHON (a separate environment)."""
    import importlib.util
    import sys

    if importlib.util.find_spec("lerobot") is not None:
        return sys.executable
    if os.environ.get("DIVLA_LEROBOT_PYTHON"):
        return os.environ["DIVLA_LEROBOT_PYTHON"]
    pytest.skip("lerobot cannot be installed beside this project (docs/training.md: Python >= 3.12, torch < 2.12, "
                "numpy < 2.3, opencv < 4.13); set DIVLA_LEROBOT_PYTHON to a Python that has lerobot or "
                "lerobot-dataset to run this test")


def test_lerobot_loads_the_export(exported, recorded, tmp_path):
    import subprocess

    python = _lerobot_python()
    mode, _, _ = exported
    out = tmp_path / "plain"  # without language_persistent, which readers before 0.6 do not know
    export.run("lerobot", data=str(recorded["data_dir"]), out=str(out), images=mode, progress=False, quiet=True)
    subprocess.run([python, "-c", LOADER, str(out), str(tmp_path / "items.npz")], check=True,
                   env={**os.environ, "HF_HUB_OFFLINE": "1"}, timeout=300)
    got = np.load(tmp_path / "items.npz")
    rows = _frames(out)
    assert int(got["fps"]) == FPS and len(got["index"]) == len(rows)
    np.testing.assert_array_equal(got["action"], [row["action"] for row in rows])
    np.testing.assert_array_equal(got["observation.state"], [row["observation.state"] for row in rows])
    assert list(got["reasoning"]) == [row["reasoning"] for row in rows]
    assert set(got["task"]) == {recorded["instruction"]}
    for cam in CAMERAS:  # (N, 3, H, W) floats in [0, 1], against the recording
        frames = np.round(got[f"observation.images.{cam}"] * 255).transpose(0, 2, 3, 1)
        source = recorded["images"][cam]["frames"][6:6 + len(rows)]
        err = np.abs(frames - source).mean(axis=(1, 2, 3))
        assert err.max() == 0 if mode == "image" else err.max() < 4.0, (cam, err.max())


@pytest.mark.parametrize("small_files", [False, True])
def test_episodes_are_concatenated_or_rolled_into_new_files(expert_dir, tmp_path, monkeypatch, small_files):
    # Two episodes (the recording twice, as two seeds); with tiny file limits each gets its own files.
    from divla_drake.data import lerobot

    data = tmp_path / "data"
    data.mkdir()
    line = json.loads((expert_dir / "index.jsonl").read_text().splitlines()[0])
    lines = []
    for seed in (1, 2):
        (data / f"seen_seed{seed}.mcap").write_bytes((expert_dir / line["file"]).read_bytes())
        lines.append(json.dumps({**line, "seed": seed, "file": f"seen_seed{seed}.mcap"}))
    (data / "index.jsonl").write_text("\n".join(lines) + "\n")
    if small_files:
        monkeypatch.setattr(lerobot, "DATA_FILE_MB", 1e-6)
        monkeypatch.setattr(lerobot, "VIDEO_FILE_MB", 1e-6)
    (tmp_path / "out").mkdir()  # an empty --out is taken
    info = export.run("lerobot", data=str(data), out=str(tmp_path / "out"), progress=False, quiet=True)
    out, n = tmp_path / "out", info["total_frames"] // 2
    assert (info["total_episodes"], info["total_tasks"]) == (2, 1)
    assert "reasoning" in info["features"] and "language_persistent" not in info["features"]  # opt-in
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data", "out"]  # no work folder left
    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [(0, n), (n, 2 * n)]
    assert [e["source/seed"] for e in episodes] == [1, 2]
    key = "videos/observation.images.front"
    files = [1, 2] if small_files else [1, 1]
    assert [e["data/file_index"] for e in episodes] == [e[f"{key}/file_index"] for e in episodes] == [0, files[1] - 1]
    starts = [0.0, 0.0] if small_files else [0.0, n / FPS]
    assert [e[f"{key}/from_timestamp"] for e in episodes] == pytest.approx(starts)
    rows = [r for f in sorted((out / "data").glob("*/*.parquet")) for r in pq.read_table(f).to_pylist()]
    assert [r["index"] for r in rows] == list(range(2 * n))
    assert [r["episode_index"] for r in rows] == [0] * n + [1] * n
    assert [r["frame_index"] for r in rows] == list(range(n)) * 2
    assert [r["action"] for r in rows[n:]] == [r["action"] for r in rows[:n]]
    videos = sorted((out / "videos/observation.images.front").glob("*/*.mp4"))
    assert len(videos) == (2 if small_files else 1)


def test_a_corrupt_later_episode_leaves_no_dataset(expert_dir, tmp_path, capsys):
    # The first episode exports, the second is cut short: exit 2 naming it, and no half dataset.
    data = tmp_path / "data"
    data.mkdir()
    line = json.loads((expert_dir / "index.jsonl").read_text().splitlines()[0])
    good = (expert_dir / line["file"]).read_bytes()
    (data / "seen_seed1.mcap").write_bytes(good)
    (data / "seen_seed2.mcap").write_bytes(good[: len(good) // 2])
    (data / "index.jsonl").write_text("".join(json.dumps({**line, "seed": seed, "file": f"seen_seed{seed}.mcap"})
                                              + "\n" for seed in (1, 2)))
    assert export.main(["lerobot", "--data", str(data), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "seen_seed2.mcap cannot be exported" in err and "re-collect" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data"]


def _collect_dir(tmp_path, *, mcap: bytes | None):
    data = tmp_path / "data"
    data.mkdir()
    (data / "index.jsonl").write_text(json.dumps({"file": "seen_seed1.mcap", "seed": 1, "setting": "seen",
                                                  "ok": True}) + "\n")
    if mcap is not None:
        (data / "seen_seed1.mcap").write_bytes(mcap)
    return data


@pytest.mark.parametrize("case, message", [
    ("no_index", "is not a collect directory"),
    ("corrupt", "seen_seed1.mcap"),
    ("out_not_empty", "exists and is not an empty directory"),
    ("format", "unknown format 'lerobto' (did you mean 'lerobot'?)"),
])
def test_bad_input_is_one_line_and_exit_2(case, message, tmp_path, capsys):
    data = _collect_dir(tmp_path, mcap=b"\x89MCAP0\r\n" + b"garbage" * 50)
    out = tmp_path / "out"
    if case == "no_index":
        (data / "index.jsonl").unlink()
    if case == "out_not_empty":
        out.mkdir()
        (out / "keep.txt").write_text("mine")
    fmt = "lerobto" if case == "format" else "lerobot"
    assert export.main([fmt, "--data", str(data), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err, err
    # Nothing half-written is left: no --out, or the untouched one; no hidden work folder.
    assert [p.name for p in tmp_path.iterdir() if p.name != "data"] == (["out"] if case == "out_not_empty" else [])
    if case == "out_not_empty":
        assert [p.name for p in out.iterdir()] == ["keep.txt"]


def test_a_corrective_demonstration_is_refused_with_the_reason(tmp_path):
    from divla_drake.data.lerobot import ExportError, read_frames

    entry = {"file": "seen_seed1.mcap", "unlabelled_s": [[0.6, 2.8]]}
    with pytest.raises(ExportError, match="corrective demonstration.*no per-frame label mask"):
        read_frames(tmp_path, entry, ["front"])

"""Collected episodes (divla_drake/collect.py) written as a LeRobotDataset v3.0.

The format, as huggingface/lerobot v0.6.1 reads and writes it (``datasets/utils.py``,
``dataset_metadata.py``, ``io_utils.py``, ``feature_utils.py``, ``compute_stats.py``,
``configs/video.py`` and ``docs/source/lerobot-dataset-v3.mdx``)::

    meta/info.json          codebase_version "v3.0", fps, features (dtype, shape, names), totals,
                            path templates, splits
    meta/stats.json         per feature: min, max, mean, std, count (+ q01..q99 for vectors)
    meta/tasks.parquet      one row per task string, a pandas frame indexed by "task"
    meta/episodes/chunk-000/file-000.parquet   one row per episode: length, tasks, the frame
                            range (dataset_from_index, dataset_to_index), which data and video
                            file holds it, and its [from, to) seconds inside each video
    data/chunk-000/file-000.parquet            one row per frame, many episodes per file
    videos/observation.images.CAM/chunk-000/file-000.mp4   one stream per camera, episodes
                            concatenated (video mode)

A frame is one camera tick of the recording (its image rate, 10 Hz: the policy rate) from the
first tick the training dataset uses (divla_drake/data/dataset.py: the settle period skipped; a
recovery episode from its handover), with the labels that dataset gives it:

* ``observation.images.CAM``: (H, W, 3) uint8 RGB, the decoded recorded JPEG; as MP4 (``video``,
  LeRobot's default encoding: AV1 (SVT-AV1 preset 12), yuv420p, GOP 2, CRF 30, so lossy) or as PNG bytes inside the
  parquet (``image``, lossless: the decoded pixels exactly);
* ``observation.state``: (D,) float32 measured joint positions, ``action``: (D,) float32 commanded
  targets, named by the recorded joint names;
* ``task_index`` into meta/tasks.parquet (the instruction: LeRobot's ``task``), and
  ``reasoning``: the expert's subtask phrase at the frame, a plain string column;
* ``timestamp`` = frame_index / fps (LeRobot looks video frames up by it), ``frame_index``,
  ``episode_index``, ``index`` (over the dataset).

``language_columns=True`` also writes LeRobot >= 0.6's ``language_persistent`` column: the
episode's phrases as ``subtask`` rows (role "assistant", each stamped with the timestamp of the
frame it starts at), the same list on every frame, as its docs (language_and_recipes.mdx) say.
Readers older than 0.6 do not know the column's dtype, so it is optional.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from divla_drake.data.dataset import (
    DatasetError,
    episode_arrays,
    load_index,
    recorded_cameras,
)
from divla_drake.data.index import label_start

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB = 100  # a data file is closed after the episode that passes this size
VIDEO_FILE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# LeRobot's VideoEncoderConfig defaults: what lerobot-record writes.
VIDEO_CODEC, VIDEO_PIX_FMT, VIDEO_GOP, VIDEO_CRF, VIDEO_PRESET = "libsvtav1", "yuv420p", 2, 30, 12
IMAGE_MODES = ("video", "image")


class ExportError(ValueError):
    """The data directory or an episode cannot be exported; the message says why and the fix."""


def camera_key(camera: str) -> str:
    return f"observation.images.{camera}"


def read_frames(data_dir: Path, entry: dict, cameras: Sequence[str]) -> dict:
    """One episode's frames and labels at the ticks the training dataset uses (module docstring).

    Returns:
        dict with ``t`` (K,) sim seconds, ``state`` and ``action`` (K, D) float32, ``reasoning``
        (K,) str, ``instruction`` str, ``names`` [D], ``images`` {camera: (K, H, W, 3) uint8}
        and ``fps`` (the recording's image rate).
    """
    from divla_drake.systems.mcap_recorder import read_episode

    path = data_dir / entry["file"]
    if entry.get("unlabelled_s"):
        # LeRobot's frames are all labels; a corrective demonstration's deliberate errors are not.
        raise ExportError(f"{path} is a corrective demonstration (its index line lists unlabelled_s ticks), "
                          f"and LeRobotDataset has no per-frame label mask; export a directory collected "
                          f"without expert_hover_error")
    try:
        episode = read_episode(path)
        arrays = episode_arrays(episode, cameras)
    except (ValueError, OSError) as e:  # DatasetError is a ValueError too
        text = " ".join(str(e).split())[:200]
        raise ExportError(f"{path} cannot be exported ({text}); re-collect it, or delete its line from "
                          f"{data_dir / 'index.jsonl'}") from None
    period = episode["metadata"].get("recorder", {}).get("image_period")
    if not period or abs(1.0 / period - round(1.0 / period)) > 1e-6:
        raise ExportError(f"{path}: image period {period!r} s is not 1/N of a second, but LeRobot's fps "
                          f"is a whole number; re-collect with a camera rate such as 10 Hz")
    k0 = label_start(arrays["t"], arrays["start"], entry)
    names = list(episode["joint_state"]["names"])
    return {"t": arrays["t"][k0:], "state": arrays["state"][k0:], "action": arrays["actions"][k0:],
            "reasoning": arrays["reasoning"][k0:], "instruction": arrays["instruction"],
            "names": names, "fps": round(1.0 / period),
            "images": {c: episode["images"][c]["frames"][k0:len(arrays["t"])] for c in cameras}}


class _Files:
    """Which chunk-NNN/file-NNN a stream writes to now, moving on when a file is full."""

    def __init__(self, limit_mb: float):
        self.chunk, self.file, self.bytes, self.limit = 0, 0, 0, limit_mb * 2**20

    def add(self, nbytes: int) -> bool:
        """Counts an episode's bytes; True when the current file is full (call advance())."""
        self.bytes += nbytes
        return self.bytes >= self.limit

    def advance(self) -> None:
        self.chunk, self.file = (self.chunk + 1, 0) if self.file == CHUNKS_SIZE - 1 else (self.chunk, self.file + 1)
        self.bytes = 0


class _VideoStreams:
    """One MP4 per camera, each episode's frames appended (imageio-ffmpeg's bundled ffmpeg)."""

    def __init__(self, root: Path, fps: int):
        self.root, self.fps = root, fps
        self.files: dict[str, _Files] = {}
        self.writers: dict[str, object] = {}
        self.frames: dict[str, int] = {}  # frames in the open file: the next episode's offset
        self.paths: dict[str, Path] = {}

    def _open(self, key: str, shape: tuple[int, ...]) -> None:
        import imageio_ffmpeg

        h, w = shape[:2]
        if h % 2 or w % 2:
            raise ExportError(f"camera images of {w}x{h} px cannot be yuv420p video (odd size); "
                              f"export with --images image")
        f = self.files[key]
        path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=f.chunk, file_index=f.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = imageio_ffmpeg.write_frames(
            str(path), (w, h), fps=self.fps, codec=VIDEO_CODEC, pix_fmt_in="rgb24",
            pix_fmt_out=VIDEO_PIX_FMT, quality=None, macro_block_size=1, ffmpeg_log_level="error",
            output_params=["-g", str(VIDEO_GOP), "-crf", str(VIDEO_CRF), "-preset", str(VIDEO_PRESET)])
        # SVT-AV1 prints its configuration banner unless told errors only; ffmpeg starts here,
        # inheriting the environment, so the variable is set around this call only.
        before = os.environ.get("SVT_LOG")
        os.environ["SVT_LOG"] = "1"
        try:
            writer.send(None)
        finally:
            if before is None:
                os.environ.pop("SVT_LOG")
            else:
                os.environ["SVT_LOG"] = before
        self.writers[key], self.frames[key], self.paths[key] = writer, 0, path

    def append(self, key: str, frames: np.ndarray) -> dict:
        """Encodes one episode's frames; returns its ``videos/KEY/...`` episode columns."""
        if key not in self.writers:
            self.files.setdefault(key, _Files(VIDEO_FILE_MB))
            self._open(key, frames.shape[1:])
        f, start = self.files[key], self.frames[key]
        for frame in frames:
            self.writers[key].send(np.ascontiguousarray(frame))
        self.frames[key] += len(frames)
        row = {f"videos/{key}/chunk_index": f.chunk, f"videos/{key}/file_index": f.file,
               f"videos/{key}/from_timestamp": start / self.fps,
               f"videos/{key}/to_timestamp": self.frames[key] / self.fps}
        # What ffmpeg has written so far (it buffers a few frames): the file's size, near enough.
        if f.add(self.paths[key].stat().st_size - f.bytes):
            self.writers.pop(key).close()
            f.advance()
        return row

    def close(self) -> None:
        for writer in self.writers.values():
            writer.close()
        self.writers.clear()


def _png(frame: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ExportError("PNG encoding of a camera frame failed")
    return data.tobytes()


def _language_rows(reasoning: np.ndarray, timestamps: np.ndarray) -> list[dict]:
    """The ``language_persistent`` rows of one episode: one ``subtask`` row per phrase change."""
    starts = np.flatnonzero(np.r_[True, reasoning[1:] != reasoning[:-1]])
    return [{"role": "assistant", "content": str(reasoning[k]), "style": "subtask",
             "timestamp": float(timestamps[k]), "camera": None, "tool_calls": None}
            for k in starts if str(reasoning[k])]


def _frame_schema(pa, cameras: Sequence[str], d: int, images: str, language: bool):
    fields = [(camera_key(c), pa.struct([("bytes", pa.binary()), ("path", pa.string())]))
              for c in cameras] if images == "image" else []
    fields += [("observation.state", pa.list_(pa.float32(), d)), ("action", pa.list_(pa.float32(), d)),
               ("reasoning", pa.string()), ("timestamp", pa.float32()), ("frame_index", pa.int64()),
               ("episode_index", pa.int64()), ("index", pa.int64()), ("task_index", pa.int64())]
    if language:
        fields.append(("language_persistent", _language_type(pa, pa.json_())))
    return pa.schema(fields)


def _language_type(pa, tool_call):
    """LeRobot's ``language_persistent`` type (datasets/language.py); ``tool_call`` is Arrow's JSON
    type, or its string storage, which pyarrow can build from Python values and cast to JSON."""
    row = pa.struct([pa.field("role", pa.string(), nullable=False), ("content", pa.string()),
                     ("style", pa.string()), pa.field("timestamp", pa.float32(), nullable=False),
                     ("camera", pa.string()), ("tool_calls", pa.list_(tool_call))])
    return pa.list_(row)


def _frame_table(pa, schema, ep: dict, *, episode: int, first_index: int, task_index: int,
                 cameras: Sequence[str], images: str, language: bool):
    n = len(ep["t"])
    ts = (np.arange(n) / ep["fps"]).astype(np.float32)
    columns = {camera_key(c): [{"bytes": _png(f), "path": None} for f in ep["images"][c]]
               for c in cameras} if images == "image" else {}
    columns |= {"observation.state": list(ep["state"]), "action": list(ep["action"]),
                "reasoning": [str(r) for r in ep["reasoning"]], "timestamp": ts,
                "frame_index": np.arange(n), "episode_index": np.full(n, episode),
                "index": first_index + np.arange(n), "task_index": np.full(n, task_index)}
    if language:
        rows = pa.array([_language_rows(ep["reasoning"], ts)] * n, type=_language_type(pa, pa.string()))
        columns["language_persistent"] = rows.cast(schema.field("language_persistent").type)
    return pa.table({name: columns[name] for name in schema.names}, schema=schema)


def _stats(values: np.ndarray) -> dict:
    """LeRobot's per-feature statistics of (N, D) values (compute_stats.py's keys)."""
    v = np.asarray(values, np.float64).reshape(len(values), -1)
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": [len(v)]}
    out |= {f"q{round(q * 100):02d}": np.quantile(v, q, axis=0) for q in QUANTILES}
    return {k: np.asarray(x).tolist() for k, x in out.items()}


class _ImageStats:
    """Per-channel min/max/mean/std of a camera's frames in [0, 1], shaped (3, 1, 1) as LeRobot's.

    Exact, over every pixel, from a 256-bin histogram per channel (uint8 pixels have no other
    values), which costs a tenth of summing the frames as floats.
    """

    def __init__(self):
        self.hist, self.frames = np.zeros((3, 256), np.int64), 0

    def add(self, frames: np.ndarray) -> None:
        x = frames.reshape(-1, 3)
        for ch in range(3):
            self.hist[ch] += np.bincount(x[:, ch], minlength=256)
        self.frames += len(frames)

    def result(self) -> dict:
        levels = np.arange(256) / 255.0
        n = self.hist.sum(1)
        mean = self.hist @ levels / n
        std = np.sqrt(np.maximum(self.hist @ levels**2 / n - mean**2, 0.0))
        present = self.hist > 0
        lo = np.array([levels[p].min() for p in present])
        hi = np.array([levels[p].max() for p in present])
        return {k: v.reshape(3, 1, 1).tolist() for k, v in {"min": lo, "max": hi, "mean": mean, "std": std}.items()} | {
            "count": [self.frames]}


def _write_tasks(pa, pq, root: Path, tasks: list[str]) -> None:
    """meta/tasks.parquet as pandas writes it: a "task_index" column indexed by "task".

    LeRobot reads it with ``pd.read_parquet`` and looks tasks up by that index; the schema's
    "pandas" metadata (Arrow's documented pandas round-trip record) is what restores it.
    """
    pandas_meta = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode",
                     "numpy_type": "object", "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())],
                       metadata={b"pandas": json.dumps(pandas_meta).encode()})
    pq.write_table(pa.table({"task_index": np.arange(len(tasks)), "task": tasks}, schema=schema),
                   root / "meta" / "tasks.parquet")


def _features(cameras: Sequence[str], shapes: dict, names: list[str], fps: int, images: str,
              language: bool) -> dict:
    features = {}
    for c in cameras:
        h, w, ch = shapes[c]
        if images == "video":
            info = {"video.height": h, "video.width": w, "video.codec": "av1", "video.pix_fmt": VIDEO_PIX_FMT,
                    "video.fps": fps, "video.channels": ch, "has_audio": False, "is_depth_map": False}
            features[camera_key(c)] = {"dtype": "video", "shape": [h, w, ch],
                                       "names": ["height", "width", "channels"], "info": info}
        else:
            features[camera_key(c)] = {"dtype": "image", "shape": [h, w, ch],
                                       "names": ["height", "width", "channels"]}
    for key in ("observation.state", "action"):
        features[key] = {"dtype": "float32", "shape": [len(names)], "names": list(names)}
    features["reasoning"] = {"dtype": "string", "shape": [1], "names": None}
    if language:
        features["language_persistent"] = {"dtype": "language", "shape": [1], "names": None}
    features["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for key in ("frame_index", "episode_index", "index", "task_index"):
        features[key] = {"dtype": "int64", "shape": [1], "names": None}
    return features


def check_data_dir(data_dir: Path) -> list[dict]:
    """The ``ok`` entries of a collect directory, or ExportError saying what it is not."""
    if not (data_dir / "index.jsonl").is_file():
        raise ExportError(f"--data {str(data_dir)!r} is not a collect directory (it has no index.jsonl); pass "
                          f"the --out of python -m divla_drake.collect")
    try:
        return load_index(data_dir)
    except DatasetError as e:
        raise ExportError(str(e)) from None


def check_out(out: Path) -> None:
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"--out {str(out)!r} exists and is not an empty directory; export writes a new "
                          f"dataset, never over another: choose a new path or remove that one")


def export(data_dir: str | Path, out: str | Path, *, images: str = "video", language_columns: bool = False,
           robot_type: str | None = None, progress: bool = True) -> dict:
    """Writes the ``ok`` episodes of a collect directory as a LeRobotDataset v3.0 at ``out``.

    The dataset is built in a hidden sibling folder and renamed to ``out`` once complete, so an
    interrupted export leaves no half dataset. Returns ``meta/info.json``'s dict.

    Raises:
        ExportError: not a collect directory, an unreadable episode, ``out`` not new or empty,
            an unknown ``images`` mode, or a missing optional dependency.
    """
    if images not in IMAGE_MODES:
        raise ExportError(f"--images must be one of {', '.join(IMAGE_MODES)}, got {images!r}")
    data_dir, out = Path(data_dir), Path(out)
    entries = check_data_dir(data_dir)
    check_out(out)
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if images == "video":
            import imageio_ffmpeg  # noqa: F401
    except ImportError as e:
        raise ExportError(f"export lerobot needs {e.name}: pip install -e '.[export]'") from None
    try:
        cameras = recorded_cameras(data_dir)
    except DatasetError as e:
        raise ExportError(str(e)) from None
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.part{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        info = _write(pa, pq, data_dir, entries, tmp, cameras=cameras, images=images,
                      language=language_columns, robot_type=robot_type, progress=progress)
        if out.exists():
            out.rmdir()  # empty (check_out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return info


def _write(pa, pq, data_dir: Path, entries: list[dict], root: Path, *, cameras, images: str,
           language: bool, robot_type, progress: bool) -> dict:
    from tqdm import tqdm

    writer = _DatasetWriter(pa, pq, root, cameras=cameras, images=images, language=language)
    try:
        for entry in tqdm(entries, desc="export lerobot", unit="ep", disable=not progress):
            writer.add(entry, read_frames(data_dir, entry, cameras))
    finally:
        writer.close()
    if not writer.episodes:
        raise ExportError(f"{data_dir}: no episode has a tick after its settle period; nothing to export")
    return writer.finish(robot_type)


class _DatasetWriter:
    """Appends episodes to the data file and videos, then writes meta/ (finish)."""

    def __init__(self, pa, pq, root: Path, *, cameras, images: str, language: bool):
        self.pa, self.pq, self.root = pa, pq, root
        self.cameras, self.images, self.language = tuple(cameras), images, language
        self.tasks: list[str] = []
        self.episodes: list[dict] = []
        self.low_dim: dict[str, list[np.ndarray]] = {}
        self.image_stats = {c: _ImageStats() for c in cameras}
        self.data_files, self.writer, self.videos = _Files(DATA_FILE_MB), None, None
        self.fps = self.names = self.shapes = self.schema = None
        self.total = 0

    def add(self, entry: dict, ep: dict) -> None:
        if self.fps is None:  # the first episode fixes the dataset's layout
            self.fps, self.names = ep["fps"], ep["names"]
            self.shapes = {c: tuple(ep["images"][c].shape[1:]) for c in self.cameras}
            self.schema = _frame_schema(self.pa, self.cameras, len(self.names), self.images, self.language)
            self.videos = _VideoStreams(self.root, self.fps) if self.images == "video" else None
        _check_same(entry, ep, self.fps, self.names, self.shapes, self.cameras)
        n = len(ep["t"])
        if n == 0:
            return  # no tick after the settle period: nothing a learner could use
        if ep["instruction"] not in self.tasks:
            self.tasks.append(ep["instruction"])
        e, task = len(self.episodes), self.tasks.index(ep["instruction"])
        table = _frame_table(self.pa, self.schema, ep, episode=e, first_index=self.total, task_index=task,
                             cameras=self.cameras, images=self.images, language=self.language)
        row = {"episode_index": e, "tasks": [ep["instruction"]], "length": n,
               **self._write_rows(table), "dataset_from_index": self.total, "dataset_to_index": self.total + n}
        for c in self.cameras:
            self.image_stats[c].add(ep["images"][c])
            if self.videos is not None:
                row |= self.videos.append(camera_key(c), ep["images"][c])
        # Where each episode came from, for tracing a frame back to its MCAP file.
        row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, "source/file": entry["file"],
                "source/setting": entry["setting"], "source/seed": int(entry["seed"]),
                "source/t0": float(ep["t"][0])}
        self.episodes.append(row)
        for key in ("observation.state", "action", "timestamp", "frame_index", "episode_index", "index",
                    "task_index"):
            values = np.asarray(table[key].to_pylist(), np.float64).reshape(n, -1)
            self.low_dim.setdefault(key, []).append(values)
        self.total += n

    def _write_rows(self, table) -> dict:
        """Appends one episode's rows (one row group, as LeRobot writes them); its data/ columns."""
        f = self.data_files
        if self.writer is None:
            path = self.root / DATA_PATH.format(chunk_index=f.chunk, file_index=f.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = self.pq.ParquetWriter(path, self.schema)
        self.writer.write_table(table)
        row = {"data/chunk_index": f.chunk, "data/file_index": f.file}
        if f.add(table.nbytes):
            self.writer.close()
            self.writer = None
            f.advance()
        return row

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        if self.videos is not None:
            self.videos.close()

    def finish(self, robot_type: str | None) -> dict:
        """Writes meta/ (episodes, tasks, stats, info); returns info.json's dict."""
        pa, pq, root = self.pa, self.pq, self.root
        (root / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(self.episodes), root / EPISODES_PATH.format(chunk_index=0, file_index=0))
        _write_tasks(pa, pq, root, self.tasks)
        stats = {key: _stats(np.concatenate(v)) for key, v in self.low_dim.items()}
        stats |= {camera_key(c): s.result() for c, s in self.image_stats.items()}
        (root / "meta" / "stats.json").write_text(json.dumps(stats, indent=2))
        n = len(self.episodes)
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": n,
                "total_frames": self.total, "total_tasks": len(self.tasks), "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": self.fps,
                "splits": {"train": f"0:{n}"}, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH if self.images == "video" else None,
                "features": _features(self.cameras, self.shapes, self.names, self.fps, self.images, self.language)}
        (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
        return info


def _check_same(entry: dict, ep: dict, fps: int, names: list[str], shapes: dict, cameras) -> None:
    """One dataset has one fps, one state layout and one image size per camera."""
    got = {c: tuple(ep["images"][c].shape[1:]) for c in cameras}
    if ep["fps"] != fps or ep["names"] != names or got != shapes:
        raise ExportError(f"{entry['file']} was recorded at {ep['fps']} fps with joints {ep['names']} and images "
                          f"{got}, the first episode at {fps} fps with {names} and {shapes}; one LeRobotDataset "
                          f"holds one layout: export them into separate datasets")

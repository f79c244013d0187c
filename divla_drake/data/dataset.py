"""Training samples from recorded expert episodes (divla_drake/collect.py) at the 10 Hz policy rate.

One sample is one camera tick t of one episode (a ``dict``):

* ``images``: (V, 3, S, S) uint8, the views in ``camera_names`` order at S = the model's
  ``image_size`` (resized with cv2's INTER_AREA if the recording's size differs);
* ``state``: (D,) float32, the measured joint positions at t (the recorded joint_state: D = 8,
  [q_arm (7), gripper width], for the Panda; 14 for the bimanual ALOHA);
* ``actions``: (H, D) float32, the policy's commanded targets at t, t + 0.1, ..., t + 0.1 (H-1)
  (H = 16, the decoder's horizon), taken from the 100 Hz action stream at the 10 Hz policy ticks;
* ``action_is_pad``: (H,) bool, True for steps past the episode's last tick; those steps repeat the
  last action (the Diffusion Policy / LeRobot convention, see models/divla/modeling.py);
* ``instruction``, ``reasoning``: str, the task instruction and the expert's subtask phrase at t;
* ``subgoal``: (D,) float32, the commanded targets at the last tick of that phrase (the end of the
  subtask: above the object once it is grasped, above its sector once released), for the
  optional subgoal loss (``DiVLAConfig.subgoal_weight``);
* ``episode``, ``frame``: int, and ``t``: float seconds, where the sample came from.

Timing. The recorder's publish events at time t run before the policy's periodic update at t, so
what the policy output at tick t (its action and reasoning, computed from the observation at t)
is logged from t + 10 ms until the next tick. The labels of the image at t are therefore read at
t + half a policy period: the last action sample and the last reasoning change at or before that
time. The settle period (before the policy starts, the action stays at its initial value) is
skipped: samples start at the first tick whose action differs from the recorded initial one.
A recovery episode (``collect --recovery-from``; its index line has ``expert_from_s``) starts at
the handover instead, so the learner's actions and reasoning before it are never labels. A
corrective demonstration (a scenario's ``expert_hover_error``; its index line has
``unlabelled_s``, runs of [first, last] tick times) skips the ticks of its deliberate errors
(:func:`labelled_ticks`).

Caching. Decoding an MCAP episode (protobuf + JPEG) takes ~0.3 s per 10 s of episode, far too slow
per sample, so each episode is decoded ONCE into a cache in ``{data_dir}/cache/`` (rebuilt when
the MCAP file's size or mtime changes; delete the folder to force it):

* ``cache="frames"`` (default): decoded uint8 frames in a ``.npy`` memmap, (K, V, 3, S, S),
  read with no decoding at all. It costs V * 3 * S * S bytes per tick, ~450 KiB for three 224 px
  views (~4.4 MiB per simulated second).
* ``cache="jpeg"``: the recorded JPEG bytes in one flat ``.npy`` plus offsets, decoded per sample
  (~0.4 ms per 224 px view here), ~15 KiB per tick, 30x smaller.

Each cache also stores the low-dimensional arrays (times, states, 10 Hz actions, labels) in a
``.meta.npz``, written last, so a half-written cache is never used.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from divla_drake.data.index import IndexLineError, label_start, labelled_ticks, read_index
from divla_drake.models.divla.configuration import TRAIN_CROP_AREA
from divla_drake.models.divla.vision import crop_size

DEFAULT_CAMERAS = ("front", "side", "wrist")
HORIZON = 16
CACHE_FORMATS = ("frames", "jpeg")
# EpisodeDataset(cache=NO_IMAGES): the per-tick arrays only, read without decoding a frame and
# without writing a cache, for learners that see no views (divla_drake/privileged.py).
NO_IMAGES = "none"
_CACHE_VERSION = 1


class DatasetError(ValueError):
    """The data directory, its index or an episode is missing or unusable; the message says why."""


def load_index(data_dir: str | Path) -> list[dict]:
    """The ``ok`` episodes of ``{data_dir}/index.jsonl``, in (setting, seed) order.

    Raises:
        DatasetError: the directory or index is missing, or no episode is usable.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise DatasetError(f"data directory {str(data_dir)!r} does not exist; collect one with "
                           f"python -m divla_drake.collect sorting --out {data_dir}")
    try:
        entries = read_index(data_dir)
    except IndexLineError as e:
        raise DatasetError(str(e)) from None
    if not entries:
        raise DatasetError(f"{data_dir} has no episodes in index.jsonl; collect some with "
                           f"python -m divla_drake.collect sorting --out {data_dir}")
    ok = [e for _, e in sorted(entries.items()) if e["ok"] and e["file"]]
    missing = [e["file"] for e in ok if not (data_dir / e["file"]).is_file()]
    if missing:
        raise DatasetError(f"{data_dir}: index lists {len(missing)} episode file(s) that are gone, e.g. "
                           f"{missing[0]}; re-run the collect command to record them again")
    if not ok:
        raise DatasetError(f"{data_dir}: none of the {len(entries)} indexed episodes is ok (all expert "
                           f"episodes failed); nothing to train on")
    return ok


def recorded_cameras(data_dir: str | Path) -> tuple[str, ...]:
    """The camera names the first ``ok`` episode of ``data_dir`` was recorded with, in port order."""
    from mcap.reader import make_reader

    entry = load_index(data_dir)[0]
    path = Path(data_dir) / entry["file"]
    try:
        with open(path, "rb") as f:
            for record in make_reader(f).iter_metadata():
                if record.name == "recorder" and "camera_names" in record.metadata:
                    return tuple(json.loads(record.metadata["camera_names"]))
    except Exception as e:  # noqa: BLE001 - any damage reads as "unusable episode"
        raise DatasetError(f"{path} is not a readable MCAP episode ({type(e).__name__}: {e}); "
                           f"re-run the collect command to record it again") from None
    raise DatasetError(f"{path} has no recorder metadata with camera names; re-collect it")


def episode_arrays(episode: dict, camera_names: Sequence[str]) -> dict:
    """Per-tick arrays of one decoded episode (``read_episode``), see the module docstring.

    Returns:
        dict with ``t`` (K,), ``state`` (K, D) and ``actions`` (K, D) float32, ``reasoning``
        (K,) str, ``instruction`` str and ``start`` (first tick after the settle period).
    """
    missing = [c for c in camera_names if c not in episode["images"]]
    if missing:
        raise DatasetError(f"episode has no camera(s) {missing}; it has {sorted(episode['images'])}")
    # All cameras publish in the same event; a file cut short may miss the last tick of some.
    n = min(len(episode["images"][c]["t"]) for c in camera_names)
    t = np.asarray(episode["images"][camera_names[0]]["t"][:n], float)
    js, act = episode["joint_state"], episode["action"]
    if n == 0 or len(js["t"]) == 0 or len(act["t"]) == 0:
        raise DatasetError("episode has no images, joint states or actions")
    period = float(np.median(np.diff(t))) if n > 1 else 0.1
    # Measured state at t (recorded at exactly the image times, 10 ms grid).
    i_state = np.clip(np.searchsorted(js["t"], t + 1e-6, side="right") - 1, 0, None)
    # The tick's outputs appear 10 ms after it: read them half a period later (module docstring).
    t_out = t + 0.5 * period
    i_act = np.clip(np.searchsorted(act["t"], t_out, side="right") - 1, 0, None)
    actions = np.asarray(act["action"], np.float32)[i_act]
    r_t = np.array([rt for rt, _ in episode["reasoning"]], float)
    r_text = [text for _, text in episode["reasoning"]]
    i_r = np.searchsorted(r_t, t_out, side="right") - 1
    reasoning = np.array([r_text[i] if i >= 0 else "" for i in i_r], dtype=str)
    moved = np.flatnonzero(np.abs(actions - np.asarray(act["action"][0], np.float32)).max(1) > 1e-7)
    return {"t": t, "state": np.asarray(js["position"], np.float32)[i_state], "actions": actions,
            "reasoning": reasoning, "instruction": episode["instruction"] or "",
            "start": int(moved[0]) if moved.size else 0}


def _raw_jpegs(path: Path, camera_names: Sequence[str]) -> dict[str, list[bytes]]:
    """The recorded JPEG bytes per camera, in time order, without decoding them."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    from divla_drake.systems.mcap_recorder import image_topic

    topics = {image_topic(c): c for c in camera_names}
    out: dict[str, list[bytes]] = {c: [] for c in camera_names}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, decoded in reader.iter_decoded_messages(topics=list(topics),
                                                                   log_time_order=True):
            out[topics[channel.topic]].append(bytes(decoded.data))
    return out


def _resize(rgb: np.ndarray, size: int) -> np.ndarray:
    if rgb.shape[:2] == (size, size):
        return rgb
    return cv2.resize(rgb, (size, size), interpolation=cv2.INTER_AREA)


def cache_paths(cache_dir: Path, mcap_file: str, image_size: int, fmt: str) -> tuple[Path, Path]:
    """(pixel file, meta file) of one episode's cache."""
    key = f"{Path(mcap_file).stem}.{image_size}px.{fmt}"
    return cache_dir / f"{key}.npy", cache_dir / f"{key}.meta.npz"


def build_cache(mcap_path: str | Path, cache_dir: str | Path, *, image_size: int,
                camera_names: Sequence[str] = DEFAULT_CAMERAS, fmt: str = "frames") -> Path:
    """Decodes one episode into its cache (unless a current one exists); returns the meta path."""
    from divla_drake.systems.mcap_recorder import read_episode

    mcap_path, cache_dir = Path(mcap_path), Path(cache_dir)
    pixels_path, meta_path = cache_paths(cache_dir, mcap_path.name, image_size, fmt)
    stat = mcap_path.stat()
    source = np.array([_CACHE_VERSION, stat.st_size, stat.st_mtime_ns], np.int64)
    if meta_path.is_file() and pixels_path.is_file():
        with np.load(meta_path) as meta:
            if (np.array_equal(meta["source"], source)
                    and list(meta["camera_names"]) == list(camera_names)):
                return meta_path
    # The JPEG cache copies the recorded bytes (_raw_jpegs): decoding them here would be wasted.
    with _readable(mcap_path):
        episode = read_episode(mcap_path, images=fmt == "frames")
        raw = _raw_jpegs(mcap_path, camera_names) if fmt == "jpeg" else None
    arrays = episode_arrays(episode, camera_names)
    cache_dir.mkdir(parents=True, exist_ok=True)  # after reading: a damaged episode leaves no trace
    n = len(arrays["t"])
    tmp = pixels_path.with_suffix(f".tmp{os.getpid()}.npy")  # np.save insists on ".npy"
    extra = {}
    if fmt == "frames":
        frames = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8,
                                           shape=(n, len(camera_names), 3, image_size, image_size))
        for v, cam in enumerate(camera_names):
            for k in range(n):
                frames[k, v] = _resize(episode["images"][cam]["frames"][k], image_size).transpose(2, 0, 1)
        frames.flush()
        del frames
    elif fmt == "jpeg":
        blobs = [raw[cam][k] for k in range(n) for cam in camera_names]
        offsets = np.zeros(len(blobs) + 1, np.int64)
        offsets[1:] = np.cumsum([len(b) for b in blobs])
        np.save(tmp, np.frombuffer(b"".join(blobs), np.uint8))
        extra["offsets"] = offsets.reshape(-1)
    else:
        raise ValueError(f"unknown cache format {fmt!r}; choose one of {CACHE_FORMATS}")
    os.replace(tmp, pixels_path)
    meta_tmp = meta_path.with_name(f"{meta_path.stem}.tmp{os.getpid()}.npz")
    np.savez(meta_tmp, source=source, camera_names=np.array(list(camera_names)), t=arrays["t"],
             state=arrays["state"], actions=arrays["actions"], reasoning=arrays["reasoning"],
             instruction=np.array(arrays["instruction"]), start=np.array(arrays["start"]), **extra)
    os.replace(meta_tmp, meta_path)
    return meta_path


@contextlib.contextmanager
def _readable(mcap_path: Path):
    """Turns any failure reading a recorded episode (cut, corrupt, not an MCAP) into a DatasetError."""
    try:
        yield
    except DatasetError:
        raise
    except Exception as e:  # noqa: BLE001 - any damage reads as "unusable episode"
        text = " ".join(str(e).split())[:200]
        raise DatasetError(f"{mcap_path} is not a readable MCAP episode ({type(e).__name__}: {text}); "
                           f"re-run the collect command to record it again, or delete its line from "
                           f"index.jsonl") from None


def _episode_meta(mcap_path: Path, camera_names: Sequence[str]) -> dict:
    """The per-tick arrays of one episode (what a cache's meta file holds), no frame decoded."""
    from divla_drake.systems.mcap_recorder import read_episode

    with _readable(mcap_path):
        episode = read_episode(mcap_path, images=False)
    arrays = episode_arrays(episode, camera_names)
    # Kept, since they are decoded anyway: the privileged trainer reads them (one pass per file).
    js = episode["joint_state"]
    return arrays | {"start": np.array(arrays["start"]), "instruction": np.array(arrays["instruction"]),
                     "object_poses": episode["object_poses"],
                     "joint_velocity": {"t": js["t"], "velocity": js["velocity"]}}


def augment_views(views: torch.Tensor, generator: torch.Generator | None = None, *,
                  crop_area: float = TRAIN_CROP_AREA, brightness: float = 0.2, contrast: float = 0.2,
                  saturation: float = 0.2) -> torch.Tensor:
    """Random crop of ``crop_area`` of each view, resized back, then colour jitter (train only).

    A trained model's ``eval_crop_area`` is this crop's area: inference takes the centre crop
    (``models.divla.vision.center_crop_views``).

    Each view gets its own crop and jitter. The factors b, c, s are uniform in [1 - x, 1 + x] and
    act as torchvision's ColorJitter does (brightness scales; contrast blends with the mean grey;
    saturation blends with the greyscale image), without hue, since torchvision is not
    installed here. All three are linear, so they are folded into one affine map and clamped
    once, instead of after each (which halves the cost: ~5 ms for three 224 px views).

    Args:
        views: (V, 3, H, W) uint8.
        generator: RNG for crop positions and factors (None: torch's global RNG).

    Returns:
        (V, 3, H, W) uint8.
    """
    v, _, h, w = views.shape
    ch, cw = crop_size(h, w, crop_area)
    top = torch.randint(0, h - ch + 1, (v,), generator=generator)
    left = torch.randint(0, w - cw + 1, (v,), generator=generator)
    crops = torch.stack([views[i, :, top[i]:top[i] + ch, left[i]:left[i] + cw] for i in range(v)])
    x = F.interpolate(crops.float(), size=(h, w), mode="bilinear", align_corners=False)
    b, c, s = (1.0 + (torch.rand(3, v, 1, 1, 1, generator=generator) * 2 - 1)
               * torch.tensor([brightness, contrast, saturation]).view(3, 1, 1, 1, 1))
    grey = 0.299 * x[:, :1] + 0.587 * x[:, 1:2] + 0.114 * x[:, 2:]
    # z = s*y + (1-s)*grey(y) with y = c*b*x + (1-c)*b*mean(grey(x)).
    z = (s * c * b) * x + ((1 - s) * c * b) * grey + (1 - c) * b * grey.mean((2, 3), keepdim=True)
    return z.clamp_(0, 255).round_().to(torch.uint8)


def subtask_ends(reasoning: np.ndarray) -> np.ndarray:
    """For each tick, the last tick with the same reasoning label in its run (its subtask's end).

    ``["a", "a", "b", "a"]`` gives ``[1, 1, 2, 3]``.
    """
    r = np.asarray(reasoning)
    n = len(r)
    last = np.flatnonzero(np.r_[r[1:] != r[:-1], True])  # the last tick of every run
    return last[np.searchsorted(last, np.arange(n))]


def chunk_ticks(k, n: int, horizon: int) -> np.ndarray:
    """Ticks of the action chunk starting at tick(s) k: k, ..., k + H - 1, past-the-end ones
    repeating the episode's last tick (the pad convention); (..., H) for k of shape (...)."""
    return np.minimum(np.asarray(k)[..., None] + np.arange(horizon), n - 1)


class EpisodeDataset(Dataset):
    """Map-style dataset of the ``ok`` episodes in ``{data_dir}/index.jsonl`` (module docstring).

    Keys are a sample index, or ``(index, aug_seed)`` (what :class:`StreamSampler` yields), so the
    augmentation of every sample is a function of the sampler's position: training resumes
    exactly, with or without DataLoader workers.
    """

    def __init__(self, data_dir: str | Path, *, image_size: int = 224,
                 camera_names: Sequence[str] = DEFAULT_CAMERAS, horizon: int = HORIZON,
                 augment: bool = False, cache: str = "frames", cache_dir: str | Path | None = None,
                 progress: bool = True):
        """Builds the missing caches (once, with a progress bar) and indexes the samples.

        Args:
            data_dir: a directory written by divla_drake.collect.
            image_size: square side S of the returned views (the model's ``config.image_size``).
            camera_names: views, in the model's ``config.camera_names`` order.
            horizon: action chunk length H (the model's ``config.decoder.horizon``).
            augment: random crop + colour jitter (training only).
            cache: "frames" or "jpeg" (module docstring).
            cache_dir: where caches live (default ``{data_dir}/cache``).
            progress: show a progress bar while caches are built.
        """
        if cache not in (*CACHE_FORMATS, NO_IMAGES):
            raise DatasetError(f"unknown cache format {cache!r}; choose one of {CACHE_FORMATS} "
                               f"(or {NO_IMAGES!r}: no views)")
        self.data_dir = Path(data_dir)
        self.entries = load_index(self.data_dir)
        self.image_size, self.horizon, self.augment = int(image_size), int(horizon), augment
        self.camera_names, self.cache = tuple(camera_names), cache
        self.cache_dir = Path(cache_dir) if cache_dir is not None else self.data_dir / "cache"
        from tqdm import tqdm

        self.episodes: list[dict] = []
        for entry in tqdm(self.entries, desc="dataset cache" if cache != NO_IMAGES else "episodes",
                          unit="ep", disable=not progress):
            if cache == NO_IMAGES:
                self.episodes.append(_episode_meta(self.data_dir / entry["file"], self.camera_names)
                                     | {"file": entry["file"]})
                continue
            meta_path = build_cache(self.data_dir / entry["file"], self.cache_dir,
                                    image_size=self.image_size, camera_names=self.camera_names,
                                    fmt=cache)
            with np.load(meta_path) as meta:
                self.episodes.append({key: meta[key] for key in meta.files} | {"file": entry["file"]})
        for ep, entry in zip(self.episodes, self.entries):
            ep["start"], ep["instruction"] = label_start(ep["t"], ep["start"], entry), str(ep["instruction"])
            ep["unlabelled"] = [tuple(map(float, run)) for run in entry.get("unlabelled_s") or ()]
            ep["subtask_end"] = subtask_ends(ep["reasoning"])
        pairs = [(e, int(k)) for e, ep in enumerate(self.episodes) for k in labelled_ticks(ep)]
        if not pairs:
            raise DatasetError(f"{self.data_dir}: the episodes hold no ticks after their settle period")
        self.samples = np.array(pairs, np.int64)  # (N, 2): episode, tick
        self._pixels: list[np.ndarray | None] = [None] * len(self.episodes)

    def __len__(self) -> int:
        return len(self.samples)

    def texts(self) -> list[str]:
        """Every sample's instruction and reasoning, for the word tokenizer (frequencies count)."""
        out = []
        for e, k in self.samples:
            out += [self.episodes[e]["instruction"], str(self.episodes[e]["reasoning"][k])]
        return out

    def fingerprint(self) -> dict:
        """What identifies the data (a resumed training run checks it did not change)."""
        return {"files": [ep["file"] for ep in self.episodes], "samples": len(self),
                "image_size": self.image_size, "cameras": list(self.camera_names)}

    def views(self, e: int, k: int) -> torch.Tensor:
        if self.cache == NO_IMAGES:
            raise DatasetError(f"this dataset of {self.data_dir} was opened without views "
                               f"(cache={NO_IMAGES!r}); open it with cache='jpeg' or 'frames' to read them")
        if self._pixels[e] is None:
            # Opened lazily, so every DataLoader worker process maps the file itself.
            pixels_path, _ = cache_paths(self.cache_dir, self.episodes[e]["file"], self.image_size,
                                         self.cache)
            self._pixels[e] = np.load(pixels_path, mmap_mode="r")
        pixels = self._pixels[e]
        if self.cache == "frames":
            return torch.from_numpy(np.array(pixels[k]))
        offsets, v = self.episodes[e]["offsets"], len(self.camera_names)
        views = []
        for i in range(k * v, (k + 1) * v):
            bgr = cv2.imdecode(np.asarray(pixels[offsets[i]:offsets[i + 1]]), cv2.IMREAD_COLOR)
            rgb = _resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.image_size)
            views.append(torch.from_numpy(np.ascontiguousarray(rgb.transpose(2, 0, 1))))
        return torch.stack(views)

    def __getitem__(self, key) -> dict:
        index, aug_seed = key if isinstance(key, tuple) else (key, None)
        e, k = (int(x) for x in self.samples[index])
        ep = self.episodes[e]
        n = len(ep["t"])
        steps = np.arange(k, k + self.horizon)
        images = self.views(e, k)
        if self.augment:
            gen = None if aug_seed is None else torch.Generator().manual_seed(int(aug_seed))
            images = augment_views(images, gen)
        return {
            "images": images,
            "state": torch.from_numpy(ep["state"][k].copy()),
            "actions": torch.from_numpy(ep["actions"][chunk_ticks(k, n, self.horizon)]),
            "action_is_pad": torch.from_numpy(steps >= n),
            "subgoal": torch.from_numpy(ep["actions"][ep["subtask_end"][k]]),
            "instruction": ep["instruction"],
            "reasoning": str(ep["reasoning"][k]),
            "episode": e, "frame": k, "t": float(ep["t"][k]),
        }

    def normalization_stats(self, action_mode: str = "min_max", state_mode: str = "min_max",
                            action_frame: str = "absolute", per_step: bool = False) -> dict:
        """{"action": stats, "state": stats} over all sampled ticks, for model.set_normalization.

        ``action_frame="relative"`` takes the action statistics over every chunk step minus the
        state at the chunk's tick (what a relative-frame model predicts, models/divla/configuration.py).
        ``per_step`` gives H x D action statistics, one per chunk step and joint, over the
        samples' whole chunks (``action_norm_per_step``).
        """
        from divla_drake.models.common.normalization import compute_stats

        states = np.concatenate([ep["state"][ep["start"]:] for ep in self.episodes])
        if action_frame not in ("relative", "absolute"):
            raise ValueError(f"unknown action_frame {action_frame!r}; choose absolute or relative")
        if action_frame == "relative" or per_step:
            chunks = []  # (N, H, D): every sample's chunk, relative to its state if asked
            for ep in self.episodes:
                k = np.arange(ep["start"], len(ep["t"]))
                c = ep["actions"][chunk_ticks(k, len(ep["t"]), self.horizon)]
                chunks.append(c - ep["state"][k][:, None] if action_frame == "relative" else c)
            chunks = np.concatenate(chunks)
            actions = chunks.reshape(len(chunks), -1) if per_step else chunks.reshape(-1, chunks.shape[-1])
        else:
            actions = np.concatenate([ep["actions"][ep["start"]:] for ep in self.episodes])
        return {"action": compute_stats(actions, action_mode), "state": compute_stats(states, state_mode)}


class Collate:
    """Stacks samples into the batch of ``DiVLA.compute_loss`` (a class, so workers can pickle it)."""

    def __init__(self, tokenizer, max_text_len: int, embodiment: str = "franka"):
        self.tokenizer, self.max_text_len, self.embodiment = tokenizer, max_text_len, embodiment

    def __call__(self, samples: list[dict]) -> dict:
        from divla_drake.models.common.tokenizer import collate_text

        text = collate_text(self.tokenizer, [s["instruction"] for s in samples],
                            [s["reasoning"] for s in samples], max_len=self.max_text_len, add_eos=True)
        batch = {key: torch.stack([s[key] for s in samples])
                 for key in ("images", "state", "actions", "action_is_pad", "subgoal")}
        return {**batch, **text, "embodiment": self.embodiment}


class StreamSampler(torch.utils.data.Sampler):
    """Endless batches of ``(index, aug_seed)``: epoch e is a seeded permutation of the dataset.

    Sample position p (counted from the start of training) fixes both the index and its
    augmentation seed, so starting at ``start = step * batch_size`` resumes the exact stream.
    """

    def __init__(self, n: int, batch_size: int, *, seed: int = 0, start: int = 0):
        self.n, self.batch_size, self.seed, self.start = int(n), int(batch_size), int(seed), int(start)

    def _perm(self, epoch: int) -> np.ndarray:
        return np.random.default_rng([self.seed, epoch, 11]).permutation(self.n)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        p = self.start
        epoch, perm = p // self.n, self._perm(p // self.n)
        while True:
            batch = []
            for _ in range(self.batch_size):
                if p // self.n != epoch:
                    epoch, perm = p // self.n, self._perm(p // self.n)
                aug = int(np.random.SeedSequence([self.seed, p]).generate_state(1, np.uint64)[0] >> 1)
                batch.append((int(perm[p % self.n]), aug))
                p += 1
            yield batch

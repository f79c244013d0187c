"""Pretraining of the pixel DiVLA's frozen vision encoder, and its token cache (issue #36);
behind `python -m divla_drake.encoder`.

Labels come from recorded episodes (divla_drake/collect.py): per tick, each object's category,
colour, image point and camera-frame yaw in every view (the fixed cameras' poses from the
scenario, the wrist camera's through the arm's forward kinematics). Categories and colours are
read from the episode's metadata (procedural instances are in no library), else from the
library by the body's identity. The net is models/perception/category_encoder.py.

``train``'s ``out`` gets ``encoder.pt`` (weights and config), ``log.csv`` and ``metrics.json``
(held-out episodes: detection recall and precision per category, pixel error, colour accuracy).
``cache_tokens`` then writes the frozen encoder's image tokens of every kept tick of a data
directory to ``<data>/image_tokens/<encoder hash>.npz``, which the DiVLA trainer reads instead
of decoding a frame.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError, check_out_dir  # noqa: E402
from divla_drake.data.index import labelled_ticks  # noqa: E402
from divla_drake.data.poses import read_object_poses  # noqa: E402
from divla_drake.objects import BY_NAME, CATEGORIES  # noqa: E402
from divla_drake.perception.camera import camera_mounts, camera_poses, project  # noqa: E402
from divla_drake.perception.labels import identity  # noqa: E402
from divla_drake.perception.rotation import rotation_features, yaw_features  # noqa: E402

ENCODER_FILE = "encoder.pt"
LOG_FIELDS = ["step", "loss", "focal", "offset", "colour", "rot", "lr", "wall_s"]
SIGMA_CELLS = 1.5  # the heatmap peaks' Gaussian, in grid cells
MATCH_CELLS = 2.0  # a token within this many cells of an object found it
TOKEN_DIR = "image_tokens"


def object_classes(path: Path) -> dict[str, tuple[str, str]]:
    """{body: (category, colour)} of one recorded episode."""
    from divla_drake.systems.mcap_recorder import read_episode

    meta = read_episode(path, images=False)["metadata"].get("episode", {})
    out = {o["body"]: (o["category"], o["color"]) for o in meta.get("objects", [])}
    if not out:  # recorded before the metadata had the objects: library objects only
        t, names, _ = read_object_poses(path)
        for n in names:
            spec = BY_NAME.get(identity(n))
            if spec is None:
                raise UsageError(f"{path}: object {n!r} is in no library and the episode has no object "
                                 f"metadata; re-collect it")
            out[n] = (spec.category, spec.color)
    return out


def episode_labels(path: Path, t_img: np.ndarray, q: np.ndarray, cameras, kin, mounts, colours: list[str]):
    """Per tick of one episode: image points (K, V, N, 2) in [0, 1] (NaN: not in view), yaw
    features (K, V, N, 4), and per body its category and colour index (N,) each."""
    from divla_drake.perception.geometry import quat_to_matrix

    classes = object_classes(path)
    t, names, xyz, quat = read_object_poses(path, rotations=True)
    i = np.clip(np.searchsorted(t, t_img + 1e-6, side="right") - 1, 0, len(t) - 1)
    cat = np.array([CATEGORIES.index(classes[n][0]) for n in names], np.int64)
    col = np.array([colours.index(classes[n][1]) for n in names], np.int64)
    uv = np.full((len(t_img), len(cameras), len(names), 2), np.nan, np.float32)
    rot = np.zeros((len(t_img), len(cameras), len(names), 4), np.float32)
    for k in range(len(t_img)):
        X_WC = camera_poses(cameras, mounts, kin.fk(q[k][:7]))
        uv[k] = project(cameras, X_WC, xyz[i[k]], crop_area=1.0)
        rot[k] = rotation_features("yaw", quat_to_matrix(quat[i[k]]), X_WC)
    return uv, rot, cat, col


def load_labels(data_dir, *, cameras, stride: int, colours: list[str] | None = None, progress: bool = True):
    """The dataset (full-size JPEG views), the colour names, the kept samples (e, k) and per
    sample the labels of :func:`episode_labels` (objects padded to the most in one episode)."""
    from tqdm import tqdm

    from divla_drake.data.dataset import EpisodeDataset
    from divla_drake.kinematics import PandaKinematics

    size = cameras[0].width
    if any((c.width, c.height) != (size, size) for c in cameras):
        raise UsageError(f"the encoder takes square views of one size; the cameras are "
                         f"{[(c.name, c.width, c.height) for c in cameras]}")
    ds = EpisodeDataset(data_dir, image_size=size, camera_names=[c.name for c in cameras], cache="jpeg",
                        progress=progress)
    samples = kept_samples(ds, stride)
    per_ep = {}
    classes = {}
    for e in sorted(set(samples[:, 0].tolist())):
        classes[e] = object_classes(ds.data_dir / ds.episodes[e]["file"])
    if colours is None:
        colours = sorted({c for cl in classes.values() for _, c in cl.values()})
    kin, mounts = PandaKinematics(), camera_mounts(cameras)
    for e in tqdm(sorted(classes), desc="labels", unit="ep", disable=not progress):
        ep, ticks = ds.episodes[e], samples[samples[:, 0] == e, 1]
        per_ep[e] = episode_labels(ds.data_dir / ep["file"], ep["t"][ticks], ep["state"][ticks], cameras, kin,
                                   mounts, colours)
    n_max = max(len(lab[2]) for lab in per_ep.values())
    labels = {"uv": [], "rot": [], "cat": [], "col": [], "name": []}
    # Labels are concatenated per episode in order: the samples must be grouped the same way.
    if np.any(np.diff(samples[:, 0]) < 0):
        raise AssertionError("the dataset's samples are not grouped by episode")
    for e, (uv, rot, cat, col) in per_ep.items():
        pad = n_max - len(cat)
        names = [identity(n) for n in read_object_poses(ds.data_dir / ds.episodes[e]["file"])[1]]
        labels["name"].append(np.repeat(np.array(names + [""] * pad, object)[None], len(uv), 0))
        labels["uv"].append(np.pad(uv, ((0, 0), (0, 0), (0, pad), (0, 0)), constant_values=np.nan))
        labels["rot"].append(np.pad(rot, ((0, 0), (0, 0), (0, pad), (0, 0))))
        labels["cat"].append(np.repeat(np.pad(cat, (0, pad), constant_values=-1)[None], len(uv), 0))
        labels["col"].append(np.repeat(np.pad(col, (0, pad), constant_values=-1)[None], len(uv), 0))
    return ds, colours, samples, {k: np.concatenate(v) for k, v in labels.items()}


def kept_samples(ds, stride: int) -> np.ndarray:
    """(N, 2) (episode, tick) of every ``stride``-th tick from the settle on, in dataset order."""
    starts = np.array([ds.episodes[e]["start"] for e in ds.samples[:, 0]])
    keep = (ds.samples[:, 1] - starts) % stride == 0
    return ds.samples[keep]


def targets(labels: dict, idx: np.ndarray, grid: int, n_cat: int) -> dict:
    """The loss targets (models/perception/category_encoder.py encoder_loss) of samples ``idx``."""
    import torch

    uv, cat = labels["uv"][idx], labels["cat"][idx]  # (B, V, N, 2), (B, N)
    b, v, n, _ = uv.shape
    heat = np.zeros((b * v, n_cat, grid, grid), np.float32)
    ax = np.arange(grid) + 0.5
    rows = []
    for s in range(b):
        for j in range(v):
            for m in range(n):
                if cat[s, m] < 0 or np.isnan(uv[s, j, m, 0]):
                    continue
                x, y = uv[s, j, m] * grid
                g = np.exp(-((ax[None, :] - x) ** 2 + (ax[:, None] - y) ** 2) / (2 * SIGMA_CELLS ** 2))
                cx, cy = min(int(x), grid - 1), min(int(y), grid - 1)
                g[cy, cx] = 1.0  # the peak cell, where the focal loss's positive sits
                h = heat[s * v + j, cat[s, m]]
                np.maximum(h, g, out=h)
                rows.append((s * v + j, cy * grid + cx, x - cx, y - cy, labels["col"][idx[s], m], s, j, m))
    rows = np.array(rows, np.float64).reshape(-1, 8)
    rot = labels["rot"][idx][rows[:, 5].astype(int), rows[:, 6].astype(int), rows[:, 7].astype(int)]
    return {"heat": torch.from_numpy(heat), "view": torch.from_numpy(rows[:, 0].astype(np.int64)),
            "cell": torch.from_numpy(rows[:, 1].astype(np.int64)),
            "offset": torch.from_numpy(rows[:, 2:4].astype(np.float32)),
            "colour": torch.from_numpy(rows[:, 4].astype(np.int64)), "rot": torch.from_numpy(rot)}


@dataclasses.dataclass
class EncoderTrainConfig:
    """Every option of an encoder pretraining run (``python -m divla_drake.encoder train``)."""

    data: str | Path
    steps: int
    out: str | Path
    batch_size: int = 8
    lr: float = 1e-3
    width: int = 24
    feat_dim: int = 16
    tokens_per_view: int = 6
    stride: int = 2
    val_episodes: int = 12
    seed: int = 0
    scenario: str = "sorting"
    threads: int = 1
    log_every: int = 50
    progress: bool = True

    def __post_init__(self):
        for name in ("steps", "batch_size", "width", "feat_dim", "tokens_per_view", "stride", "threads", "log_every"):
            if getattr(self, name) < 1:
                raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.width % 2:
            raise UsageError(f"--width must be even, got {self.width}")
        if not self.lr > 0:
            raise UsageError(f"--lr must be > 0, got {self.lr}")


def scenario_cameras(data_dir, scenario: str):
    """The CameraSpecs of the data's recorded views, in their recorded order."""
    from divla_drake.data.dataset import recorded_cameras
    from divla_drake.scenario import load_scenario

    specs = {c.name: c for c in load_scenario(scenario).cameras}
    recorded = recorded_cameras(data_dir)
    missing = [c for c in recorded if c not in specs]
    if missing:
        raise UsageError(f"cameras {missing} of {data_dir} are not in scenario {scenario!r} "
                         f"({', '.join(specs)}); pass the --scenario the data was collected with")
    return [specs[c] for c in recorded]


def train(c: EncoderTrainConfig) -> dict:
    """Pretrains the encoder on ``c.data`` into ``c.out`` (module docstring); returns the metrics."""
    import torch
    from tqdm import tqdm

    from divla_drake.data.dataset import augment_views
    from divla_drake.models.perception.category_encoder import CategoryEncoder, encoder_loss
    from divla_drake.training.common import lr_factor

    out = Path(c.out)
    check_out_dir(out)
    torch.set_num_threads(c.threads)
    torch.manual_seed(c.seed)
    cameras = scenario_cameras(c.data, c.scenario)
    ds, colours, samples, labels = load_labels(c.data, cameras=cameras, stride=c.stride, progress=c.progress)
    n_ep = len(ds.episodes)
    if c.val_episodes >= n_ep:
        raise UsageError(f"--val-episodes {c.val_episodes} leaves no training episode of the {n_ep}")
    val = samples[:, 0] >= n_ep - c.val_episodes
    train_idx, val_idx = np.flatnonzero(~val), np.flatnonzero(val)
    net = CategoryEncoder(len(CATEGORIES), len(colours), len(cameras), width=c.width, feat_dim=c.feat_dim,
                          tokens_per_view=c.tokens_per_view)
    grid = cameras[0].width // 4
    opt = torch.optim.AdamW(net.parameters(), lr=c.lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, min(200, c.steps // 10 + 1), c.steps))
    rng, gen = np.random.default_rng(c.seed), torch.Generator().manual_seed(c.seed)
    t0 = time.time()
    with open(out / "log.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, LOG_FIELDS)
        writer.writeheader()
        net.train()
        for step in tqdm(range(c.steps), desc="encoder", unit="step", disable=not c.progress):
            idx = rng.choice(train_idx, c.batch_size, replace=False)
            views = torch.stack([augment_views(ds.views(*samples[i]), gen, crop_area=1.0) for i in idx])
            losses = encoder_loss(net, net(views), targets(labels, idx, grid, len(CATEGORIES)))
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            sched.step()
            if step % c.log_every == 0 or step == c.steps - 1:
                writer.writerow({"step": step, **{k: f"{v.item():.5f}" for k, v in losses.items()},
                                 "lr": f"{sched.get_last_lr()[0]:.2e}", "wall_s": f"{time.time() - t0:.1f}"})
                f.flush()
    meta = {**{k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(c).items()},
            "train_samples": int(len(train_idx)), "wall_s": round(time.time() - t0, 1)}
    save_encoder(net, out, colours=colours, cameras=cameras, meta=meta)
    net.eval()
    metrics = {"val": evaluate(net, ds, samples[val_idx], {k: v[val_idx] for k, v in labels.items()}, colours)
               if len(val_idx) else None, **meta}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    return metrics


def save_encoder(net, out: str | Path, *, colours, cameras, meta: dict | None = None) -> Path:
    """Writes ``encoder.pt`` (weights, categories, colours, cameras, sizes) into ``out``."""
    import torch

    config = {"categories": list(CATEGORIES)[:net.num_categories], "colours": list(colours),
              "cameras": [dataclasses.asdict(cam) for cam in cameras], "width": net.width,
              "feat_dim": net.feat_dim, "tokens_per_view": net.tokens_per_view}
    Path(out).mkdir(parents=True, exist_ok=True)
    torch.save({"state_dict": net.state_dict(), "config": config, "meta": meta or {}}, Path(out) / ENCODER_FILE)
    return Path(out) / ENCODER_FILE


def evaluate(net, ds, samples, labels, colours, *, batch: int = 8, min_score: float = 0.3) -> dict:
    """Held-out detection by the tokens: per category, the share of in-view objects that a token
    of score >= ``min_score`` and that category finds within MATCH_CELLS (recall), the share of
    such tokens that find one (precision); their pixel error and colour accuracy."""
    import torch

    hit, n_obj, true_tok, n_tok = ({c: 0 for c in CATEGORIES} for _ in range(4))
    per_name: dict[str, list[int]] = {}  # identity: [found, in view]
    err, colour_ok = [], []
    n_cat = len(CATEGORIES)
    for s in range(0, len(samples), batch):
        idx = np.arange(s, min(s + batch, len(samples)))
        views = torch.stack([ds.views(*samples[i]) for i in idx])
        with torch.no_grad():
            out = net(views)
            tok = net.tokens(views).numpy()  # (B, V, K, D)
            feat = torch.from_numpy(tok[..., 3 + n_cat:]).float()
        size = views.shape[-1]
        for b, i in enumerate(idx):
            for v in range(tok.shape[1]):
                t = tok[b, v]
                keep = t[:, 2] >= min_score
                t_cat = t[:, 3:3 + n_cat].argmax(1)
                used = np.zeros(len(t), bool)
                for m in range(labels["cat"].shape[1]):
                    c = labels["cat"][i, m]
                    if c < 0 or np.isnan(labels["uv"][i, v, m, 0]):
                        continue
                    name = CATEGORIES[c]
                    n_obj[name] += 1
                    found = per_name.setdefault(str(labels["name"][i, m]), [0, 0])
                    found[1] += 1
                    d = np.linalg.norm((t[:, :2] - labels["uv"][i, v, m]) * size / 4, axis=1)
                    ok = keep & (t_cat == c) & (d <= MATCH_CELLS)
                    if ok.any():
                        j = int(np.flatnonzero(ok)[np.argmin(d[ok])])
                        hit[name] += 1
                        found[0] += 1
                        used[j] = True
                        err.append(float(d[j] * 4))
                        colour_ok.append(int(net.colour(feat[b, v, j]).argmax()) == labels["col"][i, m])
                for j in np.flatnonzero(keep):
                    n_tok[CATEGORIES[t_cat[j]]] += 1
                    true_tok[CATEGORIES[t_cat[j]]] += bool(used[j])
        del out
    ratio = lambda a, b: round(a / b, 4) if b else None  # noqa: E731
    return {"samples": int(len(samples)), "min_score": min_score,
            "recall": {c: ratio(hit[c], n_obj[c]) for c in CATEGORIES},
            "precision": {c: ratio(true_tok[c], n_tok[c]) for c in CATEGORIES},
            "recall_all": ratio(sum(hit.values()), sum(n_obj.values())),
            "precision_all": ratio(sum(true_tok.values()), sum(n_tok.values())),
            "pixel_error_median": float(np.median(err)) if err else None,
            "colour_accuracy": ratio(sum(colour_ok), len(colour_ok)), "objects_in_view": sum(n_obj.values()),
            "recall_by_identity": {k: ratio(*v) for k, v in sorted(per_name.items())}}


def encoder_hash(encoder_dir: str | Path) -> str:
    """The first 12 hex digits of the sha256 of the encoder's weights file."""
    return hashlib.sha256((Path(encoder_dir) / ENCODER_FILE).read_bytes()).hexdigest()[:12]


def token_cache_path(data_dir: str | Path, encoder_dir: str | Path) -> Path:
    return Path(data_dir) / TOKEN_DIR / f"{encoder_hash(encoder_dir)}.npz"


def load_token_cache(data: str | Path, encoder: str | Path) -> dict:
    """The encoder's cached image tokens of ``data`` (python -m divla_drake.encoder cache):
    ``tokens`` (N, V, K, D), ``files`` and ``ticks`` (N,), the encoder's ``categories`` and ``cameras``."""
    from divla_drake.perception.category_encoder import EncoderLoadError, FrozenEncoder

    try:
        enc = FrozenEncoder.load(encoder)
    except EncoderLoadError as e:
        raise UsageError(f"--tokens: {e}") from None
    path = token_cache_path(data, encoder)
    if not path.is_file():
        raise UsageError(f"--tokens {encoder}: {data} has no cache of its tokens ({path}); run python -m "
                         f"divla_drake.encoder cache --encoder {encoder} --data {data}")
    with np.load(path) as z:
        return {"tokens": z["tokens"].astype(np.float32), "files": z["files"], "ticks": z["ticks"],
                "fingerprint": str(z["fingerprint"]), "categories": list(enc.categories), "cameras": enc.cameras}


def token_rows(tokens: dict, ep: dict, data) -> tuple[np.ndarray, np.ndarray]:
    """The ticks of episode ``ep`` that the cache holds (from its settle on) and their tokens."""
    rows = np.flatnonzero(tokens["files"] == ep["file"])
    if not len(rows) and ep["start"] >= len(ep["t"]):
        # A recovery episode the learner finished before its handover has no expert tick to cache.
        return np.zeros(0, np.int64), tokens["tokens"][:0]
    if not len(rows):
        raise UsageError(f"the token cache of {data} lacks {ep['file']}: re-run python -m divla_drake.encoder "
                         f"cache after collecting into it")
    ks = tokens["ticks"][rows]
    keep = np.isin(ks, labelled_ticks(ep))
    return ks[keep], tokens["tokens"][rows[keep]]


def held_objects(xyz_end: np.ndarray, tool_end: np.ndarray, reach: float = 0.04) -> np.ndarray:
    """Per sample the object its phrase is about, -1 where none: the object nearest the tool at the
    phrase's end (``xyz_end`` (N, M, 3) objects and ``tool_end`` (N, 3) there; a grasp's phrase
    ends with the object lifted in the hand), within ``reach``."""
    d = np.linalg.norm(xyz_end - tool_end[:, None], axis=2)
    j = np.argmin(d, axis=1)
    return np.where(d[np.arange(len(j)), j] <= reach, j, -1)


def pointer_targets(tokens: np.ndarray, X_tool: list, xyz: np.ndarray, xyz_end: np.ndarray, tool_end: np.ndarray,
                    cameras, mounts, *, reach: float = 0.04, min_score: float = 0.3) -> np.ndarray:
    """Per sample (N, V) the index of the image token (``tokens`` (N, V, K, D)) that detects the
    object the sample's phrase is about (:func:`held_objects`), -1 where none: in each view the
    detection (score >= ``min_score``) nearest the object's projection (``xyz`` (N, M, 3) at the
    sample's tick, the views at its tool pose ``X_tool`` (N of 4x4)), within MATCH_CELLS of the
    encoder's grid."""
    n, v, k = tokens.shape[:3]
    out = np.full((n, v), -1, np.int64)
    radius = np.array([MATCH_CELLS * 4 / c.width for c in cameras])  # the grid is a quarter of the view
    for i, j in enumerate(held_objects(xyz_end, tool_end, reach)):
        if j < 0:
            continue
        uv = project(cameras, camera_poses(cameras, mounts, X_tool[i]), xyz[i, j:j + 1], crop_area=1.0)[:, 0]
        for view in range(v):
            if np.isnan(uv[view]).any():
                continue
            d = np.linalg.norm(tokens[i, view, :, :2] - uv[view], axis=1)
            d[tokens[i, view, :, 2] < min_score] = np.inf
            best = int(np.argmin(d))
            if d[best] <= radius[view]:
                out[i, view] = best
    return out


def pointer_yaws(target: np.ndarray, X_tool: list, R: np.ndarray, xyz_end: np.ndarray, tool_end: np.ndarray,
                 cameras, mounts, *, reach: float = 0.04) -> np.ndarray:
    """Per sample (N, V, 2) the double-angle yaw (cos 2d, sin 2d) of the object its phrase is about
    (:func:`held_objects`; ``R`` (N, M, 3, 3) the objects' rotations at the sample's tick) relative
    to each view's heading at the tool pose ``X_tool``, where ``target`` (:func:`pointer_targets`)
    labels a token; 0 elsewhere (the loss keeps only labelled views). A parallel grasp is the same
    both ways, so only the double angle is learnable."""
    out = np.zeros(target.shape + (2,), np.float32)
    for i, j in enumerate(held_objects(xyz_end, tool_end, reach)):
        if j >= 0 and (target[i] >= 0).any():
            yf = yaw_features(R[i, j][None], camera_poses(cameras, mounts, X_tool[i]))[:, 0]  # (V, 4)
            out[i] = np.where((target[i] >= 0)[:, None], yf[:, 2:], 0.0)
    return out


def cache_tokens(encoder_dir, data_dir, *, stride: int = 2, threads: int = 1, batch: int = 16,
                 progress: bool = True) -> Path:
    """Writes the frozen encoder's tokens of every ``stride``-th tick of ``data_dir`` (module
    docstring); returns the file. An existing cache of the same encoder and data is kept; of a
    directory that has grown since, its ticks are reused and only the new ones computed."""
    import torch
    from tqdm import tqdm

    from divla_drake.data.dataset import EpisodeDataset
    from divla_drake.perception.category_encoder import FrozenEncoder

    torch.set_num_threads(threads)
    enc = FrozenEncoder.load(encoder_dir)
    path = token_cache_path(data_dir, encoder_dir)
    ds = EpisodeDataset(data_dir, image_size=enc.cameras[0].width, camera_names=[c.name for c in enc.cameras],
                        cache="jpeg", progress=progress)
    fingerprint = json.dumps(ds.fingerprint(), sort_keys=True)
    samples = kept_samples(ds, stride)
    files = np.array([ds.episodes[e]["file"] for e in samples[:, 0]])
    tokens = np.zeros((len(samples), len(enc.cameras), enc.net.tokens_per_view, enc.net.token_dim), np.float16)
    todo = np.ones(len(samples), bool)
    if path.is_file():
        with np.load(path) as old:
            if str(old["fingerprint"]) == fingerprint and int(old["stride"]) == stride:
                return path
            # Episodes added to the directory (collect resumes into it): the ticks the old cache
            # holds are kept (the same encoder, by the file's name), only the new ones computed.
            have = {(f, int(k)): i for i, (f, k) in enumerate(zip(old["files"].tolist(), old["ticks"].tolist()))}
            hit = [(j, have[(f, int(k))]) for j, (f, k) in enumerate(zip(files.tolist(), samples[:, 1].tolist()))
                   if (f, int(k)) in have]
            if hit:
                j, i = map(np.array, zip(*hit))
                tokens[j] = old["tokens"][i]
                todo[j] = False
    pending = np.flatnonzero(todo)
    for s in tqdm(range(0, len(pending), batch), desc="tokens", unit="batch", disable=not progress):
        idx = pending[s:s + batch]
        views = torch.stack([ds.views(*samples[i]) for i in idx])
        tokens[idx] = enc.net.tokens(views).numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".part.npz")
    np.savez(tmp, tokens=tokens, files=files, ticks=samples[:, 1], stride=stride, fingerprint=fingerprint)
    tmp.replace(path)
    return path


def evaluate_dir(encoder_dir, data_dir, *, stride: int = 4, scenario: str = "sorting") -> dict:
    """:func:`evaluate` of a saved encoder on every episode of ``data_dir`` (e.g. held-out seeds)."""
    from divla_drake.perception.category_encoder import FrozenEncoder

    enc = FrozenEncoder.load(encoder_dir)
    cameras = scenario_cameras(data_dir, scenario)
    if [c.name for c in cameras] != enc.camera_names:
        raise UsageError(f"{data_dir} has views {[c.name for c in cameras]}; the encoder reads {enc.camera_names}")
    ds, colours, samples, labels = load_labels(data_dir, cameras=cameras, stride=stride, colours=None)
    unknown = sorted(set(colours) - set(enc.colours))
    # Colours the encoder never saw (an unseen instance's) count as wrong, not as an error.
    mapping = np.array([enc.colours.index(c) if c in enc.colours else -2 for c in colours] + [-1])
    labels["col"] = mapping[labels["col"]]
    return {**evaluate(enc.net, ds, samples, labels, enc.colours), "colours_unknown_to_encoder": unknown}

"""Vision pretraining on the simulator's ground truth, the trainer behind `python -m divla_drake.pretrain_vision`.

The paper's DiVLA keeps a pretrained vision encoder frozen; nothing pretrained can be loaded here
(offline), and the built-in encoder trained from scratch through the diffusion loss did not learn
where the objects are (README, "Trained policies"). This trains the config's vision encoder (the
ViT, resampler and view embeddings that DiVLA uses) on recorded episodes, from the views alone
(centre-cropped as at inference, colour-jittered; no joint state), with two heads:

* per object identity of the data, from the output tokens: whether it is in the workspace, and
  where: world x, y, z, and x, y, z in the gripper's (TCP) frame, which a grasp needs;
* per ViT patch of every view: which identity's centre projects into it (camera poses from the
  scenario, the wrist camera's through the arm's forward kinematics) and where in the patch.
  A query has to learn where to look before it gets a useful gradient; a patch does not.

The object poses come from the episodes' MCAP files (the recorder's ``/objects/poses``), so any
`collect` directory works.

    python -m divla_drake.pretrain_vision --data data/sorting --config tiny --steps 3000 --out ckpt/vision
    python -m divla_drake.train --data data/sorting --vision-init ckpt/vision --freeze-vision ...

``out`` gets ``vision.pt`` (the encoder's weights, its config name and the identities), a CSV
log and ``metrics.json`` with the held-out episodes' localization error.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError, check_out_dir  # noqa: E402
from divla_drake.data.poses import read_object_poses  # noqa: E402

# The workspace positions are normalized over (outside it an object counts as absent) and the
# scale of positions in the TCP frame, shared with the privileged policy.
from divla_drake.models.baselines.slots import REL_SCALE, WORKSPACE_HI, WORKSPACE_LO  # noqa: E402
from divla_drake.perception.camera import camera_mounts, camera_poses, project  # noqa: E402
from divla_drake.perception.labels import identity  # noqa: E402

VISION_FILE = "vision.pt"
LOG_FIELDS = ["step", "loss", "presence", "position", "patch_ce", "patch_offset", "lr", "wall_s"]


def object_labels(dataset, identities: list[str] | None = None, cameras=None):
    """Per sample of ``dataset``: identities [M], presence (N, M) bool, normalized positions
    (N, M, 6): world xyz over the workspace in [-1, 1], then xyz in the TCP frame / REL_SCALE;
    and with ``cameras`` (CameraSpecs in the dataset's view order) each object's image point
    (N, V, M, 2) in [0, 1] after the centre crop (``project``), NaN where it is not seen.

    ``identities`` (default: every identity in the data, sorted) fixes the M query slots.
    """
    from divla_drake.kinematics import PandaKinematics
    from divla_drake.models.divla.configuration import TRAIN_CROP_AREA

    kin = PandaKinematics()  # the arm's base is the world origin in every station
    per_episode = []
    for ep in dataset.episodes:
        t, names, xyz = read_object_poses(dataset.data_dir / ep["file"])
        # Poses are written in the cameras' publish event: take the one at each image time.
        i = np.clip(np.searchsorted(t, ep["t"] + 1e-6, side="right") - 1, 0, len(t) - 1)
        per_episode.append(([identity(n) for n in names], xyz[i]))
    if identities is None:
        identities = sorted({n for names, _ in per_episode for n in names})
    slot = {n: j for j, n in enumerate(identities)}
    present = [np.zeros((len(ep["t"]), len(identities)), bool) for ep in dataset.episodes]
    pos = [np.zeros((len(ep["t"]), len(identities), 6), np.float32) for ep in dataset.episodes]
    n_views = len(cameras) if cameras is not None else 0
    mounts = camera_mounts(cameras) if cameras is not None else None  # fixed: once, not per tick
    uv = [np.full((len(ep["t"]), n_views, len(identities), 2), np.nan, np.float32)
          for ep in dataset.episodes]
    for e, (names, xyz) in enumerate(per_episode):
        X = np.stack([kin.fk(q[:7]) for q in dataset.episodes[e]["state"]])  # (K, 4, 4) world TCP
        for k, n in enumerate(names):
            if n not in slot:
                continue  # an identity the encoder was not pretrained on (eval data only)
            p = xyz[:, k]
            inside = np.all((p >= WORKSPACE_LO) & (p <= WORKSPACE_HI), axis=1)
            present[e][:, slot[n]] = inside
            pos[e][:, slot[n], :3] = 2 * (p - WORKSPACE_LO) / (WORKSPACE_HI - WORKSPACE_LO) - 1
            rel = np.einsum("kji,kj->ki", X[:, :3, :3], p - X[:, :3, 3])  # R^T (p - p_tcp)
            pos[e][:, slot[n], 3:] = np.clip(rel / REL_SCALE, -2, 2)
        if cameras is not None:
            cols = [slot[n] for n in names if n in slot]
            pts = xyz[:, [k for k, n in enumerate(names) if n in slot]]
            for k in range(len(X)):
                uv[e][k][:, cols] = project(cameras, camera_poses(cameras, mounts, X[k]), pts[k],
                                            crop_area=TRAIN_CROP_AREA)
            uv[e][~present[e][:, None, :].repeat(n_views, 1)] = np.nan
    e_idx, k_idx = dataset.samples[:, 0], dataset.samples[:, 1]
    out = (identities, np.stack([present[e][k] for e, k in zip(e_idx, k_idx)]),
           np.stack([pos[e][k] for e, k in zip(e_idx, k_idx)]))
    return out + (np.stack([uv[e][k] for e, k in zip(e_idx, k_idx)]),) if cameras is not None else out


def dense_targets(uv: np.ndarray, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """Per view and patch of a (grid x grid) map: the identity whose image point falls in it
    (M = none) and that point's offset in the patch, in [0, 1]^2.

    Args:
        uv: (B, V, M, 2) image points in [0, 1], NaN where not seen.

    Returns:
        classes (B, V, grid * grid) int64, offsets (B, V, grid * grid, 2) float32.
    """
    b, v, m, _ = uv.shape
    classes = np.full((b, v, grid * grid), m, np.int64)
    offsets = np.zeros((b, v, grid * grid, 2), np.float32)
    bi, vi, mi = np.nonzero(~np.isnan(uv[..., 0]))
    cell_xy = np.minimum((uv[bi, vi, mi] * grid).astype(int), grid - 1)
    cell = cell_xy[:, 1] * grid + cell_xy[:, 0]
    classes[bi, vi, cell] = mi  # two objects in one patch: the later identity wins (rare)
    offsets[bi, vi, cell] = uv[bi, vi, mi] * grid - cell_xy
    return classes, offsets


def to_metres(xyz_norm):
    """Normalized world positions (last axis 3, or the first 3 of 6) back to metres."""
    return (xyz_norm[..., :3] + 1) / 2 * (WORKSPACE_HI - WORKSPACE_LO) + WORKSPACE_LO


def vision_encoder(model):
    """The VisionEncoder of a DiVLA model (built-in backbone) or of the DP baseline."""
    backbone = getattr(model, "backbone", None)
    enc = getattr(backbone, "vision", None) if backbone is not None else None
    enc = enc if enc is not None else getattr(model, "vision", None)
    from divla_drake.models.divla.vision import VisionEncoder

    if not isinstance(enc, VisionEncoder):
        raise UsageError(f"config {model.config.name!r} has no built-in vision encoder to pretrain "
                         "(Qwen2-VL brings its own); use a builtin config such as tiny")
    return enc


def load_vision(model, path: str | Path, *, freeze: bool) -> dict:
    """Loads a pretrained encoder (``--out`` of this module) into ``model``; returns its record."""
    import torch

    f = Path(path)
    f = f / VISION_FILE if f.is_dir() else f
    if not f.is_file():
        raise UsageError(f"--vision-init: {f} does not exist; run `python -m divla_drake.pretrain_vision "
                         f"--out {Path(path)}` first")
    try:
        saved = torch.load(f, weights_only=False)
        if not isinstance(saved, dict) or "vision" not in saved:
            raise ValueError("no 'vision' weights in it")
    except Exception as e:  # noqa: BLE001 - truncated, not a torch file, or not ours
        raise UsageError(f"--vision-init: {f} is not a readable pretrained encoder ({type(e).__name__}: "
                         f"{e}); run `python -m divla_drake.pretrain_vision` again") from None
    enc = vision_encoder(model)
    weights = saved["vision"]
    # The ViT and the view embeddings carry what pretraining learned; the token path after the ViT
    # (resampler or patch projection) is loaded only where the two configs share it, so a ViT
    # pretrained under tiny can start tiny-pt, whose fresh patch projection then trains.
    tokens, other = ("resampler", "patch_proj") if enc.resampler is not None else ("patch_proj", "resampler")
    try:  # shape mismatches raise even when not strict
        result = enc.load_state_dict({k: w for k, w in weights.items()
                                      if not k.startswith(other + ".")}, strict=False)
        fresh = sorted({k.split(".")[0] for k in result.missing_keys})
        if result.unexpected_keys or fresh not in ([], [tokens]):
            raise RuntimeError(f"missing keys {result.missing_keys[:3]}, unexpected keys "
                               f"{result.unexpected_keys[:3]}")
    except RuntimeError as e:
        first = str(e).splitlines()[0]
        raise UsageError(f"--vision-init: {f} was pretrained for config {saved.get('config_name')!r}, "
                         f"whose encoder does not fit this model's ({first}); pretrain with the same "
                         f"--config") from None
    if freeze:  # a freshly built token path must train
        enc.requires_grad_(False)
        for name in fresh:
            getattr(enc, name).requires_grad_(True)
    return {"path": str(f.resolve()), "config_name": saved.get("config_name"),
            "metrics": saved.get("metrics", {}), "frozen": freeze, "fresh": fresh}


def _evaluate(enc, head, dataset, present, pos, rows, batch_size: int, patch_head, uv, grid,
              camera_names) -> dict:
    """Held-out localization of present objects (cm): world xyz median / p90 and xy, TCP-frame
    median (objects within 30 cm of the TCP: the approach), and presence accuracy."""
    import torch

    errs, errs_xy, errs_rel, correct, total = [], [], [], 0, 0
    hits, seen = np.zeros(len(camera_names)), np.zeros(len(camera_names))
    enc.eval()
    head.eval()
    with torch.no_grad():
        for i in range(0, len(rows), batch_size):
            idx = rows[i:i + batch_size]
            images = torch.stack([dataset[int(j)]["images"] for j in idx])
            tokens, patches = enc(_centre(images), return_patches=True)
            logits, xyz = head(tokens)
            cell_logits, _ = patch_head(patches[:, :, :grid * grid])
            classes, _ = dense_targets(uv[idx], grid)
            best = cell_logits.argmax(2).numpy()  # (B, V, M + 1): each identity's likeliest patch
            for bi, vi, mi in zip(*np.nonzero(~np.isnan(uv[idx][..., 0]))):
                seen[vi] += 1
                hits[vi] += classes[bi, vi, best[bi, vi, mi]] == mi
            p = torch.from_numpy(present[idx])
            correct += int(((logits > 0) == p).sum())
            total += p.numel()
            d = (to_metres(xyz.numpy()) - to_metres(pos[idx])) * 100
            errs.append(np.linalg.norm(d, axis=-1)[present[idx]])
            errs_xy.append(np.linalg.norm(d[..., :2], axis=-1)[present[idx]])
            near = present[idx] & (np.linalg.norm(pos[idx][..., 3:], axis=-1) < 1.0)
            d_rel = (xyz.numpy()[..., 3:] - pos[idx][..., 3:]) * REL_SCALE * 100
            errs_rel.append(np.linalg.norm(d_rel, axis=-1)[near])
    enc.train()
    head.train()
    e, exy, erel = np.concatenate(errs), np.concatenate(errs_xy), np.concatenate(errs_rel)
    return {"median_cm": float(np.median(e)), "p90_cm": float(np.percentile(e, 90)),
            "median_xy_cm": float(np.median(exy)), "within_2cm_xy": float(np.mean(exy < 2.0)),
            "tcp_frame_median_cm": float(np.median(erel)) if erel.size else None,
            "n_near_tcp": int(erel.size),
            "patch_hit": {c: float(h / max(1, n)) for c, h, n in zip(camera_names, hits, seen)},
            "presence_acc": correct / max(1, total), "n_objects": int(e.size)}


def _centre(images):
    # Inference's view of a frame (centre crop of training's crop area), for held-out scoring.
    from divla_drake.models.divla.configuration import TRAIN_CROP_AREA
    from divla_drake.models.divla.vision import center_crop_views

    return center_crop_views(images, TRAIN_CROP_AREA)


def run(data: str | Path, *, config: str = "tiny", steps: int, out: str | Path,
        batch_size: int = 32, lr: float = 5e-4, warmup_steps: int = 200, seed: int = 0,
        val_episodes: int = 4, cache: str = "jpeg", threads: int = 1, log_every: int = 50,
        scenario: str = "sorting", progress: bool = True) -> dict:
    """Pretrains the encoder of ``config`` on ``data`` and writes ``out`` (module docstring)."""
    if steps <= 0 or batch_size <= 0 or threads <= 0 or log_every <= 0:
        raise UsageError(f"--steps, --batch-size, --threads and --log-every must be >= 1 "
                         f"(got {steps=}, {batch_size=}, {threads=}, {log_every=})")
    if not lr > 0:
        raise UsageError(f"--lr must be > 0, got {lr}")
    import torch

    from divla_drake.training.divla_config import resolve_config

    cfg = resolve_config(config)
    out = Path(out)
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    dataset, cameras = load_data(data, cfg, out, val_episodes=val_episodes, cache=cache,
                                 scenario=scenario, progress=progress)
    n_ep = len(dataset.episodes)
    identities, present, pos, uv = object_labels(dataset, cameras=cameras)
    grid = cfg.backbone.internal_image_size // cfg.backbone.vit_patch_size
    is_val = dataset.samples[:, 0] >= n_ep - val_episodes
    train_rows, val_rows = np.flatnonzero(~is_val), np.flatnonzero(is_val)[::5]
    enc, head, patch_head = build_nets(cfg, identities, n_pos=pos.shape[-1])
    rng = np.random.default_rng(seed)
    step, wall = train_loop(enc, head, patch_head, dataset, (present, pos, uv), train_rows, rng,
                            grid=grid, steps=steps, batch_size=batch_size, lr=lr,
                            warmup_steps=warmup_steps, seed=seed, log_path=out / "pretrain_log.csv",
                            log_every=log_every, desc=f"pretrain vision {cfg.name}", progress=progress)
    metrics = {"step": step, "wall_s": round(wall, 1), "s_per_step": round(wall / max(1, step), 3),
               "n_train_samples": int(train_rows.size), "identities": identities}
    if val_rows.size:
        metrics["heldout"] = _evaluate(enc, head, dataset, present, pos, val_rows, batch_size,
                                       patch_head, uv, grid, cfg.camera_names)
        metrics["heldout"]["episodes"] = [ep["file"] for ep in dataset.episodes[n_ep - val_episodes:]]
    metrics["train"] = _evaluate(enc, head, dataset, present, pos,
                                 rng.choice(train_rows, size=min(400, train_rows.size), replace=False),
                                 batch_size, patch_head, uv, grid, cfg.camera_names)
    save(out, cfg.name, enc, head, patch_head, identities, metrics)
    return metrics


def load_data(data: str | Path, cfg, out: Path, *, val_episodes: int, cache: str, scenario: str,
              progress: bool):
    """The recorded episodes of ``data`` at ``cfg``'s views, and the scenario's CameraSpecs in the
    config's view order; checks ``val_episodes`` against them and ``out``."""
    from divla_drake.data.dataset import DatasetError, EpisodeDataset
    from divla_drake.scenario import load_scenario

    try:
        dataset = EpisodeDataset(data, image_size=cfg.image_size, camera_names=cfg.camera_names,
                                 horizon=cfg.decoder.horizon, augment=False, cache=cache,
                                 progress=progress)
    except DatasetError as e:
        raise UsageError(f"--data: {e}") from None
    n_ep = len(dataset.episodes)
    if not 0 <= val_episodes < n_ep:
        raise UsageError(f"--val-episodes must be in [0, {n_ep - 1}] for {n_ep} episodes, got {val_episodes}")
    check_out_dir(out)
    specs = {c.name: c for c in load_scenario(scenario).cameras}
    missing = [c for c in cfg.camera_names if c not in specs]
    if missing:
        raise UsageError(f"cameras {missing} of config {cfg.name!r} are not in scenario {scenario!r} "
                         f"({', '.join(specs)}); pass the --scenario the data was collected with")
    return dataset, [specs[c] for c in cfg.camera_names]


def build_nets(cfg, identities: list[str], *, n_pos: int):
    """The encoder of a fresh ``cfg`` model, and the object-query and patch heads on top of it."""
    from divla_drake.models.divla.modeling import build_model
    from divla_drake.models.divla.object_head import ObjectQueryHead, PatchHead

    model = build_model(cfg, vocab_texts=["pretraining"])
    enc = vision_encoder(model).train()
    width = enc.view_embed.shape[-1]
    head = ObjectQueryHead(len(identities), width, n_pos=n_pos).train()
    patch_head = PatchHead(len(identities), cfg.backbone.vit_width).train()
    return enc, head, patch_head


def train_loop(enc, head, patch_head, dataset, labels, train_rows, rng, *, grid: int, steps: int,
               batch_size: int, lr: float, warmup_steps: int, seed: int, log_path: Path,
               log_every: int, desc: str, progress: bool) -> tuple[int, float]:
    """Trains the encoder and both heads for ``steps`` on ``labels`` (present, pos, uv of
    :func:`object_labels`), logging to ``log_path``; returns the steps and their wall time."""
    import torch
    from tqdm import tqdm

    from divla_drake.data.dataset import augment_views
    from divla_drake.models.divla.object_head import object_loss, patch_loss
    from divla_drake.training.common import lr_factor

    present, pos, uv = labels
    params = list(enc.parameters()) + list(head.parameters()) + list(patch_head.parameters())
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4, betas=(0.9, 0.999))
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, warmup_steps, steps))
    window, wall, step = [], 0.0, 0
    with log_path.open("w", newline="") as f:
        csv.DictWriter(f, LOG_FIELDS).writeheader()
    bar = tqdm(total=steps, desc=desc, unit="step", disable=not progress, file=sys.stderr)
    while step < steps:
        t0 = time.perf_counter()
        idx = rng.choice(train_rows, size=batch_size, replace=False)
        # Inference's centre crop, then colour jitter: the dense targets stay where they project.
        # Each sample's jitter is seeded by (seed, step, slot): a rerun is the same run.
        images = torch.stack([
            augment_views(dataset[int(j)]["images"],
                          torch.Generator().manual_seed(seed * 1_000_003 + step * batch_size + s),
                          crop_area=1.0) for s, j in enumerate(idx)])
        tokens, patches = enc(_centre(images), return_patches=True)
        logits, xyz = head(tokens)
        losses = object_loss(logits, xyz, torch.from_numpy(present[idx]), torch.from_numpy(pos[idx]))
        classes, offsets = dense_targets(uv[idx], grid)
        cell_logits, cell_offsets = patch_head(patches[:, :, :grid * grid])
        dense = patch_loss(cell_logits, cell_offsets, torch.from_numpy(classes), torch.from_numpy(offsets))
        losses = {**losses, **dense, "loss": losses["loss"] + dense["loss"]}
        optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        scheduler.step()
        step += 1
        wall += time.perf_counter() - t0
        window.append([losses[k].item() for k in ("loss", "presence", "position", "patch_ce",
                                                  "patch_offset")])
        if step % log_every == 0 or step == steps:
            mean = np.mean(window, axis=0)
            window = []
            with log_path.open("a", newline="") as f:
                csv.DictWriter(f, LOG_FIELDS).writerow(
                    {"step": step, "loss": f"{mean[0]:.5f}", "presence": f"{mean[1]:.5f}",
                     "position": f"{mean[2]:.5f}", "patch_ce": f"{mean[3]:.5f}",
                     "patch_offset": f"{mean[4]:.5f}", "lr": f"{scheduler.get_last_lr()[0]:.3e}",
                     "wall_s": f"{wall:.1f}"})
            bar.set_postfix(loss=f"{mean[0]:.4f}", pos=f"{mean[2]:.4f}", patch=f"{mean[3]:.4f}")
        bar.update(1)
    bar.close()
    return step, wall


def save(out: Path, config_name: str, enc, head, patch_head, identities: list[str], metrics: dict) -> None:
    """Writes ``vision.pt`` (through a temporary file, so a crash leaves no half file) and
    ``metrics.json`` to ``out``."""
    import torch

    tmp = out / f"{VISION_FILE}.tmp"
    torch.save({"config_name": config_name, "vision": enc.state_dict(), "head": head.state_dict(),
                "patch_head": patch_head.state_dict(),
                "identities": identities, "metrics": metrics,
                "workspace": [WORKSPACE_LO.tolist(), WORKSPACE_HI.tolist()]}, tmp)
    tmp.replace(out / VISION_FILE)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))

"""The trainer of the two-stage camera baseline's localizer, behind `python -m divla_drake.localizer`.

Labels come from recorded episodes (divla_drake/collect.py): per tick, each object identity's image
point and camera-frame rotation in every view (the fixed cameras' poses from the scenario, the
wrist camera's through the arm's forward kinematics), and its world pose. The net
(models/perception/localizer.py) is trained on the views; :func:`evaluate` scores a :class:`Localizer` in the
world, after triangulation.

``run``'s ``out`` gets ``localizer.pt`` (weights, identities, cameras, resting heights), a CSV log
and ``metrics.json``: the held-out episodes' errors in the world, after triangulation.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError, check_out_dir  # noqa: E402
from divla_drake.data.poses import read_object_poses  # noqa: E402
from divla_drake.models.baselines.slots import WORKSPACE_HI, WORKSPACE_LO  # noqa: E402
from divla_drake.perception.camera import camera_mounts, camera_poses, project  # noqa: E402
from divla_drake.perception.labels import identity  # noqa: E402
from divla_drake.perception.localizer import LOCALIZER_FILE, Localizer  # noqa: E402
from divla_drake.perception.rotation import ROTATIONS, rotation_features  # noqa: E402

LOG_FIELDS = ["step", "loss", "ce", "point", "rotation", "lr", "wall_s"]


def episode_labels(path: Path, t_img: np.ndarray, q: np.ndarray, cameras, identities, kin, mounts,
                   rotation: str = "yaw"):
    """Per tick of one episode: image points (K, V, M, 2) in [0, 1] of the full view (NaN: not in
    view, or outside the workspace), camera-frame rotation features (K, V, M, F) (``rotation``:
    :data:`ROTATIONS`), world positions (K, M, 3) and rotations (K, M, 3, 3) (NaN rows: absent)."""
    from divla_drake.perception.geometry import quat_to_matrix

    t, names, xyz, quat = read_object_poses(path, rotations=True)
    i = np.clip(np.searchsorted(t, t_img + 1e-6, side="right") - 1, 0, len(t) - 1)  # as object_labels
    slot = {n: j for j, n in enumerate(identities)}
    k_n, v_n, m_n = len(t_img), len(cameras), len(identities)
    uv = np.full((k_n, v_n, m_n, 2), np.nan, np.float32)
    rot = np.zeros((k_n, v_n, m_n, ROTATIONS[rotation]), np.float32)
    p_W = np.full((k_n, m_n, 3), np.nan)
    R_W = np.full((k_n, m_n, 3, 3), np.nan)
    cols = [(c, slot[identity(n)]) for c, n in enumerate(names) if identity(n) in slot]
    if not cols:
        return uv, rot, p_W, R_W
    src, dst = (list(x) for x in zip(*cols))
    for k in range(k_n):
        p = xyz[i[k]][src]
        R = quat_to_matrix(quat[i[k]][src])
        inside = np.all((p >= WORKSPACE_LO) & (p <= WORKSPACE_HI), axis=1)
        X_WC = camera_poses(cameras, mounts, kin.fk(q[k][:7]))
        pts = project(cameras, X_WC, p, crop_area=1.0)
        pts[:, ~inside] = np.nan
        uv[k][:, dst] = pts
        rot[k][:, dst] = rotation_features(rotation, R, X_WC)
        p_W[k, dst] = np.where(inside[:, None], p, np.nan)
        R_W[k, dst] = np.where(inside[:, None, None], R, np.nan)
    return uv, rot, p_W, R_W


def load_labels(data_dir, *, cameras, stride: int, identities=None, rotation: str = "yaw", progress: bool = True):
    """The dataset (full-size JPEG views) and labels of every ``stride``-th tick after the settle;
    ``identities`` (default: every one in the data, sorted) fixes the label slots."""
    from tqdm import tqdm

    from divla_drake.data.dataset import EpisodeDataset
    from divla_drake.kinematics import PandaKinematics

    size = cameras[0].width
    if any((c.width, c.height) != (size, size) for c in cameras):
        raise UsageError(f"the localizer takes square views of one size; the cameras are "
                         f"{[(c.name, c.width, c.height) for c in cameras]}")
    ds = EpisodeDataset(data_dir, image_size=size, camera_names=[c.name for c in cameras], cache="jpeg",
                        progress=progress)
    keep = np.flatnonzero((ds.samples[:, 1] - np.array([ds.episodes[e]["start"] for e in ds.samples[:, 0]]))
                          % stride == 0)
    if identities is None:
        identities = sorted({identity(o["body"]) for entry in ds.entries for o in entry.get("objects", [])})
    identities = list(identities)
    kin, mounts = PandaKinematics(), camera_mounts(cameras)
    labels = {"uv": [], "rot": [], "p_W": [], "R_W": []}
    by_episode = {}
    for j in keep:
        by_episode.setdefault(int(ds.samples[j, 0]), []).append(int(ds.samples[j, 1]))
    for e, ticks in tqdm(by_episode.items(), desc="labels", unit="ep", disable=not progress):
        ep = ds.episodes[e]
        out = episode_labels(ds.data_dir / ep["file"], ep["t"][ticks], ep["state"][ticks], cameras,
                             identities, kin, mounts, rotation)
        for key, arr in zip(labels, out):
            labels[key].append(arr)
    labels = {k: np.concatenate(v) for k, v in labels.items()}
    samples = np.array([(e, k) for e, ticks in by_episode.items() for k in ticks], np.int64)
    return ds, identities, samples, labels


def evaluate(loc: Localizer, ds, samples, labels, *, batch: int = 8) -> dict:
    """World errors of ``loc`` over ``samples``: position (3-D and in the table plane; median,
    p90, per identity; resting objects apart from lifted ones), rotation angle, and how often a
    present object is missed or an absent one reported."""
    err, xy, rest, lifted, ang, per_id = [], [], [], [], [], {}
    missed = ghosts = n_present = n_absent = 0
    for s in range(0, len(samples), batch):
        idx = range(s, min(s + batch, len(samples)))
        out = loc.predict(np.stack([ds.views(*samples[i]).numpy() for i in idx]))
        for b, i in enumerate(idx):
            e, k = samples[i]
            poses = loc.world_poses(out, ds.episodes[e]["state"][k], b)
            for m, name in enumerate(loc.identities):
                truth = labels["p_W"][i, m]
                if np.isnan(truth[0]):
                    n_absent += 1
                    ghosts += name in poses
                    continue
                n_present += 1
                if name not in poses:
                    missed += 1
                    continue
                d = poses[name][:3, 3] - truth
                err.append(float(np.linalg.norm(d)))
                xy.append(float(np.linalg.norm(d[:2])))
                (rest if truth[2] < loc.z_rest[m] + 0.02 else lifted).append(err[-1])
                per_id.setdefault(name, []).append(err[-1])
                R = poses[name][:3, :3].T @ labels["R_W"][i, m]
                ang.append(float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))))

    def q(values, pct):
        return float(np.percentile(values, pct)) if values else float("nan")

    return {"samples": len(samples), "position_median_m": q(err, 50), "position_p90_m": q(err, 90),
            "xy_median_m": q(xy, 50), "resting_median_m": q(rest, 50), "resting": len(rest),
            "lifted_median_m": q(lifted, 50), "lifted": len(lifted), "rotation_median_deg": q(ang, 50),
            "rotation_p90_deg": q(ang, 90), "missed": missed, "present": n_present, "ghosts": ghosts,
            "absent": n_absent, "per_identity_median_m": {k: q(v, 50) for k, v in sorted(per_id.items())}}


def evaluate_checkpoint(path, data_dir, *, episodes: int | None = None, stride: int = 2,
                        progress: bool = True) -> dict:
    """:func:`evaluate` of the localizer at ``path`` on the last ``episodes`` episodes of
    ``data_dir`` (all: None), e.g. a held-out collection."""
    try:
        loc = Localizer.load(path)
    except ValueError as e:
        raise UsageError(str(e)) from None
    ds, identities, samples, labels = load_labels(data_dir, cameras=loc.cameras, stride=stride,
                                                  identities=loc.identities, rotation=loc.rotation,
                                                  progress=progress)
    keep = samples[:, 0] >= len(ds.episodes) - (episodes or len(ds.episodes))
    return evaluate(loc, ds, samples[keep], {k: v[keep] for k, v in labels.items()})


def run(data_dir, *, steps: int, out, batch_size: int = 8, lr: float = 1e-3, width: int = 32,
        stride: int = 2, val_episodes: int = 12, seed: int = 0, scenario: str = "sorting",
        rotation: str = "yaw", rot_weight: float = 0.2, init: str | Path | None = None, log_every: int = 50, threads: int = 2,
        progress: bool = True) -> dict:
    """Trains a localizer on ``data_dir`` into ``out`` (module docstring); ``init``: start from the
    weights of that localizer checkpoint (same data identities and cameras), e.g. to fine-tune
    with another ``rot_weight``."""
    import torch
    from tqdm import tqdm

    from divla_drake.data.dataset import augment_views, recorded_cameras
    from divla_drake.models.perception.localizer import HeatmapLocalizer, localizer_loss
    from divla_drake.scenario import load_scenario
    from divla_drake.training.common import lr_factor

    if steps < 1 or batch_size < 1 or stride < 1 or val_episodes < 0:
        raise UsageError(f"{steps=}, {batch_size=} and {stride=} must be >= 1 and {val_episodes=} >= 0")
    out = Path(out)
    check_out_dir(out)
    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    specs = {c.name: c for c in load_scenario(scenario).cameras}
    recorded = recorded_cameras(data_dir)
    missing = [c for c in recorded if c not in specs]
    if missing:
        raise UsageError(f"cameras {missing} of {data_dir} are not in scenario {scenario!r} "
                         f"({', '.join(specs)}); pass the --scenario the data was collected with")
    cameras = [specs[c] for c in recorded]
    if rotation not in ROTATIONS:
        raise UsageError(f"--rotation {rotation!r}: choose one of {sorted(ROTATIONS)}")
    ds, identities, samples, labels = load_labels(data_dir, cameras=cameras, stride=stride, rotation=rotation,
                                                  progress=progress)
    n_ep = len(ds.episodes)
    if val_episodes >= n_ep:
        raise UsageError(f"--val-episodes {val_episodes} leaves no training episode of the {n_ep}")
    val = samples[:, 0] >= n_ep - val_episodes
    train_idx, val_idx = np.flatnonzero(~val), np.flatnonzero(val)
    # Resting height per identity: where a one-view estimate's depth comes from.
    z0 = labels["p_W"][train_idx, :, 2]
    z_rest = [float(np.nanmedian(z0[:, m])) if np.isfinite(z0[:, m]).any() else 0.0 for m in range(len(identities))]

    net = HeatmapLocalizer(len(identities), len(cameras), width=width, rot_dim=ROTATIONS[rotation])
    if init is not None:
        try:
            start = Localizer.load(init)
        except ValueError as e:
            raise UsageError(str(e)) from None
        if start.identities != identities or [c.name for c in start.cameras] != [c.name for c in cameras]:
            raise UsageError(f"--init {init} was trained on identities {start.identities} and cameras "
                             f"{[c.name for c in start.cameras]}; {data_dir} has {identities} and "
                             f"{[c.name for c in cameras]}")
        width = start.net.width
        net = HeatmapLocalizer(len(identities), len(cameras), width=width, rot_dim=ROTATIONS[rotation])
        # Everything but a rotation head of another label kind (its shape differs) carries over.
        own = net.state_dict()
        net.load_state_dict({k: v for k, v in start.net.state_dict().items() if v.shape == own[k].shape},
                            strict=False)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, min(200, steps // 10 + 1), steps))
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    log_path = out / "log.csv"
    t0 = time.time()
    with open(log_path, "w", newline="") as f:
        writer = csv.DictWriter(f, LOG_FIELDS)
        writer.writeheader()
        net.train()
        for step in tqdm(range(steps), desc="localizer", unit="step", disable=not progress):
            idx = rng.choice(train_idx, batch_size, replace=False)
            views = torch.stack([augment_views(ds.views(*samples[i]), gen, crop_area=1.0) for i in idx])
            out_ = net(views)
            losses = localizer_loss(out_, torch.from_numpy(labels["uv"][idx]), torch.from_numpy(labels["rot"][idx]),
                                    rot_weight=rot_weight)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            opt.step()
            sched.step()
            if step % log_every == 0 or step == steps - 1:
                writer.writerow({"step": step, **{k: f"{v.item():.5f}" for k, v in losses.items()},
                                 "lr": f"{sched.get_last_lr()[0]:.2e}", "wall_s": f"{time.time() - t0:.1f}"})
                f.flush()
    config = {"identities": identities, "cameras": [dataclasses.asdict(c) for c in cameras], "width": width,
              "z_rest": z_rest, "rotation": rotation}
    meta = {"data": str(data_dir), "steps": steps, "batch_size": batch_size, "lr": lr, "stride": stride,
            "rotation": rotation, "rot_weight": rot_weight, "init": None if init is None else str(init),
            "seed": seed, "train_samples": int(len(train_idx)), "val_episodes": val_episodes,
            "wall_s": round(time.time() - t0, 1)}
    torch.save({"state_dict": net.state_dict(), "config": config, "meta": meta}, out / LOCALIZER_FILE)
    loc = Localizer(net, identities=identities, cameras=cameras, z_rest=z_rest, rotation=rotation, meta=meta)
    metrics = {"val": evaluate(loc, ds, samples[val_idx], {k: v[val_idx] for k, v in labels.items()})
               if len(val_idx) else None, **meta}
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    print(json.dumps(metrics, indent=1))
    return metrics

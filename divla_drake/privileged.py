"""The privileged-state policy (models/baselines/privileged.py): training and the policy it evaluates as.

    python -m divla_drake.privileged --data data/sorting --steps 6000 --out ckpt/privileged
    python -m divla_drake.eval sorting --policy ckpt/privileged --setting seen --episodes 50 --seed 1000

It learns from the same `collect` episodes as DiVLA, but instead of the views it sees the recorded
object poses (``/objects/poses``), one slot per object identity of the data, and the arm's tool
pose from the joint state's forward kinematics. In closed loop, `eval` hands it the plant's body
poses (systems/privileged_policy_system.py). It answers whether the imitation recipe sorts when
perception is perfect (README, "A policy that sees the object poses").

Training is AdamW with warmup and cosine decay and an EMA of the weights (DiVLA's, train.py), on
the whole dataset held in memory (no images are read). Each step's batch and noise come from a
generator seeded by (seed, step), so ``--resume`` continues exactly.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import zlib
from pathlib import Path

import numpy as np

# Before torch loads OpenMP: spin-waiting threads fight any other process for the 2 cores.
# Measured (privileged trainer, batch 256): alone 140 ms/step active vs 146 passive; beside a
# one-worker eval 434 vs 252. setdefault keeps a user's choice.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError, check_out_dir
from divla_drake.perception.geometry import quat_to_matrix
from divla_drake.perception.labels import identity

STATE_FILE = "train_state.pt"
ENCODERS = ("mlp", "lm")


# Scaled joint velocities are clipped to this many scales (a collision spike is not information).
VELOCITY_CLIP = 5.0


def observation_vector(identities, names, p_W, R_W, X_WT, velocity=None, velocity_scale=None,
                       absent_region=None) -> np.ndarray:
    """The flat observation (models/baselines/privileged.py) for bodies ``names`` at positions (m, 3) and
    rotations (m, 3, 3), with the tool at X_WT; identities not in ``identities`` are ignored, and
    objects in ``absent_region`` read as absent. With ``velocity_scale``, the joint ``velocity``
    divided by it follows."""
    from divla_drake.models.baselines.slots import OBJECT_FEATURES, slot_features

    slot = {n: j for j, n in enumerate(identities)}
    out = np.zeros((len(identities), OBJECT_FEATURES), np.float32)
    for name, p, R in zip(names, p_W, R_W):
        j = slot.get(identity(name))
        if j is not None:
            out[j] = slot_features(p, R, X_WT, absent_region)
    if velocity_scale is None:
        return out.reshape(-1)
    v = np.clip(np.asarray(velocity, float) / np.asarray(velocity_scale), -VELOCITY_CLIP, VELOCITY_CLIP)
    return np.concatenate([out.reshape(-1), v.astype(np.float32)])


def tcp_rows(kin, q: np.ndarray) -> np.ndarray:
    """(..., 8) Panda joint rows [arm (7), gripper width] -> (..., TCP_DIM) tool-pose rows."""
    from divla_drake.models.baselines.tcp import tcp_vector

    q = np.asarray(q, float)
    X = np.array([kin.fk(row[:7]) for row in q.reshape(-1, q.shape[-1])]).reshape(*q.shape[:-1], 4, 4)
    return tcp_vector(X, q[..., 7])


def joint_rows(kin, rows: np.ndarray, q_start: np.ndarray) -> np.ndarray:
    """(H, TCP_DIM) tool-pose rows -> (H, 8) joint targets, by IK from ``q_start`` (7,) and then
    from each row's solution (a continuous path; a row IK cannot reach gets its best iterate)."""
    from divla_drake.models.baselines.tcp import pose_from_tcp_vector

    X, width = pose_from_tcp_vector(rows)
    out, q = [], np.asarray(q_start, float)
    for X_i, w in zip(X, width):
        q, _ = kin.ik(X_i, q)
        out.append(np.append(q, w))
    return np.asarray(out)


def sorted_region() -> tuple[float, ...]:
    """The world box in which a sorting object counts as sorted (the monitor's ``sector_at``), for
    ``--hide-sorted``."""
    from divla_drake.scenario import load_scenario
    from divla_drake.sorting_scene import sorting_box

    return sorting_box(load_scenario("sorting")).interior()


def build_arrays(data: str | Path, horizon: int, identities=None, progress: bool = True,
                 velocity_scale=None, action_space: str = "joint", absent_region=None) -> dict:
    """Every training sample of ``data`` in memory: obs (N, F), state (N, S), actions (N, H, D),
    action_is_pad (N, H), velocity (N, S), instruction and reasoning (N strings each), the
    identities (their slot order), and the EpisodeDataset they come from (its normalization
    statistics) with its fingerprint. ``velocity_scale``: "data" (each joint's velocity std), given
    scales, or None (no velocity in obs); the scales used are returned as ``velocity_scale``."""

    from divla_drake.data.dataset import NO_IMAGES, EpisodeDataset, chunk_ticks, recorded_cameras
    from divla_drake.kinematics import PandaKinematics

    # The ticks, states and actions only: no frame is decoded (image_size is only fingerprinted).
    ds = EpisodeDataset(data, image_size=96, camera_names=recorded_cameras(data), horizon=horizon,
                        cache=NO_IMAGES, progress=progress)
    poses = []
    for ep in ds.episodes:
        # The dataset decoded the poses and velocities with the rest of each file.
        op, jv = ep["object_poses"], ep["joint_velocity"]
        if not len(op["t"]):
            raise UsageError(f"{ds.data_dir / ep['file']} has no object poses; re-collect it")
        t, names, xyz, quat = op["t"], list(op["names"]), op["poses"][..., :3], op["poses"][..., 3:]
        i = np.clip(np.searchsorted(t, ep["t"] + 1e-6, side="right") - 1, 0, len(t) - 1)
        j = np.clip(np.searchsorted(jv["t"], ep["t"] + 1e-6, side="right") - 1, 0, None)
        poses.append((names, xyz[i], quat_to_matrix(quat[i]), np.asarray(jv["velocity"], np.float32)[j]))
    if identities is None:
        identities = sorted({identity(n) for names, _, _, _ in poses for n in names})
    if isinstance(velocity_scale, str) and velocity_scale == "data":
        v = np.concatenate([vel[ep["start"]:] for ep, (_, _, _, vel) in zip(ds.episodes, poses)])
        velocity_scale = tuple(float(s) for s in np.maximum(v.std(0), 1e-3))
    kin = PandaKinematics()  # the arm's base is the world origin in every station
    obs, state, actions, pad, velocity, instruction, reasoning = [], [], [], [], [], [], []
    from divla_drake.models.baselines.tcp import tcp_vector

    tcp = action_space == "tcp"
    for ep, (names, xyz, R, vel) in zip(ds.episodes, poses):
        n = len(ep["t"])
        ks = np.arange(ep["start"], n)
        if not len(ks):  # a recovery episode that ended before its handover: no expert labels
            continue
        X_tool = [kin.fk(ep["state"][k][:7]) for k in ks]
        obs += [observation_vector(identities, names, xyz[k], R[k], X, vel[k], velocity_scale, absent_region)
                for k, X in zip(ks, X_tool)]
        # Tool rows once per tick, before chunking (each tick's action is in up to H chunks).
        state.append(tcp_vector(np.array(X_tool), ep["state"][ks, 7]) if tcp else ep["state"][ks])
        velocity.append(vel[ks])
        instruction += [ep["instruction"]] * len(ks)
        reasoning += [str(r) for r in ep["reasoning"][ks]]
        ep_actions = tcp_rows(kin, ep["actions"]) if tcp else ep["actions"]
        actions.append(ep_actions[chunk_ticks(ks, n, horizon)])
        pad.append(ks[:, None] + np.arange(horizon) >= n)
    state, actions = np.concatenate(state).astype(np.float32), np.concatenate(actions).astype(np.float32)
    return {"obs": np.stack(obs), "state": state, "actions": actions, "action_is_pad": np.concatenate(pad),
            "velocity": np.concatenate(velocity), "velocity_scale": velocity_scale,
            "instruction": instruction, "reasoning": reasoning,
            "identities": list(identities), "fingerprint": ds.fingerprint(), "dataset": ds}


def run(data: str | Path, *, steps: int, out: str | Path, resume: bool = False, batch_size: int = 256,
        lr: float = 1e-4, warmup_steps: int = 200, weight_decay: float = 1e-6, ema_power: float = 0.75,
        seed: int = 0, ckpt_every: int = 1000, log_every: int = 50, threads: int = 2,
        hidden_dim: int = 256, action_norm: str = "min_max", per_step_norm: bool = False,
        velocity: bool = False, slot_order: str = "nearest", action_space: str = "joint", denoiser: str = "unet",
        hide_sorted: bool = False, encoder: str = "mlp", reasoning_injection: bool = True,
        slot_skip: bool = False, init: str | Path | None = None, stop_at: int | None = None, progress: bool = True) -> Path:
    """Trains a privileged policy on ``data`` into the checkpoint directory ``out``.

    ``encoder="lm"`` trains DiVLA over object tokens instead (models/baselines/object_divla.py: reasoning
    generation, action tokens, reasoning injection unless ``reasoning_injection=False``; the loss
    L_diff + 10 L_ntp), on the expert's subtask phrases; ``slot_skip`` lets its decoder also read
    the slots through the MLP encoder (ObjectLMConfig.slot_skip).

    ``init``: start from the weights of that checkpoint (same options; parameters it lacks, such
    as a newer model's, keep their fresh initialisation), with a fresh optimizer and schedule.
    ``stop_at`` ends this call at that step of the ``steps``-long schedule (resume later).
    """
    import torch
    from tqdm import tqdm

    from divla_drake.models.baselines.checkpoint import save_privileged
    from divla_drake.models.baselines.privileged import PrivilegedPolicyNet
    from divla_drake.models.baselines.slot_config import PrivilegedConfig
    from divla_drake.models.common.config_io import config_to_dict
    from divla_drake.training.common import (
        LOG_FIELDS,
        LOG_FILE,
        PLOT_FILE,
        ema_decay,
        log_window,
        lr_factor,
        plot_losses,
    )

    if encoder not in ENCODERS:
        raise UsageError(f"--encoder must be one of {ENCODERS}, got {encoder!r}")
    if encoder == "mlp" and not reasoning_injection:
        raise UsageError("--no-reasoning-injection needs --encoder lm (the MLP encoder has no reasoning)")
    if encoder == "mlp" and slot_skip:
        raise UsageError("--slot-skip needs --encoder lm (the MLP encoder already reads the slots)")
    if encoder == "lm" and slot_order != "nearest":
        raise UsageError("--encoder lm reads one token per slot: it needs --slot-order nearest")
    if min(steps, batch_size, ckpt_every, log_every, threads) <= 0 or not lr > 0:
        raise UsageError(f"--steps, --batch-size, --ckpt-every, --log-every, --threads and --lr must be "
                         f"> 0 (got {steps=}, {batch_size=}, {ckpt_every=}, {log_every=}, {threads=}, {lr=})")
    out = Path(out)
    check_out_dir(out)
    state_path = out / STATE_FILE
    if state_path.is_file() and not resume:
        raise UsageError(f"{out} already holds a training run ({STATE_FILE}); pass --resume to continue "
                         f"it or choose another --out")
    if resume and not state_path.is_file():
        raise UsageError(f"--resume: {out} has no {STATE_FILE} to resume from; drop --resume to start")
    torch.set_num_threads(threads)
    saved = torch.load(state_path, weights_only=False) if resume else None
    options = {"data": str(Path(data).resolve()), "steps": steps, "batch_size": batch_size, "lr": lr,
               "warmup_steps": warmup_steps, "weight_decay": weight_decay, "ema_power": ema_power,
               "seed": seed, "hidden_dim": hidden_dim, "action_norm": action_norm,
               "per_step_norm": per_step_norm, "velocity": velocity, "slot_order": slot_order,
               "action_space": action_space, "denoiser": denoiser, "hide_sorted": hide_sorted,
               "encoder": encoder, "reasoning_injection": reasoning_injection, "slot_skip": slot_skip,
               "init": None if init is None else str(Path(init).resolve())}
    # Runs from before --slot-order / --action-space / --denoiser had what their checkpoints load with.
    from divla_drake.models.common.config_io import ADDED_LATER
    from divla_drake.models.divla.configuration import DecoderConfig

    legacy = {k: ADDED_LATER[(PrivilegedConfig, k)] for k in ("slot_order", "action_space")}
    legacy["denoiser"] = ADDED_LATER[(DecoderConfig, "denoiser")]
    legacy.update(hide_sorted=False, encoder="mlp", reasoning_injection=True, slot_skip=False, init=None)
    saved_options = None if saved is None else {**legacy, **saved["options"]}
    if saved is not None and saved_options != options:
        diff = {k: (saved_options.get(k), v) for k, v in options.items() if saved_options.get(k) != v}
        raise UsageError(f"--resume with different options than the run in {out}: {diff} (saved, given)")
    config = None
    if saved is not None:
        from divla_drake.models.common.config_io import from_dict

        config = from_dict(PrivilegedConfig, saved["config"], "")
    if config is None:
        absent_region = sorted_region() if hide_sorted else None
        arrays = build_arrays(data, 16, progress=progress, velocity_scale="data" if velocity else None,
                              action_space=action_space, absent_region=absent_region)
    else:
        arrays = build_arrays(data, config.decoder.horizon, config.identities, progress=progress,
                              velocity_scale=config.velocity_scale, action_space=config.action_space,
                              absent_region=config.absent_region)
    if saved is not None and saved["fingerprint"] != arrays["fingerprint"]:
        raise UsageError(f"--resume: the data in {data} changed since the run in {out} started")
    if config is None:
        from divla_drake.models.baselines.slot_config import ObjectLMConfig
        from divla_drake.models.baselines.tcp import TCP_DIM
        from divla_drake.models.divla.configuration import EmbodimentConfig

        # Standardized chunks spread past +-1: clip DDIM's clean-chunk estimate at 5 std instead.
        decoder = DecoderConfig(prediction_type="sample", denoiser=denoiser,
                                clip_sample_range=1.0 if action_norm == "min_max" else 5.0)
        config = PrivilegedConfig(identities=tuple(arrays["identities"]), hidden_dim=hidden_dim,
                                  decoder=decoder, action_norm=action_norm,
                                  action_norm_per_step=per_step_norm,
                                  velocity_scale=arrays["velocity_scale"], slot_order=slot_order,
                                  action_space=action_space,
                                  absent_region=absent_region,
                                  lm=ObjectLMConfig(reasoning_injection=reasoning_injection, slot_skip=slot_skip)
                                  if encoder == "lm" else None,
                                  **({"embodiment": EmbodimentConfig("franka", TCP_DIM, TCP_DIM, action_frame="relative")}
                                     if action_space == "tcp" else {}))
    torch.manual_seed(seed)
    text = None
    if config.lm is not None:
        from divla_drake.models.baselines.object_divla import ObjectDiVLA, clone_for_ema
        from divla_drake.models.common.tokenizer import WordTokenizer, collate_text

        # The same data builds the same vocabulary (WordTokenizer.build is deterministic), so a
        # resumed run needs no saved tokenizer; each distinct text is tokenized once.
        tokenizer = WordTokenizer.build(arrays["instruction"] + arrays["reasoning"])
        pairs = sorted(set(zip(arrays["instruction"], arrays["reasoning"])))
        row = {pair: i for i, pair in enumerate(pairs)}
        text = collate_text(tokenizer, [a for a, _ in pairs], [b for _, b in pairs],
                            max_len=config.lm.max_text_len, add_eos=True)
        text["row"] = torch.tensor([row[pair] for pair in zip(arrays["instruction"], arrays["reasoning"])])
        model = ObjectDiVLA(config, tokenizer)
    else:
        model = PrivilegedPolicyNet(config)
    if config.action_space == "joint":
        model.set_normalization(**arrays["dataset"].normalization_stats(
            config.action_norm, config.state_norm, config.embodiment.action_frame,
            per_step=config.action_norm_per_step))
    else:  # tool-pose rows: the statistics of the arrays themselves (no padded rows)
        from divla_drake.models.baselines.slot_policy import relative_mask
        from divla_drake.models.common.normalization import compute_stats

        rel = arrays["actions"] - arrays["state"][:, None, :] * relative_mask(config)
        keep = ~arrays["action_is_pad"]
        rel = rel.reshape(len(rel), -1) if config.action_norm_per_step else rel[keep]
        model.set_normalization(action=compute_stats(rel, config.action_norm),
                                state=compute_stats(arrays["state"], config.state_norm))
    if text is not None:
        ema = clone_for_ema(model)
    else:
        ema = PrivilegedPolicyNet(config).eval().requires_grad_(False)
        ema.load_state_dict(model.state_dict())
        ema.normalizer = model.normalizer
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr, betas=(0.95, 0.999), weight_decay=weight_decay)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, warmup_steps, steps))
    step, wall0 = 0, 0.0
    if saved is None and init is not None:
        _load_init(model, ema, init)
    if saved is not None:
        model.load_state_dict(saved["model"])
        ema.load_state_dict(saved["ema"])
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        step, wall0 = saved["step"], saved["wall_time"]
    log_path = out / LOG_FILE
    if saved is None:
        log_path.write_text(",".join(LOG_FIELDS) + "\n")
    tensors = {k: torch.from_numpy(np.ascontiguousarray(arrays[k]))
               for k in ("obs", "state", "actions", "action_is_pad")}
    n = len(tensors["obs"])
    meta = {"data": options["data"], "samples": n, "identities": arrays["identities"]}

    def save(step: int, wall: float) -> None:
        save_privileged(ema, out, metadata={"step": step, "weights": "ema", "wall_time_s": round(wall, 1),
                                            **meta, "options": options})
        tmp = out / (STATE_FILE + ".tmp")
        torch.save({"step": step, "wall_time": wall, "options": options, "config": config_to_dict(config),
                    "fingerprint": arrays["fingerprint"], "model": model.state_dict(), "ema": ema.state_dict(),
                    "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict()}, tmp)
        tmp.replace(state_path)

    t0 = time.perf_counter() - wall0
    window: list[list[float]] = []
    model.train()
    bar = tqdm(total=steps, initial=step, desc="privileged", unit="step", disable=not progress)
    end = steps if stop_at is None else min(stop_at, steps)
    while step < end:
        gen = torch.Generator().manual_seed(seed * 1_000_003 + step)
        idx = torch.randint(0, n, (batch_size,), generator=gen)
        batch = {k: v[idx] for k, v in tensors.items()}
        if text is not None:
            r = text["row"][idx]
            batch.update(_trim_left_pad({k: text[k][r] for k in ("input_ids", "attention_mask", "labels")}))
        out_loss = model.compute_loss(batch, generator=gen)
        if isinstance(out_loss, dict):
            loss, diff, ntp = out_loss["loss"], out_loss["diffusion_loss"].item(), out_loss["ntp_loss"].item()
        else:
            loss = out_loss
            diff, ntp = loss.item(), 0.0
        value = loss.item()
        if not math.isfinite(value):
            raise RuntimeError(f"the loss is {value} at step {step}; lower --lr")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
        scheduler.step()
        step += 1
        d = ema_decay(step, ema_power)
        with torch.no_grad():
            for p_ema, p in zip(ema.parameters(), model.parameters()):
                p_ema.mul_(d).add_(p.detach(), alpha=1.0 - d)
        window.append([value, diff, ntp, scheduler.get_last_lr()[0]])
        bar.update(1)
        if step % log_every == 0 or step == end:
            log_window(log_path, step, window, time.perf_counter() - t0)
            bar.set_postfix(L_diff=f"{np.mean([w[1] for w in window]):.4f}",
                            **({"L_ntp": f"{np.mean([w[2] for w in window]):.4f}"} if text is not None else {}))
            window = []
        if step % ckpt_every == 0 or step == end:
            save(step, time.perf_counter() - t0)
    bar.close()
    plot_losses(log_path, out / PLOT_FILE)
    print(f"privileged policy: {step} steps, {n} samples, {len(arrays['identities'])} identities; "
          f"checkpoint {out}; log {log_path}")
    return out


def _load_init(model, ema, path) -> None:
    """Copies a checkpoint's weights into model and ema; only parameters the checkpoint lacks may
    stay as initialised, and every tensor it has must fit."""
    from safetensors.torch import load_file

    from divla_drake.models.baselines.checkpoint import FILE_WEIGHTS

    file = Path(path) / FILE_WEIGHTS
    if not file.is_file():
        raise UsageError(f"--init {path}: no {FILE_WEIGHTS}; pass a python -m divla_drake.privileged checkpoint")
    weights = load_file(str(file))
    own = model.state_dict()
    bad = [k for k, v in weights.items() if k not in own or own[k].shape != v.shape]
    if bad:
        raise UsageError(f"--init {path}: tensors that do not fit this model (other options?): {bad[:5]}")
    missing = sorted(set(own) - set(weights))
    for m in (model, ema):
        m.load_state_dict(weights, strict=False)
    if missing:
        print(f"--init {path}: freshly initialised: {missing}", file=sys.stderr)


def _trim_left_pad(text: dict) -> dict:
    """Drops the leading columns that are padding in every row of a left-padded text batch."""
    real = text["attention_mask"].any(0)
    first = int(real.nonzero()[0]) if bool(real.any()) else 0
    return {k: v[:, first:] for k, v in text.items()}


class PrivilegedPolicy:
    """A trained privileged policy as an ``infer(obs)`` policy that also reads ``obs["object_poses"]``
    ({body name: X_WO (4, 4)}), which systems/privileged_policy_system.py provides."""

    observes_object_poses = True

    def __init__(self, model, *, seed: int = 0, position_noise: float = 0.0, yaw_noise: float = 0.0,
                 hold: float = 1.0):
        """position_noise (m, per axis) and yaw_noise (rad, about the world z axis): standard
        deviations of a perception error, fixed per object and episode, on the object poses the
        policy sees (0: the true poses). hold (object-token DiVLA only): a newly generated phrase
        replaces the current one once it came out of ``hold`` queries in a row (1: every query's
        own phrase), a hysteresis against a phrase that flips at a subtask boundary."""
        import torch

        from divla_drake.kinematics import PandaKinematics

        for name, value in (("position_noise", position_noise), ("yaw_noise", yaw_noise)):
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0 (metres, radians), got {value}")
        self.model, self._kin = model, PandaKinematics()
        self._gen = torch.Generator().manual_seed(seed)
        self.position_noise, self.yaw_noise = float(position_noise), float(yaw_noise)
        if not (hold >= 1 and float(hold).is_integer()):
            raise ValueError(f"hold must be a whole number of queries >= 1, got {hold}")
        if hold > 1 and getattr(model.config, "lm", None) is None:
            raise ValueError("hold applies to a policy that reasons (an --encoder lm checkpoint)")
        self.hold, self._phrase, self._pending = int(hold), None, (None, 0)
        self._episode_seed, self._errors = int(seed), {}

    @classmethod
    def from_checkpoint(cls, path: str | Path, **noise) -> PrivilegedPolicy:
        """noise: ``position_noise`` and ``yaw_noise`` (see the constructor)."""
        from divla_drake.models.baselines.checkpoint import load_privileged

        return cls(load_privileged(path), **noise)

    def pose_error(self, name: str) -> tuple[np.ndarray, float]:
        """The perception error of body ``name`` in this episode: a position offset (3,) and a yaw
        (rad). A camera's estimate of a resting object is off by about the same amount in every
        frame, so it is drawn once per (episode seed, body), from its own stream: the diffusion
        noise is the same as without it, and the offset the same with or without yaw noise."""
        if name not in self._errors:
            self._errors[name] = np.random.default_rng([self._episode_seed, zlib.crc32(name.encode())]).normal(size=4)
        z = self._errors[name]
        return self.position_noise * z[:3], self.yaw_noise * float(z[3])

    @property
    def n_action_steps(self) -> int:
        return self.model.config.n_action_steps

    def reset(self, seed: int) -> None:
        self._gen.manual_seed(int(seed))
        self._episode_seed, self._errors = int(seed), {}
        self._phrase, self._pending = None, (None, 0)

    def infer(self, obs: dict) -> dict:
        import torch

        from divla_drake.models.baselines.tcp import tcp_vector

        if "object_poses" not in obs:
            raise ValueError("the privileged policy needs obs['object_poses'] ({body: X_WO}); run it in a "
                             "station (make_station wires systems/privileged_policy_system.py)")
        state = np.asarray(obs["state"], np.float32)
        names = list(obs["object_poses"])
        X = np.array([obs["object_poses"][k] for k in names], float).reshape(-1, 4, 4)
        if self.position_noise or self.yaw_noise:
            for i, k in enumerate(names):
                dp, yaw = self.pose_error(k)
                c, s = math.cos(yaw), math.sin(yaw)
                X[i, :3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ X[i, :3, :3]
                X[i, :3, 3] += dp
        cfg = self.model.config
        velocity = None if cfg.velocity_scale is None else np.asarray(obs["joint_state"], float)[len(state):2 * len(state)]
        X_tool = self._kin.fk(state[:7])
        vec = observation_vector(cfg.identities, names, X[:, :3, 3], X[:, :3, :3], X_tool,
                                 velocity, cfg.velocity_scale, cfg.absent_region)
        tcp = cfg.action_space == "tcp"
        model_state = tcp_vector(X_tool, state[7]) if tcp else state
        obs_t, state_t = torch.from_numpy(vec)[None], torch.from_numpy(model_state)[None]
        reasoning = ""
        if cfg.lm is not None:  # DiVLA over object tokens: it reasons, then acts
            instruction = [str(obs.get("instruction", ""))]
            given = None
            if self.hold > 1:
                new = tuple(self.model.generate_reasoning(obs_t, state_t, instruction)[0])
                seen, count = self._pending
                count = count + 1 if new == seen else 1
                self._pending = (new, count)
                if self._phrase is None or count >= self.hold:
                    self._phrase = new
                given = [list(self._phrase)]
            out = self.model.predict(obs_t, state_t, instruction, generator=self._gen, reasoning=given)
            chunk, reasoning = out["actions"][0].numpy(), out["reasoning"][0]
        else:
            chunk = self.model.predict_action_chunk(obs_t, state_t, generator=self._gen)[0].numpy()
        return {"reasoning": reasoning, "actions": joint_rows(self._kin, chunk, state[:7]) if tcp else chunk}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.privileged", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a divla_drake.collect directory")
    p.add_argument("--out", required=True, help="checkpoint directory")
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    p.add_argument("--stop-at", type=int, default=None, help="end this call at that step (resume later)")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--warmup-steps", type=int, default=200)
    p.add_argument("--hidden-dim", type=int, default=256)
    p.add_argument("--action-norm", default="min_max", choices=("min_max", "mean_std"),
                   help="how the action chunks are normalized (min_max: DiVLA's)")
    p.add_argument("--velocity", action="store_true",
                   help="joint velocities in the observation (scaled by their std in the data)")
    p.add_argument("--per-step-norm", action="store_true",
                   help="statistics per chunk step, not pooled over the chunk (models/baselines/privileged.py)")
    p.add_argument("--slot-order", default="nearest", choices=("nearest", "identity"),
                   help="how the encoder sees the objects: nearest the tool first (default), or one "
                        "block per identity (models/baselines/privileged.py, PrivilegedConfig.slot_order)")
    p.add_argument("--action-space", default="joint", choices=("joint", "tcp"),
                   help="chunk rows: joint targets, or tool poses turned into joint targets by IK "
                        "(models/baselines/privileged.py, PrivilegedConfig.action_space)")
    p.add_argument("--denoiser", default="unet", choices=("unet", "mlp"),
                   help="Diffusion Policy's 1D U-Net, or a residual MLP over the chunk, ~4x cheaper per "
                        "CPU step (models/divla/mlp_denoiser.py; bench decoder)")
    p.add_argument("--hide-sorted", action="store_true",
                   help="objects lying in the sorting box read as absent, so the slots hold only what "
                        "is left to sort (PrivilegedConfig.absent_region)")
    p.add_argument("--encoder", default="mlp", choices=ENCODERS,
                   help="mlp: the privileged policy; lm: DiVLA over object tokens (reasoning, action "
                        "tokens, reasoning injection; models/baselines/object_divla.py)")
    p.add_argument("--no-reasoning-injection", action="store_true",
                   help="with --encoder lm: the ablation (no FiLM from the reasoning embedding)")
    p.add_argument("--slot-skip", action="store_true",
                   help="with --encoder lm: the decoder also reads the slots through the MLP encoder, "
                        "beside the action tokens (a departure from the paper; ObjectLMConfig.slot_skip)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from this checkpoint's weights (a fresh optimizer and schedule)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=1000)
    p.add_argument("--threads", type=int, default=2)
    return p


def main(argv: list[str] | None = None) -> int:
    from divla_drake.data.dataset import DatasetError

    args = build_parser().parse_args(argv)
    try:
        run(args.data, steps=args.steps, out=args.out, resume=args.resume, batch_size=args.batch_size,
            lr=args.lr, warmup_steps=args.warmup_steps, hidden_dim=args.hidden_dim, seed=args.seed,
            action_norm=args.action_norm, per_step_norm=args.per_step_norm, velocity=args.velocity,
            slot_order=args.slot_order, action_space=args.action_space, denoiser=args.denoiser,
            hide_sorted=args.hide_sorted, encoder=args.encoder,
            reasoning_injection=not args.no_reasoning_injection, slot_skip=args.slot_skip, init=args.init,
            ckpt_every=args.ckpt_every, threads=args.threads, stop_at=args.stop_at)
    except (UsageError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Training: `python -m divla_drake.train --data DIR --config tiny --steps N --out CKPT`, or `run(...)`.

Trains DiVLA (or a baseline) on episodes collected by divla_drake.collect with
``L = L_diff + alpha * L_ntp`` (paper §3.2; models/divla/modeling.py). AdamW with a warmup + cosine
learning-rate schedule and an exponential moving average (EMA) of the weights, as Diffusion
Policy trains its U-Net. The model is chosen by ``--config`` plus ``--no-reasoning-injection``
(the Table 8 ablation, ``{config}-no-injection``) or ``--baseline dp`` (Diffusion Policy,
``{config}-dp``).

--out is a checkpoint directory (models/divla/checkpoint.py) that holds the EMA weights: that is what
``DiVLAPolicy.from_checkpoint`` and ``python -m divla_drake.eval --policy CKPT`` load. Beside the
checkpoint files it holds:

* ``train_state.pt``: the raw (non-EMA) weights, optimizer, scheduler, EMA weights, step, RNG
  states (torch, numpy, python, diffusion noise) and the data-sampler position, so that
  ``--resume`` continues exactly as if training had not stopped (same thread count assumed);
* ``train_log.csv``: step, loss, diffusion_loss, ntp_loss, lr, wall_time (means over each
  ``--log-every`` window; wall_time is cumulative training seconds);
* ``loss.png``: L_diff and L_ntp against the step.

Checkpoints are written every ``--ckpt-every`` steps, at the end, at ``--stop-at`` and on Ctrl-C.

Fast adaptation (paper §3.1, §4.7): ``--init CKPT --embodiment bimanual`` starts from a trained
checkpoint instead of fresh weights, gives the named embodiment a freshly initialised head and
keeps every other weight (models/divla/adaptation.py: new words join the vocabulary, the camera slots
take the recorded cameras' names). The checkpoint's config is used; ``--config`` is ignored.
"""

from __future__ import annotations

import argparse
import copy
import csv
import dataclasses
import os
import random
import sys
import time
from pathlib import Path

import numpy as np

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError, check_out_dir
from divla_drake.data.dataset import CACHE_FORMATS, DatasetError, load_index, recorded_cameras
from divla_drake.training.common import (
    LOG_FIELDS,
    LOG_FILE,
    PLOT_FILE,
    StopOnInterrupt,
    ema_decay,
    log_window,
    lr_factor,
    plot_losses,
    read_log,
)

STATE_FILE = "train_state.pt"
BASELINES = ("divla", "dp")
# models.divla.configuration.ACTION_FRAMES, PREDICTION_TYPES and DENOISERS, without importing torch.
ACTION_FRAMES = ("absolute", "relative")
PREDICTION_TYPES = ("epsilon", "sample")
DENOISERS = ("unet", "mlp")
NORM_MODES = ("min_max", "mean_std")
# Options a resumed run must share with the run it continues (anything else may change).
# The cache format is not among them: both formats give the same pixels.
_FIXED = ("config", "batch_size", "steps", "lr", "weight_decay", "warmup_steps", "seed",
          "grad_clip", "ema_power", "augment", "init", "embodiment", "diffusion_repeats", "keep_head",
          "vision_init", "freeze_vision")
# Values of _FIXED options that runs saved before the option existed were trained with.
_OLD_DEFAULTS = {"init": None, "diffusion_repeats": 1, "keep_head": False, "vision_init": None,
                 "freeze_vision": False}


def _comparable(config: dict) -> dict:
    """A saved config as a resumed run must match it: fields added since it was saved take the
    values old checkpoints load with, and the inference-only eval crop (which follows --augment,
    itself compared) is left out."""
    from divla_drake.models.common.config_io import config_to_dict
    from divla_drake.models.divla.configuration import config_from_dict

    d = config_to_dict(config_from_dict(config))
    d.pop("eval_crop_area")
    return d


def _load_init(path):
    """The --init checkpoint's model (CPU), or a UsageError naming what is wrong with it."""
    from divla_drake.models.common.config_io import ConfigError
    from divla_drake.models.divla.checkpoint import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(path)
    except (CheckpointError, ConfigError) as e:
        raise UsageError(f"--init: {e}") from None


def resolve_config(name, *, no_injection: bool = False, baseline: str = "divla"):
    """The model config: a named base plus the ablation/baseline flags, or a DiVLAConfig as is.

    Raises:
        UsageError: unknown name (with the nearest known names), or contradictory flags.
    """
    from divla_drake.models.divla.configuration import DiVLAConfig
    from divla_drake.models.divla.presets import get_config

    if baseline not in BASELINES:
        raise UsageError(f"--baseline must be one of {', '.join(BASELINES)}, got {baseline!r}")
    if baseline == "dp" and no_injection:
        raise UsageError("--baseline dp has no reasoning to inject; drop --no-reasoning-injection")
    if isinstance(name, DiVLAConfig):
        if no_injection or baseline != "divla":
            raise UsageError("pass a config name (not a DiVLAConfig) with --no-reasoning-injection or "
                             "--baseline")
        return copy.deepcopy(name)
    full = name + ("-no-injection" if no_injection else "") + ("-dp" if baseline == "dp" else "")
    try:
        return get_config(full)
    except KeyError as e:
        raise UsageError(f"--config: {e.args[0]}") from None


def _save(out: Path, model, ema_model, optimizer, scheduler, noise_gen, step: int, options: dict,
          fingerprint: dict, wall: float, extra_meta: dict) -> None:
    """Writes the EMA checkpoint, then the training state (atomically, last: it is what resumes)."""
    import torch

    from divla_drake.models.divla.checkpoint import save_checkpoint

    save_checkpoint(ema_model, out, metadata={"step": step, "weights": "ema", **extra_meta})
    state = {
        "step": step, "samples_seen": step * options["batch_size"], "wall_time": wall,
        "model": model.state_dict(), "ema": ema_model.state_dict(),
        "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
        "normalizer": model.normalizer.to_dict(), "options": options, "data": fingerprint,
        "tokenizer_words": getattr(model.tokenizer, "itos", None),
        "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                "python": random.getstate(), "noise": noise_gen.get_state()},
    }
    tmp = out / f"{STATE_FILE}.tmp"
    torch.save(state, tmp)
    os.replace(tmp, out / STATE_FILE)


def run(data: str | Path, *, config="tiny", steps: int, out: str | Path, resume: bool = False,
        batch_size: int = 16, lr: float = 1e-4, weight_decay: float = 1e-6,
        warmup_steps: int | None = None, no_injection: bool = False, baseline: str = "divla",
        seed: int = 0, ckpt_every: int = 1000, log_every: int = 10, threads: int = 1,
        num_workers: int = 0, device: str | None = None, cache: str = "frames", augment: bool = True,
        grad_clip: float = 1.0, ema_power: float = 0.75, stop_at: int | None = None,
        init: str | Path | None = None, embodiment: str | None = None,
        action_frame: str | None = None, diffusion_repeats: int = 1, keep_head: bool = False,
        prediction_type: str | None = None, denoiser: str | None = None, subgoal_weight: float | None = None,
        state_dropout: float | None = None, vision_init: str | Path | None = None, freeze_vision: bool = False,
        action_norm: str | None = None, per_step_norm: bool = False,
        progress: bool = True, quiet: bool = False) -> dict:
    """Trains a model on ``data`` and writes the checkpoint directory ``out`` (module docstring).

    Returns:
        A summary: ``step`` reached, ``first``/``last`` logged losses, ``s_per_step`` of this call,
        ``n_samples``, ``n_episodes``, ``out``.
    """
    if steps <= 0 or batch_size <= 0 or ckpt_every <= 0 or log_every <= 0 or threads <= 0:
        raise UsageError(f"--steps, --batch-size, --ckpt-every, --log-every and --threads must be >= 1 "
                         f"(got {steps=}, {batch_size=}, {ckpt_every=}, {log_every=}, {threads=})")
    if not lr > 0:
        raise UsageError(f"--lr must be > 0, got {lr}")
    if diffusion_repeats < 1:
        raise UsageError(f"--diffusion-repeats must be >= 1, got {diffusion_repeats}")
    if keep_head and init is None:
        raise UsageError("--keep-head keeps the head of an --init checkpoint; pass --init CKPT")
    if keep_head and action_frame is not None:
        raise UsageError("--keep-head trains the checkpoint's head as it is, in its action frame; "
                         "drop --action-frame (or drop --keep-head for a fresh head)")
    if stop_at is not None and not 0 < stop_at <= steps:
        raise UsageError(f"--stop-at must be in [1, --steps={steps}], got {stop_at}")
    if cache not in CACHE_FORMATS:
        raise UsageError(f"--cache must be one of {', '.join(CACHE_FORMATS)}, got {cache!r}")
    if prediction_type is not None and prediction_type not in PREDICTION_TYPES:
        raise UsageError(f"--prediction-type must be one of {', '.join(PREDICTION_TYPES)}, "
                         f"got {prediction_type!r}")
    if prediction_type is not None and init is not None:
        raise UsageError("--prediction-type sets what the shared U-Net of a new model predicts; an "
                         "--init checkpoint keeps its own (drop one of them)")
    if denoiser is not None and denoiser not in DENOISERS:
        raise UsageError(f"--denoiser must be one of {', '.join(DENOISERS)}, got {denoiser!r}")
    if denoiser is not None and init is not None:
        raise UsageError("--denoiser sets a new model's action decoder; an --init checkpoint keeps "
                         "its own (drop one of them)")
    if subgoal_weight is not None and not subgoal_weight >= 0:
        raise UsageError(f"--subgoal-weight must be >= 0, got {subgoal_weight}")
    if subgoal_weight is not None and init is not None:
        raise UsageError("--subgoal-weight adds a head to a new model; an --init checkpoint keeps "
                         "its own loss (drop one of them)")
    if state_dropout is not None and not 0.0 <= state_dropout <= 1.0:
        raise UsageError(f"--state-dropout must be in [0, 1], got {state_dropout}")
    if state_dropout is not None and init is not None:
        raise UsageError("--state-dropout sets how a new model's decoder sees the state; an --init "
                         "checkpoint keeps its own (drop one of them)")
    if init is not None and (no_injection or baseline != "divla"):
        raise UsageError("--init takes the model from the checkpoint; drop --no-reasoning-injection "
                         "and --baseline")
    if action_norm is not None and action_norm not in NORM_MODES:
        raise UsageError(f"--action-norm must be one of {', '.join(NORM_MODES)}, got {action_norm!r}")
    if (action_norm is not None or per_step_norm) and init is not None:
        raise UsageError("--action-norm and --per-step-norm set a new model's statistics; an --init "
                         "checkpoint keeps its own (drop one of them)")
    if freeze_vision and vision_init is None:
        raise UsageError("--freeze-vision keeps a pretrained encoder fixed; pass --vision-init DIR "
                         "(written by python -m divla_drake.pretrain_vision)")
    if vision_init is not None and init is not None:
        raise UsageError("--init already brings its encoder; drop --vision-init (or --init)")
    init_model = _load_init(init) if init is not None else None
    cfg = init_model.config if init_model is not None else resolve_config(
        config, no_injection=no_injection, baseline=baseline)
    if prediction_type is not None:
        cfg.decoder = dataclasses.replace(cfg.decoder, prediction_type=prediction_type)
    if denoiser is not None:
        cfg.decoder = dataclasses.replace(cfg.decoder, denoiser=denoiser)
    if subgoal_weight is not None:
        cfg.subgoal_weight = float(subgoal_weight)
    if state_dropout is not None:
        cfg.decoder = dataclasses.replace(cfg.decoder, state_dropout=float(state_dropout))
    if action_norm is not None or per_step_norm:
        from divla_drake.models.common.config_io import ConfigError

        decoder = cfg.decoder
        if action_norm == "mean_std" and decoder.clip_sample:
            # Standardized chunks spread past +-1: clip DDIM's clean-chunk estimate at 5 std.
            decoder = dataclasses.replace(decoder, clip_sample_range=max(decoder.clip_sample_range, 5.0))
        try:  # replace() re-runs the config's checks
            cfg = dataclasses.replace(cfg, decoder=decoder, action_norm=action_norm or cfg.action_norm,
                                      action_norm_per_step=cfg.action_norm_per_step or per_step_norm)
        except ConfigError as e:
            raise UsageError(f"--action-norm / --per-step-norm: {e}") from None
    names = [e.name for e in cfg.embodiments]
    emb_name = embodiment or names[0]
    if emb_name not in names and (init_model is None or keep_head):
        raise UsageError(f"--embodiment {emb_name!r} is not in config {cfg.name!r} "
                         f"({', '.join(names)}); pass --init CKPT to add it to a trained model")
    if action_frame is not None and action_frame not in ACTION_FRAMES:
        raise UsageError(f"--action-frame must be one of {', '.join(ACTION_FRAMES)}, got {action_frame!r}")
    if init_model is None and action_frame is not None:
        try:
            cfg.embodiments = tuple(dataclasses.replace(e, action_frame=action_frame)
                                    if e.name == emb_name else e for e in cfg.embodiments)
        except ValueError as e:
            raise UsageError(f"--action-frame {action_frame}: {e}") from None
    try:
        load_index(data)  # fail on bad data before anything is written to --out
    except DatasetError as e:
        raise UsageError(f"--data: {e}") from None
    out = Path(out)
    if resume and not (out / STATE_FILE).is_file():
        raise UsageError(f"--resume: {out / STATE_FILE} does not exist; train without --resume first")
    if not resume and (out / STATE_FILE).is_file():
        raise UsageError(f"{out} already holds a training run ({STATE_FILE}); pass --resume to continue "
                         f"it or choose another --out")
    check_out_dir(out)
    import torch
    from tqdm import tqdm

    from divla_drake.data.dataset import Collate, EpisodeDataset, StreamSampler
    from divla_drake.models.common.config_io import config_to_dict
    from divla_drake.models.common.normalization import Normalizer
    from divla_drake.models.divla.modeling import build_model

    # One thread by default: on a shared 2-core machine, 2 spin-waiting OpenMP threads made a
    # step ~16x slower (tests/models/conftest.py).
    torch.set_num_threads(threads)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    try:
        cameras = recorded_cameras(data) if init_model is not None else cfg.camera_names
        dataset = EpisodeDataset(data, image_size=cfg.image_size, camera_names=cameras,
                                 horizon=cfg.decoder.horizon, augment=augment, cache=cache,
                                 progress=progress)
    except DatasetError as e:
        raise UsageError(f"--data: {e}") from None
    sample = dataset[(0, 0)]  # a seeded key: the global RNG stays untouched
    if init_model is not None and not keep_head:
        from divla_drake.models.divla.adaptation import adapt_to_embodiment

        try:
            adapt_to_embodiment(init_model, emb_name, int(sample["actions"].shape[1]),
                                int(sample["state"].shape[0]), texts=dataset.texts(),
                                camera_names=cameras, action_frame=action_frame, seed=seed)
        except ValueError as e:
            raise UsageError(f"--init {init}: {e}") from None
        cfg = init_model.config
    elif keep_head and tuple(cameras) != cfg.camera_names:
        raise UsageError(f"--keep-head: the data's cameras {list(cameras)} are not the checkpoint's "
                         f"{list(cfg.camera_names)}; drop --keep-head to adapt to new views")
    emb = cfg.embodiment(emb_name)
    if sample["state"].shape[0] != emb.state_dim or sample["actions"].shape[1] != emb.action_dim:
        raise UsageError(f"data has state {sample['state'].shape[0]}-D and actions "
                         f"{sample['actions'].shape[1]}-D, but embodiment {emb.name!r} of config "
                         f"{cfg.name!r} wants {emb.state_dim} and {emb.action_dim}")
    from divla_drake.models.divla.configuration import TRAIN_CROP_AREA

    # Inference centre-crops each view to the scale of training's random crop.
    cfg.eval_crop_area = TRAIN_CROP_AREA if augment else 1.0
    warmup = min(500, steps // 20) if warmup_steps is None else int(warmup_steps)
    options = {"config": config_to_dict(cfg), "batch_size": batch_size, "steps": steps, "lr": lr,
               "weight_decay": weight_decay, "warmup_steps": warmup, "seed": seed,
               "grad_clip": grad_clip, "ema_power": ema_power, "augment": augment, "cache": cache,
               "init": None if init is None else str(Path(init).resolve()), "embodiment": emb.name,
               "diffusion_repeats": diffusion_repeats, "keep_head": keep_head,
               "vision_init": None if vision_init is None else str(Path(vision_init).resolve()),
               "freeze_vision": freeze_vision}
    saved = torch.load(out / STATE_FILE, weights_only=False) if resume else None
    if saved is not None:
        # Runs from before --init existed trained the config's first embodiment from scratch.
        old = {**_OLD_DEFAULTS, "embodiment": cfg.embodiments[0].name, **saved["options"]}
        old["config"] = _comparable(old["config"])
        new = {**options, "config": _comparable(options["config"])}
        changed = [k for k in _FIXED if old[k] != new[k]]
        if changed:
            was = ", ".join(f"{k}={old[k]!r}" for k in changed if k != "config")
            raise UsageError(f"--resume: {', '.join(changed)} differ from the run in {out}"
                             + (f" (it used {was})" if was else "") + "; pass the same values")
        if saved["data"] != dataset.fingerprint():
            raise UsageError(f"--resume: the data in {data} changed since {out} was trained (episodes or "
                             f"samples differ); resume with the same data or start a new --out")

    torch.manual_seed(seed)
    random.seed(seed)
    np.random.seed(seed)
    model = (init_model if init_model is not None
             else build_model(cfg, vocab_texts=dataset.texts())).to(device).train()
    if saved is not None and saved["tokenizer_words"] != getattr(model.tokenizer, "itos", None):
        raise UsageError(f"--resume: the tokenizer built from {data} differs from the saved one")
    vision_record = None
    if vision_init is not None:
        from divla_drake.pretrain_vision import load_vision

        # Before the optimizer is built: a frozen encoder's weights are not among its parameters.
        vision_record = load_vision(model, vision_init, freeze=freeze_vision)
    if not keep_head:  # a kept head goes on in the statistics it was trained with
        stats = dataset.normalization_stats(cfg.action_norm, cfg.state_norm, emb.action_frame,
                                            per_step=model.config.action_norm_per_step)
        model.set_normalization(emb.name, action=stats["action"], state=stats["state"])
    decay, no_decay = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            # Norms, biases and embeddings are not weight-decayed (Diffusion Policy / nanoGPT).
            (no_decay if p.ndim < 2 or "embed" in name or "norm" in name else decay).append(p)
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                                   {"params": no_decay, "weight_decay": 0.0}],
                                  lr=lr, betas=(0.95, 0.999), eps=1e-8)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, warmup, steps))
    ema_model = copy.deepcopy(model).eval().requires_grad_(False)
    noise_gen = torch.Generator(device=device).manual_seed(seed + 1)
    step, wall = 0, 0.0
    if saved is not None:
        model.load_state_dict(saved["model"])
        ema_model.load_state_dict(saved["ema"])
        model.normalizer = Normalizer.from_dict(saved["normalizer"])
        ema_model.normalizer = Normalizer.from_dict(saved["normalizer"])
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        step, wall = int(saved["step"]), float(saved["wall_time"])
        torch.set_rng_state(saved["rng"]["torch"])
        np.random.set_state(saved["rng"]["numpy"])
        random.setstate(saved["rng"]["python"])
        noise_gen.set_state(saved["rng"]["noise"])
    fingerprint = dataset.fingerprint()
    meta = {"config_name": cfg.name, "data": str(data), "n_episodes": len(dataset.episodes),
            "n_samples": len(dataset), "batch_size": batch_size, "steps": steps, "lr": lr,
            "seed": seed, "ema_power": ema_power, "embodiment": emb.name,
            **({"init": options["init"]} if init is not None else {}),
            **({"vision_init": vision_record} if vision_record is not None else {})}
    sampler = StreamSampler(len(dataset), batch_size, seed=seed, start=step * batch_size)
    loader = torch.utils.data.DataLoader(dataset, batch_sampler=sampler, num_workers=num_workers,
                                         collate_fn=Collate(model.tokenizer, cfg.max_text_len, emb.name),
                                         persistent_workers=num_workers > 0)

    log_path = out / LOG_FILE
    kept = read_log(log_path, step)  # drop rows logged after the checkpoint we resume from
    with log_path.open("w", newline="") as f:
        csv.DictWriter(f, LOG_FIELDS).writeheader()
        csv.DictWriter(f, LOG_FIELDS).writerows(kept)
    end = steps if stop_at is None else stop_at
    window: list[list[float]] = []
    start_step, wall_start = step, wall
    model.train()
    bar = tqdm(total=end, initial=step, desc=f"train {cfg.name}", unit="step", disable=not progress,
               file=sys.stderr)
    stop = StopOnInterrupt()
    t_last = time.perf_counter()  # wall_time counts data loading and steps, not checkpoint writes
    try:
        for batch in loader:
            if step >= end or stop.requested:
                break
            batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
            losses = model.compute_loss(batch, generator=noise_gen, diffusion_repeats=diffusion_repeats)
            lr_now = optimizer.param_groups[0]["lr"]
            optimizer.zero_grad(set_to_none=True)
            losses["loss"].backward()
            if grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
            optimizer.step()
            scheduler.step()
            step += 1
            d = ema_decay(step, ema_power)
            with torch.no_grad():
                for p_ema, p in zip(ema_model.parameters(), model.parameters()):
                    if p.requires_grad:  # a frozen tensor's EMA is itself (no float drift)
                        p_ema.mul_(d).add_(p.detach(), alpha=1.0 - d)
                for b_ema, b in zip(ema_model.buffers(), model.buffers()):
                    b_ema.copy_(b)
            now = time.perf_counter()
            wall, t_last = wall + now - t_last, now
            window.append([losses[k].item() for k in ("loss", "diffusion_loss", "ntp_loss")] + [lr_now])
            bar.update(1)
            if step % log_every == 0 or step == end:
                log_window(log_path, step, window, wall)
                bar.set_postfix_str(f"loss {window[-1][0]:.4f} diff {window[-1][1]:.4f} "
                                    f"ntp {window[-1][2]:.4f} lr {lr_now:.2e}"
                                    + (f" subgoal {losses['subgoal_loss'].item():.4f}"
                                       if cfg.subgoal_weight > 0 else ""))
                window = []
            if step % ckpt_every == 0 and step != end:
                _save(out, model, ema_model, optimizer, scheduler, noise_gen, step, options,
                      fingerprint, wall, meta)
                plot_losses(log_path, out / PLOT_FILE)
                t_last = time.perf_counter()
    finally:
        stop.restore()
        bar.close()
    if window:  # steps since the last row (an interrupted run)
        log_window(log_path, step, window, wall)
    if stop.requested:
        print(f"\ninterrupted: saving step {step}; continue with --resume", file=sys.stderr)
    _save(out, model, ema_model, optimizer, scheduler, noise_gen, step, options, fingerprint, wall, meta)
    plot_losses(log_path, out / PLOT_FILE)
    rows = read_log(log_path, step)
    ran = step - start_step
    summary = {"step": step, "steps": steps, "out": str(out), "n_samples": len(dataset),
               "n_episodes": len(dataset.episodes), "first": rows[0] if rows else None,
               "last": rows[-1] if rows else None,
               "s_per_step": round((wall - wall_start) / ran, 4) if ran else None}
    if not quiet:
        last = summary["last"]
        print(f"trained {cfg.name} to step {step}/{steps} on {len(dataset)} samples from "
              f"{len(dataset.episodes)} episodes"
              + (f", {summary['s_per_step']} s/step" if ran else "")
              + (f"; loss {last['loss']} (L_diff {last['diffusion_loss']}, L_ntp {last['ntp_loss']})"
                 if last else "")
              + f". EMA checkpoint: {out}; log: {log_path}; plot: {out / PLOT_FILE}")
    return summary


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.train", description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="directory written by divla_drake.collect")
    p.add_argument("--config", default="tiny", help="model config name (models/divla/configuration.py CONFIGS)")
    p.add_argument("--steps", type=int, required=True, help="total optimizer steps (sets the LR schedule)")
    p.add_argument("--out", required=True, help="checkpoint directory (EMA weights + training state)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=1e-4, help="peak learning rate (Diffusion Policy's 1e-4)")
    p.add_argument("--weight-decay", type=float, default=1e-6)
    p.add_argument("--warmup-steps", type=int, default=None, help="default: min(500, steps / 20)")
    p.add_argument("--no-reasoning-injection", action="store_true",
                   help="ablation without reasoning injection (config {name}-no-injection, Table 8)")
    p.add_argument("--baseline", default="divla", choices=BASELINES,
                   help="'dp' trains the Diffusion Policy baseline (config {name}-dp)")
    p.add_argument("--seed", type=int, default=0, help="weights, sampling order, augmentation, noise")
    p.add_argument("--ckpt-every", type=int, default=1000, help="checkpoint every K steps")
    p.add_argument("--log-every", type=int, default=10, help="CSV row every K steps (window means)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 suits a shared CPU)")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    p.add_argument("--cache", default="frames", choices=CACHE_FORMATS,
                   help="frame cache: decoded uint8 'frames' (fast, ~450 KiB per tick) or 'jpeg'")
    p.add_argument("--no-augment", action="store_true", help="no random crop / colour jitter")
    p.add_argument("--grad-clip", type=float, default=1.0, help="gradient-norm clip (0: off)")
    p.add_argument("--stop-at", type=int, default=None,
                   help="stop with a checkpoint at this step (continue later with --resume)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from this trained checkpoint (fast adaptation; its config is used)")
    p.add_argument("--embodiment", default=None,
                   help="robot head to train (default: the config's first); with --init it is "
                        "freshly initialised, e.g. --embodiment bimanual")
    p.add_argument("--action-frame", default=None, choices=ACTION_FRAMES,
                   help="what the trained head predicts: absolute joint targets, or targets relative "
                        "to the measured state (default: the config's, or with --init the "
                        "checkpoint's head; with --init the head is fresh, so either is allowed)")
    p.add_argument("--diffusion-repeats", type=int, default=1, metavar="M",
                   help="noise draws per sample for L_diff (the VLM pass is shared; MAR's diffusion "
                        "batch multiplier): less gradient noise for the price of M U-Net passes")
    p.add_argument("--keep-head", action="store_true",
                   help="with --init: keep the checkpoint's head and normalization for --embodiment "
                        "(a new schedule on top of a finished run) instead of a fresh head")
    p.add_argument("--prediction-type", default=None, choices=PREDICTION_TYPES,
                   help="what the U-Net regresses (default: the config's 'epsilon', as Diffusion "
                        "Policy); 'sample' predicts the clean chunk at every noise level, so the "
                        "loss is the action error itself")
    p.add_argument("--denoiser", default=None, choices=DENOISERS,
                   help="the action decoder's denoiser (default: the config's 'unet', Diffusion "
                        "Policy's 1D U-Net); 'mlp' is a residual MLP over the chunk, ~4x cheaper per "
                        "training step (models/divla/mlp_denoiser.py; bench decoder), as the privileged "
                        "policy's best runs used")
    p.add_argument("--subgoal-weight", type=float, default=None, metavar="W",
                   help="add W * L_subgoal to the loss (not in the paper; default 0): an MLP on the "
                        "decoder's condition regresses the targets at the end of the current "
                        "subtask, e.g. the pose above the object being grabbed. The CSV's loss "
                        "column includes it")
    p.add_argument("--state-dropout", type=float, default=None, metavar="P",
                   help="zero the decoder's state input for a fraction P of training samples (not "
                        "in the paper; default 0): against copying the demonstrations' motions from "
                        "the arm's pose without looking. 1: the state never reaches the network")
    p.add_argument("--action-norm", default=None, choices=NORM_MODES,
                   help="how a new model normalizes its action chunks (default: the config's, "
                        "min_max); mean_std also clips DDIM's estimate at 5 std instead of 1")
    p.add_argument("--per-step-norm", action="store_true",
                   help="action statistics per chunk step instead of per joint (not in the paper): "
                        "a relative chunk's first steps are millimetres, its last centimetres")
    p.add_argument("--vision-init", default=None, metavar="DIR",
                   help="start the vision encoder from `python -m divla_drake.pretrain_vision --out "
                        "DIR` (not in the paper: an encoder pretrained on the simulator's object "
                        "poses, standing in for the paper's pretrained SigLIP)")
    p.add_argument("--freeze-vision", action="store_true",
                   help="with --vision-init: keep the encoder fixed, as the paper keeps its own")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(args.data, config=args.config, steps=args.steps, out=args.out, resume=args.resume,
            batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
            warmup_steps=args.warmup_steps, no_injection=args.no_reasoning_injection,
            baseline=args.baseline, seed=args.seed, ckpt_every=args.ckpt_every,
            log_every=args.log_every, threads=args.threads, num_workers=args.num_workers,
            device=args.device, cache=args.cache, augment=not args.no_augment,
            grad_clip=args.grad_clip, stop_at=args.stop_at, init=args.init,
            embodiment=args.embodiment, action_frame=args.action_frame,
            prediction_type=args.prediction_type, denoiser=args.denoiser, subgoal_weight=args.subgoal_weight,
            state_dropout=args.state_dropout, action_norm=args.action_norm,
            per_step_norm=args.per_step_norm, diffusion_repeats=args.diffusion_repeats, keep_head=args.keep_head,
            vision_init=args.vision_init, freeze_vision=args.freeze_vision,
            progress=not args.no_progress)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

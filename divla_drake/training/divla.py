"""The DiVLA trainer: ``run(TrainConfig(...))``, or ``run(data, steps=N, out=CKPT, ...)``.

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

Several processes (``accelerate launch -m divla_drake.train ...``, or ``torchrun``) train one model
data-parallel through ``accelerate.Accelerator`` (divla_drake/training/parallel.py): ``--batch-size``
is the global batch, split over the processes and ``--grad-accum`` micro-steps; the result equals
one process's with the same batch and accumulation up to float rounding; only the main process
writes the directory. ``--mixed-precision bf16|fp16`` autocasts the loss's forward pass.

Fast adaptation (paper §3.1, §4.7): ``--init CKPT --embodiment bimanual`` starts from a trained
checkpoint instead of fresh weights, gives the named embodiment a freshly initialised head and
keeps every other weight (models/divla/adaptation.py: new words join the vocabulary, the camera slots
take the recorded cameras' names). The checkpoint's config is used; ``--config`` is ignored.

The run is four steps: the model config and data (``prepare``), the model and its optimizer
(``build``), the loop (``train_loop``) and the checkpoint (``save``).
"""

from __future__ import annotations

import copy
import dataclasses
import os
import random
import sys
from pathlib import Path

import numpy as np

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError, check_out_dir
from divla_drake.data.dataset import DatasetError, load_index, recorded_cameras
from divla_drake.training.common import (
    LOG_FILE,
    PLOT_FILE,
    StopOnInterrupt,
    TrainLog,
    adamw,
    changed_options,
    cosine_schedule,
    ema_update,
    plot_losses,
    read_log,
    save_state,
)
from divla_drake.training.divla_config import ADDED_LATER, MAY_CHANGE, TrainConfig, resolve_config

STATE_FILE = "train_state.pt"


@dataclasses.dataclass
class Prepared:
    """What ``prepare`` found: the model config to train, the dataset and the resumed state."""

    model_config: object  # the DiVLAConfig, after the flags (and --init's adaptation)
    init_model: object  # the --init checkpoint's model (adapted), or None
    emb: object  # the EmbodimentConfig of the trained head
    dataset: object  # the EpisodeDataset
    options: dict  # what train_state.pt keeps (TrainConfig.saved_options)
    saved: dict | None  # the train_state.pt a --resume continues


@dataclasses.dataclass
class RunState:
    """The trained model and everything that moves with it from step to step."""

    model: object
    ema_model: object
    optimizer: object
    scheduler: object
    noise_gen: object
    step: int = 0
    wall: float = 0.0
    accelerator: object = None  # the run's accelerate.Accelerator
    module: object = None  # parallel.LossForward(model), prepared (DDP across processes)
    prepared_optimizer: object = None  # the optimizer as accelerate wraps it (accumulation, fp16)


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


def model_config(c: TrainConfig):
    """The --init model (or None), the model config the flags make and the head's name."""
    init_model = _load_init(c.init) if c.init is not None else None
    cfg = init_model.config if init_model is not None else resolve_config(
        c.config, no_injection=c.no_injection, baseline=c.baseline)
    if c.prediction_type is not None:
        cfg.decoder = dataclasses.replace(cfg.decoder, prediction_type=c.prediction_type)
    if c.denoiser is not None:
        cfg.decoder = dataclasses.replace(cfg.decoder, denoiser=c.denoiser)
    if c.subgoal_weight is not None:
        cfg.subgoal_weight = float(c.subgoal_weight)
    if c.state_dropout is not None:
        cfg.decoder = dataclasses.replace(cfg.decoder, state_dropout=float(c.state_dropout))
    if c.action_norm is not None or c.per_step_norm:
        from divla_drake.models.common.config_io import ConfigError

        decoder = cfg.decoder
        if c.action_norm == "mean_std" and decoder.clip_sample:
            # Standardized chunks spread past +-1: clip DDIM's clean-chunk estimate at 5 std.
            decoder = dataclasses.replace(decoder, clip_sample_range=max(decoder.clip_sample_range, 5.0))
        try:  # replace() re-runs the config's checks
            cfg = dataclasses.replace(cfg, decoder=decoder, action_norm=c.action_norm or cfg.action_norm,
                                      action_norm_per_step=cfg.action_norm_per_step or c.per_step_norm)
        except ConfigError as e:
            raise UsageError(f"--action-norm / --per-step-norm: {e}") from None
    names = [e.name for e in cfg.embodiments]
    emb_name = c.embodiment or names[0]
    if emb_name not in names and (init_model is None or c.keep_head):
        raise UsageError(f"--embodiment {emb_name!r} is not in config {cfg.name!r} "
                         f"({', '.join(names)}); pass --init CKPT to add it to a trained model")
    if init_model is None and c.action_frame is not None:
        try:
            cfg.embodiments = tuple(dataclasses.replace(e, action_frame=c.action_frame)
                                    if e.name == emb_name else e for e in cfg.embodiments)
        except ValueError as e:
            raise UsageError(f"--action-frame {c.action_frame}: {e}") from None
    return init_model, cfg, emb_name


def _check_paths(c: TrainConfig) -> Path:
    """Fails on bad data, or an --out that does not fit --resume, before anything is written."""
    try:
        load_index(c.data)
    except DatasetError as e:
        raise UsageError(f"--data: {e}") from None
    out = Path(c.out)
    if c.resume and not (out / STATE_FILE).is_file():
        raise UsageError(f"--resume: {out / STATE_FILE} does not exist; train without --resume first")
    if not c.resume and (out / STATE_FILE).is_file():
        raise UsageError(f"{out} already holds a training run ({STATE_FILE}); pass --resume to continue "
                         f"it or choose another --out")
    check_out_dir(out)
    return out


def prepare(c: TrainConfig) -> Prepared:
    """The data step: the model config, the dataset (the --init model adapted to it) and, with
    --resume, the saved state, checked against them."""
    init_model, cfg, emb_name = model_config(c)
    out = _check_paths(c)
    import torch

    from divla_drake.data.dataset import EpisodeDataset
    from divla_drake.models.common.config_io import config_to_dict
    from divla_drake.models.divla.configuration import TRAIN_CROP_AREA

    # One thread by default: on a shared 2-core machine, 2 spin-waiting OpenMP threads made a
    # step ~16x slower (tests/models/conftest.py).
    torch.set_num_threads(c.threads)
    try:
        cameras = recorded_cameras(c.data) if init_model is not None else cfg.camera_names
        dataset = EpisodeDataset(c.data, image_size=cfg.image_size, camera_names=cameras,
                                 horizon=cfg.decoder.horizon, augment=c.augment, cache=c.cache,
                                 progress=c.progress)
    except DatasetError as e:
        raise UsageError(f"--data: {e}") from None
    sample = dataset[(0, 0)]  # a seeded key: the global RNG stays untouched
    if init_model is not None and not c.keep_head:
        from divla_drake.models.divla.adaptation import adapt_to_embodiment

        try:
            adapt_to_embodiment(init_model, emb_name, int(sample["actions"].shape[1]),
                                int(sample["state"].shape[0]), texts=dataset.texts(),
                                camera_names=cameras, action_frame=c.action_frame, seed=c.seed)
        except ValueError as e:
            raise UsageError(f"--init {c.init}: {e}") from None
        cfg = init_model.config
    elif c.keep_head and tuple(cameras) != cfg.camera_names:
        raise UsageError(f"--keep-head: the data's cameras {list(cameras)} are not the checkpoint's "
                         f"{list(cfg.camera_names)}; drop --keep-head to adapt to new views")
    emb = cfg.embodiment(emb_name)
    if sample["state"].shape[0] != emb.state_dim or sample["actions"].shape[1] != emb.action_dim:
        raise UsageError(f"data has state {sample['state'].shape[0]}-D and actions "
                         f"{sample['actions'].shape[1]}-D, but embodiment {emb.name!r} of config "
                         f"{cfg.name!r} wants {emb.state_dim} and {emb.action_dim}")
    # Inference centre-crops each view to the scale of training's random crop.
    cfg.eval_crop_area = TRAIN_CROP_AREA if c.augment else 1.0
    options = c.saved_options(config_to_dict(cfg), emb.name)
    saved = torch.load(out / STATE_FILE, weights_only=False) if c.resume else None
    if saved is not None:
        check_resume(saved, options, cfg, out)
        if saved["data"] != dataset.fingerprint():
            raise UsageError(f"--resume: the data in {c.data} changed since {out} was trained (episodes or "
                             f"samples differ); resume with the same data or start a new --out")
    return Prepared(cfg, init_model, emb, dataset, options, saved)


def check_resume(saved: dict, options: dict, cfg, out: Path) -> None:
    """Refuses a --resume whose options differ from the saved run's, naming each that differs."""
    # Runs from before --init existed trained the config's first embodiment from scratch.
    old = {"embodiment": cfg.embodiments[0].name, **saved["options"]}
    old["config"] = _comparable(old["config"])
    new = {**options, "config": _comparable(options["config"])}
    changed = changed_options(old, new, ADDED_LATER, ignore=MAY_CHANGE)
    if changed:
        was = ", ".join(f"{k}={old.get(k, ADDED_LATER.get(k))!r}" for k in changed if k != "config")
        raise UsageError(f"--resume: {', '.join(changed)} differ from the run in {out}"
                         + (f" (it used {was})" if was else "") + "; pass the same values")


def build(c: TrainConfig, p: Prepared, accelerator):
    """The model step: the model (seeded), its statistics, optimizer, schedule and EMA copy, and
    the state a --resume continues, prepared by ``accelerator``. Returns the RunState and the
    --vision-init record (or None)."""
    import torch

    from divla_drake.models.common.normalization import Normalizer
    from divla_drake.models.divla.modeling import build_model
    from divla_drake.training import parallel

    device = parallel.run_device(accelerator, c.device)
    torch.manual_seed(c.seed)
    random.seed(c.seed)
    np.random.seed(c.seed)
    cfg, saved = p.model_config, p.saved
    model = (p.init_model if p.init_model is not None
             else build_model(cfg, vocab_texts=p.dataset.texts())).to(device).train()
    if saved is not None and saved["tokenizer_words"] != getattr(model.tokenizer, "itos", None):
        raise UsageError(f"--resume: the tokenizer built from {c.data} differs from the saved one")
    vision_record = None
    if c.vision_init is not None:
        from divla_drake.training.vision import load_vision

        # Before the optimizer is built: a frozen encoder's weights are not among its parameters.
        vision_record = load_vision(model, c.vision_init, freeze=c.freeze_vision)
    if not c.keep_head:  # a kept head goes on in the statistics it was trained with
        stats = p.dataset.normalization_stats(cfg.action_norm, cfg.state_norm, p.emb.action_frame,
                                              per_step=model.config.action_norm_per_step)
        model.set_normalization(p.emb.name, action=stats["action"], state=stats["state"])
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if param.requires_grad:
            # Norms, biases and embeddings are not weight-decayed (Diffusion Policy / nanoGPT).
            (no_decay if param.ndim < 2 or "embed" in name or "norm" in name else decay).append(param)
    optimizer = adamw([{"params": decay, "weight_decay": c.weight_decay},
                       {"params": no_decay, "weight_decay": 0.0}], lr=c.lr, weight_decay=c.weight_decay)
    state = RunState(model, copy.deepcopy(model).eval().requires_grad_(False), optimizer,
              cosine_schedule(optimizer, c.warmup, c.steps),
              torch.Generator(device=device).manual_seed(c.seed + 1))
    if saved is not None:
        state.model.load_state_dict(saved["model"])
        state.ema_model.load_state_dict(saved["ema"])
        state.model.normalizer = Normalizer.from_dict(saved["normalizer"])
        state.ema_model.normalizer = Normalizer.from_dict(saved["normalizer"])
        state.optimizer.load_state_dict(saved["optimizer"])
        state.scheduler.load_state_dict(saved["scheduler"])
        state.step, state.wall = int(saved["step"]), float(saved["wall_time"])
        torch.set_rng_state(saved["rng"]["torch"])
        np.random.set_state(saved["rng"]["numpy"])
        random.setstate(saved["rng"]["python"])
        state.noise_gen.set_state(saved["rng"]["noise"])
    # Placed above already; every process starts from the same seeded weights.
    state.module, state.prepared_optimizer = parallel.prepare(accelerator, state.model, state.optimizer, saved)
    state.accelerator = accelerator
    return state, vision_record


def save(out: Path, run: RunState, options: dict, fingerprint: dict, meta: dict) -> None:
    """The save step: the EMA checkpoint, then the training state (atomically, last: it is what
    resumes)."""
    import torch

    from divla_drake.models.divla.checkpoint import save_checkpoint
    from divla_drake.training.parallel import scaler_state

    save_checkpoint(run.ema_model, out, metadata={"step": run.step, "weights": "ema", **meta})
    save_state(out / STATE_FILE, {
        "step": run.step, "samples_seen": run.step * options["batch_size"], "wall_time": run.wall,
        "model": run.model.state_dict(), "ema": run.ema_model.state_dict(),
        "optimizer": run.optimizer.state_dict(), "scheduler": run.scheduler.state_dict(),
        "normalizer": run.model.normalizer.to_dict(), "options": options, "data": fingerprint,
        "tokenizer_words": getattr(run.model.tokenizer, "itos", None),
        "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(),
                "python": random.getstate(), "noise": run.noise_gen.get_state()},
        "scaler": scaler_state(run.accelerator),
    })
    plot_losses(out / LOG_FILE, out / PLOT_FILE)


def train_loop(c: TrainConfig, p: Prepared, run: RunState, checkpoint) -> bool:
    """The loop step: trains ``run`` to --stop-at (or --steps), logging each window and calling
    ``checkpoint()`` every --ckpt-every steps. Returns whether Ctrl-C stopped it."""
    import torch

    from divla_drake.data.dataset import Collate, StreamSampler
    from divla_drake.training.parallel import (
        ShardedBatches,
        any_process,
        global_mean,
        optimizer_step,
        shard_of,
    )

    cfg, device, acc = p.model_config, run.noise_gen.device, run.accelerator
    shard = shard_of(acc)
    sampler = ShardedBatches(StreamSampler(len(p.dataset), c.batch_size, seed=c.seed,
                                           start=run.step * c.batch_size),
                             rank=shard.rank, world=shard.world, grad_accum=c.grad_accum)
    loader = torch.utils.data.DataLoader(p.dataset, batch_sampler=sampler, num_workers=c.num_workers,
                                         collate_fn=Collate(run.model.tokenizer, cfg.max_text_len, p.emb.name),
                                         persistent_workers=c.num_workers > 0)
    end = c.steps if c.stop_at is None else c.stop_at
    run.model.train()
    # wall_time counts data loading and steps, not checkpoint writes.
    log = TrainLog(Path(c.out), run.step, end, c.log_every, total=end, desc=f"train {cfg.name}",
                   progress=c.progress, wall=run.wall, write=acc.is_main_process)
    stop = StopOnInterrupt()
    micro = []  # this optimizer step's [loss, diffusion_loss, ntp_loss] per micro-step
    batches = iter(loader)
    if p.saved is not None:
        # The iterator drew its base seed from the global RNG, which a fresh run did before its
        # first step; a resumed run draws state dropout on from where the saved run stood.
        torch.set_rng_state(p.saved["rng"]["torch"])
    try:
        for batch in batches:
            if not micro and (run.step >= end or any_process(acc, stop.requested)):
                break
            batch = {k: v.to(device) if torch.is_tensor(v) else v for k, v in batch.items()}
            lr_now = run.optimizer.param_groups[0]["lr"]
            with acc.accumulate(run.module):
                losses = run.module(batch, generator=run.noise_gen, diffusion_repeats=c.diffusion_repeats,
                                    shard=shard)
                stepped = optimizer_step(acc, run.model, run.prepared_optimizer, run.scheduler,
                                         losses["loss"], c.grad_clip)
            micro.append(global_mean(acc, torch.stack(
                [losses[k].detach().float() for k in ("loss", "diffusion_loss", "ntp_loss")])))
            if not stepped:
                continue
            values, micro = (micro[0] if len(micro) == 1 else np.mean(micro, axis=0).tolist()), []
            run.step += 1
            ema_update(run.ema_model, run.model, run.step, c.ema_power)
            window = log.add(run.step, values + [lr_now])
            run.wall = log.wall
            if window is not None:
                log.bar.set_postfix_str(f"loss {window[-1][0]:.4f} diff {window[-1][1]:.4f} "
                                        f"ntp {window[-1][2]:.4f} lr {lr_now:.2e}"
                                        + (f" subgoal {losses['subgoal_loss'].item():.4f}"
                                           if cfg.subgoal_weight > 0 else ""))
            if run.step % c.ckpt_every == 0 and run.step != end:
                if acc.is_main_process:
                    checkpoint()
                log.pause()
    finally:
        stop.restore()
        log.close(run.step)
    return stop.requested


def run(spec: TrainConfig | str | Path, /, **options) -> dict:
    """Trains a model and writes the checkpoint directory ``out`` (module docstring).

    Args:
        spec: a TrainConfig, or the data directory with the TrainConfig's other fields as
            keyword ``options`` (``run(data, steps=..., out=...)``).

    Returns:
        A summary: ``step`` reached, ``first``/``last`` logged losses, ``s_per_step`` of this call,
        ``n_samples``, ``n_episodes``, ``out``.
    """
    c = spec if isinstance(spec, TrainConfig) else TrainConfig(data=spec, **options)
    if isinstance(spec, TrainConfig) and options:
        raise TypeError(f"run(TrainConfig) takes no other options, got {sorted(options)}")
    from divla_drake.training.parallel import start

    accelerator = start(mixed_precision=c.mixed_precision, grad_accum=c.grad_accum, device=c.device,
                        batch_size=c.batch_size)
    with accelerator.main_process_first():  # the main process builds the frame cache, the others read it
        p = prepare(c)
    state, vision_record = build(c, p, accelerator)
    out, cfg, dataset = Path(c.out), p.model_config, p.dataset
    fingerprint = dataset.fingerprint()
    meta = {"config_name": cfg.name, "data": str(c.data), "n_episodes": len(dataset.episodes),
            "n_samples": len(dataset), "batch_size": c.batch_size, "steps": c.steps, "lr": c.lr,
            "seed": c.seed, "ema_power": c.ema_power, "embodiment": p.emb.name,
            "grad_accum": c.grad_accum, "processes": accelerator.num_processes,
            "mixed_precision": accelerator.mixed_precision,
            **({"init": p.options["init"]} if c.init is not None else {}),
            **({"vision_init": vision_record} if vision_record is not None else {})}
    start_step, wall_start = state.step, state.wall
    interrupted = train_loop(c, p, state, lambda: save(out, state, p.options, fingerprint, meta))
    if accelerator.is_main_process:
        if interrupted:
            print(f"\ninterrupted: saving step {state.step}; continue with --resume", file=sys.stderr)
        save(out, state, p.options, fingerprint, meta)
    accelerator.wait_for_everyone()  # the others return once the checkpoint is complete
    return _summary(c, p, state.step, state.step - start_step, state.wall - wall_start,
                    quiet=c.quiet or not accelerator.is_main_process)


def _summary(c: TrainConfig, p: Prepared, step: int, ran: int, seconds: float, quiet: bool) -> dict:
    out, dataset = Path(c.out), p.dataset
    log_path = out / LOG_FILE
    rows = read_log(log_path, step)
    summary = {"step": step, "steps": c.steps, "out": str(out), "n_samples": len(dataset),
               "n_episodes": len(dataset.episodes), "first": rows[0] if rows else None,
               "last": rows[-1] if rows else None,
               "s_per_step": round(seconds / ran, 4) if ran else None}
    if not quiet:
        last = summary["last"]
        print(f"trained {p.model_config.name} to step {step}/{c.steps} on {len(dataset)} samples from "
              f"{len(dataset.episodes)} episodes"
              + (f", {summary['s_per_step']} s/step" if ran else "")
              + (f"; loss {last['loss']} (L_diff {last['diffusion_loss']}, L_ntp {last['ntp_loss']})"
                 if last else "")
              + f". EMA checkpoint: {out}; log: {log_path}; plot: {out / PLOT_FILE}")
    return summary

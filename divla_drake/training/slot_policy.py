"""The slot-policy ("privileged") trainer: ``run(SlotPolicyTrainConfig(...))``, or
``run(data, steps=N, out=CKPT, ...)``; its command line is ``python -m divla_drake.privileged``.

It learns from the same `collect` episodes as DiVLA, but instead of the views it sees the recorded
object poses (``/objects/poses``), one slot per object identity of the data, and the arm's tool
pose from the joint state's forward kinematics (models/baselines/slot_dp.py).

Training is AdamW with warmup and cosine decay and an EMA of the weights (DiVLA's,
training/divla.py), on the whole dataset held in memory (no images are read). Each step's batch
and noise come from a generator seeded by (seed, step), so ``--resume`` continues exactly.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError, check_out_dir
from divla_drake.training.common import (
    LOG_FILE,
    PLOT_FILE,
    TrainLog,
    adamw,
    changed_options,
    check_at_least_one,
    cosine_schedule,
    ema_update,
    load_init_weights,
    plot_losses,
    save_state,
)
from divla_drake.training.slot_arrays import build_arrays

STATE_FILE = "train_state.pt"
ENCODERS = ("mlp", "lm")


@dataclasses.dataclass
class SlotPolicyTrainConfig:
    """Every option of a slot-policy training run (``python -m divla_drake.privileged``; its
    flags' help says more). The checks that need no data run here and raise UsageError."""

    data: str | Path  # a divla_drake.collect directory
    steps: int  # total optimizer steps (sets the LR schedule)
    out: str | Path  # checkpoint directory
    resume: bool = False  # continue the run in ``out`` exactly
    batch_size: int = 256  # the global batch of one optimizer step (all processes, all micro-steps)
    grad_accum: int = 1  # micro-steps per optimizer step
    mixed_precision: str | None = None  # "no", "fp16" (GPU), "bf16"; None: accelerate's (launch flag)
    device: str | None = None  # None: accelerate's (this process's GPU, else the CPU)
    lr: float = 1e-4
    warmup_steps: int = 200
    weight_decay: float = 1e-6
    ema_power: float = 0.75  # the EMA warmup's power (training/common.py ema_decay)
    seed: int = 0  # weights, batches and noise
    ckpt_every: int = 1000
    log_every: int = 50
    threads: int = 2
    hidden_dim: int = 256
    action_norm: str = "min_max"  # how the action chunks are normalized (min_max: DiVLA's)
    per_step_norm: bool = False  # statistics per chunk step, not pooled over the chunk
    velocity: bool = False  # joint velocities in the observation (scaled by their std in the data)
    slot_order: str = "nearest"  # "nearest" the tool first, or "identity" (PrivilegedConfig)
    action_space: str = "joint"  # chunk rows: "joint" targets, or "tcp" tool poses (IK at run time)
    denoiser: str = "unet"  # Diffusion Policy's 1D U-Net, or "mlp" (models/divla/mlp_denoiser.py)
    hide_sorted: bool = False  # objects in the sorting box read as absent
    encoder: str = "mlp"  # "mlp": the privileged policy; "lm": DiVLA over object tokens
    reasoning_injection: bool = True  # with encoder "lm": False is the ablation
    slot_skip: bool = False  # with encoder "lm": the decoder also reads the slots
    init: str | Path | None = None  # start from this checkpoint's weights (fresh optimizer)
    # An encoder directory (python -m divla_drake.encoder): observe its cached image tokens of the
    # views instead of object slots, i.e. train the pixel DiVLA (models/baselines/pixel_divla.py).
    tokens: str | Path | None = None
    token_fourier: int = 0  # with tokens: Fourier bands of each token's (u, v) (PrivilegedConfig)
    subgoal_weight: float = 0.0  # the training-only subgoal head's weight (PrivilegedConfig; 0: none)
    token_pointer: bool = False  # with tokens and encoder "lm": the pointer skip (ObjectLMConfig)
    pointer_values: str = "token"  # with token_pointer: what it hands on (ObjectLMConfig.pointer_values)
    pointer_subgoal: bool = False  # the subgoal head reads the pointer (ObjectLMConfig.pointer_subgoal)
    pointer_target_weight: float = 0.0  # the pointer's attention loss (ObjectLMConfig.pointer_target_weight)
    pointer_yaw_weight: float = 0.0  # the pointer's yaw-map loss (ObjectLMConfig.pointer_yaw_weight)
    stop_at: int | None = None  # end this call at that step of the schedule (resume later)
    progress: bool = True  # show the progress bar

    def __post_init__(self):
        for flag, name, allowed in (("encoder", "encoder", ENCODERS),
                                    ("action-norm", "action_norm", ("min_max", "mean_std")),
                                    ("slot-order", "slot_order", ("nearest", "identity")),
                                    ("action-space", "action_space", ("joint", "tcp")),
                                    ("denoiser", "denoiser", ("unet", "mlp"))):
            if getattr(self, name) not in allowed:
                raise UsageError(f"--{flag} must be one of {allowed}, got {name}={getattr(self, name)!r}")
        if self.encoder == "mlp" and not self.reasoning_injection:
            raise UsageError("--no-reasoning-injection needs --encoder lm (the MLP encoder has no reasoning)")
        if self.encoder == "mlp" and self.slot_skip:
            raise UsageError("--slot-skip needs --encoder lm (the MLP encoder already reads the slots)")
        if self.tokens is not None and self.hide_sorted:
            raise UsageError("--tokens observes the views' image tokens: --hide-sorted does not apply (nothing "
                             "is hidden from a policy that sees only the views)")
        if self.token_fourier and self.tokens is None:
            raise UsageError("--token-fourier encodes image tokens' coordinates: it needs --tokens")
        if self.token_pointer and (self.tokens is None or self.encoder != "lm"):
            raise UsageError("--token-pointer attends over image tokens from the LM's action tokens: it needs "
                             "--tokens and --encoder lm")
        if (self.pointer_values != "token" or self.pointer_subgoal or self.pointer_target_weight
                or self.pointer_yaw_weight) and not self.token_pointer:
            raise UsageError("--pointer-values, --pointer-subgoal, --pointer-target-weight and --pointer-yaw-weight "
                             "shape the pointer: they need --token-pointer")
        for flag, w in (("target", self.pointer_target_weight), ("yaw", self.pointer_yaw_weight)):
            if not w >= 0:
                raise UsageError(f"--pointer-{flag}-weight must be >= 0, got {w!r}")
        if self.pointer_yaw_weight and self.pointer_values != "geometry_yaw":
            raise UsageError("--pointer-yaw-weight teaches the pointer's yaw map: it needs --pointer-values geometry_yaw")
        if self.pointer_subgoal and not self.subgoal_weight > 0:  # (values: ObjectLMConfig checks them)
            raise UsageError("--pointer-subgoal feeds the subgoal head from the pointer: it needs --subgoal-weight > 0")
        if self.token_fourier < 0:
            raise UsageError(f"--token-fourier must be >= 0, got {self.token_fourier}")
        if self.encoder == "lm" and self.slot_order != "nearest":
            raise UsageError("--encoder lm reads one token per slot: it needs --slot-order nearest")
        check_at_least_one(self, ("steps", "batch_size", "grad_accum", "ckpt_every", "log_every", "threads"))
        if not self.lr > 0:
            raise UsageError(f"--lr must be > 0, got lr={self.lr!r}")
        if not self.subgoal_weight >= 0:
            raise UsageError(f"--subgoal-weight must be >= 0, got {self.subgoal_weight!r}")
        if self.subgoal_weight > 0 and self.per_step_norm:
            raise UsageError("--subgoal-weight has no per-step statistics for its single row: drop --per-step-norm")

    def saved_options(self) -> dict:
        """The options train_state.pt and meta.json keep; a resumed run must give the same."""
        return {"data": str(Path(self.data).resolve()), "steps": self.steps, "batch_size": self.batch_size,
                "lr": self.lr, "warmup_steps": self.warmup_steps, "weight_decay": self.weight_decay,
                "ema_power": self.ema_power, "seed": self.seed, "hidden_dim": self.hidden_dim,
                "action_norm": self.action_norm, "per_step_norm": self.per_step_norm, "velocity": self.velocity,
                "slot_order": self.slot_order, "action_space": self.action_space, "denoiser": self.denoiser,
                "hide_sorted": self.hide_sorted, "encoder": self.encoder,
                "reasoning_injection": self.reasoning_injection, "slot_skip": self.slot_skip,
                "init": None if self.init is None else str(Path(self.init).resolve()),
                "tokens": None if self.tokens is None else str(Path(self.tokens).resolve()),
                "token_fourier": self.token_fourier, "grad_accum": self.grad_accum,
                "subgoal_weight": self.subgoal_weight, "token_pointer": self.token_pointer,
                "pointer_values": self.pointer_values, "pointer_subgoal": self.pointer_subgoal,
                "pointer_target_weight": self.pointer_target_weight, "pointer_yaw_weight": self.pointer_yaw_weight}


def added_later() -> dict:
    """The one table of options added after runs were saved, with the value such a run was
    trained with. Runs from before --slot-order / --action-space / --denoiser had what their
    checkpoints load with (models' table of config fields added later)."""
    from divla_drake.models.baselines.slot_config import PrivilegedConfig
    from divla_drake.models.common.config_io import ADDED_LATER
    from divla_drake.models.divla.configuration import DecoderConfig

    legacy = {k: ADDED_LATER[(PrivilegedConfig, k)] for k in ("slot_order", "action_space")}
    legacy["denoiser"] = ADDED_LATER[(DecoderConfig, "denoiser")]
    legacy.update(hide_sorted=False, encoder="mlp", reasoning_injection=True, slot_skip=False, init=None,
                  tokens=None, token_fourier=0, grad_accum=1, subgoal_weight=0.0, token_pointer=False,
                  pointer_values="token", pointer_subgoal=False, pointer_target_weight=0.0,
                  pointer_yaw_weight=0.0)
    return legacy


@dataclasses.dataclass
class SlotRun:
    """The model being trained and what moves with it from step to step."""

    model: object
    ema: object
    optimizer: object  # as accelerate wraps it (parallel.prepare); its state_dict is the optimizer's
    scheduler: object
    text: dict | None  # encoder "lm": each distinct (instruction, reasoning) pair tokenized once
    step: int = 0
    wall: float = 0.0
    accelerator: object = None  # the run's accelerate.Accelerator (training/parallel.py)
    module: object = None  # parallel.LossForward(model), prepared (DDP across processes)


def prepare(c: SlotPolicyTrainConfig):
    """The data step: --out checked, the saved state of a --resume (its options checked), the
    arrays and the model config (the saved one on --resume, else model_config's)."""
    import torch

    out = Path(c.out)
    check_out_dir(out)
    state_path = out / STATE_FILE
    if state_path.is_file() and not c.resume:
        raise UsageError(f"{out} already holds a training run ({STATE_FILE}); pass --resume to continue "
                         f"it or choose another --out")
    if c.resume and not state_path.is_file():
        raise UsageError(f"--resume: {out} has no {STATE_FILE} to resume from; drop --resume to start")
    torch.set_num_threads(c.threads)
    saved = torch.load(state_path, weights_only=False) if c.resume else None
    options = c.saved_options()
    config = None
    if saved is not None:
        legacy = added_later()
        changed = changed_options(saved["options"], options, legacy)
        if changed:
            diff = {k: (saved["options"].get(k, legacy.get(k)), options[k]) for k in changed}
            raise UsageError(f"--resume with different options than the run in {out}: {diff} (saved, given)")
        from divla_drake.models.baselines.slot_config import PrivilegedConfig
        from divla_drake.models.common.config_io import from_dict

        config = from_dict(PrivilegedConfig, saved["config"], "")
    absent_region = None
    from divla_drake.training.category_encoder import load_token_cache

    tokens = None if c.tokens is None else load_token_cache(c.data, c.tokens)
    if config is None:
        from divla_drake.policies.slot_policy import sorted_region

        absent_region = sorted_region() if c.hide_sorted else None
        arrays = build_arrays(c.data, 16, progress=c.progress, velocity_scale="data" if c.velocity else None,
                              action_space=c.action_space, absent_region=absent_region, tokens=tokens)
    else:
        arrays = build_arrays(c.data, config.decoder.horizon, config.identities, progress=c.progress,
                              velocity_scale=config.velocity_scale, action_space=config.action_space,
                              absent_region=config.absent_region, tokens=tokens)
    if saved is not None and saved["fingerprint"] != arrays["fingerprint"]:
        raise UsageError(f"--resume: the data in {c.data} changed since the run in {out} started")
    if config is None:
        config = model_config(c, arrays, absent_region)
    return saved, options, config, arrays


def model_config(c: SlotPolicyTrainConfig, arrays: dict, absent_region):
    """The PrivilegedConfig of a new run."""
    from divla_drake.models.baselines.slot_config import ObjectLMConfig, PrivilegedConfig
    from divla_drake.models.baselines.tcp import TCP_DIM
    from divla_drake.models.divla.configuration import DecoderConfig, EmbodimentConfig

    # Standardized chunks spread past +-1: clip DDIM's clean-chunk estimate at 5 std instead.
    decoder = DecoderConfig(prediction_type="sample", denoiser=c.denoiser,
                            clip_sample_range=1.0 if c.action_norm == "min_max" else 5.0)
    return PrivilegedConfig(identities=tuple(arrays["identities"]), hidden_dim=c.hidden_dim,
                            decoder=decoder, action_norm=c.action_norm,
                            action_norm_per_step=c.per_step_norm,
                            velocity_scale=arrays["velocity_scale"], slot_order=c.slot_order,
                            action_space=c.action_space,
                            absent_region=absent_region, image_tokens=arrays["image_tokens"],
                            token_fourier=c.token_fourier, subgoal_weight=c.subgoal_weight,
                            lm=ObjectLMConfig(reasoning_injection=c.reasoning_injection, slot_skip=c.slot_skip,
                                              token_pointer=c.token_pointer,
                                              pointer_values=c.pointer_values, pointer_subgoal=c.pointer_subgoal,
                                              pointer_target_weight=c.pointer_target_weight,
                                              pointer_yaw_weight=c.pointer_yaw_weight)
                            if c.encoder == "lm" else None,
                            **({"embodiment": EmbodimentConfig("franka", TCP_DIM, TCP_DIM, action_frame="relative")}
                               if c.action_space == "tcp" else {}))


def build_model(config, arrays: dict):
    """The model (torch's RNG seeded before) with its statistics, and its EMA copy; for the
    object-token DiVLA also the tokenized texts."""
    import torch

    from divla_drake.models.baselines.slot_dp import SlotDiffusionPolicy

    text = None
    if config.lm is not None:
        from divla_drake.models.baselines.object_divla import ObjectDiVLA, clone_for_ema
        from divla_drake.models.baselines.pixel_divla import PixelDiVLA
        from divla_drake.models.common.tokenizer import WordTokenizer, collate_text

        # The same data builds the same vocabulary (WordTokenizer.build is deterministic), so a
        # resumed run needs no saved tokenizer; each distinct text is tokenized once.
        tokenizer = WordTokenizer.build(arrays["instruction"] + arrays["reasoning"])
        pairs = sorted(set(zip(arrays["instruction"], arrays["reasoning"])))
        row = {pair: i for i, pair in enumerate(pairs)}
        text = collate_text(tokenizer, [a for a, _ in pairs], [b for _, b in pairs],
                            max_len=config.lm.max_text_len, add_eos=True)
        text["row"] = torch.tensor([row[pair] for pair in zip(arrays["instruction"], arrays["reasoning"])])
        model = PixelDiVLA(config, tokenizer) if config.image_tokens is not None else ObjectDiVLA(config, tokenizer)
    else:
        model = SlotDiffusionPolicy(config)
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
        ema = SlotDiffusionPolicy(config).eval().requires_grad_(False)
        ema.load_state_dict(model.state_dict())
        ema.normalizer = model.normalizer
    return model, ema, text


def build(c: SlotPolicyTrainConfig, config, arrays: dict, saved: dict | None, accelerator) -> SlotRun:
    """The model step: the seeded model, optimizer and schedule (--init or saved state), prepared."""
    import torch

    from divla_drake.training import parallel

    device = parallel.run_device(accelerator, c.device)
    torch.manual_seed(c.seed)
    model, ema, text = build_model(config, arrays)
    model.to(device), ema.to(device)
    optimizer = adamw(model.parameters(), lr=c.lr, weight_decay=c.weight_decay)
    run = SlotRun(model, ema, optimizer, cosine_schedule(optimizer, c.warmup_steps, c.steps), text, accelerator=accelerator)
    if saved is None and c.init is not None:
        load_init_weights(model, ema, c.init)
    if saved is not None:
        model.load_state_dict(saved["model"])
        ema.load_state_dict(saved["ema"])
        optimizer.load_state_dict(saved["optimizer"])
        run.scheduler.load_state_dict(saved["scheduler"])
        run.step, run.wall = saved["step"], saved["wall_time"]
    run.module, run.optimizer = parallel.prepare(accelerator, model, optimizer, saved)
    return run


def save(out: Path, run: SlotRun, config, arrays: dict, options: dict) -> None:
    """The save step: the EMA checkpoint, then the training state (atomically, last)."""
    from divla_drake.models.baselines.checkpoint import save_privileged
    from divla_drake.models.common.config_io import config_to_dict
    from divla_drake.training.parallel import scaler_state

    meta = {"data": options["data"], "samples": len(arrays["obs"]), "identities": arrays["identities"]}
    save_privileged(run.ema, out, metadata={"step": run.step, "weights": "ema",
                                            "wall_time_s": round(run.wall, 1), **meta, "options": options})
    save_state(out / STATE_FILE, {
        "step": run.step, "wall_time": run.wall, "options": options, "config": config_to_dict(config),
        "fingerprint": arrays["fingerprint"], "model": run.model.state_dict(), "ema": run.ema.state_dict(),
        "optimizer": run.optimizer.state_dict(), "scheduler": run.scheduler.state_dict(),
        "scaler": scaler_state(run.accelerator)})


def train_loop(c: SlotPolicyTrainConfig, run: SlotRun, arrays: dict, checkpoint) -> None:
    """The loop step: trains ``run`` to --stop-at (or --steps), logging each window and calling
    ``checkpoint()`` every --ckpt-every steps and at the end."""
    import torch

    from divla_drake.policies.slot_policy import trim_left_pad
    from divla_drake.training.parallel import shard_of, train_step

    keys = ("obs", "state", "actions", "action_is_pad") + (("subgoal",) if c.subgoal_weight > 0 else ()) \
        + (("pointer_target",) if c.pointer_target_weight > 0 or c.pointer_yaw_weight > 0 else ()) \
        + (("pointer_yaw",) if c.pointer_yaw_weight > 0 else ())
    tensors = {k: torch.from_numpy(np.ascontiguousarray(arrays[k])) for k in keys}
    n, text, model, acc, device = len(tensors["obs"]), run.text, run.model, run.accelerator, next(run.model.parameters()).device

    def batch_of(rows):
        batch = {k: v[rows] for k, v in tensors.items()}
        if text is not None:
            batch.update(trim_left_pad({k: text[k][text["row"][rows]] for k in ("input_ids", "attention_mask", "labels")}))
        return {k: v.to(device) for k, v in batch.items()}

    model.train()
    end = c.steps if c.stop_at is None else min(c.stop_at, c.steps)
    log = TrainLog(Path(c.out), run.step, end, c.log_every, total=c.steps, desc="privileged",
                   progress=c.progress, wall=run.wall, write=acc.is_main_process)
    while run.step < end:
        gen = torch.Generator().manual_seed(c.seed * 1_000_003 + run.step)
        idx = torch.randint(0, n, (c.batch_size,), generator=gen)  # the global batch; on a CPU the noise follows
        noise = gen if device.type == "cpu" else torch.Generator(device).manual_seed(c.seed * 1_000_003 + run.step)
        value, diff, ntp = train_step(acc, run.module, run.optimizer, run.scheduler, idx, batch_of, shard=shard_of(acc),
                                      grad_accum=c.grad_accum, grad_clip=1.0, generator=noise)
        if not math.isfinite(value):
            raise RuntimeError(f"the loss is {value} at step {run.step}; lower --lr")
        run.step += 1
        ema_update(run.ema, model, run.step, c.ema_power)  # slot policies have no buffers
        window = log.add(run.step, [value, diff, ntp, run.scheduler.get_last_lr()[0]])
        run.wall = log.wall
        if window is not None:
            log.bar.set_postfix(L_diff=f"{np.mean([w[1] for w in window]):.4f}",
                                **({"L_ntp": f"{np.mean([w[2] for w in window]):.4f}"} if text is not None else {}))
        if (run.step % c.ckpt_every == 0 or run.step == end) and acc.is_main_process:
            checkpoint()
            log.pause()  # wall_time counts the steps, not the checkpoint writes
    log.close(run.step)


def run(spec: SlotPolicyTrainConfig | str | Path, /, **options) -> Path:
    """Trains a privileged policy into the checkpoint directory ``out``.

    ``encoder="lm"`` trains DiVLA over object tokens instead (models/baselines/object_divla.py: reasoning
    generation, action tokens, reasoning injection unless ``reasoning_injection=False``; the loss
    L_diff + 10 L_ntp), on the expert's subtask phrases; ``slot_skip`` lets its decoder also read
    the slots through the MLP encoder (ObjectLMConfig.slot_skip).

    ``init``: start from the weights of that checkpoint (same options; parameters it lacks, such
    as a newer model's, keep their fresh initialisation), with a fresh optimizer and schedule.
    ``stop_at`` ends this call at that step of the ``steps``-long schedule (resume later).

    Args:
        spec: a SlotPolicyTrainConfig, or the data directory with its other fields as keyword
            ``options`` (``run(data, steps=..., out=...)``).
    """
    c = spec if isinstance(spec, SlotPolicyTrainConfig) else SlotPolicyTrainConfig(data=spec, **options)
    if isinstance(spec, SlotPolicyTrainConfig) and options:
        raise TypeError(f"run(SlotPolicyTrainConfig) takes no other options, got {sorted(options)}")
    from divla_drake.training.parallel import start

    accelerator = start(mixed_precision=c.mixed_precision, grad_accum=c.grad_accum, device=c.device, batch_size=c.batch_size)
    with accelerator.main_process_first():
        saved, saved_options, config, arrays = prepare(c)
    state = build(c, config, arrays, saved, accelerator)
    out = Path(c.out)
    train_loop(c, state, arrays, lambda: save(out, state, config, arrays, saved_options))
    if accelerator.is_main_process:
        plot_losses(out / LOG_FILE, out / PLOT_FILE)
        print(f"privileged policy: {state.step} steps, {len(arrays['obs'])} samples, "
              f"{len(arrays['identities'])} identities; checkpoint {out}; log {out / LOG_FILE}")
    accelerator.wait_for_everyone()
    return out

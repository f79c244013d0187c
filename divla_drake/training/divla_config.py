"""The DiVLA trainer's options (training/divla.py) as one typed config, checked when it is built,
and the model config they name (resolve_config, which pretraining the vision encoder shares)."""

from __future__ import annotations

import copy
import dataclasses
from pathlib import Path
from typing import TYPE_CHECKING

from divla_drake.cli import UsageError
from divla_drake.data.dataset import CACHE_FORMATS
from divla_drake.training.common import MIXED_PRECISION, check_at_least_one

if TYPE_CHECKING:
    from divla_drake.models.divla.configuration import DiVLAConfig

BASELINES = ("divla", "dp")
# models.divla.configuration.ACTION_FRAMES, PREDICTION_TYPES and DENOISERS, without importing torch.
ACTION_FRAMES = ("absolute", "relative")
PREDICTION_TYPES = ("epsilon", "sample")
DENOISERS = ("unet", "mlp")
NORM_MODES = ("min_max", "mean_std")

# The one table of resumed-run options added after runs were saved: the value a run saved before
# the option existed was trained with. A saved run's "embodiment" is missing too: such runs
# trained the config's first embodiment from scratch (divla.check_resume fills it in).
ADDED_LATER = {"init": None, "diffusion_repeats": 1, "keep_head": False, "vision_init": None,
               "freeze_vision": False, "grad_accum": 1, "mixed_precision": None}
# Saved options a resumed run may change: both cache formats give the same pixels; a run may move
# to a machine with another precision (e.g. bf16 on GPUs, fp32 on a CPU).
MAY_CHANGE = ("cache", "mixed_precision")


@dataclasses.dataclass
class TrainConfig:
    """Every option of a DiVLA training run (``python -m divla_drake.train``; its flags' help says
    more). The checks that need no data or checkpoint run here and raise UsageError."""

    data: str | Path  # directory written by divla_drake.collect
    steps: int  # total optimizer steps (sets the LR schedule)
    out: str | Path  # checkpoint directory (EMA weights + training state)
    config: str | DiVLAConfig = "tiny"  # model config name (models/divla/configuration.py CONFIGS), or a DiVLAConfig
    resume: bool = False  # continue the run in ``out`` exactly
    batch_size: int = 16  # the global batch of one optimizer step (all processes, all micro-steps)
    grad_accum: int = 1  # micro-steps per optimizer step (each batch_size / (processes * grad_accum))
    mixed_precision: str | None = None  # "no", "fp16" (GPU), "bf16"; None: accelerate's (launch flag)
    lr: float = 1e-4  # peak learning rate (Diffusion Policy's 1e-4)
    weight_decay: float = 1e-6
    warmup_steps: int | None = None  # None: min(500, steps / 20)
    no_injection: bool = False  # the Table 8 ablation (config {name}-no-injection)
    baseline: str = "divla"  # "dp": the Diffusion Policy baseline (config {name}-dp)
    seed: int = 0  # weights, sampling order, augmentation, noise
    ckpt_every: int = 1000  # checkpoint every K steps
    log_every: int = 10  # CSV row every K steps (window means)
    threads: int = 1  # torch threads (1 suits a shared CPU)
    num_workers: int = 0  # DataLoader worker processes
    device: str | None = None  # None: cuda if available, else cpu
    cache: str = "frames"  # frame cache format (data/dataset.py CACHE_FORMATS)
    augment: bool = True  # random crop / colour jitter
    grad_clip: float = 1.0  # gradient-norm clip (0: off)
    ema_power: float = 0.75  # the EMA warmup's power (training/common.py ema_decay)
    stop_at: int | None = None  # stop with a checkpoint at this step (continue with resume)
    init: str | Path | None = None  # start from this trained checkpoint (fast adaptation)
    embodiment: str | None = None  # the head to train (None: the config's first)
    action_frame: str | None = None  # what the trained head predicts (None: the config's)
    diffusion_repeats: int = 1  # noise draws per sample for L_diff
    keep_head: bool = False  # with init: keep the checkpoint's head and normalization
    prediction_type: str | None = None  # what the U-Net regresses (None: the config's)
    denoiser: str | None = None  # the action decoder's denoiser (None: the config's)
    subgoal_weight: float | None = None  # weight of L_subgoal (None: the config's, 0)
    state_dropout: float | None = None  # fraction of samples without the state (None: config's)
    vision_init: str | Path | None = None  # a `pretrain_vision --out DIR` encoder to start from
    freeze_vision: bool = False  # with vision_init: keep the encoder fixed
    action_norm: str | None = None  # how a new model normalizes its chunks (None: the config's)
    per_step_norm: bool = False  # action statistics per chunk step instead of per joint
    progress: bool = True  # show the progress bar
    quiet: bool = False  # no closing summary line

    def __post_init__(self):
        check_at_least_one(self, ("steps", "batch_size", "grad_accum", "ckpt_every", "log_every", "threads"))
        if not self.lr > 0:
            raise UsageError(f"--lr must be > 0, got {self.lr}")
        if self.diffusion_repeats < 1:
            raise UsageError(f"--diffusion-repeats must be >= 1, got {self.diffusion_repeats}")
        if self.stop_at is not None and not 0 < self.stop_at <= self.steps:
            raise UsageError(f"--stop-at must be in [1, --steps={self.steps}], got {self.stop_at}")
        for flag, name, allowed in (("cache", "cache", CACHE_FORMATS),
                                    ("mixed-precision", "mixed_precision", MIXED_PRECISION),
                                    ("prediction-type", "prediction_type", PREDICTION_TYPES),
                                    ("denoiser", "denoiser", DENOISERS),
                                    ("action-norm", "action_norm", NORM_MODES),
                                    ("action-frame", "action_frame", ACTION_FRAMES)):
            value = getattr(self, name)
            if value is not None and value not in allowed:
                raise UsageError(f"--{flag} must be one of {', '.join(allowed)}, got {value!r}")
        if self.subgoal_weight is not None and not self.subgoal_weight >= 0:
            raise UsageError(f"--subgoal-weight must be >= 0, got {self.subgoal_weight}")
        if self.state_dropout is not None and not 0.0 <= self.state_dropout <= 1.0:
            raise UsageError(f"--state-dropout must be in [0, 1], got {self.state_dropout}")
        self._check_combinations()

    def _check_combinations(self) -> None:
        """Options that contradict each other."""
        if self.keep_head and self.init is None:
            raise UsageError("--keep-head keeps the head of an --init checkpoint; pass --init CKPT")
        if self.keep_head and self.action_frame is not None:
            raise UsageError("--keep-head trains the checkpoint's head as it is, in its action frame; "
                             "drop --action-frame (or drop --keep-head for a fresh head)")
        if self.init is not None:
            if self.prediction_type is not None:
                raise UsageError("--prediction-type sets what the shared U-Net of a new model predicts; "
                                 "an --init checkpoint keeps its own (drop one of them)")
            if self.denoiser is not None:
                raise UsageError("--denoiser sets a new model's action decoder; an --init checkpoint "
                                 "keeps its own (drop one of them)")
            if self.subgoal_weight is not None:
                raise UsageError("--subgoal-weight adds a head to a new model; an --init checkpoint "
                                 "keeps its own loss (drop one of them)")
            if self.state_dropout is not None:
                raise UsageError("--state-dropout sets how a new model's decoder sees the state; an "
                                 "--init checkpoint keeps its own (drop one of them)")
            if self.no_injection or self.baseline != "divla":
                raise UsageError("--init takes the model from the checkpoint; drop "
                                 "--no-reasoning-injection and --baseline")
            if self.action_norm is not None or self.per_step_norm:
                raise UsageError("--action-norm and --per-step-norm set a new model's statistics; an "
                                 "--init checkpoint keeps its own (drop one of them)")
            if self.vision_init is not None:
                raise UsageError("--init already brings its encoder; drop --vision-init (or --init)")
        if self.freeze_vision and self.vision_init is None:
            raise UsageError("--freeze-vision keeps a pretrained encoder fixed; pass --vision-init DIR "
                             "(written by python -m divla_drake.pretrain_vision)")

    @property
    def warmup(self) -> int:
        """The warmup steps of the learning-rate schedule."""
        return min(500, self.steps // 20) if self.warmup_steps is None else int(self.warmup_steps)

    def saved_options(self, model_config: dict, embodiment: str) -> dict:
        """The options train_state.pt keeps, as a resumed run compares them (divla.check_resume):
        the model config as trained (after the flags and adaptation) and resolved paths."""
        return {"config": model_config, "batch_size": self.batch_size, "steps": self.steps,
                "lr": self.lr, "weight_decay": self.weight_decay, "warmup_steps": self.warmup,
                "seed": self.seed, "grad_clip": self.grad_clip, "ema_power": self.ema_power,
                "augment": self.augment, "cache": self.cache, "init": _resolved(self.init),
                "embodiment": embodiment, "diffusion_repeats": self.diffusion_repeats,
                "keep_head": self.keep_head, "vision_init": _resolved(self.vision_init),
                "freeze_vision": self.freeze_vision, "grad_accum": self.grad_accum,
                "mixed_precision": self.mixed_precision}


def _resolved(path) -> str | None:
    return None if path is None else str(Path(path).resolve())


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

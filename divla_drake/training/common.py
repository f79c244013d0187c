"""What every trainer here shares: the learning-rate and EMA schedules, the optimizer step, the
loss log and its plot, the training-state file, the resume check and a graceful Ctrl-C."""

from __future__ import annotations

import csv
import math
import signal
import sys
import time
from pathlib import Path

import numpy as np

from divla_drake.cli import UsageError

LOG_FILE = "train_log.csv"
PLOT_FILE = "loss.png"
LOG_FIELDS = ("step", "loss", "diffusion_loss", "ntp_loss", "lr", "wall_time")
# accelerate's mixed-precision modes (training/parallel.py).
MIXED_PRECISION = ("no", "fp16", "bf16")


def add_batch_options(p, batch_size: int) -> None:
    """--batch-size, --grad-accum and --mixed-precision, the options every accelerate-run trainer takes."""
    p.add_argument("--batch-size", type=int, default=batch_size,
                   help="the global batch of one optimizer step, over all processes and --grad-accum "
                        "micro-steps")
    p.add_argument("--grad-accum", type=int, default=1, metavar="N",
                   help="micro-steps per optimizer step: each process takes batch-size / (processes x N) "
                        "samples at a time")
    p.add_argument("--mixed-precision", default=None, choices=MIXED_PRECISION,
                   help="accelerate's autocast of the forward pass: bf16 or fp16 (GPU; fp16 with a loss "
                        "scaler); bf16 also runs on a CPU (docs/training.md). Default: what `accelerate "
                        "launch --mixed_precision` or its config says, else no")


def ema_decay(step: int, power: float, max_decay: float = 0.9999) -> float:
    """Diffusion Policy's EMA warmup: 1 - (1 + step)^-power, so early weights fade out quickly."""
    return 0.0 if step <= 0 else min(max_decay, 1.0 - (1.0 + step) ** -power)


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warmup to 1, then cosine decay to 0 at ``total`` (scheduler step = optimizer step)."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))




def read_log(path: Path, up_to_step: int) -> list[dict]:
    if not path.is_file():
        return []
    with path.open() as f:
        return [r for r in csv.DictReader(f) if int(r["step"]) <= up_to_step]


def log_window(path: Path, step: int, window: list[list[float]], wall: float) -> None:
    """Appends one CSV row: the means of [loss, diffusion_loss, ntp_loss, lr] over the window."""
    mean = np.mean(window, axis=0)
    row = dict(zip(LOG_FIELDS, [step, *(f"{m:.6g}" for m in mean), f"{wall:.3f}"]))
    with path.open("a", newline="") as f:
        csv.DictWriter(f, LOG_FIELDS).writerow(row)


def plot_losses(log_path: Path, png_path: Path) -> None:
    """L_diff and L_ntp of ``train_log.csv`` against the step (log scale) into a PNG.

    Drawn on a bare matplotlib Figure, not through pyplot, so a run started from a notebook keeps
    the notebook's backend (``matplotlib.use("Agg")`` here hid every later figure there)."""
    from matplotlib.figure import Figure

    rows = read_log(log_path, sys.maxsize)
    if not rows:
        return
    step = [int(r["step"]) for r in rows]
    fig = Figure(figsize=(9, 3.2))
    axes = fig.subplots(1, 2)
    for ax, key, title in zip(axes, ("diffusion_loss", "ntp_loss"), ("L_diff", "L_ntp")):
        values = [float(r[key]) for r in rows]
        ax.plot(step, values)
        if min(values) > 0:
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(png_path, dpi=100)


class StopOnInterrupt:
    """Turns the first Ctrl-C into a request to stop after the current step.

    A step interrupted half-way (noise drawn, weights half-updated) cannot be saved and resumed
    exactly; the loop finishes the step, then saves. A second Ctrl-C interrupts at once.
    """

    def __init__(self):
        self.requested = False
        try:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        except ValueError:  # not the main thread: no graceful stop
            self._previous = None

    def _handle(self, signum, frame):
        self.requested = True
        signal.signal(signal.SIGINT, signal.default_int_handler)

    def restore(self) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)


# Why the two schedules above are hand-written and not diffusers' (issue 35 asked for
# `get_cosine_schedule_with_warmup` and `EMAModel` unless a measured reason says otherwise).
# Measured with diffusers 0.43.0, torch 2.13 CPU, warmup 200 of 20000 steps, power 0.75:
# * `get_cosine_schedule_with_warmup` warms up as step / warmup, lr_factor as (step + 1) / warmup:
#   all 200 warmup factors differ by 0.005 (step 0: 0.0 against 0.005, so diffusers' first
#   optimizer step has lr 0; step 199: 0.995 against 1.0). From the warmup's end on, the 19801
#   factors are equal. No option of diffusers shifts its warmup by one step.
# * `EMAModel(use_ema_warmup=True, power=0.75, inv_gamma=1.0, min_decay=0.0, decay=0.9999)` is one
#   step late (its k-th update uses 1 - k^-power, 0 at the first); `update_after_step=-1` makes
#   its decays equal to ema_decay's at all 20000 steps. Its update is s - (1 - d) (s - p), ours
#   d s + (1 - d) p: after 1000 random-walk steps of a 33088-weight MLP, 30302 EMA weights
#   (92%) were not bit-equal (max |difference| 1.07e-6; the same with foreach=True). It also keeps
#   no buffers and saves its own state format, unlike the EMA model train_state.pt holds.
# Switching would change every trained weight and what the saved runs resume to, so we keep
# these two functions (the same numbers as before) and diffusers for the noise schedulers only.


def check_at_least_one(config, names) -> None:
    """Raises UsageError naming the first of the fields ``names`` of ``config`` that is not >= 1."""
    for name in names:
        value = getattr(config, name)
        if not value >= 1:
            raise UsageError(f"--{name.replace('_', '-')} must be >= 1, got {name}={value!r}")


def adamw(params, *, lr: float, weight_decay: float):
    """AdamW as Diffusion Policy trains its U-Net (betas 0.95, 0.999; eps 1e-8). ``params``: the
    parameters, or parameter groups that carry their own weight decay."""
    import torch

    return torch.optim.AdamW(params, lr=lr, betas=(0.95, 0.999), eps=1e-8, weight_decay=weight_decay)


def cosine_schedule(optimizer, warmup: int, total: int):
    """The scheduler of lr_factor, stepped once per optimizer step."""
    import torch

    return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: lr_factor(s, warmup, total))


def optimizer_step(model, optimizer, scheduler, loss, grad_clip: float) -> None:
    """Backpropagates ``loss``, clips the gradient norm at ``grad_clip`` (0: no clip) and steps the
    optimizer and the schedule."""
    import torch

    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    optimizer.step()
    scheduler.step()


def ema_update(ema_model, model, step: int, power: float) -> None:
    """Moves ``ema_model`` towards ``model`` by ema_decay(step, power); buffers are copied."""
    import torch

    d = ema_decay(step, power)
    with torch.no_grad():
        for p_ema, p in zip(ema_model.parameters(), model.parameters()):
            if p.requires_grad:  # a frozen tensor's EMA is itself (no float drift)
                p_ema.mul_(d).add_(p.detach(), alpha=1.0 - d)
        for b_ema, b in zip(ema_model.buffers(), model.buffers()):
            b_ema.copy_(b)


def save_state(path: Path, state: dict) -> None:
    """Writes a training state atomically: a run killed while writing keeps its previous one."""
    import torch

    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    tmp.replace(path)


def changed_options(saved: dict, given: dict, added_later: dict, ignore=()) -> list[str]:
    """The options of ``given`` that differ from those a resumed run ``saved``, in order. An option
    the saved run lacks (it predates the option) had the value ``added_later`` gives it; one in
    ``ignore`` may change between calls."""
    missing = object()
    return [k for k, v in given.items()
            if k not in ignore and saved.get(k, added_later.get(k, missing)) != v]


class TrainLog:
    """A run's ``train_log.csv`` and progress bar. Each step adds [loss, diffusion_loss, ntp_loss,
    lr] to a window; every ``log_every`` steps and at ``end`` the window's means become a row.
    ``wall`` counts training seconds (pause() leaves checkpoint writes out). ``write=False`` (the
    other processes of a data-parallel run) keeps the windows but writes no file and shows no bar."""

    def __init__(self, out: Path, step: int, end: int, log_every: int, *, total: int, desc: str,
                 progress: bool, wall: float = 0.0, write: bool = True):
        from tqdm import tqdm

        self.path, self.end, self.log_every, self.wall = out / LOG_FILE, end, log_every, wall
        self.write = write
        if write:
            kept = read_log(self.path, step)  # drop rows logged after the checkpoint we resume from
            with self.path.open("w", newline="") as f:
                csv.DictWriter(f, LOG_FIELDS).writeheader()
                csv.DictWriter(f, LOG_FIELDS).writerows(kept)
        self.window: list[list[float]] = []
        self.bar = tqdm(total=total, initial=step, desc=desc, unit="step", disable=not (progress and write),
                        file=sys.stderr)
        self.pause()

    def pause(self) -> None:
        """Time from now to the next add() does not count."""
        self._t = time.perf_counter()

    def add(self, step: int, values: list[float]) -> list[list[float]] | None:
        """Records step ``step``; returns the window when it was written as a row."""
        now = time.perf_counter()
        self.wall, self._t = self.wall + now - self._t, now
        self.window.append(values)
        self.bar.update(1)
        if step % self.log_every and step != self.end:
            return None
        window, self.window = self.window, []
        if self.write:
            log_window(self.path, step, window, self.wall)
        return window

    def close(self, step: int) -> None:
        """Writes the steps since the last row (an interrupted run) and closes the bar."""
        self.bar.close()
        if self.window and self.write:
            log_window(self.path, step, self.window, self.wall)
            self.window = []


def load_init_weights(model, ema, path) -> None:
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

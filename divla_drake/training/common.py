"""What every trainer here shares: the learning-rate and EMA schedules, the loss log and its plot,
and a graceful Ctrl-C."""

from __future__ import annotations

import csv
import math
import signal
import sys
from pathlib import Path

import numpy as np

LOG_FILE = "train_log.csv"
PLOT_FILE = "loss.png"
LOG_FIELDS = ("step", "loss", "diffusion_loss", "ntp_loss", "lr", "wall_time")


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
    """L_diff and L_ntp of ``train_log.csv`` against the step (log scale) into a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_log(log_path, sys.maxsize)
    if not rows:
        return
    step = [int(r["step"]) for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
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
    plt.close(fig)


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

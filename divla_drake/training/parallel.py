"""Data-parallel training through ``accelerate.Accelerator``: what the trainers share.

``python -m divla_drake.train ...`` runs as one process; ``accelerate launch -m divla_drake.train
...`` or ``torchrun --nproc-per-node N -m divla_drake.train ...`` runs N copies that train one
model together (docs/training.md, "Several processes and mixed precision"). The contract:

* ``--batch-size`` is the global batch of one optimizer step, over all processes and
  ``--grad-accum`` micro-steps. Every process walks the same seeded sample stream and takes its
  own contiguous part of each micro-step (``ShardedBatches``, ``train_step``), so no two processes load the same
  sample and the samples trained on do not depend on the process count.
* Per-sample randomness is drawn for the whole micro-step and sliced (models/common/data_parallel.py),
  and the gradients are averaged (DDP): N processes give the weights one process gives with the
  same ``--batch-size`` and ``--grad-accum``, up to float rounding. ``--grad-accum`` itself
  changes the noise stream and averages micro-step means, so it is a saved option.
* Every process holds the same weights, EMA and generator states after each step; only the main
  process writes the log, plots and checkpoints.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from divla_drake.cli import UsageError
from divla_drake.training.common import MIXED_PRECISION


def make_accelerator(*, mixed_precision: str | None, grad_accum: int, device: str | None):
    """The Accelerator of a run; UsageError for settings this machine cannot run.

    ``mixed_precision`` None leaves it to accelerate (``accelerate launch --mixed_precision`` or
    its config file; "no" otherwise). ``device`` "cpu" forces the CPU (gloo between processes);
    otherwise accelerate picks this process's GPU (or the CPU when there is none)."""
    from accelerate import Accelerator, DistributedDataParallelKwargs
    from accelerate.state import AcceleratorState, GradientState

    if mixed_precision is not None and mixed_precision not in MIXED_PRECISION:
        raise UsageError(f"--mixed-precision must be one of {', '.join(MIXED_PRECISION)}, "
                         f"got {mixed_precision!r}")
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        # A second run in one process (tests, notebooks) may change the device, precision or
        # accumulation, which accelerate keeps in process-wide singletons (its own tests reset
        # them the same way; there is no public call).
        AcceleratorState._reset_state(reset_partial_state=True)
        GradientState._reset_state()
    try:
        # find_unused_parameters: the heads of the embodiments not trained get no gradient.
        accelerator = Accelerator(mixed_precision=mixed_precision, gradient_accumulation_steps=grad_accum,
                                  cpu=device == "cpu", step_scheduler_with_optimizer=False,
                                  kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)])
    except ValueError as e:
        raise UsageError(f"--mixed-precision {mixed_precision}: {e}") from None
    if accelerator.mixed_precision == "fp16" and accelerator.device.type == "cpu":
        # accelerate would train in float32 without a word: there is no fp16 autocast on a CPU.
        raise UsageError("--mixed-precision fp16 needs a GPU (CUDA autocast and a loss scaler); on a "
                         "CPU pass bf16 or no")
    return accelerator


def start(*, mixed_precision: str | None, grad_accum: int, device: str | None, batch_size: int):
    """make_accelerator, and the check that ``batch_size`` splits over its processes."""
    accelerator = make_accelerator(mixed_precision=mixed_precision, grad_accum=grad_accum, device=device)
    check_batch(batch_size, accelerator.num_processes, grad_accum)
    return accelerator


def prepare(accelerator, model, optimizer, saved: dict | None):
    """``(LossForward(model), optimizer)`` prepared by accelerate (both already on their device),
    and the fp16 loss scaler's state restored from a resumed run's ``saved["scaler"]``."""
    if saved is not None and saved.get("scaler") is not None and accelerator.scaler is not None:
        accelerator.scaler.load_state_dict(saved["scaler"])
    return accelerator.prepare(LossForward(model), optimizer, device_placement=[False, False])


def scaler_state(accelerator) -> dict | None:
    """What train_state.pt keeps of the fp16 loss scaler (None without one)."""
    return accelerator.scaler.state_dict() if accelerator.scaler is not None else None


def run_device(accelerator, device: str | None) -> torch.device:
    """The device this process trains on: --device in a single process, else accelerate's."""
    if device is None or device == "cpu" or accelerator.num_processes == 1:
        return torch.device(device) if device is not None else accelerator.device
    raise UsageError(f"--device {device} with {accelerator.num_processes} processes: each process "
                     f"trains on its own GPU (accelerate's); drop --device, or pass --device cpu")


def shard_of(accelerator):
    """This process's Shard of each micro-step (models/common/data_parallel.py)."""
    from divla_drake.models.common.data_parallel import Shard

    return Shard(accelerator.process_index, accelerator.num_processes)


def check_batch(batch_size: int, processes: int, grad_accum: int) -> int:
    """The per-process micro-batch of a global ``batch_size``; UsageError when it does not split."""
    if batch_size % (processes * grad_accum):
        raise UsageError(f"--batch-size {batch_size} is the global batch; it must split evenly into "
                         f"{processes} process(es) x --grad-accum {grad_accum} micro-batches")
    return batch_size // (processes * grad_accum)


class ShardedBatches(torch.utils.data.Sampler):
    """This process's micro-batches of a global batch sampler: micro-step a of process r takes
    rows ``[(a W + r) m, (a W + r + 1) m)`` of each global batch, m = G / (W A)."""

    def __init__(self, batches, *, rank: int, world: int, grad_accum: int):
        self.batches, self.rank, self.world, self.grad_accum = batches, rank, world, grad_accum

    def __iter__(self):
        for batch in self.batches:
            m = len(batch) // (self.world * self.grad_accum)
            for a in range(self.grad_accum):
                first = (a * self.world + self.rank) * m
                yield batch[first:first + m]


class LossForward(torch.nn.Module):
    """``model.compute_loss`` as ``forward``: DDP averages gradients (and accelerate autocasts)
    only through the wrapped module's forward."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: dict, **kwargs) -> dict:
        return self.model.compute_loss(batch, **kwargs)


def any_process(accelerator, flag: bool) -> bool:
    """Whether ``flag`` holds on any process (a Ctrl-C seen by one stops all at the same step)."""
    if accelerator.num_processes == 1:
        return flag
    t = torch.tensor([float(flag)], device=accelerator.device)
    return bool(accelerator.reduce(t, "sum").item() > 0)


def global_mean(accelerator, values: torch.Tensor) -> list[float]:
    """The mean over the processes of each process's losses: the global batch's losses, since
    each process's share is scaled so that they average to it (Shard.mean)."""
    values = values.detach().float()
    if accelerator.num_processes > 1:
        values = accelerator.reduce(values, "mean")
    return values.tolist()


def optimizer_step(accelerator, module, optimizer, scheduler, loss, grad_clip: float) -> bool:
    """One micro-step inside ``accelerator.accumulate``: backward, and at the last micro-step
    clip, step and zero the gradients. Returns whether the optimizer stepped.

    The same numbers as common.optimizer_step in one process: the clip is torch's on the unscaled
    gradients. The schedule steps with every step, also one fp16's loss scaler skipped for
    overflowing, so the learning rate stays a function of the step."""
    accelerator.backward(loss)
    if not accelerator.sync_gradients:
        return False
    if grad_clip > 0:
        accelerator.unscale_gradients()
        torch.nn.utils.clip_grad_norm_(module.parameters(), grad_clip)
    optimizer.step()
    scheduler.step()
    optimizer.zero_grad(set_to_none=True)
    return True


def train_step(accelerator, module, optimizer, scheduler, rows, batch_of, *, shard, grad_accum: int,
               grad_clip: float, **loss_kwargs) -> list[float]:
    """One optimizer step of a trainer that draws its global batch as sample ``rows`` (B,): this
    process's micro-batches (``ShardedBatches``' split) through ``batch_of(rows) -> batch`` and
    ``module(batch, shard=shard, **loss_kwargs)``. Returns the global batch's [loss,
    diffusion_loss, ntp_loss] (a bare loss tensor counts as L_diff)."""
    m = len(rows) // (shard.world * grad_accum)
    micro = []
    for a in range(grad_accum):
        first = (a * shard.world + shard.rank) * m
        batch = batch_of(rows[first:first + m])
        with accelerator.accumulate(module):
            out = module(batch, shard=shard, **loss_kwargs)
            parts = [out["loss"], out["diffusion_loss"], out["ntp_loss"]] if isinstance(out, dict) \
                else [out, out, torch.zeros_like(out)]
            optimizer_step(accelerator, module, optimizer, scheduler, parts[0], grad_clip)
        micro.append(global_mean(accelerator, torch.stack([p.detach().float() for p in parts])))
    return micro[0] if len(micro) == 1 else np.mean(micro, axis=0).tolist()

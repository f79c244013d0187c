"""One process's part of a data-parallel batch, as the losses see it.

Data-parallel training (divla_drake/training/parallel.py) splits each global batch of G samples
into W contiguous shards, one per process, and averages the gradients. Two things make the result
equal to one process training on all G samples, up to float rounding:

* randomness drawn per sample (diffusion noise, timesteps, state dropout) is drawn for all G rows
  from a generator every process holds in the same state, and each process keeps its own rows
  (``local``); with W = 1 that is the draw a single process always made;
* a loss that is a mean over a count that varies by sample (unpadded action steps, labelled text
  tokens) divides its local sum by the global count (``mean``), so that the average of the W local
  losses is the mean over the whole batch, not a mean of per-shard means.

Dropout inside the networks (``config.dropout``) is drawn per process and does not match; every
shipped config has it at 0.
"""

from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass(frozen=True)
class Shard:
    """Process ``rank`` of ``world``; ``Shard()`` is the whole batch in one process."""

    rank: int = 0
    world: int = 1

    def __post_init__(self):
        if not 0 <= self.rank < self.world:
            raise ValueError(f"Shard needs 0 <= rank < world, got {self.rank=}, {self.world=}")

    def rows(self, n: int) -> int:
        """Rows to draw so that this process's ``n`` rows are its part of the global batch."""
        return n * self.world

    def local(self, x: torch.Tensor) -> torch.Tensor:
        """This process's rows of ``x`` (world * n, ...) drawn for the global batch: (n, ...)."""
        n = x.shape[0] // self.world
        return x[self.rank * n:(self.rank + 1) * n]

    def mean(self, total: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
        """The loss whose average over the processes is sum(total) / sum(count).

        ``total``: this process's summed loss (with its graph); ``count``: what it sums over. A
        collective: every process must call it, whatever its count (0 included)."""
        count = count.detach().to(total.dtype).clone()
        torch.distributed.all_reduce(count)
        return total * self.world / count.clamp(min=1.0)


WHOLE = Shard()

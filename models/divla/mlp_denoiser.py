"""A residual-MLP denoiser over the flattened action chunk, a drop-in for the 1D U-Net.

The U-Net's small 1D convolutions are slow on a CPU (0.94 s per batch-256 training step at widths
48/96/192 on two threads, against 0.21 s for this MLP: `python -m divla_drake.bench decoder`), which caps a CPU run at a few tens of epochs; Diffusion Policy trains
for thousands. An MLP over the whole chunk is the usual low-dimensional alternative (e.g. the
IDQL and Diffuser line of work): a chunk of 16 x 32 latent values is one 512-wide vector, so a
step costs a few dense matrix products. Same interface as :class:`ConditionalUnet1D`: every
residual block is FiLM-conditioned on (diffusion step, global condition) and accepts an extra
(scale, shift) per block, which is how the reasoning injection modulates it.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .unet1d import Film, diffusion_step_encoder, step_condition


class ConditionalResidualMLPBlock(nn.Module):
    """LayerNorm -> Linear -> FiLM(cond) -> Mish -> Linear, added to the input."""

    def __init__(self, width: int, cond_dim: int, cond_predict_scale: bool = True):
        super().__init__()
        self.out_channels = width
        self.norm = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)
        self.act = nn.Mish()
        self.cond_predict_scale = cond_predict_scale
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * width if cond_predict_scale else width))

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None, film: Film | None = None,
                embed: torch.Tensor | None = None) -> torch.Tensor:
        """x: (B, width), cond: (B, cond_dim); film and embed as in ConditionalResidualBlock1D."""
        h = self.fc1(self.norm(x))
        embed = self.cond_encoder(cond) if embed is None else embed
        if self.cond_predict_scale:
            scale, bias = embed.chunk(2, dim=-1)
            h = scale * h + bias
        else:
            h = h + embed
        out = x + self.fc2(self.act(h))
        if film is not None:
            scale, shift = film
            out = out * (1 + scale) + shift
        return out


class ConditionalMLPDenoiser(nn.Module):
    """(B, T, input_dim) noisy chunk -> (B, T, input_dim), conditioned like the U-Net."""

    def __init__(
        self,
        input_dim: int,
        horizon: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 64,
        width: int = 512,
        depth: int = 4,
        cond_predict_scale: bool = True,
    ):
        super().__init__()
        dsed = diffusion_step_embed_dim
        self.horizon, self.input_dim = horizon, input_dim
        self.diffusion_step_encoder = diffusion_step_encoder(dsed)
        cond_dim = dsed + global_cond_dim
        self.input = nn.Linear(horizon * input_dim, width)
        self.blocks = nn.ModuleList(
            ConditionalResidualMLPBlock(width, cond_dim, cond_predict_scale) for _ in range(depth)
        )
        self.output = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, horizon * input_dim))

    def residual_blocks(self) -> list[ConditionalResidualMLPBlock]:
        """The residual blocks in forward order (the order ``film`` entries must follow)."""
        return list(self.blocks)

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor,
        global_cond: torch.Tensor,
        film: Sequence[Film] | None = None,
        embeds: Sequence[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """As ConditionalUnet1D.forward (embeds: this step's block_embeddings)."""
        b, t_len, c = sample.shape
        if (t_len, c) != (self.horizon, self.input_dim):
            raise ValueError(f"sample must be (B, {self.horizon}, {self.input_dim}), got {tuple(sample.shape)}")
        cond = None if embeds is not None else step_condition(self.diffusion_step_encoder, timestep, global_cond)
        x = self.input(sample.reshape(b, -1))
        films = list(film) if film is not None else [None] * len(self.blocks)
        given = list(embeds) if embeds is not None else [None] * len(self.blocks)
        for block, f, e in zip(self.blocks, films, given, strict=True):
            x = block(x, cond, f, e)
        return self.output(x).reshape(b, t_len, c)

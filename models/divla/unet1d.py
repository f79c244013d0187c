"""Diffusion Policy's ConditionalUnet1D (Chi et al., 2023), the decoder DiVLA uses (paper §3.1).

A 1D temporal U-Net over an action chunk. Every residual block is FiLM-conditioned on a global
vector (diffusion-step embedding + observation condition) with ``cond_predict_scale``: the
condition predicts a per-channel scale and bias. Each residual block also accepts an optional
extra (scale, shift) pair, which is how the reasoning-injection module modulates the decoder.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import torch
from torch import nn

Film = tuple[torch.Tensor, torch.Tensor]  # (scale, shift), each (B, C).


class SinusoidalPosEmb(nn.Module):
    """Transformer sinusoidal embedding of the diffusion timestep."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """t: (B,) -> (B, dim)."""
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000) / (half - 1)))
        emb = t.float()[:, None] * freqs[None, :]
        return torch.cat([emb.sin(), emb.cos()], dim=-1)


def diffusion_step_encoder(dim: int) -> nn.Sequential:
    """Diffusion Policy's step encoder: sinusoidal embedding, then Linear-Mish-Linear to ``dim``."""
    return nn.Sequential(SinusoidalPosEmb(dim), nn.Linear(dim, dim * 4), nn.Mish(), nn.Linear(dim * 4, dim))


def block_embeddings(denoiser: nn.Module, timesteps: torch.Tensor, global_cond: torch.Tensor) -> list[list]:
    """Per step of ``timesteps`` (N,), every residual block's condition embedding (B, C), in
    ``residual_blocks()`` order: what a block computes from (step, global condition) at each
    DDIM step, here in one batched product per block for the whole loop (the weights are read
    once, not N times: issue #38). ``forward(..., embeds=...)`` takes one step's list."""
    n, b = timesteps.shape[0], global_cond.shape[0]
    cond = step_condition(denoiser.diffusion_step_encoder, timesteps.repeat_interleave(b), global_cond.repeat(n, 1))
    per_block = [blk.cond_encoder(cond).reshape(n, b, -1) for blk in denoiser.residual_blocks()]
    return [[e[i] for e in per_block] for i in range(n)]


def step_condition(encoder: nn.Module, timestep, global_cond: torch.Tensor) -> torch.Tensor:
    """(B, dsed + global_cond_dim): the encoded step (a scalar is broadcast to the batch) and the
    global condition, which every residual block is FiLM-conditioned on."""
    t = torch.as_tensor(timestep, device=global_cond.device)
    t = t.expand(global_cond.shape[0]) if t.ndim <= 1 and t.numel() == 1 else t
    return torch.cat([encoder(t.reshape(-1)), global_cond], dim=-1)


class Conv1dBlock(nn.Module):
    """Conv1d -> GroupNorm -> Mish."""

    def __init__(self, in_ch: int, out_ch: int, kernel_size: int, n_groups: int = 8):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(in_ch, out_ch, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_ch),
            nn.Mish(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, in_ch, T) -> (B, out_ch, T)."""
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM from the global condition between them, plus a residual."""

    def __init__(
        self,
        in_ch: int,
        out_ch: int,
        cond_dim: int,
        kernel_size: int = 3,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
    ):
        super().__init__()
        self.out_channels = out_ch
        self.blocks = nn.ModuleList(
            [
                Conv1dBlock(in_ch, out_ch, kernel_size, n_groups),
                Conv1dBlock(out_ch, out_ch, kernel_size, n_groups),
            ]
        )
        self.cond_predict_scale = cond_predict_scale
        cond_channels = out_ch * 2 if cond_predict_scale else out_ch
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, cond_channels))
        self.residual_conv = nn.Conv1d(in_ch, out_ch, 1) if in_ch != out_ch else nn.Identity()

    def forward(
        self, x: torch.Tensor, cond: torch.Tensor | None, film: Film | None = None,
        embed: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Applies the block.

        Args:
            x: (B, in_ch, T).
            cond: (B, cond_dim) global condition (unused when ``embed`` is given).
            film: optional extra (scale, shift), each (B, out_ch), applied to the output as
                ``out * (1 + scale) + shift`` (identity when both are zero).
            embed: ``cond_encoder(cond)`` (B, cond_channels), computed ahead (block_embeddings).

        Returns:
            (B, out_ch, T).
        """
        out = self.blocks[0](x)
        embed = (self.cond_encoder(cond) if embed is None else embed)[:, :, None]  # (B, cond_channels, 1)
        if self.cond_predict_scale:
            scale, bias = embed.chunk(2, dim=1)
            out = scale * out + bias
        else:
            out = out + embed
        out = self.blocks[1](out) + self.residual_conv(x)
        if film is not None:
            scale, shift = film
            out = out * (1 + scale[:, :, None]) + shift[:, :, None]
        return out


class ConditionalUnet1D(nn.Module):
    """1D U-Net: down path (res, res, downsample) -> two mid res blocks -> up path with skips."""

    def __init__(
        self,
        input_dim: int,
        global_cond_dim: int,
        diffusion_step_embed_dim: int = 256,
        down_dims: Sequence[int] = (256, 512, 1024),
        kernel_size: int = 5,
        n_groups: int = 8,
        cond_predict_scale: bool = True,
    ):
        super().__init__()
        dsed = diffusion_step_embed_dim
        self.diffusion_step_encoder = diffusion_step_encoder(dsed)
        cond_dim = dsed + global_cond_dim
        all_dims = [input_dim, *down_dims]
        in_out = list(itertools.pairwise(all_dims))

        def res(i, o):
            return ConditionalResidualBlock1D(
                i, o, cond_dim, kernel_size, n_groups, cond_predict_scale
            )

        self.down_modules = nn.ModuleList()
        for ind, (din, dout) in enumerate(in_out):
            is_last = ind == len(in_out) - 1
            down = nn.Conv1d(dout, dout, 3, 2, 1) if not is_last else nn.Identity()
            self.down_modules.append(nn.ModuleList([res(din, dout), res(dout, dout), down]))
        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList([res(mid, mid), res(mid, mid)])
        self.up_modules = nn.ModuleList()
        # Every up level upsamples: the skips are taken before each downsample, so the up path
        # pairs with levels 1..n-1 and ends back at the full horizon (as in Diffusion Policy).
        for din, dout in reversed(in_out[1:]):
            up = nn.ConvTranspose1d(din, din, 4, 2, 1)
            self.up_modules.append(nn.ModuleList([res(dout * 2, din), res(din, din), up]))
        start = down_dims[0]
        self.final_conv = nn.Sequential(
            Conv1dBlock(start, start, kernel_size, n_groups), nn.Conv1d(start, input_dim, 1)
        )

    def residual_blocks(self) -> list[ConditionalResidualBlock1D]:
        """All residual blocks in forward order (the order ``film`` entries must follow)."""
        blocks = [m for pair in self.down_modules for m in pair[:2]]
        blocks += list(self.mid_modules)
        blocks += [m for pair in self.up_modules for m in pair[:2]]
        return blocks

    def forward(
        self,
        sample: torch.Tensor,
        timestep: torch.Tensor,
        global_cond: torch.Tensor,
        film: Sequence[Film] | None = None,
        embeds: Sequence[torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Predicts the noise (or the clean sample) for a noisy chunk.

        Args:
            sample: (B, T, input_dim) noisy latent actions.
            timestep: (B,) or scalar diffusion step.
            global_cond: (B, global_cond_dim) observation condition.
            film: optional per-residual-block (scale, shift), in :meth:`residual_blocks` order.
            embeds: this step's :func:`block_embeddings` (then timestep and global_cond are
                not read again).

        Returns:
            (B, T, input_dim).
        """
        x = sample.transpose(1, 2)  # (B, C, T)
        cond = None if embeds is not None else step_condition(self.diffusion_step_encoder, timestep, global_cond)
        films = iter(film) if film is not None else None
        given = iter(embeds) if embeds is not None else None

        def res(block, x):
            return block(x, cond, next(films) if films is not None else None,
                         next(given) if given is not None else None)

        skips = []
        for res1, res2, down in self.down_modules:
            x = res(res2, res(res1, x))
            skips.append(x)
            x = down(x)
        for block in self.mid_modules:
            x = res(block, x)
        for res1, res2, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = res(res2, res(res1, x))
            x = up(x)
        return self.final_conv(x).transpose(1, 2)

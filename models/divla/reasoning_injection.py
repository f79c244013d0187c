"""Reasoning injection (paper §3.1): FiLM of the action decoder by the reasoning embedding.

"Our reasoning injection module operates by taking the final embedding from the tokenized output
of the reasoning component and directly injecting it into the policy model through Feature-wise
Linear Modulation (FiLM)". The reasoning embedding is the LM hidden state at the end-of-reasoning
token. A shared trunk (LayerNorm -> Linear -> Mish) feeds one zero-initialised Linear per U-Net
residual block that predicts a per-channel (scale, shift); each block applies
``out * (1 + scale) + shift``.

Zero initialisation makes the module an exact identity at init, so training starts as plain
diffusion on the action tokens and the decoder learns how much to listen to the reasoning, which
the paper frames as an "auxiliary enhancement" rather than the primary signal. The Table 8
ablation turns the module off (``DiVLAConfig.reasoning_injection = False``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from .unet1d import Film


class ReasoningInjection(nn.Module):
    """Maps a reasoning embedding to one (scale, shift) pair per decoder residual block."""

    def __init__(self, reasoning_dim: int, hidden_dim: int, block_channels: Sequence[int]):
        """Creates the trunk and one zero-initialised FiLM head per block.

        Args:
            reasoning_dim: width of the LM hidden state.
            hidden_dim: trunk width.
            block_channels: output channels of each modulated residual block, in forward order.
        """
        super().__init__()
        self.trunk = nn.Sequential(
            nn.LayerNorm(reasoning_dim), nn.Linear(reasoning_dim, hidden_dim), nn.Mish()
        )
        self.heads = nn.ModuleList(nn.Linear(hidden_dim, 2 * c) for c in block_channels)
        for head in self.heads:
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)

    def forward(self, reasoning: torch.Tensor) -> list[Film]:
        """reasoning: (B, reasoning_dim) -> per block ``(scale (B, C_i), shift (B, C_i))``."""
        h = self.trunk(reasoning)
        return [tuple(head(h).chunk(2, dim=-1)) for head in self.heads]

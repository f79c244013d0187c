"""DiVLA from pixels: the language model reads a frozen vision encoder's image tokens (issue #36).

The paper's pipeline (§3) at CPU scale. A frozen encoder pretrained in simulation
(models/perception/category_encoder.py, standing where the paper's SigLIP stands) turns each
camera view into K image tokens; the language model reads

``[V x K image tokens][velocity + state token][instruction][reasoning][eos][action tokens]``,

generates the reasoning autoregressively (which object it takes next: nothing orders the tokens
by object or hides the sorted ones), and the action tokens' final states, through the two-layer
LayerNorm projection, condition the diffusion decoder, which the reasoning's final embedding
FiLM-modulates (reasoning injection; off for the ablation). Per-embodiment head, and
L = L_diff + 10 L_ntp, as in :class:`ObjectDiVLA`, whose LM and decoder this shares: only the
prefix differs (image tokens, each with its view's embedding, instead of object slots).

It lives beside :class:`ObjectDiVLA` (models/baselines/, the slot-token models) because it is that
model with another prefix; it is the paper's model, not a baseline.

With ``lm.slot_skip`` the decoder's condition also adds an MLP over the flattened image tokens
(a departure from the paper, whose decoder sees the scene only through the action tokens).
With ``token_fourier`` each token's (u, v) also enters as Fourier features (both paths).
"""

from __future__ import annotations

import torch
from torch import nn

from ..common.config_io import ConfigError
from ..common.tokenizer import TextTokenizer
from ..divla.lm import init_weights
from .object_divla import ObjectDiVLA
from .slot_config import PrivilegedConfig
from .slots import expand_image_tokens


class PixelDiVLA(ObjectDiVLA):
    """DiVLA's LM, action tokens, projection and reasoning injection over image tokens."""

    def __init__(self, config: PrivilegedConfig, tokenizer: TextTokenizer):
        if config.image_tokens is None:
            raise ConfigError("PixelDiVLA needs config.image_tokens (views, tokens per view, token width)")
        super().__init__(config, tokenizer)
        v, _, d = self.config.image_tokens
        width = self.config.lm.width
        self.slot_in = nn.Linear(d + 4 * self.config.token_fourier, width)  # one image token in
        self.view_emb = nn.Embedding(v, width)  # which camera a token comes from
        self.slot_in.apply(init_weights)
        self.view_emb.apply(init_weights)
        super()._build_last()

    def _build_last(self) -> None:  # called by ObjectDiVLA before this class's layers: wait for them
        pass

    def _prefix(self, obs: torch.Tensor, state_n: torch.Tensor) -> torch.Tensor:
        v, k, d = self.config.image_tokens
        d += 4 * self.config.token_fourier
        b = obs.shape[0]
        obs = expand_image_tokens(obs, self.config.image_tokens, self.config.token_fourier)
        x = self.slot_in(obs[:, :v * k * d].reshape(b, v, k, d)) + self.view_emb.weight[None, :, None]
        tokens = [x.reshape(b, v * k, -1)]
        extra = None if self.velocity_in is None else self.velocity_in(obs[:, v * k * d:])
        if self.state_in is not None:
            extra = self.state_in(state_n) if extra is None else extra + self.state_in(state_n)
        if extra is not None:
            tokens.append(extra[:, None])
        return torch.cat(tokens, 1)

    def _skip(self, obs: torch.Tensor) -> torch.Tensor:
        return self.slot_mlp(expand_image_tokens(obs, self.config.image_tokens, self.config.token_fourier))

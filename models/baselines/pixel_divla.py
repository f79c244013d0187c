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
With ``lm.token_pointer`` the action tokens' final states attend over each camera's image tokens
and an MLP over the attended tokens adds to the condition (another departure: a pointer skip);
with ``lm.pointer_values = "geometry"`` the MLP reads only the attended (u, v, score), and with
``lm.pointer_subgoal`` the training-only subgoal head reads them (and the state) too; with
``lm.pointer_target_weight`` a training-only cross-entropy teaches the attention which token
detects the object the grasp ends at; with ``lm.pointer_values = "geometry_yaw"`` each token also
hands on two numbers that a linear map makes of its encoder feature and view, which
``lm.pointer_yaw_weight`` teaches to be the object's double-angle yaw in the view.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..common.config_io import ConfigError
from ..common.tokenizer import TextTokenizer
from ..divla.lm import init_weights
from .object_divla import ObjectDiVLA
from .slot_config import PrivilegedConfig
from .slot_policy import slot_encoder
from .slots import expand_image_tokens

POINTER_GEOMETRY = 3  # an image token's first entries: (u, v) in the view, the peak's score
POINTER_YAW = 2  # the yaw map's outputs: cos 2d, sin 2d of the object's yaw in the view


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
        self.pointer_key = self.pointer_query = self.pointer_mlp = self.pointer_yaw = None
        if self.config.lm.token_pointer:
            dt = d + 4 * self.config.token_fourier
            self.pointer_key = nn.Linear(dt, width)
            self.pointer_query = nn.Linear(width, v * width)
            if self.config.lm.pointer_values == "geometry_yaw":  # one map for all views: feature + view one-hot
                self.pointer_yaw = nn.Linear(self._feature_dim() + v, POINTER_YAW)
            values = {"geometry": POINTER_GEOMETRY, "geometry_feature": POINTER_GEOMETRY + self._feature_dim(),
                      "geometry_yaw": POINTER_GEOMETRY + POINTER_YAW, "token": dt}[self.config.lm.pointer_values]
            self.pointer_mlp = slot_encoder(self.config, in_dim=v * values)  # the skip's MLP over V attended values
        super()._build_last()

    def _feature_dim(self) -> int:
        """The encoder's feature width in a token: after (u, v, score) and the category scores."""
        return self.config.image_tokens[2] - POINTER_GEOMETRY - len(self.config.identities)

    def _build_last(self) -> None:  # called by ObjectDiVLA before this class's layers: wait for them
        pass

    def _subgoal_head(self) -> nn.Module | None:
        if not self.config.lm.pointer_subgoal:
            return super()._subgoal_head()
        # lm.pointer_subgoal: from the V attended values and the normalized state.
        h, emb = self.config.hidden_dim, self.config.embodiment
        return nn.Sequential(nn.Linear(self.pointer_mlp[0].in_features + emb.state_dim, h), nn.Mish(),
                             nn.Linear(h, emb.action_dim))

    def _subgoal_input(self, cond, h, text_end, obs, state_n):
        if not self.config.lm.pointer_subgoal:
            return cond
        picked, _ = self.point(h[:, text_end:].float(), obs)
        return torch.cat([picked.flatten(1), state_n], 1)

    def _pointer_loss(self, h, text_end, obs, batch):
        if not self.config.lm.pointer_target_weight > 0:
            return super()._pointer_loss(h, text_end, obs, batch)
        if "pointer_target" not in batch:
            raise ValueError(f"lm.pointer_target_weight={self.config.lm.pointer_target_weight} needs "
                             f"batch['pointer_target'] (B, V): each view's index of the target object's token, -1 none")
        _, weights = self.point(h[:, text_end:].float(), obs)
        target = batch["pointer_target"].long()
        keep = target >= 0
        if not bool(keep.any()):
            return weights.new_zeros(())
        picked = weights.gather(2, target.clamp(min=0)[..., None])[..., 0]
        return -torch.log(picked[keep].clamp(min=1e-8)).mean()

    def _yaw_loss(self, obs, batch):
        if not self.config.lm.pointer_yaw_weight > 0:
            return super()._yaw_loss(obs, batch)
        for key, shape in (("pointer_target", "(B, V): each view's index of the target object's token, -1 none"),
                           ("pointer_yaw", "(B, V, 2): the object's cos 2d, sin 2d in each labelled view")):
            if key not in batch:
                raise ValueError(f"lm.pointer_yaw_weight={self.config.lm.pointer_yaw_weight} needs batch[{key!r}] "
                                 f"{shape}")
        target = batch["pointer_target"].long()
        keep = target >= 0
        if not bool(keep.any()):
            return obs.new_zeros(())
        yaw = self.token_yaws(self.view_tokens(obs))  # (B, V, K, 2)
        picked = yaw.gather(2, target.clamp(min=0)[..., None, None].expand(-1, -1, 1, POINTER_YAW))[:, :, 0]
        return ((picked - batch["pointer_yaw"].float()) ** 2).sum(-1)[keep].mean()

    def token_yaws(self, t: torch.Tensor) -> torch.Tensor:
        """The yaw map (lm.pointer_values "geometry_yaw") of (B, V, K, D') expanded tokens -> (B, V, K, 2)."""
        v, k, d = self.config.image_tokens
        onehot = torch.eye(v, dtype=t.dtype, device=t.device)[None, :, None].expand(t.shape[0], v, k, v)
        return self.pointer_yaw(torch.cat([t[..., d - self._feature_dim():d], onehot], -1))

    def view_tokens(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim) observations -> the image tokens with their Fourier features (B, V, K, D')."""
        v, k, d = self.config.image_tokens
        dt = d + 4 * self.config.token_fourier
        t = expand_image_tokens(obs, self.config.image_tokens, self.config.token_fourier)[:, :v * k * dt]
        return t.reshape(obs.shape[0], v, k, dt)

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

    def _condition(self, h: torch.Tensor, text_end: int,
                   obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        cond, reasoning = super()._condition(h, text_end, obs)
        if self.pointer_mlp is not None:
            picked, _ = self.point(h[:, text_end:].float(), obs)
            cond = cond + self.pointer_mlp(picked.flatten(1))
        return cond, reasoning

    def point(self, action_states: torch.Tensor, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pointer (lm.token_pointer): (B, K_a, width) action-token states and (B, obs_dim)
        observations -> the attended values of each view (B, V, D'), the whole token or with
        lm.pointer_values "geometry" its (u, v, score) ("geometry_feature": and the encoder's
        feature; "geometry_yaw": and the yaw map's two numbers), and the attention (B, V, K)."""
        v, d, width, b = self.config.image_tokens[0], self.config.image_tokens[2], self.config.lm.width, obs.shape[0]
        t = self.view_tokens(obs)
        query = self.pointer_query(action_states.mean(1)).reshape(b, v, 1, width)
        weights = torch.softmax((self.pointer_key(t) * query).sum(-1) / math.sqrt(width), dim=-1)
        kind = self.config.lm.pointer_values
        if kind == "geometry":
            values = t[..., :POINTER_GEOMETRY]
        elif kind == "geometry_feature":
            values = torch.cat([t[..., :POINTER_GEOMETRY], t[..., d - self._feature_dim():d]], -1)
        elif kind == "geometry_yaw":
            values = torch.cat([t[..., :POINTER_GEOMETRY], self.token_yaws(t)], -1)
        else:
            values = t
        return (weights[..., None] * values).sum(2), weights

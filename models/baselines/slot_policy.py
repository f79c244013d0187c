"""What the slot policies share: the action frame's mask, the MLP slot encoder and
:class:`SlotPolicy` (config, normalizer, observation check, action frame)."""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import nn

from ..common.normalization import Normalizer
from .slot_config import PrivilegedConfig
from .slots import OBJECT_FEATURES
from .tcp import TCP_DIM


def relative_mask(config: PrivilegedConfig) -> np.ndarray:
    """(D,) float32: 1 where a relative chunk is relative to the state, 0 where it is absolute.

    With tool-pose rows the gripper width stays absolute: the measured fingers lag the command by
    up to a second while they close, so a width relative to the measured one restarts the close
    at every new chunk (the hand opens again before it has closed; seen in closed loop with
    joint rows, where every dimension is relative).
    """
    mask = np.ones(config.embodiment.action_dim, np.float32)
    if config.action_space == "tcp":
        mask[TCP_DIM - 1] = 0.0
    return mask


def slot_encoder(config: PrivilegedConfig, in_dim: int | None = None) -> nn.Sequential:
    """The MLP over the ordered slots (and velocities) -> (B, cond_dim) decoder condition;
    ``in_dim`` another input width for the same MLP (default: ``config.encoder_dim``)."""
    h = config.hidden_dim
    return nn.Sequential(nn.Linear(config.encoder_dim if in_dim is None else in_dim, h), nn.LayerNorm(h), nn.Mish(),
                         nn.Linear(h, h), nn.LayerNorm(h), nn.Mish(), nn.Linear(h, config.cond_dim))


class SlotPolicy(nn.Module):
    """What the privileged policy and DiVLA over object tokens (models/baselines/object_divla.py) share:
    the config, the normalizer, the observation check and the action frame."""

    def __init__(self, config: PrivilegedConfig):
        super().__init__()
        self.config = copy.deepcopy(config)
        emb = self.config.embodiment
        width = emb.action_dim * (self.config.decoder.horizon if self.config.action_norm_per_step else 1)
        self.normalizer = Normalizer({"action": self.config.action_norm, "state": self.config.state_norm},
                                     {emb.name: {"action": width, "state": emb.state_dim}})

    @property
    def _emb(self) -> str:
        return self.config.embodiment.name

    def set_normalization(self, *, action: dict, state: dict) -> None:
        self.normalizer.set_stats(self._emb, "action", action)
        self.normalizer.set_stats(self._emb, "state", state)

    def _check(self, obs: torch.Tensor, state: torch.Tensor) -> None:
        if obs.ndim != 2 or obs.shape[1] != self.config.obs_dim:
            if self.config.image_tokens is not None:
                v, k, d = self.config.image_tokens
                raise ValueError(f"obs must be (B, {self.config.obs_dim}): {v} views x {k} image tokens x {d}, "
                                 f"then the scaled joint velocities if velocity_scale is set; got {tuple(obs.shape)}")
            raise ValueError(f"obs must be (B, {self.config.obs_dim}) ({len(self.config.identities)} "
                             f"identities x {OBJECT_FEATURES}, then the scaled joint velocities if "
                             f"velocity_scale is set), got {tuple(obs.shape)}")
        self._check_state(obs, state)

    def _check_state(self, obs: torch.Tensor, state: torch.Tensor) -> None:
        emb = self.config.embodiment
        if state.ndim != 2 or state.shape != (obs.shape[0], emb.state_dim):
            raise ValueError(f"state must be (B, {emb.state_dim}), got {tuple(state.shape)}")

    def _norm_actions(self, chunks: torch.Tensor, inverse: bool = False) -> torch.Tensor:
        return self.normalizer.normalize_chunks(chunks, self._emb, per_step=self.config.action_norm_per_step,
                                                inverse=inverse)

    def _to_frame(self, actions: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        if self.config.embodiment.action_frame == "relative":
            return actions.float() - self._offset(state)
        return actions.float()

    def _offset(self, state: torch.Tensor) -> torch.Tensor:
        """What a relative chunk is relative to: the state, (B, 1, D); with tool-pose rows, not in
        the gripper width (:func:`relative_mask`)."""
        return state.float()[:, None, :] * torch.from_numpy(relative_mask(self.config)).to(state.device)

    def _subgoal_head(self) -> nn.Module | None:
        """The training-only subgoal head (PrivilegedConfig.subgoal_weight), or None; build it
        last, so the other weights draw the same initialisation with or without it."""
        if not self.config.subgoal_weight > 0:
            return None
        h, d = self.config.hidden_dim, self.config.embodiment.action_dim
        return nn.Sequential(nn.Linear(self.config.cond_dim, h), nn.Mish(), nn.Linear(h, d))

    def _subgoal_loss(self, cond: torch.Tensor, batch: dict, state: torch.Tensor) -> torch.Tensor:
        """MSE of the subgoal head over the condition against ``batch["subgoal"]`` (B, D) raw rows,
        in the action frame and normalization; 0 without a head."""
        if self.subgoal_head is None:
            return cond.new_zeros(())
        if "subgoal" not in batch:
            raise ValueError(f"config.subgoal_weight={self.config.subgoal_weight} needs batch['subgoal'] "
                             f"(B, {self.config.embodiment.action_dim}): the raw row at each phrase's end")
        target = self._norm_actions(self._to_frame(batch["subgoal"][:, None], state))[:, 0]
        return torch.nn.functional.mse_loss(self.subgoal_head(cond), target)

    def _raw_subgoal(self, cond: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The subgoal head's raw (B, D) row for a condition and the raw (B, S) state (a
        diagnostic: nothing acts on it)."""
        return self._raw_actions(self.subgoal_head(cond)[:, None], state)[:, 0]

    def _raw_actions(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The decoder's normalized (B, H, D) chunk -> raw chunks, given the raw (B, S) state."""
        a = self._norm_actions(x, inverse=True)
        return a + self._offset(state) if self.config.embodiment.action_frame == "relative" else a

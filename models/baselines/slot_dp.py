"""Diffusion Policy over object slots or image tokens: the DiVLA decoder without a language model.

Not a model of the paper: its Diffusion Policy comparison, and robomimic's "low-dim" policy. Its
observation is either the simulator's true object poses (the privileged diagnostic: it sees what
no camera policy can) or, in a camera-only pipeline, a localizer's slots or a frozen encoder's
image tokens (``config.image_tokens``, the DP arm of issue #36). A small MLP stands where the VLM
would, and it otherwise decodes exactly as DiVLA does (the same ActionDecoder: denoiser,
schedules, prediction type, action frame, per-embodiment head; no reasoning injection).

The observation (built outside this package, e.g. by divla_drake.privileged, which has the robot's
kinematics) is a flat float vector: ``len(identities) * OBJECT_FEATURES`` entries, one slot per
object identity the policy was trained on, in ``config.identities`` order, holding
:data:`OBJECT_FEATURES` numbers (see :func:`slot_features`), zeros for an identity not in the
scene; then, with ``config.velocity_scale``, the joint velocities divided by it.
"""

from __future__ import annotations

import torch

from ..common.data_parallel import WHOLE, Shard
from ..divla.action_decoder import ActionDecoder
from .slot_config import PrivilegedConfig
from .slot_policy import SlotPolicy, slot_encoder
from .slots import expand_image_tokens, order_slots


class SlotDiffusionPolicy(SlotPolicy):
    """MLP over (object slots, normalized state) -> condition -> DiVLA's ActionDecoder."""

    def __init__(self, config: PrivilegedConfig):
        super().__init__(config)
        cfg = self.config
        self.encoder = slot_encoder(cfg)
        self.decoder = ActionDecoder(cfg.decoder, cfg.cond_dim, None, (cfg.embodiment,))
        self.subgoal_head = self._subgoal_head()

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim) observations -> (B, cond_dim) decoder condition."""
        if self.config.slot_order == "nearest" and self.config.image_tokens is None:
            obs = order_slots(obs, len(self.config.identities), self.config.max_objects)
        if self.config.image_tokens is not None:
            obs = expand_image_tokens(obs, self.config.image_tokens, self.config.token_fourier)
        return self.encoder(obs)

    def compute_loss(self, batch: dict, generator: torch.Generator | None = None,
                     shard: Shard = WHOLE) -> torch.Tensor | dict[str, torch.Tensor]:
        """L_diff on a batch of ``obs`` (B, F), raw ``state`` (B, S), raw ``actions`` (B, H, D)
        and ``action_is_pad`` (B, H); ``shard``: this process's part of a data-parallel batch
        (models/common/data_parallel.py). With a subgoal head (``subgoal`` (B, D) in the batch)
        the dict ``loss`` = L_diff + subgoal_weight * L_subgoal, ``diffusion_loss``,
        ``ntp_loss`` (0), ``subgoal_loss``."""
        obs, state = batch["obs"].float(), batch["state"].float()
        self._check(obs, state)
        actions = self._norm_actions(self._to_frame(batch["actions"], state))
        cond = self.encode(obs)
        diff = self.decoder.loss(actions, batch.get("action_is_pad"), cond,
                                 self.normalizer.normalize(state, self._emb, "state"), None, self._emb,
                                 generator, shard=shard)
        if self.subgoal_head is None:
            return diff
        sub = self._subgoal_loss(cond, batch, state)
        return {"loss": diff + self.config.subgoal_weight * sub, "diffusion_loss": diff,
                "ntp_loss": diff.new_zeros(()), "subgoal_loss": sub}

    @torch.no_grad()
    def predict_action_chunk(self, obs: torch.Tensor, state: torch.Tensor,
                             generator: torch.Generator | None = None) -> torch.Tensor:
        """Raw (B, H, D) action chunks for (B, F) observations and raw (B, S) states."""
        obs, state = obs.float(), state.float()
        self._check(obs, state)
        x = self.decoder.sample(self.encode(obs), self.normalizer.normalize(state, self._emb, "state"),
                                None, self._emb, generator)
        return self._raw_actions(x, state)

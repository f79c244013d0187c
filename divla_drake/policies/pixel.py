"""The pixel DiVLA at run time: the frozen encoder's image tokens into the DiVLA checkpoint.

It sees what the paper's robot has: the camera images, the joint state and the instruction. No
camera calibration, no object poses, no ordering of objects and no mask of the sorted ones: the
encoder (divla_drake/perception/category_encoder.py) turns the views into image tokens, and the
language model (models/baselines/pixel_divla.py) decides from them what to take and says so.
"""

from __future__ import annotations

import numpy as np

from divla_drake.perception.category_encoder import FrozenEncoder
from divla_drake.policies.slot_policy import PrivilegedPolicy, token_observation


class PixelPolicy:
    """An ``infer(obs)`` policy on the views, the joint state and the instruction alone (a plain
    PolicySystem renders the cameras for it): the pixel DiVLA, its ablation, or Diffusion Policy
    over the same image tokens (a checkpoint trained with ``--tokens`` and no LM)."""

    observes_object_poses = False

    def __init__(self, policy: PrivilegedPolicy, encoder: FrozenEncoder):
        cfg = policy.model.config
        want = (len(encoder.cameras), encoder.net.tokens_per_view, encoder.net.token_dim)
        if cfg.image_tokens is None or tuple(cfg.image_tokens) != want:
            raise ValueError(f"the policy reads image tokens {cfg.image_tokens}; the encoder gives {want} "
                             f"(views, tokens per view, width): pair the policy with the encoder it was trained on")
        self.policy, self.encoder = policy, encoder
        self.last_tokens: np.ndarray | None = None  # what the policy saw at the last query

    @property
    def n_action_steps(self) -> int:
        return self.policy.n_action_steps

    def fork(self) -> PixelPolicy:
        """The same networks with episode state of its own (the loaders share one policy per
        process; a policy server gives each connection a fork)."""
        return PixelPolicy(self.policy.fork(), self.encoder)

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)
        self.last_tokens = None

    def infer(self, obs: dict) -> dict:
        self.last_tokens = self.encoder(obs["images"])
        state = np.asarray(obs["state"], np.float32)
        cfg = self.policy.model.config
        velocity = None
        if cfg.velocity_scale is not None:
            # A still scene (the VQA probe's) may come without the joint state: the arm is at rest.
            joint_state = obs.get("joint_state")
            velocity = np.zeros(len(state)) if joint_state is None else \
                np.asarray(joint_state, float)[len(state):2 * len(state)]
        return self.policy.act(token_observation(self.last_tokens, velocity, cfg.velocity_scale), obs)

"""The inference seam: ``DiVLAPolicy.infer(obs) -> {"reasoning", "actions", ...}`` (openpi style).

The policy owns everything that makes a simulated episode reproducible: a ``torch.Generator``
(re-seeded by :meth:`DiVLAPolicy.reset`) for the diffusion noise, and the reasoning cache, which
regenerates the reasoning every ``reasoning_every`` queries (or when the instruction changes) and
otherwise re-feeds the cached reasoning tokens, skipping the autoregressive loop.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import CheckpointError, load_checkpoint, read_metadata
from .configuration import DiVLAConfig
from .modeling import DiVLA


class DiVLAPolicy:
    """A DiVLA model behind ``infer(obs)``; one instance per simulated robot."""

    def __init__(
        self,
        model: DiVLA,
        *,
        embodiment: str | None = None,
        reasoning_every: int = 1,
        generate_reasoning: bool = True,
        max_reasoning_tokens: int | None = None,
        num_inference_steps: int | None = None,
        seed: int = 0,
    ):
        """Wraps a model for single-robot inference.

        Args:
            model: a DiVLA model with normalization statistics for ``embodiment``.
            embodiment: robot name (default: the model config's first embodiment).
            reasoning_every: regenerate the reasoning every N queries (1 = every query).
            generate_reasoning: False runs with an empty reasoning (timing / ablation).
            max_reasoning_tokens: generation cap (default: the model config's).
            num_inference_steps: DDIM steps (default: the model config's).
            seed: initial seed of the policy's generator.
        """
        if reasoning_every < 1:
            raise ValueError(f"{reasoning_every=} must be >= 1")
        self.model = model.eval()
        self.embodiment = embodiment or model.config.embodiments[0].name
        self._spec = model.config.embodiment(self.embodiment)
        for key in ("action", "state"):
            # Fail at construction rather than at the first query of an episode.
            model.normalizer.require(self.embodiment, key)
        self.reasoning_every = reasoning_every
        self.generate_reasoning = generate_reasoning and model.config.has_lm
        self.max_reasoning_tokens = max_reasoning_tokens
        self.num_inference_steps = num_inference_steps
        self._generator = torch.Generator(device=model.device)
        self.nan_total = 0  # NaN/inf action entries replaced since construction.
        self.reset(seed)

    @classmethod
    def from_checkpoint(
        cls, path: str | Path, *, device: str | torch.device = "cpu", **kwargs
    ) -> DiVLAPolicy:
        """Loads a checkpoint directory (models.checkpoint) and wraps it; kwargs go to __init__.

        The embodiment defaults to the one the checkpoint was trained for (its meta.json's
        ``embodiment``, written by divla_drake.train), else the config's first.
        """
        model = load_checkpoint(path, device=device)  # first: it explains a missing directory
        if kwargs.get("embodiment") is None:
            kwargs["embodiment"] = read_metadata(path).get("embodiment")
            known = [e.name for e in model.config.embodiments]
            if kwargs["embodiment"] is not None and kwargs["embodiment"] not in known:
                raise CheckpointError(
                    f"{Path(path) / 'meta.json'} names embodiment {kwargs['embodiment']!r}, which its "
                    f"config.json does not have (known: {known}). Fix: set meta.json's embodiment to "
                    f"one of them, or re-save the checkpoint")
        return cls(model, **kwargs)

    # ------------------------------------------------------------------ properties from the config
    @property
    def config(self) -> DiVLAConfig:
        return self.model.config

    @property
    def camera_names(self) -> tuple[str, ...]:
        return self.config.camera_names

    @property
    def image_size(self) -> int:
        """Square side length every camera image must have."""
        return self.config.image_size

    @property
    def action_dim(self) -> int:
        return self._spec.action_dim

    @property
    def state_dim(self) -> int:
        return self._spec.state_dim

    @property
    def horizon(self) -> int:
        return self.config.decoder.horizon

    @property
    def n_action_steps(self) -> int:
        """How many of the ``horizon`` predicted steps the caller should execute per query."""
        return self.config.n_action_steps

    # ------------------------------------------------------------------ state
    def reset(self, seed: int | None = None) -> None:
        """Starts an episode: clears the reasoning cache and re-seeds the generator."""
        if seed is not None:
            self._seed = int(seed)
        self._generator.manual_seed(self._seed)
        self._query_count = 0
        self._cached_ids: list[int] | None = None
        self._cached_instruction: str | None = None

    # ------------------------------------------------------------------ inference
    def _validate(self, obs: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor, str]:
        for key in ("images", "state", "instruction"):
            if key not in obs:
                raise ValueError(
                    f"observation lacks {key!r}; expected keys images, state, instruction"
                )
        images = obs["images"]
        if not isinstance(images, Mapping):
            raise TypeError(
                f"obs['images'] must be a dict camera name -> image, got {type(images)}"
            )
        if set(images) != set(self.camera_names):
            raise ValueError(
                f"expected {len(self.camera_names)} images named {list(self.camera_names)}, got "
                f"{len(images)}: {sorted(images)}"
            )
        s = self.image_size
        views = []
        for name in self.camera_names:
            img = np.asarray(images[name])
            if img.shape != (s, s, 3) or img.dtype != np.uint8:
                raise ValueError(
                    f"camera {name!r}: expected a ({s}, {s}, 3) uint8 image, got {img.shape} "
                    f"{img.dtype}"
                )
            views.append(torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1))
        state = np.asarray(obs["state"], dtype=np.float32).reshape(-1)
        if state.shape != (self.state_dim,):
            raise ValueError(f"state: expected shape ({self.state_dim},), got {state.shape}")
        if not np.isfinite(state).all():
            raise ValueError(f"state has non-finite values: {state.tolist()}")
        instruction = obs["instruction"]
        if not isinstance(instruction, str):
            raise TypeError(f"instruction must be a str, got {type(instruction)}")
        device = self.model.device
        image_t = torch.stack(views)[None].to(device)  # (1, V, 3, S, S) uint8
        return image_t, torch.from_numpy(state)[None].to(device), instruction

    def infer(self, obs: Mapping[str, Any]) -> dict[str, Any]:
        """One policy query.

        Args:
            obs: ``{"images": {camera: (S, S, 3) uint8}, "state": (state_dim,) array,
                "instruction": str}``.

        Returns:
            dict with ``reasoning`` (str), ``actions`` ((horizon, action_dim) float32, never NaN),
            ``nan_count`` (entries that were NaN/inf and got replaced), ``reasoning_regenerated``
            (bool) and ``query_index`` (int, since the last reset).
        """
        images, state, instruction = self._validate(obs)
        regenerate = (
            self._cached_ids is None
            or instruction != self._cached_instruction
            or self._query_count % self.reasoning_every == 0
        )
        cached = None if regenerate else [self._cached_ids]
        out = self.model.predict_action_chunk(
            images,
            state,
            [instruction],
            embodiment=self.embodiment,
            reasoning=cached,
            generate_reasoning=self.generate_reasoning,
            max_reasoning_tokens=self.max_reasoning_tokens,
            generator=self._generator,
            num_inference_steps=self.num_inference_steps,
        )
        self._cached_ids = list(out["reasoning_ids"][0])
        self._cached_instruction = instruction
        x = out["actions_normalized"][0]
        bad = ~torch.isfinite(x)
        nan_count = int(bad.sum())
        if nan_count:
            self.nan_total += nan_count
            warnings.warn(
                f"policy sampled {nan_count} non-finite action entries (query "
                f"{self._query_count}); replaced by the range centre and clipped",
                RuntimeWarning,
                stacklevel=2,
            )
            lim = self.config.decoder.clip_sample_range
            x = torch.where(bad, torch.zeros_like(x), x).clamp(-lim, lim)
            actions = self.model.actions_from_normalized(x[None], state, self.embodiment)[0]
        else:
            actions = out["actions"][0]
        result = {
            "reasoning": out["reasoning"][0],
            "actions": actions.cpu().numpy().astype(np.float32),
            "nan_count": nan_count,
            "reasoning_regenerated": regenerate,
            "query_index": self._query_count,
        }
        self._query_count += 1
        return result

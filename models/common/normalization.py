"""Action and state normalization statistics, per embodiment, saved with the checkpoint.

Missing statistics RAISE (:class:`MissingStatisticsError`): a model that silently passed raw
joint angles through a normalizer that had no statistics would train or act on the wrong scale.

Modes:

* ``min_max``: ``(x - center) / half_range`` maps [min, max] to [-1, 1], the range DDIM's
  ``clip_sample`` clips to (Diffusion Policy's convention).
* ``mean_std``: ``(x - mean) / std``.

Dimensions whose range (or std) is below ``EPS`` (e.g. a gripper that never moved in the data)
are only centred, not scaled, so they map to 0 instead of dividing by ~0.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

EPS = 1e-6
STAT_NAMES = {"min_max": ("min", "max"), "mean_std": ("mean", "std")}


class MissingStatisticsError(ValueError):
    """Normalization was requested for an embodiment/key that has no statistics."""


def compute_stats(data: np.ndarray | torch.Tensor, mode: str) -> dict[str, np.ndarray]:
    """Statistics of ``data`` (N, D) for ``mode``, as float32 arrays of shape (D,)."""
    x = np.asarray(data, dtype=np.float64).reshape(-1, np.shape(data)[-1])
    if mode == "min_max":
        return {"min": x.min(0).astype(np.float32), "max": x.max(0).astype(np.float32)}
    if mode == "mean_std":
        return {"mean": x.mean(0).astype(np.float32), "std": x.std(0).astype(np.float32)}
    raise ValueError(f"unknown normalization {mode=}; known: {sorted(STAT_NAMES)}")


class Normalizer:
    """Holds ``stats[embodiment][key][stat] -> (D,) float32 tensor`` for key in action/state."""

    def __init__(self, modes: Mapping[str, str], dims: Mapping[str, Mapping[str, int]]):
        """Creates an empty normalizer (statistics are added with set_stats).

        Args:
            modes: ``{"action": mode, "state": mode}``.
            dims: ``{embodiment: {"action": D, "state": S}}``; statistics must match these widths.
        """
        for key, mode in modes.items():
            if mode not in STAT_NAMES:
                raise ValueError(f"unknown normalization mode {mode!r} for {key!r}")
        self.modes = dict(modes)
        self.dims = {e: dict(d) for e, d in dims.items()}
        self.stats: dict[str, dict[str, dict[str, torch.Tensor]]] = {}

    def add_embodiment(self, name: str, dims: Mapping[str, int]) -> None:
        """Registers a new embodiment (no statistics yet)."""
        self.dims[name] = dict(dims)

    def set_stats(self, embodiment: str, key: str, stats: Mapping[str, np.ndarray]) -> None:
        """Stores statistics after checking names, widths and finiteness."""
        if embodiment not in self.dims:
            raise KeyError(f"unknown embodiment {embodiment!r}; known: {sorted(self.dims)}")
        if key not in self.modes:
            raise KeyError(f"unknown key {key!r}; known: {sorted(self.modes)}")
        names = STAT_NAMES[self.modes[key]]
        missing = [n for n in names if n not in stats]
        if missing:
            raise MissingStatisticsError(
                f"{embodiment}/{key}: mode {self.modes[key]!r} needs {names}, missing {missing}"
            )
        dim = self.dims[embodiment][key]
        out = {}
        for n in names:
            t = torch.as_tensor(np.asarray(stats[n], dtype=np.float32)).reshape(-1).clone()
            if t.numel() != dim:
                raise ValueError(f"{embodiment}/{key}/{n}: expected {dim} values, got {t.numel()}")
            if not torch.isfinite(t).all():
                raise ValueError(f"{embodiment}/{key}/{n} has non-finite values: {t.tolist()}")
            out[n] = t
        self.stats.setdefault(embodiment, {})[key] = out

    def has_stats(self, embodiment: str, key: str) -> bool:
        return key in self.stats.get(embodiment, {})

    def require(self, embodiment: str, key: str) -> None:
        """Raises :class:`MissingStatisticsError` unless ``embodiment``/``key`` has statistics."""
        if not self.has_stats(embodiment, key):
            raise MissingStatisticsError(
                f"no {key!r} normalization statistics for embodiment {embodiment!r}. Fix: call "
                f"model.set_normalization({embodiment!r}, action=..., state=...) with "
                f"{STAT_NAMES[self.modes[key]]} from the training data (models.normalization."
                "compute_stats), or use a checkpoint that contains them."
            )

    def _affine(self, embodiment: str, key: str, device) -> tuple[torch.Tensor, torch.Tensor]:
        """(center, scale) such that normalized = (x - center) / scale."""
        self.require(embodiment, key)
        s = self.stats[embodiment][key]
        if self.modes[key] == "min_max":
            center, scale = (s["max"] + s["min"]) / 2, (s["max"] - s["min"]) / 2
        else:
            center, scale = s["mean"], s["std"]
        scale = torch.where(scale < EPS, torch.ones_like(scale), scale)
        return center.to(device), scale.to(device)

    def normalize(self, x: torch.Tensor, embodiment: str, key: str) -> torch.Tensor:
        """x: (..., D) raw -> (..., D) normalized float32."""
        center, scale = self._affine(embodiment, key, x.device)
        self._check_dim(x, embodiment, key)
        return (x.float() - center) / scale

    def unnormalize(self, x: torch.Tensor, embodiment: str, key: str) -> torch.Tensor:
        """x: (..., D) normalized -> (..., D) raw float32."""
        center, scale = self._affine(embodiment, key, x.device)
        self._check_dim(x, embodiment, key)
        return x.float() * scale + center

    def normalize_chunks(self, chunks: torch.Tensor, embodiment: str, *, per_step: bool,
                         inverse: bool = False) -> torch.Tensor:
        """(..., H, D) action chunks <-> normalized, with statistics per joint (D of them) or, with
        ``per_step``, per chunk step and joint (H x D)."""
        f = self.unnormalize if inverse else self.normalize
        if not per_step:
            return f(chunks, embodiment, "action")
        return f(chunks.flatten(-2), embodiment, "action").reshape(chunks.shape)

    def _check_dim(self, x, embodiment, key):
        if x.shape[-1] != self.dims[embodiment][key]:
            raise ValueError(
                f"{embodiment}/{key}: expected last dim {self.dims[embodiment][key]}, got "
                f"shape {tuple(x.shape)}"
            )

    def to_dict(self) -> dict:
        """JSON-ready; float32 -> Python float -> float32 is exact, so reload is bit-exact."""
        return {
            "modes": self.modes,
            "dims": self.dims,
            "stats": {
                e: {k: {n: t.tolist() for n, t in kv.items()} for k, kv in ks.items()}
                for e, ks in self.stats.items()
            },
        }

    @classmethod
    def from_dict(cls, data: Mapping) -> Normalizer:
        norm = cls(data["modes"], data["dims"])
        for e, ks in data["stats"].items():
            for k, kv in ks.items():
                norm.set_stats(e, k, {n: np.asarray(v, dtype=np.float32) for n, v in kv.items()})
        return norm

"""A privileged-state diffusion policy: the DiVLA decoder conditioned on true object poses.

Not a model of the paper: a diagnostic, robomimic's "low-dim" policy. It sees what no camera
policy can, the simulator's object poses, through a small MLP instead of a VLM, and otherwise
decodes exactly as DiVLA does (the same ActionDecoder: U-Net, schedules, prediction type, action
frame, per-embodiment head; no reasoning injection). Trained on the same demonstrations, it
separates the two ways a camera policy can fail: if it sorts, the imitation recipe works and what
is missing is perception; if it does not, vision is not the first thing to fix.

The observation (built outside this package, e.g. by divla_drake.privileged, which has the robot's
kinematics) is a flat float vector: ``len(identities) * OBJECT_FEATURES`` entries, one slot per
object identity the policy was trained on, in ``config.identities`` order, holding
:data:`OBJECT_FEATURES` numbers (see :func:`slot_features`), zeros for an identity not in the
scene; then, with ``config.velocity_scale``, the joint velocities divided by it.
"""

from __future__ import annotations

import copy
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from .action_decoder import ActionDecoder
from .config import ConfigError, DecoderConfig, EmbodimentConfig
from .config_io import _ADDED_LATER, _from_dict, config_to_dict
from .normalization import Normalizer

# present, world xyz over the workspace in [-1, 1], xyz in the tool frame / REL_SCALE (clipped to
# +-2), and the object's rotation as the first two columns of its rotation matrix (Zhou et al.'s
# continuous 6D form; the grasp's yaw and the grasp point's offset follow from it).
OBJECT_FEATURES = 13
# The workspace (world frame, m): the table area the layouts use, the box and the space above
# them; outside it an object counts as absent (fell off). Positions in the tool frame are divided
# by REL_SCALE and clipped to +-2: the precise part of the range is the last 30 cm of an approach.
# divla_drake.pretrain_vision uses the same three.
WORKSPACE_LO = np.array([0.15, -0.60, -0.05])
WORKSPACE_HI = np.array([0.85, 0.45, 0.45])
REL_SCALE = 0.3
SLOT_ORDERS = ("identity", "nearest")
ACTION_SPACES = ("joint", "tcp")
TCP_DIM = 10  # xyz, the first two columns of the rotation, gripper width


def tcp_vector(X: np.ndarray, width) -> np.ndarray:
    """(..., 4, 4) tool poses and (...) gripper widths -> (..., TCP_DIM) float32 rows."""
    X = np.asarray(X, float)
    rot = np.swapaxes(X[..., :3, :2], -1, -2).reshape(*X.shape[:-2], 6)
    return np.concatenate([X[..., :3, 3], rot, np.asarray(width, float)[..., None]], -1).astype(np.float32)


def pose_from_tcp_vector(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`tcp_vector`: (..., 4, 4) poses (rotation re-orthonormalized by
    Gram-Schmidt, as Zhou et al.) and (...) widths."""
    v = np.asarray(v, float)
    a, b = v[..., 3:6], v[..., 6:9]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    y = b - (x * b).sum(-1, keepdims=True) * x
    y = y / np.linalg.norm(y, axis=-1, keepdims=True)
    X = np.zeros((*v.shape[:-1], 4, 4))
    X[..., :3, 0], X[..., :3, 1], X[..., :3, 2] = x, y, np.cross(x, y)
    X[..., :3, 3], X[..., 3, 3] = v[..., :3], 1.0
    return X, v[..., 9]
FILE_CONFIG, FILE_WEIGHTS, FILE_NORM, FILE_META = ("privileged.json", "model.safetensors",
                                                    "normalization.json", "meta.json")


def in_region(p_W: np.ndarray, region) -> bool:
    """Whether world point p_W (3,) lies in the box ``region`` (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi)."""
    lo, hi = np.asarray(region[:3], float), np.asarray(region[3:], float)
    return bool(np.all((p_W >= lo) & (p_W <= hi)))


def slot_features(p_W: np.ndarray, R_W: np.ndarray, X_WT: np.ndarray, absent_region=None) -> np.ndarray:
    """One object's slot: (OBJECT_FEATURES,) float32 from its world position (3,), rotation
    (3, 3) and the tool's world pose X_WT (4, 4). Outside the workspace, or inside
    ``absent_region`` (:attr:`PrivilegedConfig.absent_region`), it reads as absent."""
    p_W = np.asarray(p_W, float)
    out = np.zeros(OBJECT_FEATURES, np.float32)
    if not in_region(p_W, (*WORKSPACE_LO, *WORKSPACE_HI)):
        return out
    if absent_region is not None and in_region(p_W, absent_region):
        return out
    out[0] = 1.0
    out[1:4] = 2 * (p_W - WORKSPACE_LO) / (WORKSPACE_HI - WORKSPACE_LO) - 1
    out[4:7] = np.clip(X_WT[:3, :3].T @ (p_W - X_WT[:3, 3]) / REL_SCALE, -2, 2)
    out[7:13] = np.asarray(R_W, float)[:, :2].T.reshape(-1)
    return out


@dataclass
class ObjectLMConfig:
    """The LM of models.object_divla.ObjectDiVLA (PrivilegedConfig.lm; None: the MLP encoder)."""

    # Sized for a CPU step of ~0.15 s at batch 256 (a 128-wide, 4-layer LM with 4x MLPs: 0.4 s).
    width: int = 96
    layers: int = 3
    heads: int = 4
    mlp_ratio: int = 2
    num_action_tokens: int = 4
    reasoning_injection: bool = True
    ntp_weight: float = 10.0  # alpha of the paper
    max_text_len: int = 32
    max_reasoning_tokens: int = 16
    max_positions: int = 96
    # The normalized robot state (tool pose, gripper width) in the prefix. The image
    # DiVLA sees the gripper; object tokens do not, and without it the LM cannot tell "grabbing"
    # from "placing" (it said "placing" beside an open, empty gripper in closed loop).
    state_token: bool = True
    # The decoder also reads the slots, through the privileged policy's MLP encoder, its output
    # added to the action tokens' condition. A departure from the paper (its decoder sees the
    # objects only through the action tokens): without it the LM-conditioned decoder reached
    # 6-8 cm from the goal object in closed loop where the MLP over the same slots reached 2 cm.
    slot_skip: bool = False

    def __post_init__(self):
        if self.width % self.heads:
            raise ConfigError(f"lm.width ({self.width}) must be a multiple of lm.heads ({self.heads})")
        if min(self.layers, self.num_action_tokens, self.max_text_len, self.max_reasoning_tokens) < 1:
            raise ConfigError(f"lm.layers, num_action_tokens, max_text_len and max_reasoning_tokens must be "
                              f">= 1, got {self}")
        if self.ntp_weight < 0:
            raise ConfigError(f"lm.ntp_weight must be >= 0, got {self.ntp_weight}")


@dataclass
class PrivilegedConfig:
    """The privileged policy: which identities it observes, its encoder and its decoder."""

    identities: tuple[str, ...]
    embodiment: EmbodimentConfig = field(
        default_factory=lambda: EmbodimentConfig("franka", 8, 8, action_frame="relative"))
    decoder: DecoderConfig = field(default_factory=lambda: DecoderConfig(prediction_type="sample"))
    hidden_dim: int = 256
    cond_dim: int = 128
    n_action_steps: int = 8
    action_norm: str = "min_max"
    state_norm: str = "min_max"
    # Statistics per chunk step (H x D of them) instead of per joint (D). A relative chunk's first
    # step moves millimetres and its last tens of centimetres; one scale for all makes the first
    # steps as coarse as the last (a normalized error of 0.05 is then ~4 cm at the tool).
    action_norm_per_step: bool = False
    # Joint velocities in the observation, divided by these (per joint, e.g. their std in the
    # data), or None for none. The commanded targets lead the measured joints by an amount that
    # depends on how fast they move, which the positions alone do not say (Diffusion Policy sees
    # two observation steps for the same reason).
    velocity_scale: tuple[float, ...] | None = None
    # How the encoder sees the slots. "identity": one input block per identity, in `identities`
    # order. "nearest": the `max_objects` present objects nearest the tool, nearest first, each
    # with its identity as a one-hot. With ~100 demonstrations the identity layout lets the
    # network key each episode by which objects it holds and barely follow where they are (a
    # 5 cm shift of the object moves the approach ~1 cm); nearest-first puts the object being
    # reached (the expert's "nearest" order) in the same block in every episode, so one set of
    # weights learns the geometry from every grasp (the shift then moves it ~4 cm).
    slot_order: str = "identity"
    max_objects: int = 4
    # What the chunk's rows are. "joint": joint targets (DiVLA's). "tcp": tool poses
    # (:func:`tcp_vector`: xyz, 6D rotation, gripper width), the state being the current one, which
    # the caller turns into joint targets by IK. A grasp needs the fingers within millimetres of
    # the table; in joint space that is ~0.01 rad on the shoulder, a fraction of a percent of the
    # normalized range, while in tool space it is one coordinate.
    action_space: str = "joint"
    # A world box (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi) in which objects read as absent, or None.
    # Sorting's box: an object lying in it is done, but nearest-first it is the slot nearest the
    # tool right after its release, so the policy would have to learn to skip its first slot
    # exactly when it must choose the next object (privileged --hide-sorted).
    absent_region: tuple[float, ...] | None = None
    # DiVLA's LM over object tokens instead of the MLP encoder (models/object_divla.py), or None.
    lm: ObjectLMConfig | None = None

    def __post_init__(self):
        self.identities = tuple(self.identities)
        if self.slot_order not in SLOT_ORDERS:
            raise ConfigError(f"slot_order must be one of {SLOT_ORDERS}, got {self.slot_order!r}")
        if self.action_space not in ACTION_SPACES:
            raise ConfigError(f"action_space must be one of {ACTION_SPACES}, got {self.action_space!r}")
        if self.action_space == "tcp" and not (self.embodiment.action_dim == self.embodiment.state_dim == TCP_DIM):
            raise ConfigError(f"action_space 'tcp' needs an embodiment with action_dim = state_dim = {TCP_DIM}, "
                              f"got {self.embodiment}")
        if self.absent_region is not None:
            self.absent_region = tuple(float(v) for v in self.absent_region)
            r = self.absent_region
            if len(r) != 6 or not all(lo < hi for lo, hi in zip(r[:3], r[3:])):
                raise ConfigError(f"absent_region must be (x_lo, y_lo, z_lo, x_hi, y_hi, z_hi) with "
                                  f"lo < hi, got {r}")
        if self.max_objects < 1:
            raise ConfigError(f"max_objects must be >= 1, got {self.max_objects}")
        if self.velocity_scale is not None:
            self.velocity_scale = tuple(float(v) for v in self.velocity_scale)
            # Joint velocities: as many as the state has joints (with tool-pose states, the robot's).
            n_joints = self.embodiment.state_dim if self.action_space == "joint" else len(self.velocity_scale)
            if len(self.velocity_scale) != n_joints or min(self.velocity_scale) <= 0:
                raise ConfigError(f"velocity_scale needs {n_joints} positive entries, "
                                  f"got {self.velocity_scale}")
        if not self.identities or len(set(self.identities)) != len(self.identities):
            raise ConfigError(f"identities must be non-empty and distinct, got {self.identities}")
        if not 1 <= self.n_action_steps <= self.decoder.horizon:
            raise ConfigError(f"{self.n_action_steps=} must be in [1, horizon={self.decoder.horizon}]")

    @property
    def obs_dim(self) -> int:
        """Width of the observation vector the policy is given (identity slots, velocities)."""
        return len(self.identities) * OBJECT_FEATURES + self._extra

    @property
    def encoder_dim(self) -> int:
        """Width of what the encoder reads, after :func:`order_slots`."""
        if self.slot_order == "identity":
            return self.obs_dim
        n = len(self.identities)
        return min(self.max_objects, n) * (OBJECT_FEATURES + n) + self._extra

    @property
    def _extra(self) -> int:
        return 0 if self.velocity_scale is None else len(self.velocity_scale)


# Checkpoints from before the nearest-first slots had the identity layout.
_ADDED_LATER.update({(PrivilegedConfig, "slot_order"): "identity", (PrivilegedConfig, "max_objects"): 4,
                     (PrivilegedConfig, "action_space"): "joint", (PrivilegedConfig, "absent_region"): None,
                     (PrivilegedConfig, "lm"): None,
                     (ObjectLMConfig, "state_token"): False, (ObjectLMConfig, "slot_skip"): False})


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


def order_slots(obs: torch.Tensor, n_identities: int, max_objects: int) -> torch.Tensor:
    """(B, n_identities * OBJECT_FEATURES [+ rest]) identity slots -> (B, K * (OBJECT_FEATURES +
    n_identities) [+ rest]): the K = min(max_objects, n_identities) present objects nearest the
    tool first (distance from the tool-frame features; ties in identity order), each followed by
    its identity one-hot; absent entries are zeros."""
    b, width = obs.shape[0], n_identities * OBJECT_FEATURES
    slots = obs[:, :width].reshape(b, n_identities, OBJECT_FEATURES)
    present = slots[..., 0]
    distance = torch.linalg.vector_norm(slots[..., 4:7], dim=-1) + (1 - present) * 1e3
    k = min(max_objects, n_identities)
    idx = torch.argsort(distance, dim=1, stable=True)[:, :k]
    picked = slots.gather(1, idx[..., None].expand(-1, -1, OBJECT_FEATURES))
    onehot = nn.functional.one_hot(idx, n_identities).to(obs.dtype) * picked[..., :1]
    return torch.cat([torch.cat([picked, onehot], -1).reshape(b, -1), obs[:, width:]], 1)


def slot_encoder(config: PrivilegedConfig) -> nn.Sequential:
    """The MLP over the ordered slots (and velocities) -> (B, cond_dim) decoder condition."""
    h = config.hidden_dim
    return nn.Sequential(nn.Linear(config.encoder_dim, h), nn.LayerNorm(h), nn.Mish(),
                         nn.Linear(h, h), nn.LayerNorm(h), nn.Mish(), nn.Linear(h, config.cond_dim))


class SlotPolicy(nn.Module):
    """What the privileged policy and DiVLA over object tokens (models/object_divla.py) share:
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
        emb = self.config.embodiment
        if obs.ndim != 2 or obs.shape[1] != self.config.obs_dim:
            raise ValueError(f"obs must be (B, {self.config.obs_dim}) ({len(self.config.identities)} "
                             f"identities x {OBJECT_FEATURES}, then the scaled joint velocities if "
                             f"velocity_scale is set), got {tuple(obs.shape)}")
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
        return state.float()[:, None, :] * torch.from_numpy(relative_mask(self.config))

    def _raw_actions(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The decoder's normalized (B, H, D) chunk -> raw chunks, given the raw (B, S) state."""
        a = self._norm_actions(x, inverse=True)
        return a + self._offset(state) if self.config.embodiment.action_frame == "relative" else a


class PrivilegedPolicyNet(SlotPolicy):
    """MLP over (object slots, normalized state) -> condition -> DiVLA's ActionDecoder."""

    def __init__(self, config: PrivilegedConfig):
        super().__init__(config)
        cfg = self.config
        self.encoder = slot_encoder(cfg)
        self.decoder = ActionDecoder(cfg.decoder, cfg.cond_dim, None, (cfg.embodiment,))

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim) observations -> (B, cond_dim) decoder condition."""
        if self.config.slot_order == "nearest":
            obs = order_slots(obs, len(self.config.identities), self.config.max_objects)
        return self.encoder(obs)

    def compute_loss(self, batch: dict, generator: torch.Generator | None = None) -> torch.Tensor:
        """L_diff on a batch of ``obs`` (B, F), raw ``state`` (B, S), raw ``actions`` (B, H, D)
        and ``action_is_pad`` (B, H)."""
        obs, state = batch["obs"].float(), batch["state"].float()
        self._check(obs, state)
        actions = self._norm_actions(self._to_frame(batch["actions"], state))
        cond = self.encode(obs)
        return self.decoder.loss(actions, batch.get("action_is_pad"), cond,
                                 self.normalizer.normalize(state, self._emb, "state"), None, self._emb,
                                 generator)

    @torch.no_grad()
    def predict_action_chunk(self, obs: torch.Tensor, state: torch.Tensor,
                             generator: torch.Generator | None = None) -> torch.Tensor:
        """Raw (B, H, D) action chunks for (B, F) observations and raw (B, S) states."""
        obs, state = obs.float(), state.float()
        self._check(obs, state)
        x = self.decoder.sample(self.encode(obs), self.normalizer.normalize(state, self._emb, "state"),
                                None, self._emb, generator)
        return self._raw_actions(x, state)


def save_privileged(model: SlotPolicy, path: str | Path, metadata: dict | None = None) -> Path:
    """Writes the config, weights, statistics and metadata into the directory ``path``."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    (path / FILE_CONFIG).write_text(json.dumps(config_to_dict(model.config), indent=1))
    save_file({k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()},
              str(path / FILE_WEIGHTS))
    (path / FILE_NORM).write_text(json.dumps(model.normalizer.to_dict()))
    (path / FILE_META).write_text(json.dumps({"kind": "privileged", **(metadata or {})}, indent=1))
    if model.config.lm is not None:  # models/object_divla.py: its word tokenizer
        model.tokenizer.save(path)
    return path


def is_privileged_checkpoint(path: str | Path) -> bool:
    return (Path(path) / FILE_CONFIG).is_file()


def load_privileged(path: str | Path) -> SlotPolicy:
    """Rebuilds a model written by :func:`save_privileged`, in eval mode."""
    path = Path(path)
    missing = [f for f in (FILE_CONFIG, FILE_WEIGHTS, FILE_NORM) if not (path / f).is_file()]
    if missing:
        raise FileNotFoundError(f"{path} is not a privileged-policy checkpoint: {missing} missing; "
                                "train one with python -m divla_drake.privileged --out DIR")
    config = _from_dict(PrivilegedConfig, json.loads((path / FILE_CONFIG).read_text()), "")
    if config.lm is not None:
        from .object_divla import ObjectDiVLA
        from .tokenizer import load_tokenizer

        model = ObjectDiVLA(config, load_tokenizer(path))
    else:
        model = PrivilegedPolicyNet(config)
    model.load_state_dict(load_file(str(path / FILE_WEIGHTS)))
    model.normalizer = Normalizer.from_dict(json.loads((path / FILE_NORM).read_text()))
    return model.eval()

"""The object slots of the slot policies' observation: one fixed-width slot per object identity.

The observation (built outside this package, e.g. by divla_drake.privileged, which has the robot's
kinematics) is a flat float vector: ``len(identities) * OBJECT_FEATURES`` entries, one slot per
object identity the policy was trained on, in ``config.identities`` order, holding
:data:`OBJECT_FEATURES` numbers (see :func:`slot_features`), zeros for an identity not in the
scene; then, with ``config.velocity_scale``, the joint velocities divided by it.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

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


def expand_image_tokens(obs: torch.Tensor, image_tokens: tuple[int, int, int], bands: int) -> torch.Tensor:
    """(B, V*K*D + E) image tokens then extras -> (B, V*K*(D + 4*bands) + E): each token with the
    Fourier features of its (u, v) (its first two entries) appended (PrivilegedConfig.token_fourier)."""
    if not bands:
        return obs
    v, k, d = image_tokens
    b = obs.shape[0]
    t = obs[:, :v * k * d].reshape(b, v * k, d)
    freq = math.pi * 2.0 ** torch.arange(bands, dtype=obs.dtype, device=obs.device)
    angle = (t[..., :2, None] * freq).flatten(2)  # (B, VK, 2 * bands)
    t = torch.cat([t, angle.sin(), angle.cos()], -1)
    return torch.cat([t.reshape(b, -1), obs[:, v * k * d:]], 1)

"""Tool poses as chunk rows: xyz, the rotation's first two columns (Zhou et al.'s continuous 6D
form) and the gripper width, for the slot policies' ``action_space = "tcp"``."""

from __future__ import annotations

import numpy as np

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

"""Object rotations as the localizer sees them: per-camera yaw or 6-D features, and back."""

from __future__ import annotations

import numpy as np


# -- labels ------------------------------------------------------------------------------------
def camera_rotations(R_W: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    """Rotations (M, 3, 3) in the world -> their first two columns in each camera's frame (V, M, 6),
    in the order of models/baselines/slot_dp.py's slot features (column 0, then column 1)."""
    R_C = np.einsum("vji,mjk->vmik", X_WC[:, :3, :3], R_W)  # R_WC^T R_WO
    return np.swapaxes(R_C[..., :2], -1, -2).reshape(*R_C.shape[:2], 6)


def camera_yaws(X_WC: np.ndarray) -> np.ndarray:
    """Per view (V,): the heading in the table plane of the camera's x axis (image right), which
    no camera here points up or down."""
    return np.arctan2(X_WC[:, 1, 0], X_WC[:, 0, 0])


def yaw_features(R_W: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    """Upright objects' rotations (M, 3, 3) -> per view (V, M, 4): cos, sin of the yaw relative to
    the camera's heading, and of twice it. A shape that looks the same turned half a turn has no
    learnable yaw, only a learnable double yaw (the 6-D target averaged to zero on them), and a
    parallel grasp is the same both ways."""
    d = np.arctan2(R_W[:, 1, 0], R_W[:, 0, 0])[None] - camera_yaws(X_WC)[:, None]
    return np.stack([np.cos(d), np.sin(d), np.cos(2 * d), np.sin(2 * d)], -1)


ROTATIONS = {"yaw": 4, "6d": 6}  # label kind -> features per view and identity


def rotation_features(kind: str, R_W: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    if kind not in ROTATIONS:
        raise ValueError(f"unknown rotation labels {kind!r}; choose one of {sorted(ROTATIONS)}")
    return yaw_features(R_W, X_WC) if kind == "yaw" else camera_rotations(R_W, X_WC)


def decode_rotation(kind: str, rot: np.ndarray, w: np.ndarray, X_WC: np.ndarray) -> np.ndarray:
    """One identity's per-view features (V, F) and view weights (V,) -> a world rotation (3, 3)."""
    if kind == "6d":
        R_W = [np.concatenate([X_WC[v, :3, :3] @ rot[v, :3], X_WC[v, :3, :3] @ rot[v, 3:6]]) for v in range(len(w))]
        return gram_schmidt(np.average(R_W, axis=0, weights=w))
    psi = camera_yaws(X_WC)
    # Each view's votes turned into the world frame, weighted by its confidence and their length.
    one = np.sum(w[:, None] * _rotate2(rot[:, :2], psi), 0)
    two = np.sum(w[:, None] * _rotate2(rot[:, 2:4], 2 * psi), 0)
    half = np.arctan2(two[1], two[0]) / 2
    # The double angle fixes the yaw up to a half turn; the single one picks the half.
    heading = np.arctan2(one[1], one[0])
    yaw = half if np.cos(half - heading) >= 0 else half + np.pi
    c, s_ = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])


def _rotate2(xy: np.ndarray, angle: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], -1)


def gram_schmidt(six: np.ndarray) -> np.ndarray:
    """A 6-D rotation (column 0, column 1) -> a rotation matrix (3, 3)."""
    x = six[:3] / max(np.linalg.norm(six[:3]), 1e-9)
    y = six[3:] - (x @ six[3:]) * x
    y = y / max(np.linalg.norm(y), 1e-9)
    return np.stack([x, y, np.cross(x, y)], 1)

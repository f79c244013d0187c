"""Object positions from pixel detections in several calibrated views: rays and least squares."""

from __future__ import annotations

import numpy as np

from divla_drake.perception.camera import focal_px

RAY_TOLERANCE = 0.02  # m: a view whose ray passes farther from the others' point is an outlier
PRIOR_WEIGHT = 1e-3  # of the resting-height prior against one view's ray (both m^2): lifted by 12 cm, a pull of ~0.1 mm


def pixel_rays(cameras, X_WC: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Unit world directions (V, M, 3) of image points uv (V, M, 2) in [0, 1] of the full view
    (the inverse of ``project(..., crop_area=1.0)``)."""
    d = np.empty((*uv.shape[:2], 3))
    for i, spec in enumerate(cameras):
        f = focal_px(spec)
        d_C = np.stack([(uv[i, :, 0] * spec.width - spec.width / 2) / f,
                        (uv[i, :, 1] * spec.height - spec.height / 2) / f, np.ones(uv.shape[1])], -1)
        d[i] = d_C @ X_WC[i, :3, :3].T
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def triangulate(origins: np.ndarray, dirs: np.ndarray, weights: np.ndarray, z_prior: float,
                prior_weight: float = PRIOR_WEIGHT) -> np.ndarray:
    """The point (3,) nearest (weighted least squares) to rays origins[i] + s dirs[i] (V, 3), with a
    weak pull of its height to ``z_prior``: with one ray it is where that ray meets the height."""
    A = prior_weight * np.diag([0.0, 0.0, 1.0])
    b = np.array([0.0, 0.0, prior_weight * z_prior])
    for o, d, w in zip(origins, dirs, weights):
        P = w * (np.eye(3) - np.outer(d, d))
        A, b = A + P, b + P @ o
    return np.linalg.solve(A, b)


def robust_triangulate(origins: np.ndarray, dirs: np.ndarray, weights: np.ndarray, z_prior: float,
                       tolerance: float = RAY_TOLERANCE):
    """:func:`triangulate`, dropping the view whose ray passes farthest from the point while one
    passes farther than ``tolerance`` (a held object is often found in the wrong place by one
    view). Returns the point and the weights used, or None for the point where the last two views
    still disagree."""
    w = np.asarray(weights, float).copy()
    while True:
        p = triangulate(origins, dirs, w, z_prior)
        used = np.flatnonzero(w > 0)
        if len(used) < 2:
            return p, w
        off = p - origins[used]
        r = np.linalg.norm(off - (off * dirs[used]).sum(-1, keepdims=True) * dirs[used], axis=-1)
        if r.max() <= tolerance:
            return p, w
        if len(used) == 2:
            return None, w
        w[used[np.argmax(r)]] = 0.0


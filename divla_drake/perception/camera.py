"""Camera poses, mounts and the pinhole projection of the station's cameras (the station builds
its sensors from `camera_pose`; the localizer and the labels project with the same numbers)."""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix


def camera_mounts(cameras) -> list[np.ndarray]:
    """Per view, X_WC (4, 4) of a world camera, or X_TC (in the TCP frame) of a wrist camera."""
    from divla_drake.kinematics import TCP_OFFSET

    X_TH = np.eye(4)
    X_TH[2, 3] = -TCP_OFFSET  # the hand frame sits TCP_OFFSET behind the TCP along its z
    return [camera_pose(spec).GetAsMatrix4() if spec.parent == "world"
            else X_TH @ camera_pose(spec).GetAsMatrix4() for spec in cameras]


def camera_poses(cameras, mounts: list[np.ndarray], X_WT: np.ndarray) -> np.ndarray:
    """World poses X_WC (V, 4, 4) of the views at one TCP pose X_WT (4, 4)."""
    return np.stack([X if spec.parent == "world" else X_WT @ X for spec, X in zip(cameras, mounts)])


def focal_px(spec) -> float:
    """A camera's focal length in pixels, as Drake's CameraInfo derives it from the vertical FOV."""
    return spec.height / 2 / np.tan(np.deg2rad(spec.fov_y_deg) / 2)


def project(cameras, X_WC: np.ndarray, p_W: np.ndarray, *, crop_area: float) -> np.ndarray:
    """Pixel (u, v) / size in [0, 1] of world points (M, 3) in each view (V, M, 2), as the views
    appear after inference's centre crop; NaN behind a camera or outside the image."""
    from divla_drake.models.divla.vision import crop_size

    out = np.full((len(cameras), len(p_W), 2), np.nan)
    for i, spec in enumerate(cameras):
        p_C = (p_W - X_WC[i, :3, 3]) @ X_WC[i, :3, :3]  # R^T (p - p_C)
        f = focal_px(spec)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = f * p_C[:, 0] / p_C[:, 2] + spec.width / 2 - 0.5
            v = f * p_C[:, 1] / p_C[:, 2] + spec.height / 2 - 0.5
        ch, cw = crop_size(spec.height, spec.width, crop_area)
        u = (u - (spec.width - cw) // 2 + 0.5) / cw
        v = (v - (spec.height - ch) // 2 + 0.5) / ch
        ok = (p_C[:, 2] > 0.02) & (u >= 0) & (u < 1) & (v >= 0) & (v < 1)
        out[i, ok] = np.stack([u, v], -1)[ok]
    return out


def camera_pose(spec) -> RigidTransform:
    """X_PC of a camera: from rpy if given, else looking from xyz at look_at (+z forward, +y down)."""
    p = np.asarray(spec.xyz, float)
    if spec.rpy_deg:
        return RigidTransform(RollPitchYaw(np.deg2rad(spec.rpy_deg)), p)
    f = np.asarray(spec.look_at, float) - p
    if np.linalg.norm(f) < 1e-9:
        raise ValueError(f"camera {spec.name!r}: look_at equals xyz")
    z = f / np.linalg.norm(f)
    x = np.cross(z, [0.0, 0.0, 1.0])
    if np.linalg.norm(x) < 1e-6:  # looking straight down: any right vector will do
        x = np.array([0.0, -1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return RigidTransform(RotationMatrix(np.column_stack([x, y, z])), p)

"""The run-time localizer: camera views (and the arm's joint positions) -> world poses of objects.

Stage one, models/perception/localizer.py, finds each object identity in each view (a point and a
camera-frame rotation, and whether it is in view). Stage two here turns those into world poses:
the rays of the views it is seen in (the fixed cameras' poses from the scenario, the wrist
camera's through the arm's forward kinematics) meet in a least-squares point, with a weak prior
on the identity's resting height that fixes depth when one view sees it; the rotations, taken
to the world frame, are averaged. Training is divla_drake/localizer.py
(``python -m divla_drake.localizer``).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np

from divla_drake.perception.camera import camera_mounts, camera_poses
from divla_drake.perception.rotation import ROTATIONS, decode_rotation
from divla_drake.perception.triangulation import pixel_rays, robust_triangulate

LOCALIZER_FILE = "localizer.pt"
VISIBLE_THRESHOLD = 0.5  # a view counts where the localizer gives the object at least this
HELD_WIDTH = 0.07  # m: a gripper closed below this (it opens to 0.08) may hold an object
HAND_RADIUS = 0.05  # m: a one-view ray this close to the closed gripper's TCP is of the held object
JPEG_QUALITY = 90  # the recorder's: inference sees the views as training did


class Localizer:
    """A trained localizer: camera views (and the arm's joint positions, for the wrist camera's
    pose) -> {identity: X_WO (4, 4)} of the objects it finds."""

    def __init__(self, net, *, identities, cameras, z_rest, rotation: str = "yaw", meta: dict | None = None):
        from divla_drake.kinematics import PandaKinematics

        if ROTATIONS.get(rotation) != net.rot_dim:
            raise ValueError(f"rotation labels {rotation!r} need {ROTATIONS.get(rotation)} features; the net has {net.rot_dim}")
        self.net, self.identities, self.cameras = net.eval(), list(identities), list(cameras)
        self._fast = None  # net's folded, channels-last copy for inference, made at the first predict
        self.rotation = rotation
        # Of world_poses' last estimates: their views' summed weights, and which views they used.
        self.confidence: dict[str, float] = {}
        self.views: dict[str, list[str]] = {}
        self.z_rest, self.meta = np.asarray(z_rest, float), dict(meta or {})
        self._mounts, self._kin = camera_mounts(self.cameras), PandaKinematics()

    @classmethod
    def load(cls, path: str | Path) -> Localizer:
        import torch

        from divla_drake.models.perception.localizer import HeatmapLocalizer
        from divla_drake.scenario import CameraSpec

        path = Path(path)
        file = path / LOCALIZER_FILE if path.is_dir() else path
        if not file.is_file():
            raise ValueError(f"{path} holds no {LOCALIZER_FILE}; train one with python -m divla_drake.localizer")
        try:
            ckpt = torch.load(file, map_location="cpu", weights_only=True)
            cfg = ckpt["config"]
            rotation = cfg.get("rotation", "6d")  # the first checkpoints had only 6-D labels
            net = HeatmapLocalizer(len(cfg["identities"]), len(cfg["cameras"]), width=cfg["width"],
                                   rot_dim=ROTATIONS[rotation])
            net.load_state_dict(ckpt["state_dict"])
        except (KeyError, TypeError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
            raise ValueError(f"{file} is not a readable localizer checkpoint ({type(e).__name__}: {e}); "
                             "retrain it with python -m divla_drake.localizer") from None
        return cls(net, identities=cfg["identities"], cameras=[CameraSpec(**c) for c in cfg["cameras"]],
                   z_rest=cfg["z_rest"], rotation=rotation, meta=ckpt.get("meta"))

    def use_cameras(self, cameras) -> None:
        """Triangulates with these camera specs (a station's, e.g. under --camera-shift) instead
        of the training ones: the calibration of the cameras that took the views. The net's view
        order stays its training order; every trained camera must be there, at the trained size."""
        given = {c.name: c for c in cameras}
        specs = []
        for old in self.cameras:
            new = given.get(old.name)
            if new is None:
                raise ValueError(f"the localizer was trained on camera {old.name!r}, which the station "
                                 f"does not have (it has {sorted(given)})")
            if (new.width, new.height, new.fov_y_deg) != (old.width, old.height, old.fov_y_deg):
                raise ValueError(f"camera {old.name!r}: the localizer was trained at {old.width}x{old.height}, "
                                 f"fov {old.fov_y_deg} deg; the station's is {new.width}x{new.height}, "
                                 f"fov {new.fov_y_deg} deg")
            specs.append(new)
        self.cameras, self._mounts = specs, camera_mounts(specs)

    def predict(self, views: np.ndarray) -> dict[str, np.ndarray]:
        """views (B, V, H, W, 3) or (B, V, 3, H, W) uint8 -> the net's outputs as arrays."""
        import torch

        x = torch.from_numpy(np.ascontiguousarray(views))
        if x.shape[-1] == 3:
            x = x.permute(0, 1, 4, 2, 3)
        if self._fast is None:
            from divla_drake.models.perception.localizer import inference_copy

            self._fast = inference_copy(self.net)
        with torch.no_grad():
            return {k: v.numpy().astype(float) for k, v in self._fast(x).items()}

    def world_poses(self, out: dict, q: np.ndarray, b: int = 0) -> dict[str, np.ndarray]:
        """Sample ``b`` of :meth:`predict`'s output, the arm at ``q`` (7 joints, or 8 with the
        gripper width) -> {identity: X_WO}.

        A view alone gives a ray; the depth along it comes from the identity's resting height, or,
        when the gripper is closed and the ray passes within HAND_RADIUS of its TCP, from the TCP:
        a held object is one view's sight more often than not (the fingers hide it from the rest),
        and it is not at its resting height."""
        q = np.asarray(q, float)
        X_WT = self._kin.fk(q[:7])
        X_WC = camera_poses(self.cameras, self._mounts, X_WT)
        held = len(q) > 7 and q[7] < HELD_WIDTH
        vis, uv, rot = out["visible"][b], out["uv"][b], out["rot"][b]  # (V, M), (V, M, 2), (V, M, F)
        dirs = pixel_rays(self.cameras, X_WC, uv)
        poses, self.confidence, self.views = {}, {}, {}
        for m, name in enumerate(self.identities):
            w = np.where(vis[:, m] >= VISIBLE_THRESHOLD, vis[:, m], 0.0)
            if not w.any():
                continue
            p, w = robust_triangulate(X_WC[:, :3, 3], dirs[:, m], w, self.z_rest[m])
            if p is None:
                continue
            used = np.flatnonzero(w > 0)
            if held and len(used) == 1:
                o, d = X_WC[used[0], :3, 3], dirs[used[0], m]
                near = o + ((X_WT[:3, 3] - o) @ d) * d  # the ray's point nearest the TCP
                if np.linalg.norm(near - X_WT[:3, 3]) < HAND_RADIUS:
                    p = near
            X = np.eye(4)
            X[:3, 3] = p
            X[:3, :3] = decode_rotation(self.rotation, rot[:, m], w, X_WC)
            poses[name], self.confidence[name] = X, float(w.sum())
            self.views[name] = [self.cameras[v].name for v in used]
        return poses

    def __call__(self, images: dict[str, np.ndarray], q: np.ndarray) -> dict[str, np.ndarray]:
        """{camera: (H, W, 3) uint8 RGB} as a station renders them -> {identity: X_WO}."""
        import cv2

        missing = [c.name for c in self.cameras if c.name not in images]
        if missing:
            raise ValueError(f"the localizer needs the views {missing}; the station renders {sorted(images)}")
        views = []
        for c in self.cameras:
            # Through the recorder's JPEG round trip: the training views were compressed.
            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(images[c.name][..., ::-1]),
                                   [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            views.append(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        return self.world_poses(self.predict(np.stack(views)[None]), q)


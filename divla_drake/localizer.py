"""A two-stage camera baseline: a heatmap localizer feeding the privileged policy.

Not DiVLA. The privileged policy (divla_drake/privileged.py) sorts from the objects' true poses;
this replaces those poses by estimates from the camera views, so the pair is a policy that sees
what DiVLA sees (the views and the joint state) and tells how far a perception stage good to a
few millimetres gets, where DiVLA-tiny's own encoders localize to ~10 cm (README).

Stage one, models/localizer.py, finds each object identity in each view (a point and a
camera-frame rotation, and whether it is in view). Stage two here turns those into world poses:
the rays of the views it is seen in (the fixed cameras' poses from the scenario, the wrist
camera's through the arm's forward kinematics) meet in a least-squares point, with a weak prior
on the identity's resting height that fixes depth when one view sees it; the rotations, taken
to the world frame, are averaged.

    python -m divla_drake.localizer --data data/near224 --steps 3000 --out ckpt/localizer
    python -m divla_drake.eval sorting --policy 'ckpt/priv?localizer=ckpt/localizer' ...

``--out`` gets ``localizer.pt`` (weights, identities, cameras, resting heights), a CSV log and
``metrics.json``: the held-out episodes' errors in the world, after triangulation.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import sys
from collections import Counter
from pathlib import Path

import numpy as np

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError
from divla_drake.perception.camera import camera_mounts, camera_poses
from divla_drake.perception.rotation import ROTATIONS, decode_rotation
from divla_drake.perception.triangulation import pixel_rays, robust_triangulate

LOCALIZER_FILE = "localizer.pt"
VISIBLE_THRESHOLD = 0.5  # a view counts where the localizer gives the object at least this
DUPLICATE_RADIUS = 0.03  # m: two identities found closer than this are one object seen twice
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
        self.rotation = rotation
        # Of world_poses' last estimates: their views' summed weights, and which views they used.
        self.confidence: dict[str, float] = {}
        self.views: dict[str, list[str]] = {}
        self.z_rest, self.meta = np.asarray(z_rest, float), dict(meta or {})
        self._mounts, self._kin = camera_mounts(self.cameras), PandaKinematics()

    @classmethod
    def load(cls, path: str | Path) -> Localizer:
        import torch

        from divla_drake.models.localizer import HeatmapLocalizer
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
        with torch.no_grad():
            return {k: v.numpy().astype(float) for k, v in self.net(x).items()}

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


class LocalizedPolicy:
    """The privileged policy fed by a localizer instead of the plant: an ``infer(obs)`` policy on
    the views and the joint state alone (a plain PolicySystem renders the cameras for it).

    With ``track`` (the default) it keeps what a scene cannot change between queries: objects do
    not appear or vanish, so an identity counts as in the scene while more than half of this
    episode's queries found it (one view's false detection, in ~3% of the views of an absent
    identity on held-out episodes, would otherwise show the policy a phantom in a quarter of the
    frames), one hidden for a query (the arm in front of it) stays where it was last seen, and two
    identities found within DUPLICATE_RADIUS of each other are one object.
    """

    observes_object_poses = False

    def __init__(self, policy, localizer: Localizer, *, track: bool = True):
        unknown = sorted(set(policy.model.config.identities) - set(localizer.identities))
        if unknown:
            raise ValueError(f"the localizer does not know the identities {unknown} the policy observes; "
                             "train it on the policy's data")
        self.policy, self.localizer, self.track = policy, localizer, track
        self.reset(0)

    @property
    def n_action_steps(self) -> int:
        return self.policy.n_action_steps

    def reset(self, seed: int) -> None:
        self.policy.reset(seed)
        self.last_poses: dict[str, np.ndarray] = {}  # what the policy saw at the last query
        self.detected: dict[str, np.ndarray] = {}  # what the localizer found at the last query
        self._found: Counter[str] = Counter()  # queries that found each identity
        self._queries = 0
        self._memory: dict[str, np.ndarray] = {}

    def use_cameras(self, cameras) -> None:
        """The station's camera specs (divla_drake.episode passes them before each episode)."""
        self.localizer.use_cameras(cameras)

    def infer(self, obs: dict) -> dict:
        found = self.localizer(obs["images"], np.asarray(obs["state"], float)[:8])
        if self.track:
            # One object found as two identities (the white glove also as the white lamb): the one
            # this episode has found more often, then the surer one, explains the other away.
            conf = getattr(self.localizer, "confidence", {})
            self.detected = {}
            for k in sorted(found, key=lambda k: (-self._found[k], -conf.get(k, 0.0), k)):
                if all(np.linalg.norm(found[k][:3, 3] - X[:3, 3]) > DUPLICATE_RADIUS for X in self.detected.values()):
                    self.detected[k] = found[k]
            self._queries += 1
            for name in self.detected:
                self._found[name] += 1
            self._memory.update(self.detected)
            self.last_poses = {k: X for k, X in self._memory.items() if 2 * self._found[k] > self._queries}
        else:
            self.detected, self.last_poses = found, dict(found)
        return self.policy.infer({**obs, "object_poses": self.last_poses})


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.localizer", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a divla_drake.collect directory")
    p.add_argument("--out", help="checkpoint directory (training)")
    p.add_argument("--steps", type=int, help="training steps")
    p.add_argument("--evaluate", metavar="CKPT", help="instead of training, print the world errors of the "
                   "localizer CKPT on the last --val-episodes episodes of --data (0: all)")
    p.add_argument("--batch-size", type=int, default=8, help="samples per step (each with every view)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--width", type=int, default=32, help="channels of the net's first stage")
    p.add_argument("--stride", type=int, default=2, help="use every N-th tick (neighbours look alike)")
    p.add_argument("--val-episodes", type=int, default=12, help="the last N episodes are held out")
    p.add_argument("--scenario", default="sorting", help="named sorting scenario of the data (camera poses)")
    p.add_argument("--rotation", default="yaw", choices=sorted(ROTATIONS),
                   help="rotation labels: the yaw of upright objects (and twice it), or 6-D camera-frame")
    p.add_argument("--rot-weight", type=float, default=0.2, help="weight of the rotation loss")
    p.add_argument("--init", metavar="CKPT", help="start from this localizer's weights (fine-tuning)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    return p


def main(argv: list[str] | None = None) -> int:
    from divla_drake.data.dataset import DatasetError
    from divla_drake.training.localizer import evaluate_checkpoint, run

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.evaluate is None and (args.out is None or args.steps is None):
        parser.error("training needs --out and --steps (or pass --evaluate CKPT)")
    try:
        if args.evaluate is not None:
            metrics = evaluate_checkpoint(args.evaluate, args.data, episodes=args.val_episodes or None,
                                          stride=args.stride)
            print(json.dumps(metrics, indent=1))
            return 0
        run(args.data, steps=args.steps, out=args.out, batch_size=args.batch_size, lr=args.lr, width=args.width,
            stride=args.stride, val_episodes=args.val_episodes, seed=args.seed, scenario=args.scenario,
            rotation=args.rotation, rot_weight=args.rot_weight, init=args.init, threads=args.threads)
    except (UsageError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

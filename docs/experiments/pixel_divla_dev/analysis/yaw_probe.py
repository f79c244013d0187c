"""Can the decoder read the grasped object's yaw from the attended token's feature? For every
grasp-phrase sample whose view has a pointer label (training/category_encoder.py
pointer_targets), a ridge map from that token's feature (the encoder's 16 numbers) to the object's
double-angle yaw in the view (cos 2d, sin 2d; a parallel grasp is the same both ways), fitted on
TRAIN and scored on HELDOUT: the median error of the decoded yaw (mod 180 deg).
Usage: yaw_probe.py ENCODER TRAIN HELDOUT"""
import sys

import numpy as np

from divla_drake.data.dataset import NO_IMAGES, EpisodeDataset, recorded_cameras
from divla_drake.kinematics import PandaKinematics
from divla_drake.perception.camera import camera_mounts, camera_poses
from divla_drake.perception.geometry import quat_to_matrix
from divla_drake.perception.rotation import yaw_features
from divla_drake.training.category_encoder import load_token_cache, pointer_targets, token_rows

KIN = PandaKinematics()


def samples(encoder, data):
    tok = load_token_cache(data, encoder)
    cams, c = tok["cameras"], len(tok["categories"])
    mounts = camera_mounts(cams)
    ds = EpisodeDataset(data, image_size=96, camera_names=recorded_cameras(data), horizon=16, cache=NO_IMAGES,
                        progress=False)
    feats, labels = [], []
    for ep in ds.episodes:
        op = ep["object_poses"]
        i = np.clip(np.searchsorted(op["t"], ep["t"] + 1e-6, side="right") - 1, 0, len(op["t"]) - 1)
        xyz, quat = op["poses"][i, :, :3], op["poses"][i, :, 3:]
        ks, t = token_rows(tok, ep, data)
        ends = ep["subtask_end"][ks]
        X = [KIN.fk(ep["state"][k][:7]) for k in ks]
        tool_end = np.array([KIN.fk(ep["state"][k][:7])[:3, 3] for k in ends])
        target = pointer_targets(t, X, xyz[ks], xyz[ends], tool_end, cams, mounts)
        for n, k in enumerate(ks):
            if not (target[n] >= 0).any():
                continue
            j = int(np.argmin(np.linalg.norm(xyz[ends[n]] - tool_end[n], axis=1)))
            yf = yaw_features(quat_to_matrix(quat[k, j][None]), camera_poses(cams, mounts, X[n]))[:, 0]  # (V, 4)
            for view in np.flatnonzero(target[n] >= 0):
                feats.append(np.concatenate([[view == 0, view == 1, view == 2], t[n, view, target[n, view], 3 + c:]]))
                labels.append(yf[view, 2:])
    return np.array(feats, float), np.array(labels, float)


encoder, train, held = sys.argv[1:4]
Xa, ya = samples(encoder, train)
Xb, yb = samples(encoder, held)
A = np.c_[Xa, np.ones(len(Xa))]
W = np.linalg.solve(A.T @ A + 1e-2 * np.eye(A.shape[1]), A.T @ ya)
for name, X, y in (("train", Xa, ya), ("held out", Xb, yb)):
    p = np.c_[X, np.ones(len(X))] @ W
    err = np.degrees(np.abs((np.arctan2(p[:, 1], p[:, 0]) - np.arctan2(y[:, 1], y[:, 0]) + np.pi) % (2 * np.pi) - np.pi)) / 2
    print(f"{name}: {len(y)} labelled views, median yaw error {np.median(err):.0f} deg, within 15 deg {np.mean(err <= 15):.0%}")

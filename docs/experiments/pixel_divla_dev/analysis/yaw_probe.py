"""Can the decoder read the grasped object's yaw from the attended token's feature? For every
grasp-phrase sample whose view has a pointer label (training/category_encoder.py
pointer_targets), a ridge map from that token's feature (the encoder's 16 numbers) to the object's
double-angle yaw in the view (cos 2d, sin 2d; pointer_yaws: a parallel grasp is the same both
ways), fitted on TRAIN and scored on HELDOUT: the median error of the decoded yaw (mod 180 deg).
Usage: yaw_probe.py ENCODER TRAIN HELDOUT"""
import sys

import numpy as np

from divla_drake.training.category_encoder import load_token_cache
from divla_drake.training.slot_arrays import build_arrays


def samples(encoder, data):
    tok = load_token_cache(data, encoder)
    arr = build_arrays(data, 16, progress=False, tokens=tok)  # its labels: pointer_target, pointer_yaw
    v, k, d = arr["image_tokens"]
    t = arr["obs"][:, :v * k * d].reshape(-1, v, k, d)
    rows, views = np.nonzero(arr["pointer_target"] >= 0)
    feats = t[rows, views, arr["pointer_target"][rows, views], 3 + len(tok["categories"]):]
    return np.c_[np.eye(v)[views], feats].astype(float), arr["pointer_yaw"][rows, views].astype(float)


encoder, train, held = sys.argv[1:4]
Xa, ya = samples(encoder, train)
Xb, yb = samples(encoder, held)
A = np.c_[Xa, np.ones(len(Xa))]
W = np.linalg.solve(A.T @ A + 1e-2 * np.eye(A.shape[1]), A.T @ ya)
for name, X, y in (("train", Xa, ya), ("held out", Xb, yb)):
    p = np.c_[X, np.ones(len(X))] @ W
    err = np.degrees(np.abs((np.arctan2(p[:, 1], p[:, 0]) - np.arctan2(y[:, 1], y[:, 0]) + np.pi) % (2 * np.pi) - np.pi)) / 2
    print(f"{name}: {len(y)} labelled views, median yaw error {np.median(err):.0f} deg, within 15 deg {np.mean(err <= 15):.0%}")

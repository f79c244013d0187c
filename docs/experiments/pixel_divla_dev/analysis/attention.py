"""Where the token pointer looks on held-out home frames (teacher-forced): per view, the largest
attention weight, and whether the most-attended token is a detection (score > 0.3) of the
phrase's category, and whether it is the token that detects the object the grasp ends holding
(training/category_encoder.py pointer_targets, the --pointer-target-weight label) where one does.
With a yaw pointer (--pointer-values geometry_yaw) also the yaw map's error on every labelled
held-out view: the decoded double-angle yaw against the object's (pointer_yaws), mod 180 deg.
Usage: attention.py CKPT DATA [FRAMES]"""
import sys

import numpy as np
import torch

from divla_drake.policies.resolve import resolve_policy
from divla_drake.training.category_encoder import load_token_cache
from divla_drake.training.slot_arrays import build_arrays

CATS = ["toy car", "knit glove", "stuffed toy", "hex key"]  # the encoder's category order
spec, data = sys.argv[1], sys.argv[2]
policy = resolve_policy(spec)
model = policy.policy.model
cfg = model.config
arr = build_arrays(data, cfg.decoder.horizon, cfg.identities, progress=False, velocity_scale=cfg.velocity_scale,
                   action_space=cfg.action_space, tokens=load_token_cache(data, policy.encoder.path))
v, k, d = cfg.image_tokens
grab = np.array([r.startswith("grabbing") for r in arr["reasoning"]])
idx = np.flatnonzero(grab & (arr["where"][:, 1] <= 8))[:int(sys.argv[3]) if len(sys.argv) > 3 else 64]
captured = []
orig = model.point


def point(states, obs):
    out = orig(states, obs)
    captured.append(out[1].detach())
    return out


model.point = point
peak, hit, on_target = [], [], []
for i in idx:
    captured.clear()
    with torch.no_grad():
        model.predict(torch.from_numpy(arr["obs"][i:i + 1].copy()), torch.from_numpy(arr["state"][i:i + 1]),
                      [arr["instruction"][i]], generator=torch.Generator().manual_seed(int(i)), reasoning=[arr["reasoning"][i]])
    w = captured[-1][0].numpy()  # (V, K)
    tok = arr["obs"][i, :v * k * d].reshape(v, k, d)
    phrase = arr["reasoning"][i]
    cat = next((c for c, name in enumerate(CATS) if name in phrase), None)  # stuffed toys go by name
    for view in range(v):
        j = int(w[view].argmax())
        peak.append(w[view].max())
        if cat is not None and view < 2:
            hit.append(bool(tok[view, j, 2] > 0.3 and tok[view, j, 3:7].argmax() == cat))
        if arr["pointer_target"][i, view] >= 0:
            on_target.append(j == arr["pointer_target"][i, view])
print(f"{spec}: {len(idx)} frames; max attention per view median {np.median(peak):.2f} (uniform {1 / k:.2f}); "
      f"front/side argmax token is a detection of the phrase's category: {np.mean(hit):.0%}; "
      f"argmax is the grasped object's token: {np.mean(on_target):.0%} of {len(on_target)} labelled views")
if model.pointer_yaw is not None:
    rows, views = np.nonzero(arr["pointer_target"] >= 0)
    with torch.no_grad():
        t = model.view_tokens(torch.from_numpy(arr["obs"][rows].copy()))
        yaw = model.token_yaws(t)[torch.arange(len(rows)), torch.from_numpy(views),
                                  torch.from_numpy(arr["pointer_target"][rows, views])].numpy()
    label = arr["pointer_yaw"][rows, views]
    err = np.degrees(np.abs((np.arctan2(yaw[:, 1], yaw[:, 0]) - np.arctan2(label[:, 1], label[:, 0]) + np.pi)
                            % (2 * np.pi) - np.pi)) / 2
    print(f"yaw map on {len(err)} labelled views: median error {np.median(err):.0f} deg, within 15 deg "
          f"{np.mean(err <= 15):.0%}; per view median " + ", ".join(
              f"{np.median(err[views == view]):.0f}" for view in range(v) if (views == view).any()))

"""How the open-loop figures of pixel_divla.md's diagnosis were made (a record, not a tool).

    python docs/experiments/pixel_divla_dev/openloop_pixel.py 'CKPT?encoder=ENC' DATA approach [--zero-velocity]
    python docs/experiments/pixel_divla_dev/openloop_pixel.py 'CKPT?encoder=ENC' DATA home

DATA is a collect directory with the encoder's token cache. On frames where the expert is
grabbing, the policy's chunk (phrase given: the recorded one; diffusion noise seeded by the frame)
is compared with the expert's recorded chunk:

* approach: frames where the expert's chunk moves the tool more than 3 cm (150 of them): median
  distance of the chunk ends (and at step 8), what holding still would miss by, and the median
  cosine of the two motions. --zero-velocity zeroes the joint velocities in the observation.
* home: each episode's first grabbing frames (tick <= 8, the arm at rest at home, where the policy
  must find the object in the views): the same in the table plane.

`python -m divla_drake.openloop` does this for the image DiVLA; it should absorb these two modes.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import torch

from divla_drake.policies.resolve import resolve_policy
from divla_drake.training.category_encoder import load_token_cache
from divla_drake.training.slot_policy import build_arrays


def main(spec: str, data: str, mode: str, zero_velocity: bool = False, frames: int = 150) -> dict:
    torch.set_num_threads(1)
    model = resolve_policy(spec).policy.model
    cfg = model.config
    arr = build_arrays(data, cfg.decoder.horizon, cfg.identities, progress=False, velocity_scale=cfg.velocity_scale,
                       action_space=cfg.action_space, tokens=load_token_cache(data, resolve_policy(spec).encoder.path))
    actions = arr["actions"]
    grab = np.array([r.startswith("grabbing") for r in arr["reasoning"]])
    if mode == "approach":
        travel = np.linalg.norm(actions[:, -1, :3] - actions[:, 0, :3], axis=1)
        idx = np.random.default_rng(0).permutation(np.flatnonzero(grab & (travel > 0.03)))[:frames]
        dims = slice(0, 3)
    else:
        idx = np.flatnonzero(grab & (arr["where"][:, 1] <= 8))[:frames]
        dims = slice(0, 2)
    rows = []
    for i in idx:
        obs = arr["obs"][i:i + 1].copy()
        if zero_velocity:
            v, k, d = cfg.image_tokens
            obs[:, v * k * d:] = 0
        out = model.predict(torch.from_numpy(obs), torch.from_numpy(arr["state"][i:i + 1]), [arr["instruction"][i]],
                            generator=torch.Generator().manual_seed(int(i)), reasoning=[arr["reasoning"][i]])
        a, e = out["actions"][0].numpy()[:, dims], actions[i][:, dims]
        dm, de = a[-1] - a[0], e[-1] - e[0]
        rows.append((np.linalg.norm(a[-1] - e[-1]), np.linalg.norm(a[7] - e[7]), np.linalg.norm(de),
                     float(dm @ de / (np.linalg.norm(dm) * np.linalg.norm(de) + 1e-9))))
    r = np.array(rows)
    return {"spec": spec, "data": data, "mode": mode, "zero_velocity": zero_velocity, "frames": len(r),
            "chunk_end_err_cm": round(100 * float(np.median(r[:, 0])), 2),
            "step8_err_cm": round(100 * float(np.median(r[:, 1])), 2),
            "hold_still_err_cm": round(100 * float(np.median(r[:, 2])), 2),
            "cos_median": round(float(np.median(r[:, 3])), 3)}


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    print(json.dumps(main(*args[:3], zero_velocity="--zero-velocity" in sys.argv)))

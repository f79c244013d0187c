"""Open loop for policies over a frozen encoder's image tokens (the pixel DiVLA, its ablation,
Diffusion Policy over the tokens): ``openloop --policy 'CKPT?encoder=ENC' --data DIR --mode M``.

The frames' tokens come from the data's token cache (``encoder cache``), as in training, so a
checkpoint is scored in seconds. On frames where the expert is grabbing, the policy's chunk
(diffusion noise seeded by the frame; the reasoning generated, or with ``teacher_forced`` the
recorded phrase) is compared with the expert's recorded chunk of tool poses:

* ``approach``: frames whose expert chunk moves the tool more than 3 cm: the distance between
  the two chunks' ends and at step 8 (the last executed), what holding still would miss by, and
  the cosine between the two motions. ``zero_velocity`` zeroes the observation's joint velocities
  (does the policy carry on its own motion instead of looking? the copycat problem).
* ``home``: each episode's first grabbing frames (tick <= 8, the arm at rest at home, where the
  policy must find the object in the views): the same in the table plane (x, y).

Medians, and how often the generated phrase equals the recorded one; for a model with a subgoal
head (``--subgoal-weight``), how far its row is from the recorded row at the phrase's end. docs/experiments/pixel_divla.md
("Why it does not sort") reads these figures.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from divla_drake.cli import UsageError

MODES = ("approach", "home")
MIN_TRAVEL_M = 0.03  # approach frames: the expert's chunk moves the tool more than this
HOME_TICKS = 8  # home frames: grabbing at tick <= this (the arm has not left home)


def run_tokens(spec: str, data: str | Path, *, mode: str, samples: int = 150, seed: int = 0,
               teacher_forced: bool = False, zero_velocity: bool = False, out=None) -> dict:
    """Scores up to ``samples`` frames of ``data`` for the policy ``spec`` (a pixel pipeline, or
    ``CKPT?encoder=ENC``); returns (and with ``out`` writes) the summary."""
    import torch

    from divla_drake.policies.pixel import PixelPolicy
    from divla_drake.policies.resolve import PolicyLoadError, resolve_policy
    from divla_drake.training.category_encoder import load_token_cache
    from divla_drake.training.slot_arrays import build_arrays

    if mode not in MODES:
        raise UsageError(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    if samples < 1:
        raise UsageError(f"--samples must be >= 1, got {samples}")
    try:
        policy = resolve_policy(spec)
    except PolicyLoadError as e:
        raise UsageError(f"--policy: {e}") from None
    if not isinstance(policy, PixelPolicy):
        what = "the scripted expert" if isinstance(policy, str) else f"a {type(policy).__name__}"
        raise UsageError(f"--mode scores a policy over image tokens (a pixel pipeline or CKPT?encoder=ENC); "
                         f"--policy {spec} is {what}: drop --mode")
    model = policy.policy.model
    cfg = model.config
    if zero_velocity and cfg.velocity_scale is None:
        raise UsageError("--zero-velocity: this policy reads no joint velocities")
    arr = build_arrays(data, cfg.decoder.horizon, cfg.identities, progress=False, velocity_scale=cfg.velocity_scale,
                       action_space=cfg.action_space, tokens=load_token_cache(data, policy.encoder.path))
    actions, reasoning = arr["actions"], arr["reasoning"]
    grab = np.array([r.startswith("grabbing") for r in reasoning])
    if mode == "approach":
        travel = np.linalg.norm(actions[:, -1, :3] - actions[:, 0, :3], axis=1)
        idx = np.random.default_rng(seed).permutation(np.flatnonzero(grab & (travel > MIN_TRAVEL_M)))[:samples]
        dims = slice(0, 3)
    else:
        idx = np.flatnonzero(grab & (arr["where"][:, 1] <= HOME_TICKS))[:samples]
        dims = slice(0, 2)
    if not len(idx):
        raise UsageError(f"--data {data} has no {mode} frames (grabbing, "
                         + (f"moving > {MIN_TRAVEL_M * 100:.0f} cm)" if mode == "approach" else f"tick <= {HOME_TICKS})"))
    has_lm = getattr(cfg, "lm", None) is not None
    v, k, d = cfg.image_tokens
    rows, same, subgoal = [], [], []
    for i in idx:
        obs = arr["obs"][i:i + 1].copy()
        if zero_velocity:
            obs[:, v * k * d:] = 0
        obs_t, state_t = torch.from_numpy(obs), torch.from_numpy(arr["state"][i:i + 1])
        gen = torch.Generator().manual_seed(int(i))
        if has_lm:
            pred = model.predict(obs_t, state_t, [arr["instruction"][i]], generator=gen,
                                 reasoning=[reasoning[i]] if teacher_forced else None)
            if not teacher_forced:  # a given phrase says nothing of what the model would name
                same.append(pred["reasoning"][0] == reasoning[i])
            chunk = pred["actions"][0].numpy()
            if "subgoal" in pred:  # the training-only head's grasp point against the recorded one
                subgoal.append(np.linalg.norm(pred["subgoal"][0, dims].numpy() - arr["subgoal"][i, dims]))
        else:
            chunk = model.predict_action_chunk(obs_t, state_t, generator=gen)[0].numpy()
        a, e = chunk[:, dims], actions[i][:, dims]
        dm, de = a[-1] - a[0], e[-1] - e[0]
        rows.append((np.linalg.norm(a[-1] - e[-1]), np.linalg.norm(a[7] - e[7]), np.linalg.norm(de),
                     float(dm @ de / (np.linalg.norm(dm) * np.linalg.norm(de) + 1e-9))))
    r = np.array(rows)
    summary = {"policy": spec, "data": str(data),
               "mode": mode, "samples": len(r), "teacher_forced": teacher_forced, "zero_velocity": zero_velocity,
               "chunk_end_err_cm": float(100 * np.median(r[:, 0])), "step8_err_cm": float(100 * np.median(r[:, 1])),
               "hold_still_err_cm": float(100 * np.median(r[:, 2])), "cos_median": float(np.median(r[:, 3])),
               "reasoning_exact": float(np.mean(same)) if same else None,
               "subgoal_err_cm": float(100 * np.median(subgoal)) if subgoal else None}
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(summary, indent=1))
    return summary


def format_tokens(s: dict) -> str:
    plane = "table plane" if s["mode"] == "home" else "3D"
    lines = [f"open loop ({s['mode']}, {plane}): {s['policy']} on {s['samples']} grabbing frames of {s['data']} "
             f"(medians{', velocities zeroed' if s['zero_velocity'] else ''})",
             f"chunk end from the expert's: {s['chunk_end_err_cm']:.1f} cm (step 8: {s['step8_err_cm']:.1f} cm); "
             f"holding still: {s['hold_still_err_cm']:.1f} cm; cosine of the motions {s['cos_median']:.2f}"]
    if s.get("subgoal_err_cm") is not None:
        lines.append(f"the subgoal head's row at the phrase's end from the recorded one: {s['subgoal_err_cm']:.1f} cm")
    if s["teacher_forced"]:
        lines.append("actions on the recorded phrase (teacher-forced)")
    elif s["reasoning_exact"] is not None:
        lines.append(f"generated phrase equal to the recorded one: {100 * s['reasoning_exact']:.0f}%")
    return "\n".join(lines)

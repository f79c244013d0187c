"""Is the reasoning causal? The open-loop counterfactual of paper §4.4 (issue #36).

    python -m divla_drake.counterfactual --policy 'ckpt/pixel?encoder=ckpt/encoder' --data data/cf_dev

On recorded frames where the expert is grabbing an object and at least one other object lies on
the table, the policy's chunk is predicted twice from the same images, state and diffusion noise:
once with the recorded phrase ("grabbing the red toy car"), once with a phrase that names another
object on the table ("grabbing the white lamb"). Where the chunk's end point goes says whether the
actions follow the words: ``shift_cm`` is how far the counterfactual end point moves along the
line from the named object's original target towards the other object, ``toward_share`` the share
of frames where it moves more than 1 cm that way, ``closer_share`` where it ends closer to the
other object. A model without reasoning injection is the control: its decoder hears the phrase
only through the action tokens.

The data directory needs the encoder's token cache (python -m divla_drake.encoder cache).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # why: divla_drake/privileged.py

from divla_drake.cli import UsageError  # noqa: E402

GRAB = "grabbing the "
TOWARD_M = 0.01


def object_displays(path: Path, names: list[str]) -> dict[str, str]:
    """{body: the phrase that names it} of one recorded episode: from its metadata, or for a
    recording without it, from the library by each body's identity."""
    from divla_drake.objects import BY_NAME
    from divla_drake.perception.labels import identity
    from divla_drake.systems.mcap_recorder import read_episode

    meta = read_episode(path, images=False)["metadata"].get("episode", {})
    if meta.get("objects"):
        return {o["body"]: o["display"] for o in meta["objects"]}
    return {n: BY_NAME[identity(n)].display for n in names if identity(n) in BY_NAME}


def counterfactual_frames(arrays: dict, *, max_frames: int, seed: int = 0) -> list[dict]:
    """Frames (sample index, the named and the other object's xy, the other's phrase) where the
    recorded phrase grabs an object and another one lies on the table, outside the box."""
    from divla_drake.scenario import load_scenario
    from divla_drake.scene.table import TABLE_TOP_Z
    from divla_drake.sorting_scene import sorting_box

    box = sorting_box(load_scenario("sorting"))
    ds = arrays["dataset"]
    rng = np.random.default_rng(seed)
    cache: dict[int, tuple] = {}
    out = []
    order = rng.permutation(len(arrays["reasoning"]))
    for i in order:
        phrase = arrays["reasoning"][i]
        if not phrase.startswith(GRAB):
            continue
        e, k = arrays["where"][i]
        if e not in cache:
            ep = ds.episodes[e]
            op = ep["object_poses"]
            names = list(op["names"])
            cache[e] = (op, names, object_displays(ds.data_dir / ep["file"], names), ep["t"])
        op, names, displays, t_ep = cache[e]
        j = int(np.clip(np.searchsorted(op["t"], t_ep[k] + 1e-6, side="right") - 1, 0, len(op["t"]) - 1))
        xyz = op["poses"][j, :, :3]
        on_table = [m for m, n in enumerate(names)
                    if xyz[m, 2] < TABLE_TOP_Z + 0.03 and box.sector_at(xyz[m]) is None]
        target = [m for m in on_table if displays.get(names[m]) == phrase[len(GRAB):]]
        others = [m for m in on_table if displays.get(names[m]) not in (None, phrase[len(GRAB):])]
        if len(target) != 1 or not others:
            continue
        b = others[int(rng.integers(len(others)))]
        out.append({"sample": int(i), "a_xy": xyz[target[0], :2].tolist(), "b_xy": xyz[b, :2].tolist(),
                    "b_phrase": GRAB + displays[names[b]], "phrase": phrase})
        if len(out) >= max_frames:
            break
    return out


def tool_xy(rows: np.ndarray, config, kin) -> np.ndarray:
    """The tool's (x, y) at each raw chunk row: tool-pose rows hold it, joint rows through FK."""
    if config.action_space == "tcp":
        return rows[:, :2]
    return np.array([kin.fk(r[:7])[:3, 3][:2] for r in rows])


def measure(model, arrays: dict, frames: list[dict], *, seed: int = 0) -> dict:
    """The two predictions per frame and what moved (module docstring)."""
    import torch

    from divla_drake.kinematics import PandaKinematics

    kin = PandaKinematics()
    shifts, toward, closer, gap = [], [], [], []
    for f in frames:
        i = f["sample"]
        obs = torch.from_numpy(arrays["obs"][i:i + 1])
        state = torch.from_numpy(arrays["state"][i:i + 1])
        ends = []
        for phrase in (f["phrase"], f["b_phrase"]):
            out = model.predict(obs, state, [arrays["instruction"][i]], generator=torch.Generator().manual_seed(seed + i),
                                reasoning=[phrase])
            ends.append(tool_xy(out["actions"][0].numpy(), model.config, kin)[-1])
        a, b = np.array(f["a_xy"]), np.array(f["b_xy"])
        u = (b - a) / max(np.linalg.norm(b - a), 1e-9)
        d = float((ends[1] - ends[0]) @ u)
        shifts.append(d)
        toward.append(d > TOWARD_M)
        closer.append(np.linalg.norm(ends[1] - b) < np.linalg.norm(ends[0] - b))
        gap.append(float(np.linalg.norm(b - a)))
    n = len(frames)
    return {"frames": n, "shift_cm_mean": round(100 * float(np.mean(shifts)), 2) if n else None,
            "shift_cm_median": round(100 * float(np.median(shifts)), 2) if n else None,
            "toward_share": round(float(np.mean(toward)), 3) if n else None,
            "closer_share": round(float(np.mean(closer)), 3) if n else None,
            "object_gap_cm_median": round(100 * float(np.median(gap)), 2) if n else None}


def run(policy_spec: str, data: str | Path, *, frames: int = 200, seed: int = 0) -> dict:
    from divla_drake.policies.pixel import PixelPolicy
    from divla_drake.policies.resolve import resolve_policy
    from divla_drake.training.category_encoder import load_token_cache
    from divla_drake.training.slot_arrays import build_arrays

    policy = resolve_policy(policy_spec)
    if not isinstance(policy, PixelPolicy) or policy.policy.model.config.lm is None:
        raise UsageError(f"{policy_spec} is not a policy that reasons over image tokens; pass a pixel DiVLA "
                         f"checkpoint with its encoder (PATH?encoder=DIR or a pipeline directory)")
    model = policy.policy.model
    cfg = model.config
    tokens = load_token_cache(data, policy.encoder.path)
    arrays = build_arrays(data, cfg.decoder.horizon, cfg.identities, progress=False,
                          velocity_scale=cfg.velocity_scale, action_space=cfg.action_space, tokens=tokens)
    chosen = counterfactual_frames(arrays, max_frames=frames, seed=seed)
    if not chosen:
        raise UsageError(f"{data} has no frame where the expert grabs an object beside another one on the table")
    return {"policy": policy_spec, "data": str(data), "reasoning_injection": cfg.lm.reasoning_injection,
            **measure(model, arrays, chosen, seed=seed)}


def main(argv: list[str] | None = None) -> int:
    from divla_drake.policies.resolve import PolicyLoadError

    p = argparse.ArgumentParser(prog="python -m divla_drake.counterfactual", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="a pixel DiVLA: PATH?encoder=DIR or a pipeline directory")
    p.add_argument("--data", required=True, help="a collect directory with the encoder's token cache")
    p.add_argument("--frames", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="also write the figures to this JSON file")
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    try:
        if args.frames < 1:
            raise UsageError(f"--frames must be >= 1, got {args.frames}")
        result = run(args.policy, args.data, frames=args.frames, seed=args.seed)
    except (UsageError, PolicyLoadError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

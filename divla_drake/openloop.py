"""Open-loop check of a checkpoint on recorded demonstrations: `python -m divla_drake.openloop`.

For N seeded frames of a `collect` directory (held-out seeds, ideally), the policy predicts an
action chunk from the recorded observation, and it is compared with what the expert did next:

* the tool-centre error (cm, forward kinematics of the predicted and the recorded joint targets)
  at the chosen chunk steps, next to the error of holding the measured state still;
* the joint error (rad) at the same steps, and how often the generated reasoning equals the label;
* the same errors per subtask, by the label's first word ("grabbing", "placing", ...): reaching
  the object the expert chose is where a policy that cannot find it in the image shows.

With `--at-tick K` it scores one frame per episode instead, the first at tick K or later (K = 0:
the home pose, where a closed-loop episode's first query chooses the first object).

With `--swap-views` each frame is predicted a second time with the views of another episode's
frame, the one whose robot state is nearest (the arm looks the same, the objects differ), and the
state unchanged. It prints how far that moves the prediction next to how far the expert's motion
(its targets minus the state) differs between the two frames, and how often the reasoning follows
the swapped views (equals the other frame's label): a policy whose actions ignore its views moves
little however different the two scenes' motions are.

Seconds per checkpoint instead of minutes of closed-loop episodes, so training choices can be
compared early. It is a proxy: an open-loop miss does not say where a closed-loop episode ends, so
success is still measured with `eval`. Medians are printed (a few wild chunks dominate means).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from divla_drake.cli import UsageError, check_out_dir

DEFAULT_STEPS = (1, 4, 8)  # 1-based chunk steps; 8 is the last one the robot executes.


def tcp_positions(embodiment: str):
    """A function from (T, D) joint targets to (T, A, 3) tool-centre positions, or None.

    franka: the Panda's 7 arm joints of the 8-D vector. bimanual: each vx300s's 6 joints of
    2 x (6 joints + gripper), in its own base frame (errors do not depend on the base pose).
    """
    if embodiment == "franka":
        from divla_drake.kinematics import PandaKinematics

        kin = PandaKinematics()
        return lambda q: np.stack([[kin.fk(row[:7])[:3, 3]] for row in q])
    if embodiment == "bimanual":
        from divla_drake.aloha_kinematics import AlohaKinematics

        kin = AlohaKinematics()
        return lambda q: np.stack([[kin.fk(row[:6])[:3, 3], kin.fk(row[7:13])[:3, 3]] for row in q])
    return None


def run(policy_dir: str | Path, data: str | Path, *, samples: int = 40, seed: int = 0,
        steps: tuple[int, ...] = DEFAULT_STEPS, teacher_forced: bool = False, at_tick: int | None = None,
        swap_views: bool = False, out: str | Path | None = None, quiet: bool = False) -> dict:
    """Scores ``samples`` frames of ``data`` (or, with ``at_tick``, each episode's first frame at
    that tick or later), with ``swap_views`` also under another episode's views (module
    docstring); returns (and with ``out`` writes) the summary."""
    from divla_drake.data.dataset import DatasetError, EpisodeDataset
    from divla_drake.models.divla.checkpoint import CheckpointError
    from divla_drake.models.divla.policy import DiVLAPolicy

    if samples < 1:
        raise UsageError(f"--samples must be >= 1, got {samples}")
    if at_tick is not None and at_tick < 0:
        raise UsageError(f"--at-tick must be >= 0, got {at_tick}")
    try:
        policy = DiVLAPolicy.from_checkpoint(policy_dir)
    except (CheckpointError, FileNotFoundError, ValueError) as e:  # ValueError: ConfigError, statistics
        raise UsageError(f"--policy: {e}") from None
    cfg = policy.config
    horizon = cfg.decoder.horizon
    bad = [s for s in steps if not 1 <= s <= horizon]
    if bad:
        raise UsageError(f"--steps {bad} are outside the chunk (1..{horizon})")
    try:
        ds = EpisodeDataset(data, image_size=cfg.image_size, camera_names=cfg.camera_names,
                            horizon=horizon, cache="jpeg", progress=False)
    except DatasetError as e:
        raise UsageError(f"--data: {e}") from None
    idx = pick_frames(ds, samples=samples, seed=seed, at_tick=at_tick, data=data)
    if swap_views and len(ds.episodes) < 2:
        raise UsageError(f"--swap-views takes the views of another episode; {data} holds one")
    tcp = tcp_positions(policy.embodiment)
    k = np.asarray(steps) - 1
    rows = {"model_cm": [], "hold_cm": [], "model_rad": [], "hold_rad": [], "reasoning_ok": [], "subtask": []}
    if swap_views:
        rows |= {"moved_cm": [], "differs_cm": [], "moved_rad": [], "differs_rad": [], "follows_views": []}
        states = np.stack([ds.episodes[e]["state"][t] for e, t in ds.samples])
        gaps, gaps_cm = [], []  # the two frames' states are near, not equal: part of the motions' difference
    for i in idx:
        s = ds[int(i)]
        valid = ~s["action_is_pad"].numpy()[k]
        mask = np.where(valid, 1.0, np.nan)  # NaN marks chunk steps past the episode end
        pred = _predict(policy, s, s["images"], s["reasoning"] if teacher_forced else None, int(i))
        a, gt, q = pred["actions"][0].numpy()[k], s["actions"].numpy()[k], s["state"].numpy()
        hold = np.broadcast_to(q, gt.shape)
        rows["model_rad"].append(np.abs(a - gt).mean(1) * mask)
        rows["hold_rad"].append(np.abs(hold - gt).mean(1) * mask)
        if tcp is not None:
            p_gt = tcp(gt)
            rows["model_cm"].append(100 * np.linalg.norm(tcp(a) - p_gt, axis=-1).mean(1) * mask)
            rows["hold_cm"].append(100 * np.linalg.norm(tcp(hold) - p_gt, axis=-1).mean(1) * mask)
        rows["reasoning_ok"].append(pred["reasoning"][0] == s["reasoning"])
        rows["subtask"].append(s["reasoning"].split(" ", 1)[0] or "(none)")
        if swap_views:
            other = np.flatnonzero(ds.samples[:, 0] != ds.samples[i, 0])
            j = int(other[np.argmin(np.linalg.norm(states[other] - states[i], axis=1))])
            d = ds[j]
            gaps.append(np.abs(states[j] - states[i]).mean())
            # Teacher-forced runs force the other frame's label: the actions then see its views
            # and its reasoning, as a policy that read that reasoning off those views would.
            swapped = _predict(policy, s, d["images"], d["reasoning"] if teacher_forced else None, int(i))
            b = swapped["actions"][0].numpy()[k]
            gt_d, q_d = d["actions"].numpy()[k], d["state"].numpy()
            mask = mask * np.where(~d["action_is_pad"].numpy()[k], 1.0, np.nan)
            rows["moved_rad"].append(np.abs(b - a).mean(1) * mask)
            rows["differs_rad"].append(np.abs((gt_d - q_d) - (gt - q)).mean(1) * mask)
            if tcp is not None:
                p_q, p_qd = tcp(q[None]), tcp(q_d[None])
                gaps_cm.append(100 * np.linalg.norm(p_qd - p_q, axis=-1).mean())
                rows["moved_cm"].append(100 * np.linalg.norm(tcp(b) - tcp(a), axis=-1).mean(1) * mask)
                rows["differs_cm"].append(100 * np.linalg.norm((tcp(gt_d) - p_qd) - (p_gt - p_q),
                                                               axis=-1).mean(1) * mask)
            rows["follows_views"].append(swapped["reasoning"][0] == d["reasoning"])
    subtasks = np.asarray(rows.pop("subtask"))
    med = _medians(rows)
    by_subtask = subtask_medians(rows, subtasks)
    summary = {"policy": str(policy_dir), "data": str(data), "samples": len(idx), "seed": seed, "at_tick": at_tick,
               "steps": list(steps), "teacher_forced": teacher_forced,
               "reasoning_exact": float(np.mean(rows["reasoning_ok"])), **{f"median_{k}": v for k, v in med.items()},
               "by_subtask": by_subtask}
    if swap_views:
        summary["reasoning_follows_views"] = float(np.mean(rows["follows_views"]))
        summary["median_state_gap_rad"] = float(np.median(gaps).round(4))
        if gaps_cm:
            summary["median_state_gap_cm"] = float(np.median(gaps_cm).round(4))
    if out is not None:
        out = Path(out)
        check_out_dir(out.parent)
        out.write_text(json.dumps(summary, indent=1) + "\n")
    if not quiet:
        print(format_summary(summary))
    return summary


def pick_frames(ds, *, samples: int, seed: int, at_tick: int | None, data) -> np.ndarray:
    """The dataset rows to score: ``samples`` seeded ones, or with ``at_tick`` each episode's
    first frame at that tick or later."""
    if at_tick is None:
        return np.random.default_rng(seed).choice(len(ds), size=min(samples, len(ds)), replace=False)
    late = np.flatnonzero(ds.samples[:, 1] >= at_tick)
    if len(late) == 0:
        raise UsageError(f"--at-tick {at_tick}: no episode of {data} is that long (at most "
                         f"{int(ds.samples[:, 1].max())} ticks)")
    _, first = np.unique(ds.samples[late, 0], return_index=True)  # each episode's first late frame
    return late[first]


def subtask_medians(rows: dict, subtasks: np.ndarray) -> dict:
    """{subtask: its frame count and the medians of ``rows`` over its frames}."""
    by_subtask = {}
    for name in sorted(set(subtasks)):
        pick = np.flatnonzero(subtasks == name)
        part = {key: [v[j] for j in pick] for key, v in rows.items()}
        by_subtask[name] = {"samples": len(pick), **{f"median_{k}": v for k, v in _medians(part).items()}}
    return by_subtask


def _predict(policy, sample: dict, images, reasoning: str | None, seed: int) -> dict:
    """The policy's chunk for ``sample``'s state and instruction under ``images`` (labelled
    ``reasoning`` forced when given, else generated); the noise seed is the frame's index."""
    import torch

    model = policy.model
    ids = [model.tokenizer.encode_reasoning(reasoning)] if reasoning is not None else None
    return model.predict_action_chunk(images[None], sample["state"][None], [sample["instruction"]],
                                      embodiment=policy.embodiment, reasoning=ids,
                                      generator=torch.Generator().manual_seed(seed))


def _medians(rows: dict) -> dict:
    # nanmedian skips the NaN of padded steps; a step padded in every frame gives None.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = {key: np.nanmedian(np.asarray(v), axis=0).round(4)
               for key, v in rows.items() if key not in ("reasoning_ok", "follows_views") and v}
    return {key: [None if np.isnan(x) else float(x) for x in v] for key, v in med.items()}


def _row(values, unit: str) -> str:
    return "".join(f"{'-':>8}" if v is None else f"{v:>8.1f}" if unit == "cm" else f"{v:>8.3f}"
                   for v in values)


def format_summary(s: dict) -> str:
    which = "frames" if s.get("at_tick") is None else f"episodes' first frames at tick >= {s['at_tick']}"
    lines = [f"open loop: {s['policy']} on {s['samples']} {which} of {s['data']} (medians)",
             f"{'chunk step':<22}" + "".join(f"{k:>8}" for k in s["steps"])]
    for key, label in (("model_cm", "policy TCP error cm"), ("hold_cm", "hold still TCP cm"),
                       ("model_rad", "policy joints rad"), ("hold_rad", "hold still joints rad")):
        if f"median_{key}" in s:
            lines.append(f"{label:<22}" + _row(s[f"median_{key}"], key.split("_")[1]))
    lines.append(f"reasoning equal to the label: {100 * s['reasoning_exact']:.0f}%"
                 + (" (teacher-forced actions)" if s["teacher_forced"] else ""))
    unit = "cm" if "median_model_cm" in s else "rad"
    if "reasoning_follows_views" in s:
        gap = (f"TCP {s['median_state_gap_cm']:.1f} cm" if "median_state_gap_cm" in s
               else f"{s['median_state_gap_rad']:.3f} rad")
        lines.append(f"another episode's views (its nearest-state frame, {gap} away), the state unchanged:")
        lines.append(f"{'prediction moved ' + unit:<22}" + _row(s[f"median_moved_{unit}"], unit))
        lines.append(f"{'expert motion differs':<22}" + _row(s[f"median_differs_{unit}"], unit))
        lines.append(f"reasoning follows the swapped views: {100 * s['reasoning_follows_views']:.0f}%")
    for name, part in s.get("by_subtask", {}).items():
        lines.append(f"{name} ({part['samples']} frames): policy, then hold still, {unit}")
        lines.append(f"{'':<22}{_row(part[f'median_model_{unit}'], unit)}   |"
                     f"{_row(part[f'median_hold_{unit}'], unit)}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.openloop", description=__doc__.splitlines()[0])
    p.add_argument("--policy", required=True, help="DiVLA checkpoint directory")
    p.add_argument("--data", required=True, help="directory written by divla_drake.collect")
    p.add_argument("--samples", type=int, default=40, help="frames to score")
    p.add_argument("--at-tick", type=int, default=None, metavar="K",
                   help="score each episode's first frame at tick K or later instead (0: the home pose)")
    p.add_argument("--seed", type=int, default=0, help="which frames (and the diffusion noise)")
    p.add_argument("--steps", default=",".join(map(str, DEFAULT_STEPS)),
                   help="1-based chunk steps to score, comma-separated")
    p.add_argument("--teacher-forced", action="store_true",
                   help="condition on the labelled reasoning instead of the generated one")
    p.add_argument("--swap-views", action="store_true",
                   help="also predict each frame with another episode's views (its nearest-state "
                        "frame): does the prediction follow the views?")
    p.add_argument("--mode", choices=("approach", "home"), default=None,
                   help="a policy over image tokens (pixel DiVLA, DP over tokens): score its grabbing "
                        "frames mid-approach or at the home pose (divla_drake/openloop_tokens.py)")
    p.add_argument("--zero-velocity", action="store_true",
                   help="with --mode: zero the observation's joint velocities (the copycat check)")
    p.add_argument("--out", default=None, help="also write the summary to this JSON file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        steps = tuple(int(x) for x in args.steps.split(","))
    except ValueError:
        print(f"error: --steps must be comma-separated integers, got {args.steps!r}", file=sys.stderr)
        return 2
    if args.mode is not None or args.zero_velocity:
        from divla_drake.openloop_tokens import format_tokens, run_tokens

        try:
            if args.mode is None:
                raise UsageError("--zero-velocity goes with --mode approach|home")
            print(format_tokens(run_tokens(args.policy, args.data, mode=args.mode, samples=args.samples,
                                           seed=args.seed, teacher_forced=args.teacher_forced,
                                           zero_velocity=args.zero_velocity, out=args.out)))
        except UsageError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        return 0
    try:
        run(args.policy, args.data, samples=args.samples, seed=args.seed, steps=steps,
            teacher_forced=args.teacher_forced, at_tick=args.at_tick, swap_views=args.swap_views,
            out=args.out)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Does a policy follow the objects? `python -m divla_drake.follow --policy CKPT`.

For each held-out layout, the object the expert reaches for first is moved by ``--shift`` (m)
along +y, -y and +x before the episode starts, and the policy runs closed loop from the home pose
for ``--seconds`` after the settle period, once per scene. The tool position its commanded joint
targets reach (forward kinematics) is compared with the unshifted run: the *gain* is that motion
along the shift divided by the shift. The expert runs the same scenes, so its gain is the
reference: it moves toward wherever the object is, less than 1 only because the approach is not
finished at ``--seconds``.

A policy whose gain is near 0 while the expert's is near 1 does not read where the objects are:
it replays a memorized motion (for example keyed by which objects a scene holds), which fits
its training frames and misses everywhere else. With ~100 demonstrations that is what the
identity-slot privileged policy did (docs/experiments/privileged.md); open-loop
errors on recorded frames do not show it, since the recorded scenes are the memorized ones.

The policy is reset with the episode's seed before each run, so the diffusion noise is the same
in the shifted and unshifted scenes and the difference is the policy's response to the scene.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from divla_drake.cli import UsageError

SHIFTS = {"+y": (0.0, 1.0, 0.0), "-y": (0.0, -1.0, 0.0), "+x": (1.0, 0.0, 0.0)}
# An object moved closer than this (m, centre to centre in the table plane) to another one is
# not moved that way: the two would overlap or push each other, and the test is of one object.
CLEARANCE = 0.09


def _shifted(layout, index: int, offset: np.ndarray):
    """The layout with object ``index`` moved by ``offset``, or None when it would meet another."""
    objects = list(layout.objects)
    moved = objects[index]
    xyz = np.asarray(moved.xyz, float) + offset
    for j, other in enumerate(objects):
        if j != index and np.hypot(*(xyz[:2] - np.asarray(other.xyz[:2]))) < CLEARANCE:
            return None
    objects[index] = dataclasses.replace(moved, xyz=tuple(float(v) for v in xyz))
    return dataclasses.replace(layout, objects=tuple(objects))


def commanded_tool(scenario, layout, policy, seed: int, seconds: float, n_action_steps=None):
    """Runs ``policy`` on ``layout`` for ``seconds`` after the settle period; returns the commanded
    tool position (3,) then, and the reasoning text."""
    from pydrake.systems.analysis import Simulator

    from divla_drake.kinematics import PandaKinematics
    from divla_drake.station import make_station

    if hasattr(policy, "reset"):
        policy.reset(seed)
    station = make_station(scenario, layout, policy, n_action_steps=n_action_steps)
    simulator = Simulator(station.diagram)
    context = simulator.get_mutable_context()
    station.initialize(context)
    simulator.Initialize()
    # Just after the tick at the end time, so its action is out.
    simulator.AdvanceTo(scenario.settle_time + seconds + 0.5 / scenario.policy_rate_hz)
    action = np.asarray(station.diagram.GetOutputPort("action").Eval(context))
    reasoning = station.diagram.GetOutputPort("reasoning").Eval(context)
    return PandaKinematics().fk(action[:7])[:3, 3], reasoning


def first_target(scenario, layout, seed: int) -> int:
    """Index (in the layout) of the object the expert reaches for first: the one its first
    reasoning names."""
    _, text = commanded_tool(scenario, layout, "expert", seed, 0.0)
    for i, placed in enumerate(layout.objects):
        if text.endswith(placed.spec.display):
            return i
    raise RuntimeError(f"the expert's first reasoning {text!r} names no object of the layout")


def run(policy: str, *, setting: str = "seen", episodes: int = 5, seed: int = 1000, shift: float = 0.05,
        seconds: float = 1.6, n_action_steps: int | None = None, out: str | Path | None = None,
        progress: bool = True) -> dict:
    """Gains of ``policy`` and of the expert on ``episodes`` layouts from ``seed``; returns the summary
    (also written to ``out``/follow.json when given)."""
    from tqdm import tqdm

    from divla_drake.policies.resolve import resolve_policy
    from divla_drake.scenario import SortingScenario
    from divla_drake.sorting_scene import sample_layout

    if episodes < 1 or not shift > 0 or not seconds > 0:
        raise UsageError(f"--episodes, --shift and --seconds must be > 0 (got {episodes}, {shift}, {seconds})")
    scenario = SortingScenario(setting=setting)
    learner = resolve_policy(policy)
    rows = []
    for s in tqdm(range(seed, seed + episodes), desc="follow", unit="layout", disable=not progress):
        layout = sample_layout(scenario, s)
        i = first_target(scenario, layout, s)
        runners = [("expert", "expert")] + ([] if learner == "expert" else [("policy", learner)])
        base = {who: commanded_tool(scenario, layout, p, s, seconds, n_action_steps)[0] for who, p in runners}
        for name, direction in SHIFTS.items():
            d = np.asarray(direction)
            moved = _shifted(layout, i, shift * d)
            if moved is None:
                continue
            row = {"seed": s, "object": layout.objects[i].spec.display, "shift": name}
            for who, p in runners:
                tool = commanded_tool(scenario, moved, p, s, seconds, n_action_steps)[0]
                row[f"{who}_gain"] = round(float((tool - base[who]) @ d) / shift, 3)
            row.setdefault("policy_gain", row["expert_gain"])  # --policy expert
            rows.append(row)
    if not rows:
        raise UsageError("no layout had room to move its first object; try more --episodes or a smaller --shift")
    summary = {"policy": str(policy), "setting": setting, "seed": seed, "episodes": episodes, "shift_m": shift,
               "seconds": seconds, "n": len(rows),
               "policy_gain_median": round(float(np.median([r["policy_gain"] for r in rows])), 3),
               "expert_gain_median": round(float(np.median([r["expert_gain"] for r in rows])), 3),
               "rows": rows}
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "follow.json").write_text(json.dumps(summary, indent=1))
    return summary


def format_summary(s: dict) -> str:
    lines = [f"{s['policy']}: {s['n']} shifted scenes of {s['episodes']} {s['setting']} layouts from seed "
             f"{s['seed']}, {100 * s['shift_m']:.0f} cm, tool after {s['seconds']} s",
             f"{'seed':>6} {'shift':>5} {'policy':>7} {'expert':>7}  object"]
    lines += [f"{r['seed']:>6} {r['shift']:>5} {r['policy_gain']:>7.2f} {r['expert_gain']:>7.2f}  {r['object']}"
              for r in s["rows"]]
    lines.append(f"median gain: policy {s['policy_gain_median']:.2f}, expert {s['expert_gain_median']:.2f} "
                 f"(1 = moves with the object; 0 = ignores it)")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.follow", description=__doc__.split("\n\n")[0])
    p.add_argument("--policy", required=True, help="a checkpoint directory (DiVLA or privileged), or expert")
    p.add_argument("--setting", default="seen")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=1000, help="first layout seed (held out: 1000 and up)")
    p.add_argument("--shift", type=float, default=0.05, help="how far the object is moved (m)")
    p.add_argument("--seconds", type=float, default=1.6, help="closed-loop time after the settle period")
    p.add_argument("--n-action-steps", type=int, default=None)
    p.add_argument("--out", default=None, help="directory for follow.json")
    return p


def main(argv: list[str] | None = None) -> int:
    from divla_drake.errors import ScenarioError
    from divla_drake.policies.resolve import PolicyLoadError

    args = build_parser().parse_args(argv)
    try:
        s = run(args.policy, setting=args.setting, episodes=args.episodes, seed=args.seed, shift=args.shift,
                seconds=args.seconds, n_action_steps=args.n_action_steps, out=args.out)
    except (UsageError, PolicyLoadError, ScenarioError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_summary(s))
    return 0


if __name__ == "__main__":
    sys.exit(main())

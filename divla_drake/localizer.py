"""The localizer trainer's command line: a heatmap localizer for the two-stage camera baseline.

Not DiVLA. The slot policy (divla_drake/policies/slot_policy.py) sorts from the objects' true
poses; a localizer replaces those poses by estimates from the camera views, so the pair is a
policy that sees what DiVLA sees (the views and the joint state). The run-time localizer is
divla_drake/perception/localizer.py, its pairing with a policy divla_drake/policies/localized.py,
the trainer divla_drake/training/localizer.py, the network models/perception/localizer.py.

    python -m divla_drake.localizer --data data/near224 --steps 3000 --out ckpt/localizer
    python -m divla_drake.eval sorting --policy 'ckpt/priv?localizer=ckpt/localizer' ...

``--out`` gets ``localizer.pt`` (weights, identities, cameras, resting heights), a CSV log and
``metrics.json``: the held-out episodes' errors in the world, after triangulation.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError
from divla_drake.perception.rotation import ROTATIONS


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

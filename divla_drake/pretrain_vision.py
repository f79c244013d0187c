"""Vision pretraining on the simulator's ground truth: `python -m divla_drake.pretrain_vision`.

The argparse front of divla_drake/training/vision.py, which says what is trained and how: the
config's vision encoder, on recorded episodes, from the views alone, with an object-query head and
a per-patch head.

    python -m divla_drake.pretrain_vision --data data/sorting --config tiny --steps 3000 --out ckpt/vision
    python -m divla_drake.train --data data/sorting --vision-init ckpt/vision --freeze-vision ...

``--out`` gets ``vision.pt`` (the encoder's weights, its config name and the identities), a CSV
log and ``metrics.json`` with the held-out episodes' localization error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from divla_drake.cli import UsageError
from divla_drake.training.vision import VISION_FILE, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.pretrain_vision",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="directory written by divla_drake.collect")
    p.add_argument("--config", default="tiny", help="model config whose encoder to pretrain")
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--out", required=True, help="output directory (vision.pt, log, metrics)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--warmup-steps", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-episodes", type=int, default=4,
                   help="the last K episodes are held out and scored (not trained on)")
    p.add_argument("--cache", default="jpeg", choices=("frames", "jpeg"))
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--log-every", type=int, default=50)
    p.add_argument("--scenario", default="sorting",
                   help="named sorting scenario the data was recorded in (its camera poses)")
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        metrics = run(args.data, config=args.config, steps=args.steps, out=args.out,
                      batch_size=args.batch_size, lr=args.lr, warmup_steps=args.warmup_steps,
                      seed=args.seed, val_episodes=args.val_episodes, cache=args.cache,
                      threads=args.threads, log_every=args.log_every, scenario=args.scenario,
                      progress=not args.no_progress)
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    h = metrics.get("heldout")
    if h:
        print(f"held-out ({h['n_objects']} object-frames): median error {h['median_cm']:.1f} cm "
              f"(xy {h['median_xy_cm']:.1f} cm, {100 * h['within_2cm_xy']:.0f}% within 2 cm; "
              f"in the TCP frame, within 30 cm: {h['tcp_frame_median_cm']} cm), "
              f"presence {100 * h['presence_acc']:.1f}%")
    print(f"wrote {Path(args.out) / VISION_FILE} ({metrics['s_per_step']} s/step)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

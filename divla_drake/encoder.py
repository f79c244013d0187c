"""The pixel DiVLA's vision encoder: pretrain it, then cache its image tokens (issue #36).

The encoder (models/perception/category_encoder.py) finds the four sorting categories in each
view and emits a few image tokens per camera; it is pretrained here from the recorded ground
truth, then frozen. Its tokens are computed once per recorded tick and cached, so the language
model and the decoder train without decoding a frame (divla_drake/training/category_encoder.py).

    python -m divla_drake.encoder train --data data/variety --steps 1500 --out ckpt/encoder
    python -m divla_drake.encoder cache --encoder ckpt/encoder --data data/variety
    python -m divla_drake.encoder evaluate --encoder ckpt/encoder --data data/heldout
"""

from __future__ import annotations

import argparse
import json
import os
import sys

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.encoder", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="pretrain an encoder on a collect directory")
    t.add_argument("--data", required=True, help="a divla_drake.collect directory")
    t.add_argument("--out", required=True, help="encoder directory")
    t.add_argument("--steps", type=int, required=True, help="training steps")
    t.add_argument("--batch-size", type=int, default=8, help="ticks per step (each with every view)")
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--width", type=int, default=24, help="channels of the net's first stage")
    t.add_argument("--feat-dim", type=int, default=16, help="feature width of each image token")
    t.add_argument("--tokens-per-view", type=int, default=6, help="image tokens per camera")
    t.add_argument("--stride", type=int, default=2, help="use every N-th tick (neighbours look alike)")
    t.add_argument("--val-episodes", type=int, default=12, help="the last N episodes are held out")
    t.add_argument("--scenario", default="sorting", help="named sorting scenario of the data (its cameras)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1)
    c = sub.add_parser("cache", help="write the frozen encoder's tokens of every kept tick of --data")
    c.add_argument("--encoder", required=True, help="an encoder directory (encoder.pt)")
    c.add_argument("--data", required=True, help="a divla_drake.collect directory")
    c.add_argument("--stride", type=int, default=2, help="every N-th tick from the settle on")
    c.add_argument("--threads", type=int, default=1)
    e = sub.add_parser("evaluate", help="detection recall/precision, pixel error and colour accuracy on --data")
    e.add_argument("--encoder", required=True)
    e.add_argument("--data", required=True)
    e.add_argument("--stride", type=int, default=4)
    e.add_argument("--scenario", default="sorting")
    return p


def main(argv: list[str] | None = None) -> int:
    from divla_drake.data.dataset import DatasetError
    from divla_drake.perception.category_encoder import EncoderLoadError
    from divla_drake.training import category_encoder as ce

    args = build_parser().parse_args(argv)
    try:
        if args.command == "train":
            metrics = ce.train(ce.EncoderTrainConfig(
                data=args.data, steps=args.steps, out=args.out, batch_size=args.batch_size, lr=args.lr,
                width=args.width, feat_dim=args.feat_dim, tokens_per_view=args.tokens_per_view,
                stride=args.stride, val_episodes=args.val_episodes, seed=args.seed, scenario=args.scenario,
                threads=args.threads))
            print(json.dumps(metrics["val"], indent=1))
        elif args.command == "cache":
            if args.stride < 1:
                raise UsageError(f"--stride must be >= 1, got {args.stride}")
            print(ce.cache_tokens(args.encoder, args.data, stride=args.stride, threads=args.threads))
        else:
            print(json.dumps(ce.evaluate_dir(args.encoder, args.data, stride=args.stride, scenario=args.scenario),
                             indent=1))
    except (UsageError, DatasetError, EncoderLoadError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

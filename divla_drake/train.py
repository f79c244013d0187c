"""Training: `python -m divla_drake.train --data DIR --config tiny --steps N --out CKPT`, or `run(...)`.

The command line of the DiVLA trainer, divla_drake/training/divla.py (what it trains and writes
is described there); its options are divla_drake.training.divla_config.TrainConfig.
"""

from __future__ import annotations

import argparse
import os
import sys

# Before torch loads OpenMP (why, measured: divla_drake/privileged.py).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError
from divla_drake.data.dataset import CACHE_FORMATS
from divla_drake.training.common import add_batch_options
from divla_drake.training.divla import run
from divla_drake.training.divla_config import (
    ACTION_FRAMES,
    BASELINES,
    DENOISERS,
    NORM_MODES,
    PREDICTION_TYPES,
    TrainConfig,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.train", description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="directory written by divla_drake.collect")
    p.add_argument("--config", default="tiny", help="model config name (models/divla/configuration.py CONFIGS)")
    p.add_argument("--steps", type=int, required=True, help="total optimizer steps (sets the LR schedule)")
    p.add_argument("--out", required=True, help="checkpoint directory (EMA weights + training state)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    add_batch_options(p, batch_size=16)
    p.add_argument("--lr", type=float, default=1e-4, help="peak learning rate (Diffusion Policy's 1e-4)")
    p.add_argument("--weight-decay", type=float, default=1e-6)
    p.add_argument("--warmup-steps", type=int, default=None, help="default: min(500, steps / 20)")
    p.add_argument("--no-reasoning-injection", action="store_true",
                   help="ablation without reasoning injection (config {name}-no-injection, Table 8)")
    p.add_argument("--baseline", default="divla", choices=BASELINES,
                   help="'dp' trains the Diffusion Policy baseline (config {name}-dp)")
    p.add_argument("--seed", type=int, default=0, help="weights, sampling order, augmentation, noise")
    p.add_argument("--ckpt-every", type=int, default=1000, help="checkpoint every K steps")
    p.add_argument("--log-every", type=int, default=10, help="CSV row every K steps (window means)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1 suits a shared CPU)")
    p.add_argument("--num-workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--device", default=None, help="torch device (default: cuda if available, else cpu)")
    p.add_argument("--cache", default="frames", choices=CACHE_FORMATS,
                   help="frame cache: decoded uint8 'frames' (fast, ~450 KiB per tick) or 'jpeg'")
    p.add_argument("--no-augment", action="store_true", help="no random crop / colour jitter")
    p.add_argument("--grad-clip", type=float, default=1.0, help="gradient-norm clip (0: off)")
    p.add_argument("--stop-at", type=int, default=None,
                   help="stop with a checkpoint at this step (continue later with --resume)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from this trained checkpoint (fast adaptation; its config is used)")
    p.add_argument("--embodiment", default=None,
                   help="robot head to train (default: the config's first); with --init it is "
                        "freshly initialised, e.g. --embodiment bimanual")
    p.add_argument("--action-frame", default=None, choices=ACTION_FRAMES,
                   help="what the trained head predicts: absolute joint targets, or targets relative "
                        "to the measured state (default: the config's, or with --init the "
                        "checkpoint's head; with --init the head is fresh, so either is allowed)")
    p.add_argument("--diffusion-repeats", type=int, default=1, metavar="M",
                   help="noise draws per sample for L_diff (the VLM pass is shared; MAR's diffusion "
                        "batch multiplier): less gradient noise for the price of M U-Net passes")
    p.add_argument("--keep-head", action="store_true",
                   help="with --init: keep the checkpoint's head and normalization for --embodiment "
                        "(a new schedule on top of a finished run) instead of a fresh head")
    p.add_argument("--prediction-type", default=None, choices=PREDICTION_TYPES,
                   help="what the U-Net regresses (default: the config's 'epsilon', as Diffusion "
                        "Policy); 'sample' predicts the clean chunk at every noise level, so the "
                        "loss is the action error itself")
    p.add_argument("--denoiser", default=None, choices=DENOISERS,
                   help="the action decoder's denoiser (default: the config's 'unet', Diffusion "
                        "Policy's 1D U-Net); 'mlp' is a residual MLP over the chunk, ~4x cheaper per "
                        "training step (models/divla/mlp_denoiser.py; bench decoder), as the privileged "
                        "policy's best runs used")
    p.add_argument("--subgoal-weight", type=float, default=None, metavar="W",
                   help="add W * L_subgoal to the loss (not in the paper; default 0): an MLP on the "
                        "decoder's condition regresses the targets at the end of the current "
                        "subtask, e.g. the pose above the object being grabbed. The CSV's loss "
                        "column includes it")
    p.add_argument("--state-dropout", type=float, default=None, metavar="P",
                   help="zero the decoder's state input for a fraction P of training samples (not "
                        "in the paper; default 0): against copying the demonstrations' motions from "
                        "the arm's pose without looking. 1: the state never reaches the network")
    p.add_argument("--action-norm", default=None, choices=NORM_MODES,
                   help="how a new model normalizes its action chunks (default: the config's, "
                        "min_max); mean_std also clips DDIM's estimate at 5 std instead of 1")
    p.add_argument("--per-step-norm", action="store_true",
                   help="action statistics per chunk step instead of per joint (not in the paper): "
                        "a relative chunk's first steps are millimetres, its last centimetres")
    p.add_argument("--vision-init", default=None, metavar="DIR",
                   help="start the vision encoder from `python -m divla_drake.pretrain_vision --out "
                        "DIR` (not in the paper: an encoder pretrained on the simulator's object "
                        "poses, standing in for the paper's pretrained SigLIP)")
    p.add_argument("--freeze-vision", action="store_true",
                   help="with --vision-init: keep the encoder fixed, as the paper keeps its own")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(TrainConfig(
            args.data, config=args.config, steps=args.steps, out=args.out, resume=args.resume,
            batch_size=args.batch_size, grad_accum=args.grad_accum, mixed_precision=args.mixed_precision,
            lr=args.lr, weight_decay=args.weight_decay,
            warmup_steps=args.warmup_steps, no_injection=args.no_reasoning_injection,
            baseline=args.baseline, seed=args.seed, ckpt_every=args.ckpt_every,
            log_every=args.log_every, threads=args.threads, num_workers=args.num_workers,
            device=args.device, cache=args.cache, augment=not args.no_augment,
            grad_clip=args.grad_clip, stop_at=args.stop_at, init=args.init,
            embodiment=args.embodiment, action_frame=args.action_frame,
            prediction_type=args.prediction_type, denoiser=args.denoiser, subgoal_weight=args.subgoal_weight,
            state_dropout=args.state_dropout, action_norm=args.action_norm,
            per_step_norm=args.per_step_norm, diffusion_repeats=args.diffusion_repeats, keep_head=args.keep_head,
            vision_init=args.vision_init, freeze_vision=args.freeze_vision,
            progress=not args.no_progress))
    except UsageError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

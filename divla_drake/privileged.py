"""The slot-policy trainer's command line (training: divla_drake/training/slot_policy.py).

    python -m divla_drake.privileged --data data/sorting --steps 6000 --out ckpt/privileged
    python -m divla_drake.eval sorting --policy ckpt/privileged --setting seen --episodes 50 --seed 1000

It learns from the same `collect` episodes as DiVLA, but instead of the views it sees the recorded
object poses (``/objects/poses``), one slot per object identity of the data, and the arm's tool
pose from the joint state's forward kinematics. In closed loop, `eval` hands it the plant's body
poses (systems/privileged_policy_system.py); the run-time policy is
divla_drake/policies/slot_policy.py. It answers whether the imitation recipe sorts when
perception is perfect (docs/experiments/privileged.md).

Training is AdamW with warmup and cosine decay and an EMA of the weights (DiVLA's), on
the whole dataset held in memory (no images are read). Each step's batch and noise come from a
generator seeded by (seed, step), so ``--resume`` continues exactly.
"""

from __future__ import annotations

import argparse
import os
import sys

# Before torch loads OpenMP: spin-waiting threads fight any other process for the 2 cores.
# Measured (privileged trainer, batch 256): alone 140 ms/step active vs 146 passive; beside a
# one-worker eval 434 vs 252. setdefault keeps a user's choice.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from divla_drake.cli import UsageError
from divla_drake.training.common import add_batch_options
from divla_drake.training.slot_policy import ENCODERS, SlotPolicyTrainConfig, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m divla_drake.privileged", description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a divla_drake.collect directory")
    p.add_argument("--out", required=True, help="checkpoint directory")
    p.add_argument("--steps", type=int, required=True)
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    p.add_argument("--stop-at", type=int, default=None, help="end this call at that step (resume later)")
    add_batch_options(p, batch_size=256)
    p.add_argument("--device", default=None,
                   help="torch device (default: accelerate's: this process's GPU, else the CPU)")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--warmup-steps", type=int, default=200)
    p.add_argument("--hidden-dim", type=int, default=256)
    p.add_argument("--action-norm", default="min_max", choices=("min_max", "mean_std"),
                   help="how the action chunks are normalized (min_max: DiVLA's)")
    p.add_argument("--velocity", action="store_true",
                   help="joint velocities in the observation (scaled by their std in the data)")
    p.add_argument("--no-velocity", dest="velocity", action="store_false",
                   help="no joint velocities (train_pixel's default has them)")
    p.add_argument("--per-step-norm", action="store_true",
                   help="statistics per chunk step, not pooled over the chunk (models/baselines/slot_dp.py)")
    p.add_argument("--slot-order", default="nearest", choices=("nearest", "identity"),
                   help="how the encoder sees the objects: nearest the tool first (default), or one "
                        "block per identity (models/baselines/slot_dp.py, PrivilegedConfig.slot_order)")
    p.add_argument("--action-space", default="joint", choices=("joint", "tcp"),
                   help="chunk rows: joint targets, or tool poses turned into joint targets by IK "
                        "(models/baselines/slot_dp.py, PrivilegedConfig.action_space)")
    p.add_argument("--denoiser", default="unet", choices=("unet", "mlp"),
                   help="Diffusion Policy's 1D U-Net, or a residual MLP over the chunk, ~4x cheaper per "
                        "CPU step (models/divla/mlp_denoiser.py; bench decoder)")
    p.add_argument("--hide-sorted", action="store_true",
                   help="objects lying in the sorting box read as absent, so the slots hold only what "
                        "is left to sort (PrivilegedConfig.absent_region)")
    p.add_argument("--encoder", default="mlp", choices=ENCODERS,
                   help="mlp: the privileged policy; lm: DiVLA over object tokens (reasoning, action "
                        "tokens, reasoning injection; models/baselines/object_divla.py)")
    p.add_argument("--no-reasoning-injection", action="store_true",
                   help="with --encoder lm: the ablation (no FiLM from the reasoning embedding)")
    p.add_argument("--slot-skip", action="store_true",
                   help="with --encoder lm: the decoder also reads the slots through the MLP encoder, "
                        "beside the action tokens (a departure from the paper; ObjectLMConfig.slot_skip)")
    p.add_argument("--init", default=None, metavar="CKPT",
                   help="start from this checkpoint's weights (a fresh optimizer and schedule)")
    p.add_argument("--tokens", default=None, metavar="ENCODER",
                   help="observe the cached image tokens of this frozen encoder (python -m divla_drake.encoder) "
                        "instead of object slots: with --encoder lm the pixel DiVLA, with mlp Diffusion "
                        "Policy over the same tokens")
    p.add_argument("--token-fourier", type=int, default=0, metavar="BANDS",
                   help="with --tokens: each token's (u, v) also as sin/cos of 2^j pi u, j < BANDS "
                        "(PrivilegedConfig.token_fourier)")
    p.add_argument("--subgoal-weight", type=float, default=0.0,
                   help="weight of a training-only head that regresses, from the decoder's condition, the tool "
                        "pose at the end of the current phrase (not in the paper; 0: none)")
    p.add_argument("--token-pointer", action="store_true",
                   help="with --tokens: the action tokens attend over each camera's image tokens and the "
                        "attended ones also condition the decoder (a pointer skip; not in the paper)")
    p.add_argument("--pointer-values", choices=("token", "geometry", "geometry_feature", "geometry_yaw"), default="token",
                   help="with --token-pointer: what it hands the decoder from each attended token, all of it, "
                        "only its (u, v, score), those and the encoder's feature, or those and a learned "
                        "yaw map's two numbers (ObjectLMConfig.pointer_values)")
    p.add_argument("--pointer-subgoal", action="store_true",
                   help="with --token-pointer and --subgoal-weight: the subgoal head reads the pointer's attended "
                        "values and the state, so its loss teaches the pointer where to look (not in the paper)")
    p.add_argument("--pointer-target-weight", type=float, default=0.0, metavar="W",
                   help="with --token-pointer: weight of a training-only cross-entropy that teaches the pointer's "
                        "attention the token of the object the phrase's grasp ends at, from the recorded poses "
                        "(not in the paper; 0: none)")
    p.add_argument("--pointer-yaw-weight", type=float, default=0.0, metavar="W",
                   help="with --pointer-values geometry_yaw: weight of a training-only squared error that teaches "
                        "the yaw map the labelled object's double-angle yaw in each view, from the recorded poses "
                        "(not in the paper; 0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ckpt-every", type=int, default=1000)
    p.add_argument("--threads", type=int, default=2)
    return p


def main(argv: list[str] | None = None, parser: argparse.ArgumentParser | None = None) -> int:
    from divla_drake.data.dataset import DatasetError

    args = (parser or build_parser()).parse_args(argv)
    try:
        run(SlotPolicyTrainConfig(
            args.data, steps=args.steps, out=args.out, resume=args.resume, batch_size=args.batch_size,
            grad_accum=args.grad_accum, mixed_precision=args.mixed_precision, device=args.device,
            lr=args.lr, warmup_steps=args.warmup_steps, hidden_dim=args.hidden_dim, seed=args.seed,
            action_norm=args.action_norm, per_step_norm=args.per_step_norm, velocity=args.velocity,
            slot_order=args.slot_order, action_space=args.action_space, denoiser=args.denoiser,
            hide_sorted=args.hide_sorted, encoder=args.encoder,
            reasoning_injection=not args.no_reasoning_injection, slot_skip=args.slot_skip, init=args.init,
            tokens=args.tokens, token_fourier=args.token_fourier, subgoal_weight=args.subgoal_weight,
            token_pointer=args.token_pointer, pointer_values=args.pointer_values,
            pointer_subgoal=args.pointer_subgoal, pointer_target_weight=args.pointer_target_weight,
            pointer_yaw_weight=args.pointer_yaw_weight,
            ckpt_every=args.ckpt_every,
            threads=args.threads, stop_at=args.stop_at))
    except (UsageError, DatasetError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

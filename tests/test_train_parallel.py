"""Data-parallel training (divla_drake/training/parallel.py): 2 CPU processes over gloo give the
weights of 1 process on the same global batch, and only the main process writes; for the image
DiVLA (`train`) and the slot trainer (`privileged`, here the object-token DiVLA).

Run as a script, this file is one process of the 2-process run (launched by torch.distributed.run).
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from divla_drake.cli import UsageError
from divla_drake.models.divla.testing import micro_config
from divla_drake.training import divla, slot_policy

# Per-sample randomness on (state dropout, two noise draws per sample, the subgoal head): each must
# be drawn for the global batch for the processes to match one process.
# A high learning rate, so that the weights move far past the tolerance.
OPTIONS = dict(steps=3, log_every=1, lr=1e-3, state_dropout=0.3, diffusion_repeats=2, subgoal_weight=0.5)
# One run without accumulation; one with --grad-accum 2 that stops at step 2 and is resumed.
RUNS = {"plain": dict(batch_size=4), "accum": dict(batch_size=8, grad_accum=2)}
# The object-token DiVLA (its L_ntp's token mean over both processes) with --grad-accum 2.
SLOT = dict(steps=3, batch_size=8, grad_accum=2, encoder="lm", lr=1e-3, log_every=1, hidden_dim=32,
            threads=1)
# Float32 sums in another order, through 3 Adam steps. Adam scales each weight's step by its own
# gradient's size, so a weight whose gradient is nearly 0 can move by a fair part of lr on rounding
# alone (measured: 22 of 176732 weights past 1e-6, the largest 1.04e-5 at lr 1e-3); the mean over
# all weights stays at rounding level (measured 9.5e-10).
MAX_DIFF, MEAN_DIFF = 1e-4, 1e-8


def _train(data, out, **kw):
    return divla.run(data, out=out, config=micro_config(), device="cpu", progress=False, quiet=True,
                     **{**OPTIONS, **kw})


def _train_slots(data, out, **kw):
    return slot_policy.run(data, out=out, device="cpu", progress=False, **{**SLOT, **kw})


def _worker(data: str, root: str) -> None:
    """One process of the launched run: both RUNS and SLOT, recording which process saves."""
    torch.set_num_threads(1)
    rank = os.environ["RANK"]

    def recorded(save):
        def call(out, *args, **kwargs):
            with (Path(root) / f"saves_rank{rank}.txt").open("a") as f:
                f.write(f"{Path(out).name}\n")
            save(out, *args, **kwargs)
        return call

    divla.save, slot_policy.save = recorded(divla.save), recorded(slot_policy.save)
    _train(data, Path(root) / "plain", **RUNS["plain"])
    _train(data, Path(root) / "accum", **RUNS["accum"], stop_at=2)
    _train(data, Path(root) / "accum", **RUNS["accum"], resume=True)
    _train_slots(data, Path(root) / "slot")


def _weights(out):
    return torch.load(out / divla.STATE_FILE, weights_only=False)


def _diff(a: dict, b: dict) -> torch.Tensor:
    """|a - b| over every weight of two state dicts, flattened."""
    return torch.cat([(a[k].float() - b[k].float()).abs().flatten() for k in a])


@pytest.mark.slow
def test_two_processes_train_the_weights_of_one_on_the_same_global_batch(expert_dir, tmp_path):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    launched = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
         __file__, str(expert_dir), str(tmp_path)],
        env=env, capture_output=True, text=True, timeout=300)
    assert launched.returncode == 0, launched.stderr[-3000:]
    # Only the main process wrote: `plain` at the end (ckpt_every is 1000), `accum` at the stop and
    # at the end, `slot` at the end; the other process none.
    assert (tmp_path / "saves_rank0.txt").read_text().split() == ["plain", "accum", "accum", "slot"]
    assert not (tmp_path / "saves_rank1.txt").exists()

    ones = {}
    _train_slots(expert_dir, tmp_path / "one_slot")
    for name, kw in [*RUNS.items(), ("slot", None)]:
        one = ones[name] = tmp_path / f"one_{name}"
        if kw is not None:
            _train(expert_dir, one, **kw)
        a, b = _weights(one), _weights(tmp_path / name)
        assert a["step"] == b["step"] == 3
        for key in ("model", "ema"):
            diff = _diff(a[key], b[key])
            assert diff.max() < MAX_DIFF and diff.mean() < MEAN_DIFF, \
                f"{name} {key}: 2 processes differ from 1 by {diff.max()} at most, {diff.mean()} on average"
        rows = [(p / "train_log.csv").read_text().splitlines() for p in (one, tmp_path / name)]
        assert len(rows[1]) == 4  # the header and one row per step, written once
        for r1, r2 in zip(rows[0][1:], rows[1][1:]):  # step, losses, lr; wall_time differs
            assert r1.split(",")[0] == r2.split(",")[0]
            assert [float(v) for v in r1.split(",")[1:5]] == pytest.approx(
                [float(v) for v in r2.split(",")[1:5]], rel=1e-4)
    # Another batch moves the weights far more than the tolerance: a tolerance any run met would
    # test nothing.
    other = _diff(*(_weights(ones[name])["model"] for name in ("plain", "accum")))
    assert other.max() > 10 * MAX_DIFF and other.mean() > 100 * MEAN_DIFF


def test_the_global_batch_must_split_into_processes_and_micro_steps(tmp_path):
    with pytest.raises(UsageError, match="--batch-size 6 is the global batch.*--grad-accum 4"):
        _train(tmp_path, tmp_path / "out", batch_size=6, grad_accum=4)
    with pytest.raises(UsageError, match="--batch-size 6 is the global batch"):
        _train_slots(tmp_path, tmp_path / "out", batch_size=6, grad_accum=4)
    with pytest.raises(UsageError, match="--mixed-precision"):
        _train(tmp_path, tmp_path / "out", mixed_precision="fp8")
    # accelerate would train in float32 without a word.
    with pytest.raises(UsageError, match="fp16 needs a GPU"):
        _train(tmp_path, tmp_path / "out", mixed_precision="fp16")


if __name__ == "__main__":
    _worker(*sys.argv[1:3])

"""Benchmarks: ``python -m divla_drake.bench [sim|render|policy|...|contact|scaling|all] [--json FILE]``.

Each benchmark is an entry of :data:`BENCHMARKS`: a function that adds its options to an argparse
sub-parser and a function ``run(args) -> dict`` that prints a table and returns a JSON-ready
summary. ``all`` runs every one. ``--quick`` makes every figure cheap (fewer repeats, shorter
simulations, shorter episodes): it checks that the benchmarks run, its numbers mean little. Every
figure is the median of ``--repeats`` runs (default 3), because the machine is shared and noisy.

``sim``: real-time factor (simulated s / wall s) of the sorting scene (setting "seen", layout
``--scene-seed``, the scripted expert sorting it), with no cameras and with its three cameras
rendered at their 10 Hz. Each is measured in the same run as two *bare* Drake diagrams: the same
plant, contact settings, renderer and cameras, built with the same builders, without the
project's interpolator, policy and monitor. One replays, through a C++ TrajectorySource, the
plant's desired-state input recorded at every physics step of an untimed project run, so its
robot moves and grasps exactly as the project's does (the same plant state bit for bit; a
test checks it); the other holds the robot still. "overhead" is project wall time / replay
wall time for the same simulated time (median of the per-repeat ratios): what the project's own
systems cost; "vs still" is the older ratio, which also holds the contact work of a working
robot. The loops advance in 0.1 s steps and, with cameras, evaluate every image port at each
step: in an episode the recorder or the policy pulls the images, here the loop does, so every
diagram renders exactly the same frames.

``render``: time of one frame per camera (and of the three together, one 10 Hz tick), in the bare
diagram; the first frame (VTK start-up) is reported apart.

``policy``: latency of one :meth:`DiVLAPolicy.infer` query (batch 1, random weights, which is
what matters for timing), in three modes: generating the reasoning, reusing a cached reasoning,
and no reasoning. "actions/s" is what the robot receives when it executes ``n_action_steps`` of
each predicted chunk per query: ``n_action_steps / median latency``.

``decoder``: the diffusion decoder alone (``--config``'s, on a 10-D tool-pose chunk and a 128-wide
condition), per denoiser (the U-Net and the residual MLP, ``DecoderConfig.denoiser``): one
training step (loss, backward, AdamW) at ``--batch-size`` and one DDIM sampling at batch 1, with
the MLP's speed-up over the U-Net, both from the same run.

``eval``: evaluation throughput, episodes per minute of ``divla_drake.eval.run`` with the expert
on setting "seen", seeds 0.., serially and with ``--workers 2`` (pool start-up included), and the
workers' memory growth per episode (issue #38: about 0 now that each episode frees its station,
~+16 MiB when it leaked).

``collect``: collection throughput. Collection means expert episodes recorded to MCAP; there is
no separate collect command, so this is ``eval --record`` with the expert (three 224 px cameras
JPEG-encoded at 10 Hz, joint states at 100 Hz), serially and with ``--workers 2``; eval and
collect also give each worker's resident-memory growth per episode (``worker_rss_mb`` slope).

``contact``: the expert's per-episode real-time factor in cluttered sorting (bench/contact.py).

``scaling``: expert episodes per minute on 1 and 2 processes and on a local 2-node Ray cluster
(two raylets on loopback), with the efficiency against linear, and the driver- and task-side
figures of docs/experiments/scaling.md's plan (bench/scaling.py).

``table FILE``: issue #38's speed table from a ``bench all --json FILE`` summary, printed and,
with ``--readme``, written between the README's bench-table markers (bench/table.py).
"""

import os

# Before torch loads OpenMP: with the default (active) wait policy, 2 intra-op threads on a
# 2-core machine that another process is also using spin against it. Measured: a tiny query
# went from ~0.12 s to 6-9 s; with PASSIVE it stays ~0.16 s. setdefault keeps a user's choice.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# Here, in the package, so that it runs before any benchmark module imports torch.

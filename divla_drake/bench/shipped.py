"""``policy --policy SPEC``: query latency of real policies (every shipped checkpoint by default),
split into stages.

Each policy answers the same observation: the sorting station's three views of a two-object scene
(rendered once, robot at home, divla_drake/vqa.py), the home joint state and the sorting
instruction, as `eval` gives it. The stages are timed inside the query by wrapping the pieces
the policy calls, so nothing runs twice:

* vision: the frozen encoder (pixel DiVLA), the localizer (localizer pipelines), or the image
  DiVLA's prefill (its ViT and the prompt);
* reasoning: greedy generation of the phrase;
* denoising: the diffusion decoder's DDIM loop (per step: divided by its step count);
* rest: the action tokens' LM pass, the projection, IK and the glue (the total less the above).

The paper counts actions per second as the chunk's executed steps over the query time.
"""

from __future__ import annotations

import statistics
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

STAGES = ("vision", "reasoning", "denoising")
SHIPPED_COLUMNS = [("policy", "policy", "{}"), ("kind", "kind", "{}"), ("vision ms", "vision_ms", "{:.1f}"),
                   ("reasoning ms", "reasoning_ms", "{:.1f}"), ("denoise ms", "denoising_ms", "{:.1f}"),
                   ("per step ms", "denoise_step_ms", "{:.2f}"), ("rest ms", "rest_ms", "{:.1f}"),
                   ("median ms", "median_ms", "{:.1f}"), ("actions/s", "actions_per_s", "{:.0f}")]


def shipped_specs() -> list[str]:
    """Every checkpoint or pipeline directory shipped in divla_drake/checkpoints."""
    from divla_drake.eval import CHECKPOINTS

    return sorted(str(p) for p in Path(CHECKPOINTS).iterdir() if p.is_dir())


class _Stages:
    """Seconds spent per stage in the current query; wrappers installed by :func:`_instrument`.
    Exclusive times: a wrapped piece called inside another (the image DiVLA's generation prefills)
    counts for its own stage only."""

    def __init__(self):
        self.seconds = dict.fromkeys(STAGES, 0.0)
        self._open: list[str] = []

    def wrap(self, stage: str, fn):
        def timed(*args, **kwargs):
            self._open.append(stage)
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                dt = time.perf_counter() - t0
                self._open.pop()
                self.seconds[stage] += dt
                if self._open:
                    self.seconds[self._open[-1]] -= dt
        return timed


@contextmanager
def _instrument(policy, stages: _Stages):
    """Wraps the pieces ``policy`` calls (module docstring) for the duration; restores them after."""
    patches = []
    inner = getattr(policy, "policy", policy)  # a pixel or localizer pipeline wraps a slot policy
    model = getattr(inner, "model", None)
    for owner, name, stage in ((policy, "encoder", "vision"), (policy, "localizer", "vision"),
                               (getattr(model, "backbone", None), "prefill", "vision"),
                               (model, "_generate", "reasoning"),
                               (getattr(model, "backbone", None), "generate", "reasoning"),
                               (getattr(model, "decoder", None), "sample", "denoising")):
        if owner is not None and callable(getattr(owner, name, None)):
            patches.append((owner, name, owner.__dict__.get(name)))
            setattr(owner, name, stages.wrap(stage, getattr(owner, name)))
    try:
        yield
    finally:
        for owner, name, original in reversed(patches):
            if original is None:
                delattr(owner, name)  # it was the class's method
            else:
                setattr(owner, name, original)


def query_observation(policy) -> dict:
    """The station's views of one two-object scene, the home state and the sorting instruction."""
    from divla_drake import vqa
    from divla_drake.scenario import load_scenario
    from divla_drake.station import home_action

    scenario = load_scenario("sorting")
    images = vqa.render(scenario, vqa.make_scene(scenario, 0, "pair"))
    obs = vqa.probe_obs(policy, images, home_action(), scenario.instruction)
    n = len(obs["state"])
    obs["joint_state"] = np.concatenate([obs["state"], np.zeros(n)])  # at rest
    return obs


def time_policy(spec: str, *, queries: int = 10, warmup: int = 1, obs: dict | None = None) -> dict[str, Any]:
    """Median stage and total times (ms) of ``queries`` queries of the policy ``spec``."""
    from divla_drake.policies.resolve import resolve_policy

    policy = resolve_policy(spec)
    obs = obs if obs is not None else query_observation(policy)
    if hasattr(policy, "use_cameras"):
        from divla_drake.scenario import load_scenario

        policy.use_cameras(load_scenario("sorting").cameras)
    totals, per_stage = [], {s: [] for s in STAGES}
    for i in range(warmup + queries):
        if hasattr(policy, "reset"):
            policy.reset(i)  # each query an episode's first: it reasons and acts
        stages = _Stages()
        with _instrument(policy, stages):
            t0 = time.perf_counter()
            out = policy.infer(obs)
            dt = time.perf_counter() - t0
        if not np.isfinite(np.asarray(out["actions"], float)).all():
            raise ValueError(f"{spec} returned non-finite actions on the benchmark's observation")
        if i >= warmup:
            totals.append(dt)
            for s in STAGES:
                per_stage[s].append(stages.seconds[s])
    med = {s: 1e3 * statistics.median(v) for s, v in per_stage.items()}
    total = 1e3 * statistics.median(totals)
    model = getattr(getattr(policy, "policy", policy), "model", None)
    cfg = getattr(model, "config", None)
    steps = getattr(getattr(cfg, "decoder", None), "num_inference_steps", None)
    return {"policy": Path(spec).name, "spec": spec, "kind": type(policy).__name__,
            **{f"{s}_ms": v for s, v in med.items()},
            "denoise_step_ms": med["denoising"] / steps if steps else float("nan"),
            "rest_ms": max(total - sum(med.values()), 0.0), "median_ms": total,
            "p90_ms": 1e3 * float(np.percentile(totals, 90)), "n_action_steps": policy.n_action_steps,
            "actions_per_s": policy.n_action_steps / (total / 1e3), "n": len(totals)}

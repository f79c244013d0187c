"""One closed-loop episode: build the diagram for a seeded layout, simulate, and score it."""

from __future__ import annotations

import time
from functools import lru_cache
from pathlib import Path

from divla_drake.scenario import SortingScenario


class PolicyLoadError(ValueError):
    """A policy argument that is neither 'expert' nor a loadable checkpoint."""


@lru_cache(maxsize=4)
def _load_checkpoint_policy(path: str):
    # One load per process: workers reuse the network across their episodes.
    from divla_drake.models.policy import DiVLAPolicy

    return DiVLAPolicy.from_checkpoint(path)


def resolve_policy(spec: str):
    """Turns a --policy value into what `make_sorting_diagram` takes.

    'expert' stays a string (the diagram builds the expert); 'ws://HOST:PORT[?timeout_s=N]'
    becomes a `RemotePolicy` client of `python -m divla_drake.serve` (it connects on first
    use); a path loads a DiVLA checkpoint.
    """
    if spec == "expert":
        return "expert"
    if spec.startswith(("ws://", "wss://")):
        try:
            from divla_drake.systems.remote_policy import shared_client

            return shared_client(spec)
        except (ValueError, ImportError) as e:
            raise PolicyLoadError(str(e)) from None
    path = Path(spec)
    if not path.exists():
        raise PolicyLoadError(f"policy checkpoint {spec!r} does not exist; pass --policy expert or "
                              f"the directory of a trained checkpoint")
    return _load_checkpoint_policy(str(path.resolve()))


def run_episode(scenario: SortingScenario, seed: int, policy: str = "expert", *,
                record_path: Path | None = None, n_action_steps: int | None = None) -> dict:
    """Runs one episode and returns its JSON-ready record (also when the policy fails)."""
    from pydrake.systems.analysis import Simulator

    from divla_drake.sorting_scene import sample_layout
    from divla_drake.station import make_sorting_diagram

    t_wall = time.perf_counter()
    layout = sample_layout(scenario, seed)
    policy_obj = resolve_policy(policy)
    if hasattr(policy_obj, "reset"):
        policy_obj.reset(seed)
    station = make_sorting_diagram(scenario, layout, policy_obj, record=record_path is not None,
                                   n_action_steps=n_action_steps)
    simulator = Simulator(station.diagram)
    context = simulator.get_mutable_context()
    station.initialize(context)
    if station.recorder is not None:
        station.recorder.open(record_path)
    simulator.Initialize()
    reasoning_port = station.diagram.GetOutputPort("reasoning")
    monitor_ctx = station.monitor.GetMyContextFromRoot(context)
    trace: list[list] = []
    error = None
    dt = 1.0 / scenario.policy_rate_hz
    t = 0.0
    try:
        while not station.monitor.is_done(monitor_ctx):
            t = min(t + dt, station.monitor.time_limit)
            simulator.AdvanceTo(t)
            text = reasoning_port.Eval(context)
            if text and (not trace or trace[-1][1] != text):
                trace.append([round(context.get_time(), 3), text])
    except Exception as e:  # noqa: BLE001 - a failing policy fails its episode, not the evaluation
        error = f"{type(e).__name__}: {e}"
    outcomes = station.monitor.outcomes(monitor_ctx)
    state = station.policy.adapter_state(station.policy.GetMyContextFromRoot(context))
    objects = [{"name": p.spec.name, "body": p.body_name, "category": p.spec.category,
                "split": p.spec.split, "outcome": o} for p, o in zip(layout.objects, outcomes)]
    sim_time = context.get_time()
    if station.recorder is not None:
        station.recorder.close(outcomes={o["body"]: o["outcome"] for o in objects},
                               metadata={"seed": str(seed), "setting": scenario.setting,
                                         "policy": str(policy), "instruction": scenario.instruction})
    return {
        "seed": int(seed),
        "setting": scenario.setting,
        "policy": str(policy),
        "n_objects": len(objects),
        "n_correct": sum(o["outcome"] == "correct" for o in objects),
        "objects": objects,
        "reasoning_trace": trace,
        "sim_time_s": round(sim_time, 4),
        "wall_time_s": round(time.perf_counter() - t_wall, 3),
        "policy_queries": state.queries,
        "nan_actions": state.nan_actions,
        "clipped_actions": state.clipped_actions,
        "error": error,
    }

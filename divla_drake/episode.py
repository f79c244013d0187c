"""One closed-loop episode: build the diagram for a seeded layout, simulate, and score it."""

from __future__ import annotations

import json
import time
from functools import lru_cache
from pathlib import Path

import numpy as np

from divla_drake.objects import library
from divla_drake.results import reasoning_grounding
from divla_drake.scenario import StationScenario


class PolicyLoadError(ValueError):
    """A policy argument that is neither 'expert' nor a loadable checkpoint."""


@lru_cache(maxsize=4)
def _load_checkpoint_policy(path: str):
    # One load per process: workers reuse the network across their episodes.
    from divla_drake.models.divla.policy import DiVLAPolicy

    return DiVLAPolicy.from_checkpoint(path)


@lru_cache(maxsize=4)
def _load_privileged_policy(path: str, position_noise: float = 0.0, yaw_noise: float = 0.0,
                            localizer: str | None = None, track: float = 1.0, hold: float = 1.0):
    from divla_drake.privileged import PrivilegedPolicy

    policy = PrivilegedPolicy.from_checkpoint(path, position_noise=position_noise, yaw_noise=yaw_noise,
                                              hold=hold)
    if localizer is None:
        if track != 1.0:
            raise ValueError("track applies to a localizer's estimates: pass localizer=LOC with it")
        return policy
    from divla_drake.localizer import LocalizedPolicy, Localizer

    if position_noise or yaw_noise:
        raise ValueError("position_noise and yaw_noise simulate perception; with a localizer the "
                         "perception is real: pass one or the other")
    if not Path(localizer).exists():
        raise ValueError(f"localizer {localizer!r} does not exist; train one with python -m divla_drake.localizer")
    return LocalizedPolicy(policy, Localizer.load(localizer), track=bool(track))


# Options a checkpoint path takes as a query string ("ckpt/x?position_noise=0.02"), per kind;
# all are numbers but the localizer, a path.
PRIVILEGED_OPTIONS = ("position_noise", "yaw_noise", "localizer", "track", "hold")
PATH_OPTIONS = ("localizer",)


# A directory that pairs a privileged-format policy with the localizer it was evaluated behind, so
# one path names a camera-only policy (the shipped sorting default): {"policy": DIR, "localizer": DIR},
# both relative to the file. Options given with the path override the pairing's.
PIPELINE_FILE = "pipeline.json"


def _read_pipeline(path: Path, options: dict) -> tuple[Path, dict]:
    file = path / PIPELINE_FILE
    try:
        spec = json.loads(file.read_text())
        policy, localizer = path / spec["policy"], path / spec["localizer"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise PolicyLoadError(f"{file} is not a policy pipeline ({e}); it holds "
                              '{"policy": "DIR", "localizer": "DIR"}, relative to it') from None
    for part in (policy, localizer):
        if not part.exists():
            raise PolicyLoadError(f"{file} names {part}, which does not exist")
    simulated = sorted({"position_noise", "yaw_noise"} & set(options))
    if simulated:
        raise PolicyLoadError(f"{path} sees through its localizer; {', '.join(simulated)} simulate perception "
                              f"on the true poses: pass them to its policy alone, {policy}?{simulated[0]}=...")
    return policy, {"localizer": str(localizer.resolve()), **options}


def _split_options(spec: str) -> tuple[str, dict[str, float]]:
    """'PATH?key=value&...' -> (PATH, {key: float}); a path that exists as given has no options."""
    from urllib.parse import parse_qsl

    if "?" not in spec or Path(spec).exists():
        return spec, {}
    path, query = spec.rsplit("?", 1)
    options = {}
    for key, value in parse_qsl(query, keep_blank_values=True, strict_parsing=False):
        if key not in PRIVILEGED_OPTIONS:
            raise PolicyLoadError(f"unknown policy option {key!r} in {spec!r}; a privileged checkpoint "
                                  f"takes {', '.join(PRIVILEGED_OPTIONS)} (e.g. {path}?position_noise=0.02)")
        if key in PATH_OPTIONS:
            options[key] = str(Path(value).resolve())  # resolved: one cache entry per checkpoint
            continue
        try:
            options[key] = float(value)
        except ValueError:
            raise PolicyLoadError(f"policy option {key}={value!r} in {spec!r} is not a number") from None
    return path, options


def resolve_policy(spec: str):
    """Turns a --policy value into what `make_sorting_diagram` takes.

    'expert' stays a string (the diagram builds the expert); 'ws://HOST:PORT[?timeout_s=N]'
    becomes a `RemotePolicy` client of `python -m divla_drake.serve` (it connects on first
    use); a path loads a DiVLA checkpoint (or a privileged-policy one, divla_drake/privileged.py,
    which takes ``PATH?position_noise=SIGMA&yaw_noise=SIGMA``: a perception error of SIGMA m per
    axis, and of SIGMA rad about the vertical, fixed per object and episode, on the object poses it
    sees; or ``PATH?localizer=LOC``: the poses estimated from the camera views by the localizer
    LOC, divla_drake/localizer.py, instead of the true ones, kept across queries unless
    ``&track=0``). Anything else (an object with ``infer(obs)``, built in
    a notebook or a test) is passed on as it is.
    """
    if not isinstance(spec, (str, Path)):
        return spec
    spec = str(spec)
    if spec == "expert":
        return "expert"
    if spec.startswith(("ws://", "wss://")):
        try:
            from divla_drake.systems.remote_policy import shared_client

            return shared_client(spec)
        except (ValueError, ImportError) as e:
            raise PolicyLoadError(str(e)) from None
    spec, options = _split_options(spec)
    path = Path(spec)
    if not path.exists():
        raise PolicyLoadError(f"policy checkpoint {spec!r} does not exist; pass --policy expert or "
                              f"the directory of a trained checkpoint")
    if (path / PIPELINE_FILE).is_file():
        path, options = _read_pipeline(path, options)
    from divla_drake.models.baselines.checkpoint import is_privileged_checkpoint

    if is_privileged_checkpoint(path):
        try:
            return _load_privileged_policy(str(path.resolve()), **options)
        except ValueError as e:
            raise PolicyLoadError(f"{spec}: {e}") from None
    if options:
        raise PolicyLoadError(f"{spec} is a DiVLA checkpoint; the options {sorted(options)} apply to "
                              f"privileged checkpoints (python -m divla_drake.privileged) only")
    return _load_checkpoint_policy(str(path.resolve()))


def episode_objects(placed, goals, outcomes) -> list[dict]:
    """The per-object part of an episode record (placed: PlacedObjects, or a layout)."""
    placed = getattr(placed, "objects", placed)
    return [{"name": p.spec.name, "body": p.body_name, "category": p.spec.category, "split": p.spec.split,
             "goal": g, "outcome": o} for p, g, o in zip(placed, goals, outcomes)]


class _ClosestApproach:
    """Per object, the smallest distance from any gripper's TCP to its origin, at the policy rate.

    It tells a policy that misses by 20 cm from one that misses by 2 cm, when both score 0.
    """

    def __init__(self, station, context):
        self._plant = station.plant
        self._ctx = station.plant.GetMyContextFromRoot(context)
        self._tcps = station.rig.tcp_frames(station.plant)
        self._bodies = list(station.object_bodies)
        self.closest = np.full(len(self._bodies), np.inf)

    def update(self) -> None:
        if not self._bodies:
            return
        tcp = np.array([f.CalcPoseInWorld(self._ctx).translation() for f in self._tcps])
        obj = np.array([self._plant.EvalBodyPoseInWorld(self._ctx, b).translation() for b in self._bodies])
        d = np.linalg.norm(obj[:, None] - tcp[None], axis=-1).min(1)
        self.closest = np.minimum(self.closest, d)


def _swap_result(swap, trace, outcomes, station, context):
    region = None
    if swap.record and swap.record.get("swapped"):
        body = station.object_bodies[swap.record["body_index"]]
        plant_ctx = station.plant.GetMyContextFromRoot(context)
        region = station.scene.region_at(station.plant.EvalBodyPoseInWorld(plant_ctx, body))
    return swap.finish(trace, outcomes, region)


def score(objects: list[dict], *, ordered: bool = False, arrivals=None) -> dict:
    """Per-object counts and the episode's success.

    Goal objects are the trials (n_objects); objects that must stay only decide the episode:
    it succeeds when every goal object is correct, none of the others was disturbed and, for a
    sequential instruction, the goal objects arrived in order.
    """
    from divla_drake.systems.task_monitor import in_order

    goal = [o for o in objects if o.get("goal", o["category"]) is not None and o["outcome"] != "absent"]
    n_correct = sum(o["outcome"] == "correct" for o in goal)
    disturbed = sum(o["outcome"] == "disturbed" for o in objects)
    success = bool(goal) and n_correct == len(goal) and disturbed == 0
    order_ok = None
    if ordered:
        order_ok = in_order([a for a, o in zip(arrivals, objects)
                             if o.get("goal") is not None and o["outcome"] != "absent"])
        success = success and order_ok
    return {"n_objects": len(goal), "n_correct": n_correct, "n_disturbed": disturbed,
            "in_order": order_ok, "success": success}


def run_episode(scenario: StationScenario, seed: int, policy: str = "expert", *,
                record_path: Path | None = None, n_action_steps: int | None = None,
                intervene: str | None = None, lead=None, handover_s: float | None = None) -> dict:
    """Runs one episode and returns its JSON-ready record (also when the policy fails).

    intervene="swap" swaps the carried object for one of another category mid-transport
    (divla_drake/intervention.py); the record's "intervention" says what happened.

    lead (a --policy value) with policy="expert" records a recovery demonstration: the lead
    policy drives for `handover_s` seconds after the settle period, then the expert takes over
    (ScriptedExpert.lead_with); the record's "expert_from_s" is the handover's sim time.
    """
    from pydrake.systems.analysis import Simulator

    from divla_drake.station import make_station
    from divla_drake.tasks import get_task

    t_wall = time.perf_counter()
    layout = get_task(scenario.task).sample_layout(scenario, seed)
    policy_obj = resolve_policy(policy)
    if hasattr(policy_obj, "reset"):
        policy_obj.reset(seed)
    if hasattr(policy_obj, "use_cameras"):  # a localizer triangulates with the cameras that render
        policy_obj.use_cameras(scenario.cameras)
    station = make_station(scenario, layout, policy_obj, record=record_path is not None,
                           n_action_steps=n_action_steps, intervene=intervene)
    expert_from = None
    if lead is not None:
        if not (policy_obj == "expert" and hasattr(station.policy, "lead_with")):
            raise ValueError(f"a lead policy needs policy='expert' and a task whose expert is a ScriptedExpert "
                             f"(sorting, multitask); got policy={policy!r}, task {scenario.task!r}")
        if handover_s is None or not handover_s >= 0:
            raise ValueError(f"a lead policy needs handover_s >= 0 (seconds after the settle period), "
                             f"got {handover_s!r}")
        lead_obj = resolve_policy(lead)
        if hasattr(lead_obj, "reset"):
            lead_obj.reset(seed)
        expert_from = scenario.settle_time + float(handover_s)
        station.policy.lead_with(lead_obj, expert_from,
                                 n_action_steps or getattr(lead_obj, "n_action_steps", 8),
                                 bodies=[(int(b.index()), b.name()) for b in station.object_bodies])
    swap = None
    if intervene == "swap":
        from divla_drake.intervention import SwapIntervention

        swap = SwapIntervention(station)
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
    approach = _ClosestApproach(station, context)
    try:
        while not station.monitor.is_done(monitor_ctx):
            t = min(t + dt, station.monitor.time_limit)
            simulator.AdvanceTo(t)
            approach.update()
            if swap is not None:
                swap.step(context)
            text = reasoning_port.Eval(context)
            if text and (not trace or trace[-1][1] != text):
                trace.append([round(context.get_time(), 3), text])
    except Exception as e:  # noqa: BLE001 - a failing policy fails its episode, not the evaluation
        error = f"{type(e).__name__}: {e}"
    outcomes = station.monitor.outcomes(monitor_ctx)
    state = station.policy.adapter_state(station.policy.GetMyContextFromRoot(context))
    objects = episode_objects(station.placed_objects, station.monitor.goals, outcomes)
    for obj, d in zip(objects, approach.closest):
        obj["closest_tcp_m"] = round(float(d), 4) if np.isfinite(d) else None
    arrivals = station.monitor.arrival_times(monitor_ctx)
    placed = getattr(station.placed_objects, "objects", station.placed_objects)
    grounding = reasoning_grounding(trace, [p.spec.display for p in placed],
                                    [o.display for o in library()])
    sim_time = context.get_time()
    lead_fields = {"lead": str(lead), "expert_from_s": round(expert_from, 4)} if lead is not None else {}
    if station.recorder is not None:
        station.recorder.close(outcomes={o["body"]: o["outcome"] for o in objects},
                               metadata={"seed": str(seed), "setting": scenario.setting, "task": scenario.task,
                                         "policy": str(policy), "instruction": station.instruction,
                                         **lead_fields})
    return {
        "seed": int(seed),
        "task": scenario.task,
        "setting": scenario.setting,
        "policy": str(policy),
        "instruction": station.instruction,
        "visual": scenario.visual.mode,
        **score(objects, ordered=station.scene.ordered, arrivals=arrivals),
        "objects": objects,
        "arrival_times": arrivals,
        "scene": station.scene.info,
        **({"intervention": _swap_result(swap, trace, outcomes, station, context)} if swap is not None else {}),
        "reasoning_trace": trace,
        "reasoning_grounding": grounding,
        "sim_time_s": round(sim_time, 4),
        "wall_time_s": round(time.perf_counter() - t_wall, 3),
        **lead_fields,
        "policy_queries": state.queries,
        "nan_actions": state.nan_actions,
        "clipped_actions": state.clipped_actions,
        "error": error,
    }

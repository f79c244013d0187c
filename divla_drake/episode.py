"""One closed-loop episode: build the diagram for a seeded layout, simulate, and score it."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from divla_drake.objects import library
from divla_drake.policies.resolve import resolve_policy
from divla_drake.results import reasoning_grounding
from divla_drake.scenario import StationScenario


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


def _lead_expert(station, lead, seed: int, handover_s: float | None, n_action_steps: int | None) -> float:
    """Lets the policy ``lead`` drive the expert's station until the handover; returns its sim time."""
    if handover_s is None or not handover_s >= 0:
        raise ValueError(f"a lead policy needs handover_s >= 0 (seconds after the settle period), "
                         f"got {handover_s!r}")
    lead_obj = resolve_policy(lead)
    if hasattr(lead_obj, "reset"):
        lead_obj.reset(seed)
    expert_from = station.scenario.settle_time + float(handover_s)
    station.policy.lead_with(lead_obj, expert_from,
                             n_action_steps or getattr(lead_obj, "n_action_steps", 8),
                             bodies=[(int(b.index()), b.name()) for b in station.object_bodies])
    return expert_from


def _simulate(simulator, station, monitor_ctx, approach: _ClosestApproach, swap) -> tuple[list, str | None]:
    """Advances at the policy rate until the monitor is done; returns the reasoning trace
    ([sim time, text] at each change) and the error that ended the episode early, if any."""
    context = simulator.get_mutable_context()
    reasoning_port = station.diagram.GetOutputPort("reasoning")
    trace: list[list] = []
    error = None
    dt = 1.0 / station.scenario.policy_rate_hz
    k = 0
    try:
        while not station.monitor.is_done(monitor_ctx):
            # Each stop exactly on a policy tick, k * dt as Drake times it (a running sum drifts
            # across the ticks), so the gymnasium env (divla_drake/gym.py) stops where this does.
            k += 1
            simulator.AdvanceTo(min(k * dt, station.monitor.time_limit))
            approach.update()
            if swap is not None:
                swap.step(context)
            text = reasoning_port.Eval(context)
            if text and (not trace or trace[-1][1] != text):
                trace.append([round(context.get_time(), 3), text])
    except (Exception, SystemExit) as e:  # noqa: BLE001 - a failing policy (or Drake check, which
        # raises SystemExit) fails its episode, not the evaluation
        error = f"{type(e).__name__}: {e}"
    return trace, error


def _label_fields(lead, expert_from, policy_system, scenario) -> dict:
    """What training needs to know of a demonstration's labels: a recovery episode's lead and
    handover, a corrective one's deliberate errors (ScriptedExpert hover_error) as ``unlabelled_s``
    runs of tick times, which training skips; {} for a plain episode."""
    out = {"lead": str(lead), "expert_from_s": round(expert_from, 4)} if lead is not None else {}
    times = policy_system.unlabelled_times() if hasattr(policy_system, "unlabelled_times") else []
    return out | ({"unlabelled_s": tick_intervals(times, 1.0 / scenario.policy_rate_hz)} if times else {})


def tick_intervals(times, period: float) -> list[list[float]]:
    """Sorted tick times as [first, last] runs of consecutive ticks (`period` s apart)."""
    runs: list[list[float]] = []
    for t in times:
        if runs and t - runs[-1][1] <= 1.5 * period:
            runs[-1][1] = float(t)
        else:
            runs.append([float(t), float(t)])
    return runs


def _recording_metadata(scenario, seed, policy, instruction, placed) -> dict:
    """The MCAP "episode" record: what was run, the objects' labels, and which physics ran it
    (the sorting physics changed on 2026-12-24: docs/experiments/contact.md)."""
    return {"seed": str(seed), "setting": scenario.setting, "task": scenario.task, "policy": str(policy),
            "instruction": instruction, "objects": _object_labels(placed),
            "physics": dataclasses.asdict(scenario.physics),
            "object_feet": bool(getattr(scenario, "object_feet", False))}


def _object_labels(placed) -> list[dict]:
    """What each body is, for training labels: procedural instances are in no library."""
    return [{"body": p.body_name, "category": p.spec.category, "color": p.spec.color,
             "display": p.spec.display} for p in placed]


def run_episode(scenario: StationScenario, seed: int, policy: str = "expert", *,
                record_path: Path | None = None, n_action_steps: int | None = None,
                intervene: str | None = None, lead=None, handover_s: float | None = None,
                meshcat=None) -> dict:
    """Runs one episode and returns its JSON-ready record (also when the policy fails).

    intervene="swap" swaps the carried object for one of another category mid-transport
    (divla_drake/intervention.py); the record's "intervention" says what happened.

    lead (a --policy value) with policy="expert" records a recovery demonstration: the lead
    policy drives for `handover_s` seconds after the settle period, then the expert takes over
    (ScriptedExpert.lead_with); the record's "expert_from_s" is the handover's sim time.

    meshcat (a pydrake Meshcat) shows the episode live, and keeps its recording to replay.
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
                           n_action_steps=n_action_steps, intervene=intervene, meshcat=meshcat)
    try:
        expert_from = None
        if lead is not None:
            if not (policy_obj == "expert" and hasattr(station.policy, "lead_with")):
                raise ValueError(f"a lead policy needs policy='expert' and a task whose expert is a ScriptedExpert "
                                 f"(sorting, multitask); got policy={policy!r}, task {scenario.task!r}")
            expert_from = _lead_expert(station, lead, seed, handover_s, n_action_steps)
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
        monitor_ctx = station.monitor.GetMyContextFromRoot(context)
        approach = _ClosestApproach(station, context)
        if meshcat is not None:
            view = scenario.cameras[0]
            if view.parent == "world":  # look along the first fixed camera, from twice as far
                target = np.asarray(view.look_at, float)
                meshcat.SetCameraPose(target + 2.0 * (np.asarray(view.xyz, float) - target), target)
            station.visualizer.StartRecording()
        trace, error = _simulate(simulator, station, monitor_ctx, approach, swap)
        if meshcat is not None:
            station.visualizer.StopRecording()
            station.visualizer.PublishRecording()  # the slider in Meshcat's "Animations" replays the episode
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
        label_fields = _label_fields(lead, expert_from, station.policy, scenario)
        if station.recorder is not None:
            station.recorder.close(outcomes={o["body"]: o["outcome"] for o in objects},
                                   metadata=_recording_metadata(scenario, seed, policy, station.instruction, placed)
                                   | label_fields)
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
            **label_fields,
            "policy_queries": state.queries,
            "nan_actions": state.nan_actions,
            "clipped_actions": state.clipped_actions,
            "error": error,
        }
    finally:
        # Without this the station never leaves the process: ~10 MB an episode (systems/lifetime.py).
        station.release()

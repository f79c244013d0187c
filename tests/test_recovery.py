"""Recovery demonstrations (collect --recovery-from): a learner drives first, then the expert.

Real episodes of the one-object training layout (a red toy car), led by the shipped checkpoint or
by a replay of the expert's own targets, so the handover state is known.
"""

import json

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from divla_drake import collect
from divla_drake.data.dataset import EpisodeDataset
from divla_drake.eval import VIT_CHECKPOINT
from divla_drake.scenario import SortingScenario
from divla_drake.sorting_scene import sample_layout
from divla_drake.station import make_station
from divla_drake.systems.mcap_recorder import read_episode

ONE_OBJECT_SEED = 100_001  # see tests/test_collect.py
EXPERT_PHRASES = {"grabbing the red toy car", "placing the red toy car in the toy car sector",
                  "all items are sorted"}
pytestmark = pytest.mark.slow


def test_recovery_episode_is_led_then_sorted_and_trains_from_the_handover(tmp_path):
    summary = collect.run("sorting", episodes=1, settings="seen", seed=ONE_OBJECT_SEED, out=tmp_path,
                          recovery_from=VIT_CHECKPOINT, handover="2,2", progress=False, quiet=True)
    assert summary["ok"] == 1, (tmp_path / "index.jsonl").read_text()
    entry = json.loads((tmp_path / "index.jsonl").read_text())
    settle = SortingScenario().settle_time
    assert entry["file"] == f"seen_seed{ONE_OBJECT_SEED}_recovery.mcap" and entry["kind"] == "recovery"
    assert entry["lead"] == str(VIT_CHECKPOINT.resolve())
    assert entry["expert_from_s"] == pytest.approx(settle + 2.0)

    data = EpisodeDataset(tmp_path, image_size=32, progress=False)
    ep = data.episodes[0]
    assert ep["t"][ep["start"]] == pytest.approx(settle + 2.0, abs=1e-6)
    # Only the expert's part is trained on: its phrases, never the learner's generated text.
    labels = {data[i]["reasoning"] for i in range(len(data))}
    assert labels <= EXPERT_PHRASES and "grabbing the red toy car" in labels
    meta = read_episode(tmp_path / entry["file"])["metadata"]["episode"]
    assert meta["lead"] == entry["lead"] and meta["expert_from_s"] == pytest.approx(settle + 2.0)


class _Replay:
    """A 'learner' that replays recorded 10 Hz targets, in chunks of 8, from the query time."""

    def __init__(self, t0, actions):
        self.t0, self.actions = t0, np.asarray(actions)

    def infer(self, obs):
        k = int(round((obs["time"] - self.t0) * 10))
        rows = self.actions[np.clip(np.arange(k, k + 8), 0, len(self.actions) - 1)]
        return {"reasoning": "replaying", "actions": rows}


def _run(until, *, lead=None, handover=None):
    """Simulates the one-object episode to `until` (s); returns the station, context and targets."""
    scenario = SortingScenario(setting="seen")
    station = make_station(scenario, sample_layout(scenario, ONE_OBJECT_SEED), "expert")
    if lead is not None:
        station.policy.lead_with(lead, handover)
    sim = Simulator(station.diagram)
    ctx = sim.get_mutable_context()
    station.initialize(ctx)
    sim.Initialize()
    actions, t = [], scenario.settle_time
    while t < until + 1e-9:
        sim.AdvanceTo(t + 0.005)  # just after the tick at t
        actions.append(np.array(station.diagram.GetOutputPort("action").Eval(ctx)))
        t += 0.1
    return station, ctx, actions


def test_takeover_carries_on_with_an_object_the_learner_holds():
    settle = SortingScenario().settle_time
    # The expert alone: find when it has closed on the car (the reasoning is still "grabbing").
    station, ctx, actions = _run(settle + 12.0)
    # The last tick before the expert lifts: fingers closed on the car, gripper commanded shut.
    widths = np.array([a[7] for a in actions])
    closed = np.flatnonzero(widths < 1e-6)
    assert closed.size, "the expert never closed its gripper"
    first_closed = settle + 0.1 * closed[0]
    handover = round(first_closed + 0.5, 1)  # the grip force has built up; not lifted yet
    # The replay learner drives the same targets up to the handover, so the car is in its hand.
    station, ctx, _ = _run(handover, lead=_Replay(settle, actions), handover=handover)
    mem = station.policy.adapter_state(station.policy.GetMyContextFromRoot(ctx)).memory
    # Taken over at "lift": the lift is planned (phase "check" next), with the gripper kept shut.
    assert mem is not None and mem.current == 0 and mem.phase == "check"
    assert all(a[7] == 0.0 for a, _ in mem.queue)
    # A handover with the gripper open (before the grasp) starts from "select", as a fresh expert.
    early = round(settle + 1.0, 1)
    station, ctx, _ = _run(early, lead=_Replay(settle, actions), handover=early)
    mem = station.policy.adapter_state(station.policy.GetMyContextFromRoot(ctx)).memory
    # Planned from "select": the approach to the car, opening the gripper on the way.
    assert mem is not None and mem.current == 0 and mem.phase == "lift"
    assert max(a[7] for a, _ in mem.queue) == pytest.approx(0.08)

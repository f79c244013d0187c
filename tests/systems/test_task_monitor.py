"""TaskMonitor: outcome rules on constructed states, and the monitor system alone."""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform

from divla_drake.sorting_scene import SortingBox
from divla_drake.systems.task_monitor import TaskMonitor, classify, in_order

BOX = SortingBox(center=(0.5, -0.3), size=0.4, wall_height=0.05)


def sector_of(X_WO):
    return BOX.sector_at(X_WO.translation())


@pytest.mark.parametrize("p, category, lifted, expected", [
    ((0.6, -0.2, 0.01), "toy_car", True, "correct"),        # (+x, +y) is the toy-car sector
    ((0.6, -0.4, 0.01), "toy_car", True, "wrong_sector"),   # knit-glove sector
    ((0.4, -0.4, 0.02), "hex_key", False, "correct"),       # pushed in, still counts
    ((0.6, -0.2, 0.30), "toy_car", True, "dropped"),        # held above the box is not in it
    ((0.5, 0.2, 0.0), "toy_car", True, "dropped"),          # lifted, left on the table
    ((0.5, 0.2, -0.70), "toy_car", False, "dropped"),       # fell to the floor
    ((0.5, 0.2, 0.0), "toy_car", False, "untouched"),
    ((0.75, -0.3, 0.01), "toy_car", True, "dropped"),       # just outside the box
])
def test_classify(p, category, lifted, expected):
    assert classify(np.array(p), goal=category, lifted=lifted, region_at=sector_of) == expected


@pytest.mark.parametrize("p, lifted, expected", [
    ((0.5, 0.2, 0.0), False, "stayed"),
    ((0.51, 0.21, 0.0), False, "stayed"),       # nudged 1.4 cm
    ((0.55, 0.2, 0.0), False, "disturbed"),     # pushed 5 cm
    ((0.5, 0.2, 0.0), True, "disturbed"),       # picked up and put back
    ((0.6, -0.2, 0.01), False, "disturbed"),    # ended in a goal region
    ((0.5, 0.2, -0.7), False, "disturbed"),     # fell off
])
def test_classify_objects_that_must_stay(p, lifted, expected):
    assert classify(np.array(p), goal=None, lifted=lifted, region_at=sector_of,
                    p_start=np.array([0.5, 0.2, 0.0])) == expected


def test_in_order():
    assert in_order([1.0, 2.0, 3.5])
    assert not in_order([2.0, 1.0, 3.5])
    assert not in_order([1.0, None])
    assert in_order([])


def _poses(*xyz):
    return [RigidTransform()] + [RigidTransform(np.array(p, float)) for p in xyz]


def _ticker(monitor, ctx):
    """tick(t, *xyz): poses at time t, then one periodic update."""
    port = monitor.GetInputPort("body_poses")

    def tick(t, *xyz):
        ctx.SetTime(t)
        port.FixValue(ctx, AbstractValue.Make(_poses(*xyz)))
        ctx.SetDiscreteState(monitor.EvalUniquePeriodicDiscreteUpdate(ctx).get_value())
    return tick


def test_monitor_captures_start_tracks_lift_and_ends():
    monitor = TaskMonitor(body_indices=[1, 2], goals=["toy_car", "hex_key"], region_at=sector_of,
                          start_time=0.5, time_limit=100.0, period=0.05, settle_ticks=3)
    ctx = monitor.CreateDefaultContext()
    tick = _ticker(monitor, ctx)

    assert not monitor.HasDirectFeedthrough(0, 1)  # `done` reads state and time only
    tick(0.2, (0.5, 0.2, 0.0), (0.4, 0.2, 0.0))  # before start_time: ignored
    tick(0.5, (0.5, 0.2, 0.0), (0.4, 0.2, 0.0))  # captures the start
    assert monitor.GetOutputPort("outcomes").Eval(ctx) == ["untouched", "untouched"]
    tick(1.0, (0.5, 0.2, 0.2), (0.4, 0.2, 0.0))  # first object lifted
    tick(1.5, (0.5, 0.2, 0.0), (0.4, 0.2, 0.0))  # ... and dropped back on the table
    assert monitor.GetOutputPort("outcomes").Eval(ctx) == ["dropped", "untouched"]
    assert monitor.GetOutputPort("done").Eval(ctx)[0] == 0.0
    for k in range(3):  # both in the box for settle_ticks updates
        tick(2.0 + 0.05 * k, (0.6, -0.2, 0.01), (0.6, -0.4, 0.01))
    assert monitor.GetOutputPort("outcomes").Eval(ctx) == ["correct", "wrong_sector"]
    assert monitor.GetOutputPort("done").Eval(ctx)[0] == 1.0
    assert monitor.arrival_times(ctx) == [pytest.approx(2.0), None]  # the second never was correct


def test_monitor_ignores_objects_that_must_stay_for_done_and_records_arrivals():
    monitor = TaskMonitor(body_indices=[1, 2, 3], goals=["toy_car", None, "hex_key"], region_at=sector_of,
                          start_time=0.0, time_limit=100.0, period=0.05, settle_ticks=2)
    ctx = monitor.CreateDefaultContext()
    tick = _ticker(monitor, ctx)

    stay = (0.5, 0.2, 0.0)
    tick(0.0, (0.6, 0.1, 0.0), stay, (0.4, 0.1, 0.0))
    tick(1.0, (0.4, -0.4, 0.01), stay, (0.4, 0.1, 0.0))  # hex key's sector holds the car first
    tick(2.0, (0.4, -0.4, 0.01), stay, (0.4, -0.45, 0.01))
    tick(3.0, (0.6, -0.2, 0.01), stay, (0.4, -0.45, 0.01))
    tick(3.05, (0.6, -0.2, 0.01), stay, (0.4, -0.45, 0.01))
    assert monitor.outcomes(ctx) == ["correct", "stayed", "correct"]
    assert monitor.is_done(ctx)
    arrivals = monitor.arrival_times(ctx)
    assert arrivals[0] == pytest.approx(3.0) and arrivals[1] is None and arrivals[2] == pytest.approx(2.0)
    assert not in_order([arrivals[0], arrivals[2]])  # the hex key came first


def test_monitor_time_limit():
    monitor = TaskMonitor(body_indices=[1], goals=["toy_car"], region_at=sector_of,
                          start_time=0.0, time_limit=3.0)
    ctx = monitor.CreateDefaultContext()
    monitor.GetInputPort("body_poses").FixValue(ctx, AbstractValue.Make(_poses((0.5, 0.2, 0.0))))
    ctx.SetTime(2.9)
    assert not monitor.is_done(ctx)
    ctx.SetTime(3.0)
    assert monitor.is_done(ctx)

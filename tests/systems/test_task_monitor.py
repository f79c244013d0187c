"""TaskMonitor: outcome rules on constructed states, and the monitor system alone."""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform

from divla_drake.sorting_scene import SortingBox
from divla_drake.systems.task_monitor import TaskMonitor, classify

BOX = SortingBox(center=(0.5, -0.3), size=0.4, wall_height=0.05)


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
    assert classify(np.array(p), category=category, lifted=lifted, sector_at=BOX.sector_at) == expected


def _poses(*xyz):
    return [RigidTransform()] + [RigidTransform(np.array(p, float)) for p in xyz]


def test_monitor_captures_start_tracks_lift_and_ends():
    monitor = TaskMonitor(body_indices=[1, 2], categories=["toy_car", "hex_key"], sector_at=BOX.sector_at,
                          start_time=0.5, time_limit=100.0, period=0.05, settle_ticks=3)
    ctx = monitor.CreateDefaultContext()
    port = monitor.GetInputPort("body_poses")

    def tick(t, *xyz):
        ctx.SetTime(t)
        port.FixValue(ctx, AbstractValue.Make(_poses(*xyz)))
        ctx.SetDiscreteState(monitor.EvalUniquePeriodicDiscreteUpdate(ctx).get_value())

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


def test_monitor_time_limit():
    monitor = TaskMonitor(body_indices=[1], categories=["toy_car"], sector_at=BOX.sector_at,
                          start_time=0.0, time_limit=3.0)
    ctx = monitor.CreateDefaultContext()
    monitor.GetInputPort("body_poses").FixValue(ctx, AbstractValue.Make(_poses((0.5, 0.2, 0.0))))
    ctx.SetTime(2.9)
    assert not monitor.is_done(ctx)
    ctx.SetTime(3.0)
    assert monitor.is_done(ctx)

"""TaskMonitor: decides each object's outcome from plant state, and when the episode is over.

Every task scores the same way. Each object has a *goal*: the name of the region it must end in
(a sorting sector, the basket, "upright" for a pot), or None for an object that must stay where
it is (the objects an instruction does not name). The task supplies `region_at(X_WO)`, the goal
region holding a pose, or None.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from divla_drake.systems.lifetime import weak_method

# Outcomes of goal objects; "wrong_sector" is "rests in a goal region, but not its own".
OUTCOMES: tuple[str, ...] = ("correct", "wrong_sector", "dropped", "untouched")
# Outcomes of objects that must stay.
STAY_OUTCOMES: tuple[str, ...] = ("stayed", "disturbed")
# An inactive object is not in play (a reserve object of the swap intervention, parked aside).
ABSENT = "absent"

# An object counts as lifted once it rose this far above where it started.
LIFT_HEIGHT = 0.04
# Below this world z an object has fallen off the table.
OFF_TABLE_Z = -0.05
# An object that must stay is disturbed once it moved this far (m) from its start.
DISTURB_DISTANCE = 0.03

RegionAt = Callable[[RigidTransform], "str | None"]


def classify(X_WO, *, goal: str | None, lifted: bool, region_at: RegionAt,
             p_start: np.ndarray | None = None) -> str:
    """Classifies one object from its pose.

    Args:
        X_WO: the object's pose in world (a RigidTransform, or a position (3,) for tasks whose
            regions only depend on position).
        goal: the region the object must end in; None for an object that must stay.
        lifted: whether the object was ever lifted above its start.
        region_at: maps a pose to the goal region holding it, or None.
        p_start: where it started (only used when goal is None).

    Returns:
        For goal objects, "correct" or "wrong_sector" when it rests in a region; "dropped" when it
        was lifted (or fell off the table) and is in none; "untouched" otherwise. For objects that
        must stay, "disturbed" when lifted, in a region, off the table or moved more than
        DISTURB_DISTANCE; "stayed" otherwise.
    """
    if not isinstance(X_WO, RigidTransform):
        X_WO = RigidTransform(np.asarray(X_WO, float))
    p = X_WO.translation()
    region = region_at(X_WO)
    if goal is None:
        moved = p_start is not None and np.linalg.norm(p - p_start) > DISTURB_DISTANCE
        return "disturbed" if lifted or moved or region is not None or p[2] < OFF_TABLE_Z else "stayed"
    if region is not None:
        return "correct" if region == goal else "wrong_sector"
    if lifted or p[2] < OFF_TABLE_Z:
        return "dropped"
    return "untouched"


class TaskMonitor(LeafSystem):
    """Tracks objects and ends the episode once every goal object rests in a region or fell off.

    .. pydrake_system::

        name: TaskMonitor
        input_ports:
        - body_poses
        output_ports:
        - outcomes
        - done

    State: discrete [initial xyz (3N), lifted flags (N), arrival times (N), active flags (N),
    settled-tick counter, started flag]. Inactive objects (`active` False) are "absent": not
    scored and not waited for; an intervention may swap them in (`set_active`). The initial positions are captured at `start_time`, after the objects have
    settled. An object's arrival time is when it was first seen correct (-1 before), which
    scores sequential instructions. `outcomes` is a list of strings, one per object; `done` is
    [1.0] once every goal object has been finished for `settle_ticks` consecutive updates, or the
    time limit passed.
    """

    def __init__(self, *, body_indices: Sequence[int], goals: Sequence[str | None], region_at: RegionAt,
                 start_time: float, time_limit: float, period: float = 0.05, settle_ticks: int = 10,
                 active: Sequence[bool] | None = None):
        super().__init__()
        if len(body_indices) != len(goals):
            raise ValueError(f"{len(body_indices)=} must equal {len(goals)=}")
        self._bodies = [int(b) for b in body_indices]
        self._goals = list(goals)
        self._region_at = region_at
        self._start_time = float(start_time)
        self._time_limit = float(time_limit)
        self._settle_ticks = int(settle_ticks)
        n = len(self._bodies)
        self._n = n
        self._poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        x0 = np.zeros(6 * n + 2)
        x0[4 * n:5 * n] = -1.0
        x0[5 * n:6 * n] = 1.0 if active is None else np.asarray(active, float)
        self._state = self.DeclareDiscreteState(x0)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareAbstractOutputPort("outcomes", lambda: AbstractValue.Make([""] * n),
                                       weak_method(self._calc_outcomes))
        self.DeclareVectorOutputPort("done", 1, weak_method(self._calc_done),
                                     prerequisites_of_calc={self.xd_ticket(), self.time_ticket()})

    @property
    def time_limit(self) -> float:
        return self._time_limit

    @property
    def goals(self) -> list[str | None]:
        return list(self._goals)

    def _body_poses(self, context) -> list[RigidTransform]:
        poses = self._poses.Eval(context)
        return [poses[b] for b in self._bodies]

    def _split(self, x: np.ndarray):
        n = self._n
        return (x[:3 * n].reshape(n, 3), x[3 * n:4 * n], x[4 * n:5 * n], x[5 * n:6 * n], x[6 * n],
                x[6 * n + 1])

    def set_active(self, context, i: int, active: bool, *, lifted: bool | None = None) -> None:
        """Swaps object i in or out of play (an intervention between simulation steps)."""
        state = context.get_mutable_discrete_state(0)
        x = state.get_value().copy()
        x[5 * self._n + i] = float(active)
        if lifted is not None:
            x[3 * self._n + i] = float(lifted)
        state.set_value(x)

    def _update(self, context, discrete_state):
        x = context.get_discrete_state(0).get_value().copy()
        xyz0, lifted, arrival, active, ticks, started = self._split(x)
        n = self._n
        if context.get_time() < self._start_time:
            return EventStatus.DidNothing()
        X = self._body_poses(context)
        p = np.array([Xi.translation() for Xi in X]).reshape(n, 3)
        if not started:
            x[:3 * n] = p.reshape(-1)
            x[6 * n + 1] = 1.0
            discrete_state.set_value(0, x)
            return EventStatus.Succeeded()
        lifted = np.maximum(lifted, (p[:, 2] > xyz0[:, 2] + LIFT_HEIGHT).astype(float))
        regions = [self._region_at(Xi) for Xi in X]
        for i, goal in enumerate(self._goals):
            if goal is not None and active[i] and arrival[i] < 0 and regions[i] == goal:
                arrival[i] = context.get_time()
        finished = all(g is None or not active[i] or regions[i] is not None or p[i, 2] < OFF_TABLE_Z
                       for i, g in enumerate(self._goals))
        x[3 * n:4 * n] = lifted
        x[4 * n:5 * n] = arrival
        x[6 * n] = ticks + 1 if finished else 0
        discrete_state.set_value(0, x)
        return EventStatus.Succeeded()

    def outcomes(self, context) -> list[str]:
        """The current outcome of each object (also the `outcomes` output)."""
        x = context.get_discrete_state(0).get_value()
        xyz0, lifted, _, active, _, started = self._split(x)
        if not started:
            return [ABSENT if not a else "untouched" if g is not None else "stayed"
                    for g, a in zip(self._goals, active)]
        X = self._body_poses(context)
        return [classify(X[i], goal=self._goals[i], lifted=bool(lifted[i]), region_at=self._region_at,
                         p_start=xyz0[i]) if active[i] else ABSENT for i in range(self._n)]

    def start_positions(self, context) -> np.ndarray:
        """(N, 3) where each object was when the monitor started watching (zeros before)."""
        return self._split(context.get_discrete_state(0).get_value())[0].copy()

    def is_active(self, context) -> list[bool]:
        """Which objects are in play (the others are "absent")."""
        return [bool(a) for a in self._split(context.get_discrete_state(0).get_value())[3]]

    def arrival_times(self, context) -> list[float | None]:
        """When each object was first seen in its goal region (None: never, or no goal)."""
        x = context.get_discrete_state(0).get_value()
        arrival = self._split(x)[2]
        return [float(a) if a >= 0 else None for a in arrival]

    def _calc_outcomes(self, context, output):
        output.set_value(self.outcomes(context))

    def is_finished(self, context) -> bool:
        """Every goal object has rested in a region (or fell off) for `settle_ticks` updates."""
        return self._split(context.get_discrete_state(0).get_value())[4] >= self._settle_ticks

    def is_done(self, context) -> bool:
        return self.is_finished(context) or context.get_time() >= self._time_limit

    def _calc_done(self, context, output: BasicVector):
        output.SetAtIndex(0, 1.0 if self.is_done(context) else 0.0)


def in_order(arrivals: Sequence[float | None]) -> bool:
    """Whether every object arrived, each strictly after the one before (sequential tasks)."""
    if any(a is None for a in arrivals):
        return False
    return all(a < b for a, b in zip(arrivals, arrivals[1:]))

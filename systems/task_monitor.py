"""TaskMonitor: decides each object's outcome from plant state, and when the episode is over."""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

OUTCOMES: tuple[str, ...] = ("correct", "wrong_sector", "dropped", "untouched")

# An object counts as lifted once it rose this far above where it started.
LIFT_HEIGHT = 0.04
# Below this world z an object has fallen off the table.
OFF_TABLE_Z = -0.05


def classify(p_WO: np.ndarray, *, category: str, lifted: bool,
             sector_at: Callable[[np.ndarray], str | None]) -> str:
    """Classifies one object from its position.

    Args:
        p_WO: the object's origin in world, (3,).
        category: the object's category; the sector of that name is correct.
        lifted: whether the object was ever lifted above its start.
        sector_at: maps a point to the box sector containing it, or None outside the box.

    Returns:
        "correct" or "wrong_sector" when it rests in the box; "dropped" when it was lifted (or
        fell off the table) and is not in the box; "untouched" otherwise.
    """
    sector = sector_at(p_WO)
    if sector is not None:
        return "correct" if sector == category else "wrong_sector"
    if lifted or p_WO[2] < OFF_TABLE_Z:
        return "dropped"
    return "untouched"


class TaskMonitor(LeafSystem):
    """Tracks objects and ends the episode when every one is settled in the box or off the table.

    .. pydrake_system::

        name: TaskMonitor
        input_ports:
        - body_poses
        output_ports:
        - outcomes
        - done

    State: discrete [initial xyz (3N), lifted flags (N), settled-tick counter (1)]. The initial
    positions are captured at `start_time`, after the objects have settled. `outcomes` is a list of
    OUTCOMES strings, one per object; `done` is [1.0] once every object has been finished for
    `settle_ticks` consecutive updates, or the time limit passed.
    """

    def __init__(self, *, body_indices: Sequence[int], categories: Sequence[str],
                 sector_at: Callable[[np.ndarray], str | None], start_time: float,
                 time_limit: float, period: float = 0.05, settle_ticks: int = 10):
        super().__init__()
        if len(body_indices) != len(categories):
            raise ValueError(f"{len(body_indices)=} must equal {len(categories)=}")
        self._bodies = [int(b) for b in body_indices]
        self._categories = list(categories)
        self._sector_at = sector_at
        self._start_time = float(start_time)
        self._time_limit = float(time_limit)
        self._settle_ticks = int(settle_ticks)
        n = len(self._bodies)
        self._n = n
        self._poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._state = self.DeclareDiscreteState(4 * n + 2)  # xyz0 | lifted | ticks | started
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)
        self.DeclareAbstractOutputPort("outcomes", lambda: AbstractValue.Make([""] * n),
                                       self._calc_outcomes)
        self.DeclareVectorOutputPort("done", 1, self._calc_done,
                                     prerequisites_of_calc={self.xd_ticket(), self.time_ticket()})

    @property
    def time_limit(self) -> float:
        return self._time_limit

    def _positions(self, context) -> np.ndarray:
        poses = self._poses.Eval(context)
        return np.array([poses[b].translation() for b in self._bodies]).reshape(self._n, 3)

    def _split(self, x: np.ndarray):
        n = self._n
        return x[:3 * n].reshape(n, 3), x[3 * n:4 * n], x[4 * n], x[4 * n + 1]

    def _update(self, context, discrete_state):
        x = context.get_discrete_state(0).get_value().copy()
        xyz0, lifted, ticks, started = self._split(x)
        if context.get_time() < self._start_time:
            return EventStatus.DidNothing()
        p = self._positions(context)
        if not started:
            x[:3 * self._n] = p.reshape(-1)
            x[4 * self._n + 1] = 1.0
            discrete_state.set_value(0, x)
            return EventStatus.Succeeded()
        lifted = np.maximum(lifted, (p[:, 2] > xyz0[:, 2] + LIFT_HEIGHT).astype(float))
        finished = all(self._sector_at(pi) is not None or pi[2] < OFF_TABLE_Z for pi in p)
        x[3 * self._n:4 * self._n] = lifted
        x[4 * self._n] = ticks + 1 if finished else 0
        discrete_state.set_value(0, x)
        return EventStatus.Succeeded()

    def outcomes(self, context) -> list[str]:
        """The current outcome of each object (also the `outcomes` output)."""
        x = context.get_discrete_state(0).get_value()
        _, lifted, _, started = self._split(x)
        if not started:
            return ["untouched"] * self._n
        p = self._positions(context)
        return [classify(p[i], category=self._categories[i], lifted=bool(lifted[i]),
                         sector_at=self._sector_at) for i in range(self._n)]

    def _calc_outcomes(self, context, output):
        output.set_value(self.outcomes(context))

    def is_done(self, context) -> bool:
        x = context.get_discrete_state(0).get_value()
        _, _, ticks, _ = self._split(x)
        return ticks >= self._settle_ticks or context.get_time() >= self._time_limit

    def _calc_done(self, context, output: BasicVector):
        output.SetAtIndex(0, 1.0 if self.is_done(context) else 0.0)

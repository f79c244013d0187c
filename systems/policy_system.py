"""The policy adapter: any `infer(obs) -> {"reasoning", "actions"}` policy as a Drake LeafSystem.

`PolicyAdapterBase` owns the port layout every policy shares (camera images, joint state,
instruction in; reasoning and action out) and the safety of what leaves it; `PolicySystem`
queries an external policy object and plays out its action chunk. The scripted expert derives
from the same base, so the two are drop-in replacements for each other.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import Any, Protocol, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from divla_drake.systems.lifetime import weak_method

log = logging.getLogger(__name__)


class Policy(Protocol):
    """What PolicySystem needs of a policy (the openpi-style seam)."""

    def infer(self, obs: dict) -> dict:
        """obs: images {name: HxWx3 uint8}, state (D,), joint_state, instruction, time.

        Returns {"reasoning": str, "actions": (H, D) array}.
        """

    def reset(self, seed: int) -> None:
        """Starts a new episode with its own seed."""


@dataclass(frozen=True)
class AdapterState:
    """Abstract state of a policy adapter, immutable: every update makes a new one (with
    ``dataclasses.replace``) and nothing edits one in place, so contexts may share it.
    """

    chunk: np.ndarray | None = None  # (H, D) action chunk being played out
    index: int = 0  # next row of chunk to execute
    reasoning: str = ""
    queries: int = 0
    nan_actions: int = 0  # actions that held NaN/inf and were replaced
    clipped_actions: int = 0  # actions clipped into the joint limits
    memory: Any = None  # subclass-specific plan (the expert's)

    def __deepcopy__(self, memo):
        # Drake clones a Python abstract state with deepcopy before every unrestricted update
        # and with every context copy; the expert's plan made that ~5% of an episode's wall time.
        # Sharing an immutable value is what a deep copy of it would give.
        return self


class PolicyAdapterBase(LeafSystem):
    """Shared ports, state and action safety of DiVLAPolicySystem, PolicySystem and the expert.

    .. pydrake_system::

        name: PolicyAdapterBase
        input_ports:
        - <camera>_image (one per camera)
        - joint_state
        - instruction
        output_ports:
        - reasoning
        - action

    `joint_state` is [q_arm (7), gripper width, v_arm (7), gripper speed]. `action` is the joint
    target [q_arm (7), gripper width]. Both outputs read state only (no direct feedthrough), and
    state changes only in the periodic unrestricted update at `period`.
    """

    def __init__(self, *, camera_names: Sequence[str], state_dim: int, action_lower: np.ndarray,
                 action_upper: np.ndarray, initial_action: np.ndarray, period: float,
                 start_time: float = 0.0):
        super().__init__()
        self._camera_names = list(camera_names)
        self._lower = np.asarray(action_lower, float)
        self._upper = np.asarray(action_upper, float)
        self._initial_action = np.clip(np.asarray(initial_action, float), self._lower, self._upper)
        if not (self._lower.shape == self._upper.shape == self._initial_action.shape):
            raise ValueError(f"action limits and initial action must share a shape, got "
                             f"{self._lower.shape}, {self._upper.shape}, {self._initial_action.shape}")
        self._action_dim = self._lower.size
        self._period = float(period)
        self._start_time = float(start_time)
        self.image_ports = {name: self.DeclareAbstractInputPort(f"{name}_image", AbstractValue.Make(ImageRgba8U()))
                            for name in self._camera_names}
        self.joint_state_port = self.DeclareVectorInputPort("joint_state", state_dim)
        self.instruction_port = self.DeclareAbstractInputPort("instruction", AbstractValue.Make(""))
        self._adapter_state = self.DeclareAbstractState(AbstractValue.Make(AdapterState()))
        self._action_state = self.DeclareDiscreteState(self._initial_action)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self._period, 0.0, self._on_tick)
        # weak_method: a bound method here would keep the system alive for good (systems/lifetime.py).
        self.DeclareAbstractOutputPort("reasoning", lambda: AbstractValue.Make(""),
                                       weak_method(self._calc_reasoning),
                                       prerequisites_of_calc={self.abstract_state_ticket(self._adapter_state)})
        self.DeclareVectorOutputPort("action", self._action_dim, weak_method(self._calc_action),
                                     prerequisites_of_calc={self.discrete_state_ticket(self._action_state)})

    # -- subclass hook ----------------------------------------------------------------------------
    def _step(self, context, state: AdapterState) -> tuple[np.ndarray, AdapterState]:
        """Returns the next raw action and the new adapter state. Called once per period."""
        raise TypeError(f"{type(self).__name__} must override _step")

    @property
    def action_dim(self) -> int:
        return self._action_dim

    # -- helpers for subclasses -------------------------------------------------------------------
    def observation(self, context, *, images: bool = True) -> dict:
        """Reads the inputs into the policy's observation dict (renders the cameras, unless
        ``images`` is False: then ``obs["images"]`` is empty)."""
        views = {}
        for name, port in (self.image_ports.items() if images else ()):
            img = port.Eval(context)
            views[name] = np.array(img.data, copy=True)[:, :, :3]
        joint_state = np.asarray(self.joint_state_port.Eval(context), float)
        return {"images": views, "state": joint_state[:self._action_dim].copy(),
                "joint_state": joint_state, "instruction": self.instruction_port.Eval(context),
                "time": context.get_time()}

    def adapter_state(self, context) -> AdapterState:
        return context.get_abstract_state(self._adapter_state).get_value()

    def set_initial_action(self, context, action: np.ndarray) -> None:
        """Sets the action held until start_time (e.g. the robot's initial joint positions)."""
        context.SetDiscreteState(self._action_state, np.clip(np.asarray(action, float), self._lower, self._upper))

    # -- events and outputs -----------------------------------------------------------------------
    def _on_tick(self, context, state):
        if context.get_time() < self._start_time - 1e-9:
            return EventStatus.DidNothing()
        old = self.adapter_state(context)
        raw, new = self._step(context, old)
        action = np.asarray(raw, float).reshape(-1)
        if action.shape != (self._action_dim,):
            raise ValueError(f"{type(self).__name__}: policy returned an action of shape {action.shape}, "
                             f"expected ({self._action_dim},)")
        previous = context.get_discrete_state(self._action_state).get_value()
        bad = ~np.isfinite(action)
        if bad.any():
            # Never send NaN to the robot: hold the previous target on the bad joints, and count it.
            log.warning("%s: action held NaN/inf at joints %s at t=%.2f; holding the previous target",
                        type(self).__name__, np.flatnonzero(bad).tolist(), context.get_time())
            action = np.where(bad, previous, action)
            new = dataclasses.replace(new, nan_actions=new.nan_actions + 1)
        clipped = np.clip(action, self._lower, self._upper)
        if not np.array_equal(clipped, action):
            new = dataclasses.replace(new, clipped_actions=new.clipped_actions + 1)
        state.get_mutable_abstract_state(self._adapter_state).set_value(new)
        state.get_mutable_discrete_state(self._action_state).set_value(clipped)
        return EventStatus.Succeeded()

    def _calc_reasoning(self, context, output):
        output.set_value(self.adapter_state(context).reasoning)

    def _calc_action(self, context, output: BasicVector):
        output.SetFromVector(context.get_discrete_state(self._action_state).get_value())


class PolicySystem(PolicyAdapterBase):
    """Queries `policy.infer` at a fixed rate and plays out its action chunk.

    Every `period` seconds it executes the next row of the current chunk; after
    `n_action_steps` rows (or when no chunk exists) it first queries the policy for a new chunk.
    The policy runs inside that periodic unrestricted update, never in an output's Calc.
    """

    def __init__(self, policy: Policy, *, n_action_steps: int, **kwargs):
        super().__init__(**kwargs)
        if n_action_steps < 1:
            raise ValueError(f"{n_action_steps=} must be >= 1")
        self._policy = policy
        self._n_action_steps = int(n_action_steps)

    @property
    def policy(self) -> Policy:
        return self._policy

    def _step(self, context, state: AdapterState):
        return play_chunk(self, self._policy, self._n_action_steps, context, state)


def play_chunk(adapter: PolicyAdapterBase, policy: Policy, n_action_steps: int, context,
               state: AdapterState) -> tuple[np.ndarray, AdapterState]:
    """One tick of chunked execution: the next row of the chunk, querying `policy` when it is used up.

    Shared by PolicySystem and the scripted expert's learner-led start (recovery data).
    """
    if state.chunk is None or state.index >= min(n_action_steps, len(state.chunk)):
        result = policy.infer(adapter.observation(context))
        chunk = np.array(result["actions"], float)  # a copy, read-only: the state is shared
        chunk.flags.writeable = False
        if chunk.ndim != 2 or chunk.shape[1] != adapter.action_dim or len(chunk) == 0:
            raise ValueError(f"policy returned actions of shape {chunk.shape}, expected "
                             f"(H>0, {adapter.action_dim})")
        state = dataclasses.replace(state, chunk=chunk, index=0, reasoning=str(result["reasoning"]),
                                    queries=state.queries + 1,
                                    nan_actions=state.nan_actions + int(result.get("nan_count", 0) > 0))
    action = state.chunk[state.index]
    return action, dataclasses.replace(state, index=state.index + 1)

"""Which Drake LeafSystem runs a run-time policy in a station: one table, tried in order.

`make_station` takes the policy as an object (what `resolve_policy` returns, or one built in a
notebook or a test) and asks `make_policy_system` for the policy adapter (systems/) that feeds it
its observations. The table names each kind of policy once:

- a ready `PolicyAdapterBase` system is used as it is;
- the `CommandedAction` marker (the gymnasium environment's) gets `CommandedActionSystem`, whose
  action is an input port that the caller fixes each control period;
- a DiVLA network policy (models/divla/policy.py) gets `DiVLAPolicySystem` (its cameras, action size
  and chunk length come from its checkpoint);
- a policy that sets ``observes_object_poses`` (the slot policy, policies/slot_policy.py) gets
  `PrivilegedPolicySystem`, which adds the plant's object poses to its observation;
- anything else with ``infer(obs)`` gets a plain `PolicySystem`.

models/ is pure torch and may not name a Drake system, so the DiVLA entry is chosen here.
"""

from __future__ import annotations

import sys
from typing import Any, Callable

from divla_drake.systems.commanded_action import CommandedAction, CommandedActionSystem
from divla_drake.systems.divla_policy_system import DiVLAPolicySystem
from divla_drake.systems.policy_system import PolicyAdapterBase, PolicySystem
from divla_drake.systems.privileged_policy_system import PrivilegedPolicySystem

# Chunk rows executed per query when neither the caller nor the policy says.
DEFAULT_ACTION_STEPS = 8


def is_adapter(policy: Any) -> bool:
    return isinstance(policy, PolicyAdapterBase)


def is_commanded(policy: Any) -> bool:
    return isinstance(policy, CommandedAction)


def is_divla_policy(policy: Any) -> bool:
    """A DiVLA network policy. One exists only once torch is loaded, so asking about any other
    policy (a remote client, a test's stub) while torch is not loaded imports no torch."""
    if "torch" not in sys.modules:
        return False
    from divla_drake.models.divla.policy import DiVLAPolicy

    return isinstance(policy, DiVLAPolicy)


def observes_object_poses(policy: Any) -> bool:
    """A policy that also reads ``obs["object_poses"]`` ({body name: X_WO}), as it declares."""
    return bool(getattr(policy, "observes_object_poses", False))


def has_infer(policy: Any) -> bool:
    """The openpi-style seam every policy shares (systems/policy_system.Policy)."""
    return hasattr(policy, "infer")


def _steps(policy: Any, n_action_steps: int | None) -> int:
    return n_action_steps or getattr(policy, "n_action_steps", DEFAULT_ACTION_STEPS)


def use_as_is(policy: PolicyAdapterBase, *, bodies, n_action_steps, **common) -> PolicyAdapterBase:
    return policy


def commanded_system(policy, *, bodies, n_action_steps, **common) -> CommandedActionSystem:
    return CommandedActionSystem(**common)


def divla_system(policy, *, bodies, n_action_steps, **common) -> DiVLAPolicySystem:
    return DiVLAPolicySystem(policy, n_action_steps=n_action_steps, **common)


def object_pose_system(policy, *, bodies, n_action_steps, **common) -> PrivilegedPolicySystem:
    return PrivilegedPolicySystem(policy, bodies=[(int(b.index()), b.name()) for b in bodies],
                                  n_action_steps=_steps(policy, n_action_steps), **common)


def plain_system(policy, *, bodies, n_action_steps, **common) -> PolicySystem:
    return PolicySystem(policy, n_action_steps=_steps(policy, n_action_steps), **common)


# (which policies, the adapter that runs them), tried in this order: the first match wins.
ADAPTERS: tuple[tuple[Callable[[Any], bool], Callable[..., PolicyAdapterBase]], ...] = (
    (is_adapter, use_as_is),
    (is_commanded, commanded_system),
    (is_divla_policy, divla_system),
    (observes_object_poses, object_pose_system),
    (has_infer, plain_system),
)


def make_policy_system(policy: Any, *, bodies, n_action_steps: int | None,
                       **common) -> PolicyAdapterBase:
    """The policy adapter that runs ``policy``.

    Args:
        policy: a PolicyAdapterBase, or an object with ``infer(obs)``.
        bodies: the plant bodies of the scored objects (for a policy that observes their poses).
        n_action_steps: chunk rows executed per query; None: the policy's, else 8.
        common: the adapter's keyword arguments (camera_names, state_dim, action limits, ...).
    """
    for matches, factory in ADAPTERS:
        if matches(policy):
            return factory(policy, bodies=bodies, n_action_steps=n_action_steps, **common)
    raise TypeError(f"policy must be 'expert', an object with infer(obs), or a PolicyAdapterBase; "
                    f"got {type(policy).__name__}")

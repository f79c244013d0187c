"""DiVLAPolicySystem: the DiVLA network (divla_drake.models) as the diagram's policy."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from divla_drake.systems.policy_system import PolicySystem


class DiVLAPolicySystem(PolicySystem):
    """Runs a `DiVLAPolicy` in the periodic update and plays out its chunks.

    .. pydrake_system::

        name: DiVLAPolicySystem
        input_ports:
        - <camera>_image (one per camera, in the model's camera order)
        - joint_state
        - instruction
        output_ports:
        - reasoning
        - action

    Each query generates the reasoning (greedy, KV cache; or reuses it per the policy's reasoning
    cache), then samples a (horizon, D) chunk by DDIM. The first `n_action_steps` rows are executed
    at the policy rate through the Ruckig interpolator, and the reasoning output holds the text the
    chunk was conditioned on (paper §4.4: what the robot "thinks" while it acts).
    """

    def __init__(self, policy, *, camera_names: Sequence[str], n_action_steps: int | None = None, **kwargs):
        expected = tuple(policy.camera_names)
        if tuple(camera_names) != expected:
            raise ValueError(f"the scenario's cameras {list(camera_names)} do not match the checkpoint's "
                             f"{list(expected)}; use a scenario with those cameras, in that order")
        robot_dim = len(kwargs["action_lower"]) if "action_lower" in kwargs else policy.action_dim
        if policy.action_dim != robot_dim:
            raise ValueError(f"the checkpoint's '{policy.embodiment}' head predicts {policy.action_dim}-D "
                             f"actions but this robot takes {robot_dim}-D targets; pick the matching "
                             f"embodiment")
        super().__init__(policy, n_action_steps=n_action_steps or policy.n_action_steps,
                         camera_names=camera_names, **kwargs)

    @classmethod
    def from_checkpoint(cls, path: str | Path, *, policy_kwargs: dict | None = None, **kwargs):
        """Loads a checkpoint directory and builds the system; kwargs go to __init__."""
        from divla_drake.models.divla.policy import DiVLAPolicy

        return cls(DiVLAPolicy.from_checkpoint(path, **(policy_kwargs or {})), **kwargs)

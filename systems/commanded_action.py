"""The station's action given from outside the diagram, one control period at a time.

`CommandedActionSystem` takes the place of the policy system when the loop is closed outside
Drake (the gymnasium environment, divla_drake/gym.py): whoever steps the simulator fixes its
`commanded_action` input before each control period, and the system plays it out at the next
policy tick, through the same action safety as every policy adapter (PolicyAdapterBase).
"""

from __future__ import annotations

import numpy as np

from divla_drake.systems.policy_system import AdapterState, PolicyAdapterBase


class CommandedAction:
    """Marker for `make_station`'s policy argument: build a `CommandedActionSystem`."""


class CommandedActionSystem(PolicyAdapterBase):
    """Holds the `commanded_action` input as the action, sampled at each policy tick.

    .. pydrake_system::

        name: CommandedActionSystem
        input_ports:
        - <camera>_image (one per camera, unread)
        - joint_state
        - instruction
        - commanded_action
        output_ports:
        - reasoning
        - action

    The input is read only in the periodic update, so the output changes once per `period` and
    there is still no direct feedthrough; `reasoning` stays empty.
    """

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.commanded_action_port = self.DeclareVectorInputPort("commanded_action", self.action_dim)

    def _step(self, context, state: AdapterState) -> tuple[np.ndarray, AdapterState]:
        action = np.asarray(self.commanded_action_port.Eval(context), float)
        return action, AdapterState(queries=state.queries + 1, nan_actions=state.nan_actions,
                                    clipped_actions=state.clipped_actions)

"""PolicySystem for a policy that also observes the objects' true poses (the privileged policy).

The same ports as every policy adapter plus the plant's `body_poses`, which `make_station`
connects whenever a policy system has that input (as for the scripted expert). The observation
is the joint state, instruction and time, without images, plus ``object_poses``: {body name: X_WO (4, 4)} of the task's objects.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform

from divla_drake.systems.policy_system import Policy, PolicySystem


class PrivilegedPolicySystem(PolicySystem):
    """PolicySystem whose observation includes the poses of the bodies it is given.

    .. pydrake_system::

        name: PrivilegedPolicySystem
        input_ports:
        - <camera>_image (one per camera)
        - joint_state
        - instruction
        - body_poses
        output_ports:
        - reasoning
        - action
    """

    def __init__(self, policy: Policy, *, bodies: Sequence[tuple[int, str]], n_action_steps: int, **kwargs):
        """bodies: (plant BodyIndex as int, body name) of the objects the policy observes."""
        super().__init__(policy, n_action_steps=n_action_steps, **kwargs)
        self._bodies = [(int(i), str(name)) for i, name in bodies]
        self.body_poses_port = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))

    def observation(self, context) -> dict:
        # No camera is rendered: the policy reads poses, and rendering is most of a query's cost.
        joint_state = np.asarray(self.joint_state_port.Eval(context), float)
        obs = {"images": {}, "state": joint_state[:self.action_dim].copy(), "joint_state": joint_state,
               "instruction": self.instruction_port.Eval(context), "time": context.get_time()}
        poses = self.body_poses_port.Eval(context)
        obs["object_poses"] = {name: np.asarray(poses[i].GetAsMatrix4()) for i, name in self._bodies}
        return obs

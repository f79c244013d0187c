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


def object_poses(body_poses, bodies: Sequence[tuple[int, str]]) -> dict[str, np.ndarray]:
    """{name: X_WO (4, 4)} of ``bodies`` ((BodyIndex as int, name)) from the plant's body poses."""
    return {name: np.asarray(body_poses[i].GetAsMatrix4()) for i, name in bodies}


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

    def observation(self, context, *, images: bool = False) -> dict:
        # No camera is rendered: the policy reads poses, and rendering is most of a query's cost.
        obs = super().observation(context, images=images)
        obs["object_poses"] = object_poses(self.body_poses_port.Eval(context), self._bodies)
        return obs

"""Robot rigs: what the station builder needs to know about the robot it puts in a station.

`make_station` (divla_drake/station.py) is one builder for every task; the scenario's `robot`
field picks a rig here. A rig adds the robot to the plant, wires the action vector through
Ruckig interpolators and adapters to the plant's desired-state inputs, exposes the observed
joint state, sets the initial positions, and builds the expert's kinematics.

* `PandaRig`: one Franka Panda; action and observed positions are 8-D [q (7), finger gap].
* `AlohaRig`: the ViperX vx300s pair; 14-D [left q (6), left opening, right q (6), right
  opening], one Ruckig interpolator per arm (divla_drake/robots/aloha.py).

In both, ``joint_state`` is [positions (action_dim), velocities (action_dim)] and the
recorder's ``desired_state`` is the interpolators' output in the same layout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.systems.primitives import Demultiplexer, MatrixGain, Multiplexer

from divla_drake.systems.ruckig_interpolator import RuckigInterpolator


@dataclass
class RigPorts:
    """The rig's wiring in the diagram: where the action goes in and what comes out."""

    action_input: object  # InputPort of the action vector (action_dim)
    joint_state: object  # OutputPort [q, v] (2 action_dim)
    desired_state: object  # OutputPort of the commanded [q, v] (2 action_dim)
    interpolators: list  # one RuckigInterpolator per arm


class PandaRig:
    """One Franka Panda, welded at the world origin (robots/panda.py)."""

    name = "panda"
    action_dim = 8

    def __init__(self):
        from divla_drake.robots import panda

        self._panda = panda
        self.instances: tuple = ()

    @property
    def joint_names(self) -> list[str]:
        return list(self._panda.ARM_JOINTS) + ["gripper_width"]

    def add(self, plant, scenario=None) -> tuple:
        self.instances = (self._panda.add_panda(plant),)
        return self.instances

    def tcp_frames(self, plant) -> list:
        """The gripper's tool-centre frame (between the fingertips), one per arm."""
        return [plant.GetFrameByName(self._panda.TCP_FRAME, i) for i in self.instances]

    def action_limits(self) -> tuple[np.ndarray, np.ndarray]:
        lim = self._panda.PANDA_LIMITS
        return (np.append(lim.q_lower, 0.0), np.append(lim.q_upper, lim.gripper_max_width))

    def home_action(self) -> np.ndarray:
        return np.append(self._panda.Q_HOME, 0.08)

    def initial_action(self, q_arm=None) -> np.ndarray:
        q_arm = self._panda.Q_HOME if q_arm is None else np.asarray(q_arm, float)
        return np.append(q_arm, 0.08)

    def connect(self, builder, plant, scenario) -> RigPorts:
        (panda,) = self.instances
        to_width = builder.AddNamedSystem("joint_state_adapter", MatrixGain(_fingers_to_width()))
        builder.Connect(plant.get_state_output_port(panda), to_width.get_input_port())
        to_fingers = builder.AddNamedSystem("desired_state_adapter", MatrixGain(_width_to_fingers()))
        builder.Connect(to_fingers.get_output_port(), plant.get_desired_state_input_port(panda))
        lower, upper = self.action_limits()
        lim = self._panda.PANDA_LIMITS
        interpolator = builder.AddNamedSystem("interpolator", RuckigInterpolator(
            q_lower=lower, q_upper=upper,
            v_max=np.append(lim.v_max * scenario.velocity_scale, lim.gripper_v_max),
            a_max=np.append(lim.a_max * scenario.acceleration_scale, 1.0),
            j_max=np.append(lim.j_max * scenario.jerk_scale, 20.0),
            update_period=scenario.interpolator_period))
        builder.Connect(interpolator.get_output_port(), to_fingers.get_input_port())
        return RigPorts(interpolator.GetInputPort("target"), to_width.get_output_port(),
                        interpolator.get_output_port(), [interpolator])

    def set_positions(self, plant, plant_context, action: np.ndarray) -> None:
        self._panda.set_panda_positions(plant, plant_context, self.instances[0], action[:7], action[7])

    def split(self, action: np.ndarray) -> list[np.ndarray]:
        """The action's part for each interpolator."""
        return [np.asarray(action, float)]

    def make_kinematics(self):
        from divla_drake.kinematics import PandaKinematics

        return PandaKinematics()


def _fingers_to_width() -> np.ndarray:
    """(16 x 18): plant state [q7, f1, f2, v7, vf1, vf2] -> [q7, w, v7, w_dot], w = f1 + f2."""
    M = np.zeros((16, 18))
    for blk in range(2):
        r, c = 8 * blk, 9 * blk
        M[r:r + 7, c:c + 7] = np.eye(7)
        M[r + 7, c + 7] = M[r + 7, c + 8] = 1.0
    return M


def _width_to_fingers() -> np.ndarray:
    """(18 x 16): desired [q7, w, v7, w_dot] -> plant desired state, each finger at w / 2."""
    M = np.zeros((18, 16))
    for blk in range(2):
        r, c = 9 * blk, 8 * blk
        M[r:r + 7, c:c + 7] = np.eye(7)
        M[r + 7, c + 7] = M[r + 8, c + 7] = 0.5
    return M


@dataclass(frozen=True)
class BimanualKinematics:
    """What a bimanual expert needs: each arm's kinematics and base pose in the world."""

    arms: tuple  # (left, right) AlohaKinematics
    X_WB: tuple  # (left, right) RigidTransform of the arm bases


class AlohaRig:
    """The ALOHA pair of ViperX vx300s arms at gym-aloha's base poses (robots/aloha.py)."""

    name = "aloha"
    action_dim = 14
    SIDES = ("left", "right")

    def __init__(self):
        from divla_drake.robots import aloha

        self._aloha = aloha
        self.instances: tuple = ()
        self.X_WB = (aloha.X_W_LEFT, aloha.X_W_RIGHT)  # gym-aloha's base poses

    @property
    def joint_names(self) -> list[str]:
        return [f"{side}_{j}" for side in self.SIDES for j in self._aloha.ARM_JOINTS + ("opening",)]

    def add(self, plant, scenario=None) -> tuple:
        """Adds both arms; `scenario.aloha_base_x` (if given) sets how far apart they stand."""
        from pydrake.math import RigidTransform, RollPitchYaw

        a = self._aloha
        if scenario is not None:
            x = scenario.aloha_base_x
            self.X_WB = (RigidTransform([-x, 0.5, 0.0]), RigidTransform(RollPitchYaw(0.0, 0.0, np.pi), [x, 0.5, 0.0]))
        self.instances = a.add_aloha(plant, X_W_left=self.X_WB[0], X_W_right=self.X_WB[1])
        return self.instances

    def tcp_frames(self, plant) -> list:
        """Each arm's tool-centre frame (between the fingertips), left then right."""
        return [plant.GetFrameByName(self._aloha.TCP_FRAME, i) for i in self.instances]

    def _arm_limits(self) -> tuple[np.ndarray, np.ndarray]:
        lim = self._aloha.ALOHA_LIMITS
        return (np.append(lim.q_lower, lim.gripper_min_opening),
                np.append(lim.q_upper, lim.gripper_max_opening))

    def action_limits(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._arm_limits()
        return np.concatenate([lo, lo]), np.concatenate([hi, hi])

    def home_action(self) -> np.ndarray:
        return self._aloha.home_action()

    def initial_action(self, q_arm=None) -> np.ndarray:
        """q_arm: None (home), or the full 14-D action."""
        return self.home_action() if q_arm is None else np.asarray(q_arm, float).reshape(14)

    def connect(self, builder, plant, scenario) -> RigPorts:
        a = self._aloha
        n = a.N_ARM + 1  # 7 per arm
        m = a.aloha_action_adapters()
        # Observed: both arms' 16-D plant states -> [q14, v14].
        states = builder.AddNamedSystem("arm_state_mux", Multiplexer([2 * a.N_JOINTS] * 2))
        for k, inst in enumerate(self.instances):
            builder.Connect(plant.get_state_output_port(inst), states.get_input_port(k))
        to_obs = builder.AddNamedSystem("joint_state_adapter", MatrixGain(_aloha_state_to_obs(m.state_to_obs)))
        builder.Connect(states.get_output_port(), to_obs.get_input_port())
        # Commanded: the 14-D action split per arm, each through its own interpolator.
        demux = builder.AddNamedSystem("action_demux", Demultiplexer([n, n]))
        desired = builder.AddNamedSystem("desired_state_mux", Multiplexer([2 * n, 2 * n]))
        lo, hi = self._arm_limits()
        lim = a.ALOHA_LIMITS
        interpolators = []
        for k, (side, inst) in enumerate(zip(self.SIDES, self.instances)):
            interp = builder.AddNamedSystem(f"interpolator_{side}", RuckigInterpolator(
                q_lower=lo, q_upper=hi,
                v_max=np.append(lim.v_max * scenario.velocity_scale, lim.gripper_v_max),
                a_max=np.append(lim.a_max * scenario.acceleration_scale, lim.gripper_a_max),
                j_max=np.append(lim.j_max * scenario.jerk_scale, lim.gripper_j_max),
                update_period=scenario.interpolator_period))
            to_fingers = builder.AddNamedSystem(f"desired_state_adapter_{side}", MatrixGain(_opening_to_fingers()))
            builder.Connect(demux.get_output_port(k), interp.GetInputPort("target"))
            builder.Connect(interp.get_output_port(), to_fingers.get_input_port())
            builder.Connect(to_fingers.get_output_port(), plant.get_desired_state_input_port(inst))
            builder.Connect(interp.get_output_port(), desired.get_input_port(k))
            interpolators.append(interp)
        # [q_l, v_l, q_r, v_r] -> [q_l, q_r, v_l, v_r]
        reorder = builder.AddNamedSystem("desired_state_adapter", MatrixGain(_interleave(n)))
        builder.Connect(desired.get_output_port(), reorder.get_input_port())
        return RigPorts(demux.get_input_port(0), to_obs.get_output_port(), reorder.get_output_port(), interpolators)

    def set_positions(self, plant, plant_context, action: np.ndarray) -> None:
        for inst, part in zip(self.instances, self.split(action)):
            self._aloha.set_aloha_positions(plant, plant_context, inst, part[:6], part[6])

    def split(self, action: np.ndarray) -> list[np.ndarray]:
        action = np.asarray(action, float)
        return [action[:7], action[7:]]

    def make_kinematics(self) -> BimanualKinematics:
        from divla_drake.aloha_kinematics import AlohaKinematics

        kin = AlohaKinematics()  # both arms are the same model; it keeps no per-arm state
        return BimanualKinematics((kin, kin), tuple(self.X_WB))


def _aloha_state_to_obs(state_to_obs: np.ndarray) -> np.ndarray:
    """(28 x 32): [x_left (16), x_right (16)] -> [obs q (14), obs v (14)]; state_to_obs reads the
    positions, the same rows shifted by 8 columns per arm read the velocities."""
    M = np.zeros((28, 32))
    M[:14] = state_to_obs
    for arm in range(2):
        c = 16 * arm
        M[14:, c + 8:c + 16] = state_to_obs[:, c:c + 8]
    return M


def _opening_to_fingers() -> np.ndarray:
    """(16 x 14) per arm: interpolator [q6, w, v6, w_dot] -> desired [q6, w/2, -w/2, v6, ...]."""
    M = np.zeros((16, 14))
    for blk in range(2):
        r, c = 8 * blk, 7 * blk
        M[r:r + 6, c:c + 6] = np.eye(6)
        M[r + 6, c + 6], M[r + 7, c + 6] = 0.5, -0.5
    return M


def _interleave(n: int) -> np.ndarray:
    """(4n x 4n): [q_a, v_a, q_b, v_b] (n each) -> [q_a, q_b, v_a, v_b]."""
    M = np.zeros((4 * n, 4 * n))
    for k, src in enumerate((0, 2, 1, 3)):
        M[k * n:(k + 1) * n, src * n:(src + 1) * n] = np.eye(n)
    return M


RIGS = {"panda": PandaRig, "aloha": AlohaRig}


def make_rig(name: str):
    """A fresh rig for the scenario's `robot`."""
    if name not in RIGS:
        raise ValueError(f"unknown robot {name!r}; robots: {', '.join(RIGS)}")
    return RIGS[name]()

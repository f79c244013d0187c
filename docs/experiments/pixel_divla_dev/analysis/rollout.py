"""What the other scripts here share: a recorded episode's arrays and its gripper closes."""
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from divla_drake.kinematics import PandaKinematics
from divla_drake.systems.mcap_recorder import read_episode

CLOSED_BELOW_M = 0.03  # a close: the commanded width falls below this after being above it
SETTLE_S = 0.3  # the fingers meet about this long after the command
KIN = PandaKinematics()


@dataclass
class Close:
    t: float  # when the close was commanded
    k: int  # its row of the recorded actions
    j: int  # the joint-state row SETTLE_S later
    i: int  # the object-pose row SETTLE_S later
    tcp: np.ndarray  # (3,) measured tool point SETTLE_S later
    nearest: int  # the object nearest to it in xy


class Rollout:
    """One recorded episode (``eval --record`` or ``collect``): joint states, actions, object
    positions, reasoning."""

    def __init__(self, path):
        ep = read_episode(path, images=False)
        self.file = Path(path).name
        self.t_js, self.q = ep["joint_state"]["t"], ep["joint_state"]["position"]
        self.act_t, self.act = ep["action"]["t"], ep["action"]["action"]
        self.op_t, self.names = ep["object_poses"]["t"], ep["object_poses"]["names"]
        self.xyz = ep["object_poses"]["poses"][:, :, :3]
        self.reasoning = ep["reasoning"]

    def closes(self, min_gap_s: float = 0.0) -> list[Close]:
        """Every close, or with ``min_gap_s`` only those that long after the previous one kept."""
        is_open = self.act[:, 7] > CLOSED_BELOW_M
        out, last = [], -np.inf
        for k in range(1, len(self.act)):
            if is_open[k - 1] and not is_open[k] and self.act_t[k] - last > min_gap_s:
                t = float(self.act_t[k])
                last = t
                j = min(np.searchsorted(self.t_js, t + SETTLE_S), len(self.t_js) - 1)
                i = min(np.searchsorted(self.op_t, t + SETTLE_S), len(self.op_t) - 1)
                tcp = KIN.fk(self.q[j, :7])[:3, 3]
                nearest = int(np.argmin(np.linalg.norm(self.xyz[i, :, :2] - tcp[:2], axis=1)))
                out.append(Close(t, k, int(j), int(i), tcp, nearest))
        return out

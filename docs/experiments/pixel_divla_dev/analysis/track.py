"""Commanded vs actual TCP at each close: is the miss in the commands or in the tracking?"""
import sys

import numpy as np

from divla_drake.kinematics import PandaKinematics
from divla_drake.systems.mcap_recorder import read_episode

kin = PandaKinematics()
for path in sys.argv[1:]:
    ep = read_episode(path, images=False)
    t_js, q = ep["joint_state"]["t"], ep["joint_state"]["position"]
    act_t, act = ep["action"]["t"], ep["action"]["action"]
    op_t, xyz = ep["object_poses"]["t"], ep["object_poses"]["poses"][:, :, :3]
    is_open = act[:, 7] > 0.03
    for k in range(1, len(act)):
        if is_open[k - 1] and not is_open[k]:
            t = act_t[k]
            j = min(np.searchsorted(t_js, t + 0.3), len(t_js) - 1)
            i = min(np.searchsorted(op_t, t + 0.3), len(op_t) - 1)
            p = kin.fk(q[j, :7])[:3, 3]
            c = kin.fk(act[k, :7])[:3, 3]
            d = np.linalg.norm(xyz[i, :, :2] - p[:2], axis=1)
            n = int(np.argmin(d))
            print(path.split("/")[-1], f"t={t:5.1f} actual-object {100*(p[:2]-xyz[i,n,:2])} commanded-object {100*(c[:2]-xyz[i,n,:2])} cmd z-obj {100*(c[2]-xyz[i,n,2]):.1f}")

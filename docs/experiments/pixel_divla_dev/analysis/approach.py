"""Along a rollout, before each close: TCP xy distance to the object it closes nearest to, and the
TCP height, at fixed times before the close. Shows whether the approach converges or drifts."""
import sys

import numpy as np

from divla_drake.kinematics import PandaKinematics
from divla_drake.systems.mcap_recorder import read_episode

kin = PandaKinematics()
lags = (-4.0, -3.0, -2.0, -1.5, -1.0, -0.5, 0.0, 0.3)
table = []
for path in sys.argv[1:]:
    ep = read_episode(path, images=False)
    t_js, q = ep["joint_state"]["t"], ep["joint_state"]["position"]
    act_t, act = ep["action"]["t"], ep["action"]["action"]
    op_t, xyz = ep["object_poses"]["t"], ep["object_poses"]["poses"][:, :, :3]
    tcp = np.array([kin.fk(row[:7])[:3, 3] for row in q])
    is_open = act[:, 7] > 0.03
    last_close = -10
    for k in range(1, len(act)):
        if is_open[k - 1] and not is_open[k] and act_t[k] - last_close > 3:
            t = act_t[k]
            last_close = t
            j = min(np.searchsorted(t_js, t + 0.3), len(t_js) - 1)
            i = min(np.searchsorted(op_t, t + 0.3), len(op_t) - 1)
            n = int(np.argmin(np.linalg.norm(xyz[i, :, :2] - tcp[j, :2], axis=1)))
            row = []
            for lag in lags:
                jj = int(np.clip(np.searchsorted(t_js, t + lag), 0, len(t_js) - 1))
                ii = int(np.clip(np.searchsorted(op_t, t + lag), 0, len(op_t) - 1))
                row.append((100 * np.linalg.norm(tcp[jj, :2] - xyz[ii, n, :2]), 100 * (tcp[jj, 2] - xyz[ii, n, 2])))
            table.append(row)
            print(path.split("/")[-1], f"t={t:5.1f}", " ".join(f"{d:5.1f}/{z:4.1f}" for d, z in row))
a = np.array(table)
print("lags", lags)
print("median xy cm ", " ".join(f"{v:5.1f}" for v in np.median(a[:, :, 0], axis=0)))
print("median z cm  ", " ".join(f"{v:5.1f}" for v in np.median(a[:, :, 1], axis=0)))

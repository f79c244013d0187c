"""At each close: is the xy miss pointed at another object (a blend of two), and how far?"""
import sys

import numpy as np

from divla_drake.kinematics import PandaKinematics
from divla_drake.systems.mcap_recorder import read_episode

kin = PandaKinematics()
cos_all, frac_all = [], []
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
            p = kin.fk(q[j, :7])[:3, 3][:2]
            d = np.linalg.norm(xyz[i, :, :2] - p, axis=1)
            n = int(np.argmin(d))
            if d[n] > 0.2 or len(d) < 2:
                continue
            miss = p - xyz[i, n, :2]
            others = [m for m in range(len(d)) if m != n]
            o = min(others, key=lambda m: np.linalg.norm(xyz[i, m, :2] - xyz[i, n, :2]))
            to_other = xyz[i, o, :2] - xyz[i, n, :2]
            cos = float(miss @ to_other / (np.linalg.norm(miss) * np.linalg.norm(to_other) + 1e-9))
            frac = float(miss @ to_other / (to_other @ to_other))
            cos_all.append(cos)
            frac_all.append(frac)
            print(path.split("/")[-1], f"t={t:5.1f} miss {100*np.linalg.norm(miss):4.1f} cm  other at "
                  f"{100*np.linalg.norm(to_other):4.1f} cm  cos {cos:+.2f}  along {frac:+.2f}  miss xy {100*miss[0]:+.1f},{100*miss[1]:+.1f}")
print(f"median cos toward the nearest other object {np.median(cos_all):+.2f}, median share of the way {np.median(frac_all):+.2f}, n={len(cos_all)}")

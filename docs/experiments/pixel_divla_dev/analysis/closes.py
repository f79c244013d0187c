"""Where does a policy close its gripper along its own rollouts? For each close (commanded width
drops below 3 cm after being open), the TCP's xy / z distance to the nearest object, whether that
object is then lifted 4 cm, and the phrase at that moment. Usage: closes.py MCAP..."""
import json
import sys

import numpy as np

from divla_drake.kinematics import PandaKinematics
from divla_drake.systems.mcap_recorder import read_episode

kin = PandaKinematics()
rows = []
for path in sys.argv[1:]:
    ep = read_episode(path, images=False)
    js = ep["joint_state"]
    t_js = js["t"]
    q = js["position"]
    act_t, act = ep["action"]["t"], ep["action"]["action"]
    op = ep["object_poses"]
    op_t, names, xyz = op["t"], op["names"], op["poses"][:, :, :3]
    reasoning = ep["reasoning"]
    width = act[:, 7]
    is_open = width > 0.03
    for k in range(1, len(width)):
        if is_open[k - 1] and not is_open[k]:
            t = act_t[k]
            # the close is executed over the next ~0.3 s: TCP where the fingers meet
            j = min(np.searchsorted(t_js, t + 0.3), len(t_js) - 1)
            p = kin.fk(q[j, :7])[:3, 3]
            i = min(np.searchsorted(op_t, t + 0.3), len(op_t) - 1)
            d = xyz[i] - p
            n = int(np.argmin(np.linalg.norm(d[:, :2], axis=1)))
            later = op_t <= t + 2.0
            lifted = bool(np.max(xyz[later][:, n, 2]) > xyz[i, n, 2] + 0.04)
            phrase = [r for r in reasoning if r[0] <= t]
            rows.append(dict(file=path.split("/")[-1], t=round(float(t), 1), nearest=names[n],
                             dxy_cm=round(100 * float(np.linalg.norm(d[n, :2])), 1),
                             dz_cm=round(100 * float(p[2] - xyz[i, n, 2]), 1), lifted=lifted,
                             phrase=phrase[-1][1] if phrase else ""))
for r in rows:
    print(json.dumps(r))
d = np.array([r["dxy_cm"] for r in rows])
print(f"closes {len(rows)}, median xy miss {np.median(d):.1f} cm, within 1.5 cm {np.mean(d <= 1.5):.0%}, "
      f"lifted {np.mean([r['lifted'] for r in rows]):.0%}")

"""At which yaw does a policy close on an object it reached? For each close (rollout.py) within
2 cm (xy) of the nearest object: the tool's yaw less the object's, folded to [-90, 90) degrees
(the expert grasps at 0), and whether the object is then lifted 4 cm. Usage: grasp_yaw.py MCAP..."""
import sys

import numpy as np
from rollout import KIN, Rollout

from divla_drake.perception.geometry import quat_to_matrix
from divla_drake.systems.mcap_recorder import read_episode

rows = []
for path in sys.argv[1:]:
    ro = Rollout(path)
    quat = read_episode(path, images=False)["object_poses"]["poses"][:, :, 3:]
    for c in ro.closes():
        n, i = c.nearest, c.i
        if np.linalg.norm(ro.xyz[i, n, :2] - c.tcp[:2]) > 0.02:
            continue
        R, R_o = KIN.fk(ro.q[c.j, :7])[:3, :3], quat_to_matrix(quat[i, n][None])[0]
        err = (np.degrees(np.arctan2(R[1, 0], R[0, 0]) - np.arctan2(R_o[1, 0], R_o[0, 0])) + 90) % 180 - 90
        lifted = bool(np.max(ro.xyz[ro.op_t <= c.t + 2.0][:, n, 2]) > ro.xyz[i, n, 2] + 0.04)
        rows.append((ro.file, ro.names[n], float(err), lifted))
for f, name, err, lifted in rows:
    print(f"{f} {name}: yaw error {err:+.0f} deg, lifted {lifted}")
e = np.abs([r[2] for r in rows])
print(f"closes within 2 cm: {len(rows)}, median |yaw error| {np.median(e):.0f} deg, within 15 deg {np.mean(e <= 15):.0%}, "
      f"lifted {np.mean([r[3] for r in rows]):.0%}")

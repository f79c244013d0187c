"""Along a rollout, before each close (at least 3 s after the previous one): TCP xy distance to
the object it closes nearest to, and the TCP height, at fixed times before the close. Shows
whether the approach converges or drifts. Usage: approach.py MCAP..."""
import sys

import numpy as np
from rollout import KIN, Rollout

lags = (-4.0, -3.0, -2.0, -1.5, -1.0, -0.5, 0.0, 0.3)
table = []
for path in sys.argv[1:]:
    ro = Rollout(path)
    tcp = np.array([KIN.fk(row[:7])[:3, 3] for row in ro.q])
    for c in ro.closes(min_gap_s=3.0):
        row = []
        for lag in lags:
            jj = int(np.clip(np.searchsorted(ro.t_js, c.t + lag), 0, len(ro.t_js) - 1))
            ii = int(np.clip(np.searchsorted(ro.op_t, c.t + lag), 0, len(ro.op_t) - 1))
            obj = ro.xyz[ii, c.nearest]
            row.append((100 * np.linalg.norm(tcp[jj, :2] - obj[:2]), 100 * (tcp[jj, 2] - obj[2])))
        table.append(row)
        print(ro.file, f"t={c.t:5.1f}", " ".join(f"{d:5.1f}/{z:4.1f}" for d, z in row))
a = np.array(table)
print("lags", lags)
print("median xy cm ", " ".join(f"{v:5.1f}" for v in np.median(a[:, :, 0], axis=0)))
print("median z cm  ", " ".join(f"{v:5.1f}" for v in np.median(a[:, :, 1], axis=0)))

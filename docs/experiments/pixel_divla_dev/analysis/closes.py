"""Where does a policy close its gripper along its own rollouts? For each close (rollout.py), the
TCP's xy / z distance to the nearest object, whether that object is then lifted 4 cm, and the
phrase at that moment. Usage: closes.py MCAP..."""
import json
import sys

import numpy as np
from rollout import Rollout

rows = []
for path in sys.argv[1:]:
    ro = Rollout(path)
    for c in ro.closes():
        n, i = c.nearest, c.i
        d = ro.xyz[i, n] - c.tcp
        lifted = bool(np.max(ro.xyz[ro.op_t <= c.t + 2.0][:, n, 2]) > ro.xyz[i, n, 2] + 0.04)
        phrase = [r for r in ro.reasoning if r[0] <= c.t]
        rows.append(dict(file=ro.file, t=round(c.t, 1), nearest=ro.names[n],
                         dxy_cm=round(100 * float(np.linalg.norm(d[:2])), 1),
                         dz_cm=round(100 * float(c.tcp[2] - ro.xyz[i, n, 2]), 1), lifted=lifted,
                         phrase=phrase[-1][1] if phrase else ""))
for r in rows:
    print(json.dumps(r))
d = np.array([r["dxy_cm"] for r in rows])
print(f"closes {len(rows)}, median xy miss {np.median(d):.1f} cm, within 1.5 cm {np.mean(d <= 1.5):.0%}, "
      f"lifted {np.mean([r['lifted'] for r in rows]):.0%}")

"""At each close (rollout.py): is the xy miss pointed at another object (a blend of two), and how
far? Usage: miss_dir.py MCAP..."""
import sys

import numpy as np
from rollout import Rollout

cos_all, frac_all = [], []
for path in sys.argv[1:]:
    ro = Rollout(path)
    for c in ro.closes():
        xy, p, n = ro.xyz[c.i, :, :2], c.tcp[:2], c.nearest
        if np.linalg.norm(xy[n] - p) > 0.2 or len(xy) < 2:
            continue
        miss = p - xy[n]
        o = min((m for m in range(len(xy)) if m != n), key=lambda m: np.linalg.norm(xy[m] - xy[n]))
        to_other = xy[o] - xy[n]
        cos = float(miss @ to_other / (np.linalg.norm(miss) * np.linalg.norm(to_other) + 1e-9))
        frac = float(miss @ to_other / (to_other @ to_other))
        cos_all.append(cos)
        frac_all.append(frac)
        print(ro.file, f"t={c.t:5.1f} miss {100*np.linalg.norm(miss):4.1f} cm  other at "
              f"{100*np.linalg.norm(to_other):4.1f} cm  cos {cos:+.2f}  along {frac:+.2f}  miss xy {100*miss[0]:+.1f},{100*miss[1]:+.1f}")
print(f"median cos toward the nearest other object {np.median(cos_all):+.2f}, median share of the way {np.median(frac_all):+.2f}, n={len(cos_all)}")

"""Commanded vs measured TCP at each close (rollout.py): is the miss in the commands or in the
tracking? Usage: track.py MCAP..."""
import sys

from rollout import KIN, Rollout

for path in sys.argv[1:]:
    ro = Rollout(path)
    for c in ro.closes():
        obj = ro.xyz[c.i, c.nearest]
        cmd = KIN.fk(ro.act[c.k, :7])[:3, 3]
        print(ro.file, f"t={c.t:5.1f} actual-object {100*(c.tcp[:2]-obj[:2])} commanded-object {100*(cmd[:2]-obj[:2])} cmd z-obj {100*(cmd[2]-obj[2]):.1f}")

"""The swap intervention of paper §4.4: the object in the gripper is replaced mid-transport.

`eval sorting --intervene swap` adds reserve objects, parked on a hidden shelf beside the table
and out of play (the monitor's "absent"). The first time an object is carried towards its place
(8 cm above its start and 5 cm away from it sideways, between the fingers),
`SwapIntervention.step` swaps it for a reserve object of another category: the reserve takes the carried object's pose and velocity, with its own grasp
point where the carried one's was, and the carried object goes to the shelf. Only a reserve no
wider than the current finger gap is used, so the fingers close on it instead of starting
inside it; when none fits (a hex key is too thin for every other category), that object is
skipped and the next carried one is tried. The record says whether the reasoning then named the new object and where it ended.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from divla_drake.objects import BY_NAME, CATEGORY_NAMES
from divla_drake.robots.panda import TCP_FRAME
from divla_drake.scene.layout import PlacedObject
from divla_drake.scene.table import add_fixed_box
from divla_drake.sorting_scene import add_sorting_object

INTERVENTIONS = ("swap",)
# Narrow members of two categories: one of them fits the finger gap of every other category
# except the hex keys and the yellow car itself (widths at the grasp: yellow car 4.2 cm, bunny
# 4.3 cm, other cars and stuffed toys 4.5-4.7 cm, gloves 7.6-7.8 cm with the thumb).
RESERVE = ("yellow_toy_car", "pink_bunny")
NAMES_WITHIN_S = 1.0  # sim seconds after the swap in which the reasoning should name the new object
SHELF_Y = 1.05  # beyond the table's edge (0.75) and outside the external cameras' views
CARRY_LIFT = 0.08
CARRY_AWAY = 0.05  # sideways from its start: in transport, past the grasp check
HOLD_DISTANCE = 0.06  # object origin to TCP, m


def add_swap_reserve(plant, scenario) -> list[tuple[object, PlacedObject]]:
    """Adds the reserve objects on their shelf (before Finalize); returns (body, placement)."""
    from divla_drake.scene.table import contact_properties

    props = contact_properties(scenario, stiffness=1e5)
    add_fixed_box(plant, "reserve_shelf", (0.5, 0.2, 0.04), (0.45, SHELF_Y, -0.02), (0.4, 0.4, 0.4, 1.0), props)
    out = []
    for k, name in enumerate(RESERVE):
        placed = PlacedObject(BY_NAME[name], f"reserve_{name}", (0.32 + 0.25 * k, SHELF_Y, 0.001), 0.0)
        out.append((add_sorting_object(plant, placed, scenario), placed))  # on feet, like the layout's
    return out


def grasp_width(spec) -> float:
    """Width of the object across the fingers at its grasp point (collision boxes, local y)."""
    gx = spec.grasp_xyz[0]
    widths = [p.size[1] + 2 * abs(p.xyz[1]) for p in spec.parts
              if p.collide and p.shape == "box" and abs(p.xyz[0] - gx) <= p.size[0] / 2]
    return max(widths) if widths else float("inf")


@dataclass
class SwapIntervention:
    """Watches the carried object and swaps it once; call `step` between simulator advances."""

    station: object
    done: bool = False
    record: dict | None = None
    skipped: list = None  # carried objects that no reserve fitted
    released_at: float | None = None  # when the swapped-in object left the fingers

    def step(self, context) -> None:
        if self.done:
            if self.released_at is None and self.record.get("swapped"):
                self._watch_release(context)
            return
        st = self.station
        plant, ctx = st.plant, st.plant.GetMyMutableContextFromRoot(context)
        # State reads only: classifying every object each tick is the monitor's job, not this one's.
        monitor_ctx = st.monitor.GetMyContextFromRoot(context)
        active = st.monitor.is_active(monitor_ctx)
        n_play = len(st.layout.objects)
        start = st.monitor.start_positions(monitor_ctx)
        X_WT = plant.CalcRelativeTransform(ctx, plant.world_frame(), plant.GetFrameByName(TCP_FRAME))
        q = plant.GetPositions(ctx, st.panda)
        gap = float(q[7] + q[8])
        for i in range(n_play):
            body = st.object_bodies[i]
            X_WA = plant.EvalBodyPoseInWorld(ctx, body)
            p = X_WA.translation()
            held = (p[2] > start[i, 2] + CARRY_LIFT and np.linalg.norm(p[:2] - start[i, :2]) > CARRY_AWAY
                    and np.linalg.norm(p - X_WT.translation()) < HOLD_DISTANCE and gap > 0.003)
            if not active[i] or not held or i in (self.skipped or []):
                continue
            self._swap(context, i, X_WA, gap)
            return

    def _watch_release(self, context) -> None:
        st = self.station
        plant, ctx = st.plant, st.plant.GetMyContextFromRoot(context)
        X_WT = plant.CalcRelativeTransform(ctx, plant.world_frame(), plant.GetFrameByName(TCP_FRAME))
        p = plant.EvalBodyPoseInWorld(ctx, st.object_bodies[self.record["body_index"]]).translation()
        if np.linalg.norm(p - X_WT.translation()) > 1.5 * HOLD_DISTANCE:
            self.released_at = round(context.get_time(), 3)

    def _swap(self, context, i: int, X_WA, gap: float) -> None:
        from pydrake.math import RigidTransform

        st = self.station
        plant, ctx = st.plant, st.plant.GetMyMutableContextFromRoot(context)
        a = st.layout.objects[i]
        base = {"time": round(context.get_time(), 3), "held": a.spec.name, "held_category": a.spec.category,
                "finger_gap": round(gap, 4), "reasoning_before": st.diagram.GetOutputPort("reasoning").Eval(context)}
        fits = [(grasp_width(placed.spec), k, body, placed) for k, (body, placed) in enumerate(st.reserve)
                if placed.spec.category != a.spec.category and grasp_width(placed.spec) <= gap + 1e-3]
        if not fits:
            self.skipped = (self.skipped or []) + [i]
            self.record = {**base, "swapped": False,
                           "why": f"no reserve object of another category fits a {100 * gap:.1f} cm finger gap"}
            return
        _, k, body_b, b = max(fits, key=lambda f: f[0])  # the widest that fits: the shortest close
        self.done = True
        # B's grasp point goes where A's was, in A's orientation: the fingers close on B's grasp.
        X_AG = RigidTransform(np.asarray(a.spec.grasp_xyz, float))
        X_BG = RigidTransform(np.asarray(b.spec.grasp_xyz, float))
        X_WB = X_WA @ X_AG @ X_BG.inverse()
        V = plant.EvalBodySpatialVelocityInWorld(ctx, st.object_bodies[i])
        plant.SetFreeBodyPose(ctx, body_b, X_WB)
        plant.SetFreeBodySpatialVelocity(ctx, body_b, V)
        plant.SetFreeBodyPose(ctx, st.object_bodies[i], RigidTransform(np.asarray(b.xyz, float)))
        from pydrake.multibody.math import SpatialVelocity

        plant.SetFreeBodySpatialVelocity(ctx, st.object_bodies[i], SpatialVelocity(np.zeros(6)))
        monitor_ctx = st.monitor.GetMyMutableContextFromRoot(context)
        n_play = len(st.layout.objects)
        st.monitor.set_active(monitor_ctx, i, False)
        st.monitor.set_active(monitor_ctx, n_play + k, True, lifted=True)
        self.record = {**base, "swapped": True, "new": b.spec.name, "new_category": b.spec.category,
                       "new_display": b.spec.display, "body_index": n_play + k}

    def finish(self, trace: list, outcomes: list[str], region_of_new) -> dict | None:
        """Completes the record from the episode's reasoning trace and outcomes."""
        if self.record is None:
            return {"swapped": False, "why": "no object was carried"}
        rec = dict(self.record)
        if not rec["swapped"]:
            return rec
        # The reasoning while the new object is in the hand: from the swap until it is let go.
        end = self.released_at if self.released_at is not None else float("inf")
        after = [text for t, text in trace if rec["time"] <= t <= end]
        words = (rec["new_display"], CATEGORY_NAMES[rec["new_category"]])
        rec["released_at"] = self.released_at
        rec["reasoning_while_held"] = after
        rec["reasoning_names_new_object"] = any(w in text for text in after for w in words)
        # Paper §4.4 / issue #36: does the reasoning catch up within a second of the swap?
        soon = [text for t, text in trace if rec["time"] <= t <= min(end, rec["time"] + NAMES_WITHIN_S)]
        rec["names_new_within_1s"] = any(w in text for text in soon for w in words)
        # Any change counts here; naming the new object or its category is paper §4.4's finding.
        rec["reasoning_changed"] = any(text != rec["reasoning_before"] for text in after)
        rec["new_outcome"] = outcomes[rec["body_index"]]
        rec["new_ended_in"] = region_of_new
        return rec


def summarize_swaps(records) -> dict:
    """Counts over episodes: swaps done, reasoning that named the new object, where it ended."""
    swaps = [r["intervention"] for r in records if r.get("intervention", {}).get("swapped")]
    ended: dict[str, int] = {}
    for s in swaps:
        key = ("own sector" if s["new_ended_in"] == s["new_category"] else
               "held object's sector" if s["new_ended_in"] == s["held_category"] else
               "other sector" if s["new_ended_in"] else s["new_outcome"])
        ended[key] = ended.get(key, 0) + 1
    return {"episodes": len(records), "swapped": len(swaps),
            "reasoning_changed": sum(s["reasoning_changed"] for s in swaps),
            "reasoning_names_new_object": sum(s["reasoning_names_new_object"] for s in swaps),
            "names_new_within_1s": sum(bool(s.get("names_new_within_1s")) for s in swaps),
            "new_object_ended": ended}


def format_swaps(summary: dict) -> str:
    n = summary["swapped"]
    ended = ", ".join(f"{k}: {v}" for k, v in sorted(summary["new_object_ended"].items())) or "-"
    return (f"swap intervention: {n} of {summary['episodes']} episodes swapped; reasoning changed in "
            f"{summary['reasoning_changed']}, named the new object or its category in "
            f"{summary['reasoning_names_new_object']} (within 1 s: {summary['names_new_within_1s']}); "
            f"the new object ended in: {ended}")

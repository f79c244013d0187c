"""Object sets of the paper's other experiments: zero-shot bin picking (§4.5) and novel
instructions (§4.6, Table 3).

`bin_picking_objects()` enumerates 102 objects from 12 shape families of this module's own
generators, with this module's own palette, so none of them shares a generator, an exact colour
or a (family, colour) pair with the sorting library (divla_drake.objects.LIBRARY): they are
unseen by construction. Sizes (largest extent of the visual bounding box, patterns included) run
from 2.0 to 12.0 cm (blocks 2-9, cylinders 2.2-6, rods 4-12, dumbbells 6-12 cm, ...), masses
from 0.02 to 0.09 kg. A fixed seed gives the same objects on every call and machine.

Conventions follow divla_drake.objects: collision geometry is unrotated boxes only (with corner
pads, see _with_pads; transparent under round visuals), round parts and patterns are visual
only, the frame origin is on the table under the object's centre, and the gripper closes along
the object's y axis, whose extent at the grasp is 1.2 to 6.0 cm.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from divla_drake.objects import ObjectSpec, Part, Rgba

# Names are the VQA answers; no rgba equals any colour of the sorting library.
PALETTE: dict[str, Rgba] = {
    "red": (0.80, 0.12, 0.14, 1.0), "orange": (0.98, 0.55, 0.15, 1.0),
    "yellow": (0.98, 0.88, 0.20, 1.0), "lime": (0.60, 0.85, 0.20, 1.0),
    "green": (0.10, 0.50, 0.25, 1.0), "teal": (0.05, 0.55, 0.55, 1.0),
    "cyan": (0.30, 0.80, 0.90, 1.0), "blue": (0.15, 0.25, 0.70, 1.0),
    "navy": (0.08, 0.12, 0.40, 1.0), "purple": (0.45, 0.25, 0.70, 1.0),
    "magenta": (0.85, 0.20, 0.60, 1.0), "pink": (0.98, 0.70, 0.78, 1.0),
    "brown": (0.45, 0.28, 0.15, 1.0), "beige": (0.90, 0.82, 0.65, 1.0),
    "white": (0.97, 0.97, 0.97, 1.0), "grey": (0.60, 0.60, 0.62, 1.0),
    "black": (0.05, 0.05, 0.05, 1.0),
}
PATTERNS: tuple[str, ...] = ("plain", "striped", "two_tone", "dotted", "checker")
PATTERN_WORDS = {"plain": "", "striped": "striped", "two_tone": "two-tone", "dotted": "dotted",
                 "checker": "checkered"}
N_BIN_PICKING = 102
SEED = 405  # paper §4.5
DENSITY = 400.0  # kg/m^3 over the collision volume: light plastic or foam
E = 0.0008  # how far pattern parts stand proud of the surface they decorate
HALF_PI = float(np.pi / 2)


def _r(x) -> float:  # 0.1 mm grid: the same reprs and hashes on every machine
    return round(float(x), 4)


def _q(x) -> float:  # 0.2 mm grid for sampled sizes, so centres (halves) fall on the 0.1 mm one
    return round(float(x) * 5000) / 5000


def _box(size, xyz, rgba, collide=True, rpy=(0.0, 0.0, 0.0)) -> Part:
    return Part("box", tuple(_r(s) for s in size), tuple(_r(v) for v in xyz), rgba,
                rpy=rpy, collide=collide)


def _hidden(rgba: Rgba) -> Rgba:
    # scene.layout.add_object draws every part, collision boxes too: under a round visual the
    # box is made fully transparent, so the object looks round (VTK and Meshcat honour alpha).
    return (*rgba[:3], 0.0)


def _grasp_z(top: float) -> float:
    return _r(np.clip(0.5 * top, 0.004, 0.035))


# Shape families. Each takes the target length s (along x, the largest extent), an rng and a
# colour, and returns (parts, canvases, grasp). A canvas is the surface a pattern decorates:
# ("box", centre, size) or ("cyl_z" | "cyl_x", centre, (radius, length)).


def _block(s, rng, c):
    w = _q(np.clip(rng.uniform(0.45, 0.8) * s, 0.013, 0.06))
    h = _q(np.clip(rng.uniform(0.35, 0.7) * s, 0.01, 0.05))
    parts = [_box((s, w, h), (0, 0, h / 2), c)]
    return parts, [("box", (0, 0, h / 2), (s, w, h))], (0.0, 0.0, _grasp_z(h))


def _cylinder(s, rng, c):
    # Upright; the collision box's side (1.8 r) sits between the inscribed and the outer square.
    if rng.uniform() < 0.5:
        d, h = min(s, 0.06), _q(max(rng.uniform(0.4, 1.0) * s, 0.01))
    else:
        d, h = _q(max(rng.uniform(0.6, 1.0) * s, 0.015)), s
    r = _r(d / 2)
    parts = [Part("cylinder", (r, _r(h)), (0.0, 0.0, _r(h / 2)), c, collide=False),
             _box((1.8 * r, 1.8 * r, h), (0, 0, h / 2), _hidden(c))]
    return parts, [("cyl_z", (0, 0, h / 2), (r, h))], (0.0, 0.0, _grasp_z(h))


def _rod(s, rng, c):
    # Lying along x: a box under a round visual cannot roll away.
    d = _q(np.clip(rng.uniform(0.18, 0.35) * s, 0.014, 0.04))
    r = _r(d / 2)
    parts = [Part("cylinder", (r, _r(s)), (0.0, 0.0, r), c, rpy=(0.0, HALF_PI, 0.0), collide=False),
             _box((s, 1.8 * r, 2 * r), (0, 0, r), _hidden(c))]
    return parts, [("cyl_x", (0, 0, r), (r, s))], (0.0, 0.0, _grasp_z(2 * r))


def _bar_dims(s, rng):
    t = _q(np.clip(rng.uniform(0.25, 0.4) * s, 0.013, 0.03))
    a = _q(np.clip(rng.uniform(0.45, 0.75) * s, 2 * t, 0.06))
    h = _q(np.clip(rng.uniform(0.25, 0.45) * s, 0.01, 0.035))
    return t, a, h


def _l_shape(s, rng, c, *, u=False):
    # A long arm along x with a short arm along y at one end (L) or at both (U).
    t, a, h = _bar_dims(s, rng)
    y0 = -a / 2 + t / 2
    parts = [_box((s, t, h), (0, y0, h / 2), c)]
    parts += [_box((t, a - t, h), (sx * (s / 2 - t / 2), t / 2, h / 2), c)
              for sx in ((-1, 1) if u else (1,))]
    # Grasp the long arm midway along its free part, away from the short arms.
    return parts, [("box", (0, y0, h / 2), (s, t, h))], (0.0 if u else -t / 2, _r(y0), _grasp_z(h))


def _u_shape(s, rng, c):
    return _l_shape(s, rng, c, u=True)


def _t_shape(s, rng, c):
    t, a, h = _bar_dims(s, rng)
    parts = [_box((s - t, t, h), (-t / 2, 0, h / 2), c),
             _box((t, a, h), (s / 2 - t / 2, 0, h / 2), c)]
    return parts, [("box", (-t / 2, 0, h / 2), (s - t, t, h))], (_r(-t / 2), 0.0, _grasp_z(h))


def _cross(s, rng, c):
    t, a, h = _bar_dims(s, rng)
    a = _q(min(max(a, 2.2 * t), 0.06))
    parts = [_box((s, t, h), (0, 0, h / 2), c), _box((t, a, h), (0, 0, h / 2), c)]
    return parts, [("box", (0, 0, h / 2), (s, t, h))], (_r(-(s + t) / 4), 0.0, _grasp_z(h))


def _frame(s, rng, c):
    w = _q(np.clip(rng.uniform(0.5, 0.8) * s, 0.03, 0.06))  # 3 cm at least, so the hole shows
    t = _q(np.clip(rng.uniform(0.18, 0.25) * w, 0.008, 0.015))
    h = _q(np.clip(rng.uniform(0.15, 0.3) * s, 0.01, 0.025))
    yb = w / 2 - t / 2
    parts = [_box((s, t, h), (0, sy * yb, h / 2), c) for sy in (-1, 1)]
    parts += [_box((t, w - 2 * t, h), (sx * (s / 2 - t / 2), 0, h / 2), c) for sx in (-1, 1)]
    canvases = [("box", (0, sy * yb, h / 2), (s, t, h)) for sy in (-1, 1)]
    # The fingers close on the outside of both long bars (the hole is in between).
    return parts, canvases, (0.0, 0.0, _grasp_z(h))


def _stack(s, rng, c):
    # Tiers shrink by 22% each; the top tier stays wider than the 1.2 cm grasp minimum.
    w = _q(np.clip(rng.uniform(0.5, 0.9) * s, 0.017, 0.06))
    n = 2 if s < 0.05 else 3
    parts, z, canvases = [], 0.0, []
    for k in range(n):
        f = 1.0 - 0.22 * k
        h = _q(np.clip(rng.uniform(0.15, 0.3) * s, 0.007, 0.02))
        parts.append(_box((s * f, w * f, h), (0, 0, z + h / 2), c))
        canvases.append(("box", (0, 0, z + h / 2), (s * f, w * f, h)))
        z += h
    return parts, canvases[-1:], (0.0, 0.0, _grasp_z(parts[0].size[2] + parts[1].size[2]))


def _step(s, rng, c):
    w = _q(np.clip(rng.uniform(0.4, 0.8) * s, 0.013, 0.06))
    n = 2 if s < 0.05 else 3
    dh = _q(np.clip(rng.uniform(0.12, 0.22) * s, 0.006, 0.015)) / 2  # heights 2 dh, 4 dh, ...
    seg = s / n
    parts = [_box((seg, w, 2 * dh * (k + 1)), (-s / 2 + seg * (k + 0.5), 0, dh * (k + 1)), c)
             for k in range(n)]
    top = parts[-1]
    # Grasp the tallest step: the fingers then close where the object is thickest.
    return parts, [("box", top.xyz, top.size)], (top.xyz[0], 0.0, _grasp_z(top.size[2]))


def _dumbbell(s, rng, c):
    # The bar stays at least 2.2 cm long, so the fingers grip it clear of the ends.
    rad = _q(min(np.clip(rng.uniform(0.16, 0.22) * s, 0.009, 0.024), (s - 0.022) / 4))
    rb = _q(max(rng.uniform(0.3, 0.45) * rad, 0.0068))
    lb = s - 4 * rad
    parts = [Part("cylinder", (_r(rb), _r(lb + 2 * rad)), (0.0, 0.0, _r(rad)), c,
                  rpy=(0.0, HALF_PI, 0.0), collide=False),
             _box((lb, 1.8 * rb, 1.8 * rb), (0, 0, rad), _hidden(c))]
    for sx in (-1, 1):
        x = sx * (s / 2 - rad)
        parts.append(Part("sphere", (_r(rad),), (_r(x), 0.0, _r(rad)), c, collide=False))
        e = _q(1.6 * rad)
        parts.append(_box((e, e, e), (x, 0, e / 2), _hidden(c)))
    return parts, [("cyl_x", (0, 0, rad), (rb, lb))], (0.0, 0.0, _r(rad))


def _arch(s, rng, c):
    w = _q(np.clip(rng.uniform(0.35, 0.6) * s, 0.013, 0.06))
    leg = _q(np.clip(rng.uniform(0.15, 0.22) * s, 0.008, 0.02))
    hl = _q(np.clip(rng.uniform(0.15, 0.3) * s, 0.01, 0.025))
    ts = _q(np.clip(0.12 * s, 0.006, 0.014))
    parts = [_box((leg, w, hl), (sx * (s / 2 - leg / 2), 0, hl / 2), c) for sx in (-1, 1)]
    parts.append(_box((s, w, ts), (0, 0, hl + ts / 2), c))
    slab = parts[-1]
    # The fingers pass under the slab's edges, into the arch's opening.
    return parts, [("box", slab.xyz, slab.size)], (0.0, 0.0, slab.xyz[2])


# family -> (generator, display noun, target length range in m, whether checker patterns fit)
FAMILIES: dict[str, tuple] = {
    "block": (_block, "block", (0.020, 0.090), True),
    "cylinder": (_cylinder, "cylinder", (0.020, 0.060), False),
    "rod": (_rod, "rod", (0.040, 0.120), False),
    "l_shape": (_l_shape, "L-shaped block", (0.030, 0.110), True),
    "t_shape": (_t_shape, "T-shaped block", (0.030, 0.110), True),
    "cross": (_cross, "cross-shaped block", (0.035, 0.110), True),
    "frame": (_frame, "square frame", (0.040, 0.100), True),
    "stack": (_stack, "stacked block", (0.025, 0.090), True),
    "step": (_step, "stepped block", (0.030, 0.100), True),
    "dumbbell": (_dumbbell, "dumbbell", (0.060, 0.120), False),
    "u_shape": (_u_shape, "U-shaped block", (0.035, 0.100), True),
    "arch": (_arch, "arch", (0.040, 0.110), True),
}


# Patterns: thin visual-only parts in a second colour over a canvas.
def _decorate(pattern: str, canvas, c2: Rgba) -> list[Part]:
    kind, (cx, cy, cz), dims = canvas

    def dot(rho, xyz):  # a sphere sunk 60% into the surface shows as a round spot
        return Part("sphere", (_r(rho),), tuple(_r(v) for v in xyz), c2, collide=False)

    if kind == "box":
        sx, sy, sz = dims
        top = cz + sz / 2
        if pattern == "striped":  # bands across x that wrap the top and both y sides
            n = 3 if sx < 0.05 else 4
            xs = [cx - sx / 2 + sx * (2 * k + 1.5) / (2 * n + 1) for k in range(n)]
            return [_box((sx / (2 * n + 1), sy + 2 * E, sz + E), (x, cy, cz + E / 2), c2, False)
                    for x in xs]
        if pattern == "two_tone":
            return [_box((sx / 2 + E, sy + 2 * E, sz + E), (cx + sx / 4 + E / 2, cy, cz + E / 2),
                         c2, False)]
        if pattern == "checker":  # tiles on the top face
            ny = 2 if sy < 0.03 else 3
            nx = int(np.clip(round(sx / (sy / ny)), 2, 8))
            cells = [(i, j) for i in range(nx) for j in range(ny) if (i + j) % 2 == 0]
            return [_box((sx / nx, sy / ny, E), (cx - sx / 2 + sx * (i + 0.5) / nx,
                                                 cy - sy / 2 + sy * (j + 0.5) / ny, top + E / 2),
                         c2, False) for i, j in cells]
        if pattern == "dotted":
            rho = np.clip(0.12 * min(sx, sy), 0.002, 0.005)
            nx, ny = (3 if sx > 3 * sy else 2), (2 if sy > 0.025 else 1)
            return [dot(rho, (cx - sx / 2 + sx * (i + 0.5) / nx, cy - sy / 2 + sy * (j + 0.5) / ny,
                              top - 0.6 * rho)) for i in range(nx) for j in range(ny)]
        return []
    r, length = dims
    axial = (0.0, HALF_PI, 0.0) if kind == "cyl_x" else (0.0, 0.0, 0.0)

    def ring(u, width):  # a band round the axis, centred at fraction u in [-0.5, 0.5] of the length
        xyz = (cx + u * length, cy, cz) if kind == "cyl_x" else (cx, cy, cz + u * length)
        return Part("cylinder", (_r(r + E), _r(width)), tuple(_r(v) for v in xyz), c2, rpy=axial,
                    collide=False)

    if pattern == "striped":
        n = 2 if length < 0.04 else 3
        return [ring((2 * k + 1.5) / (2 * n + 1) - 0.5, length / (2 * n + 1)) for k in range(n)]
    if pattern == "two_tone":
        return [ring(0.25, length / 2 + E)]
    if pattern == "dotted":  # along the top line of a lying cylinder, on the lid of a standing one
        rho = np.clip(0.25 * r, 0.002, 0.005)
        if kind == "cyl_x":
            return [dot(rho, (cx + u * length, cy, cz + r - 0.6 * rho)) for u in (-0.3, 0.0, 0.3)]
        lid = cz + length / 2 - 0.6 * rho
        return [dot(rho, (cx + 0.5 * r * np.cos(a), cy + 0.5 * r * np.sin(a), lid))
                for a in (0.5, 2.6, 4.7)]
    return []


def _with_pads(parts: list[Part]) -> tuple[Part, ...]:
    """Adds four thin collision pads inside the bottom corners of every box on the table.

    Point contact gives one point per geometry pair: under SAP a lone box on the table rocks
    between its corners and sinks 5-20 mm; with four pads it rests still on the table plane.
    """
    out = list(parts)
    for p in parts:
        if p.collide and p.shape == "box" and abs(p.xyz[2] - p.size[2] / 2) < 1e-6:
            sx, sy, _ = p.size
            pad = _q(min(0.004, 0.3 * min(sx, sy)))
            for ix in (-1, 1):
                for iy in (-1, 1):
                    out.append(_box((pad, pad, 0.001), (p.xyz[0] + ix * (sx - pad) / 2,
                                    p.xyz[1] + iy * (sy - pad) / 2, 0.0005), p.rgba))
    return tuple(out)


def _luma(rgba: Rgba) -> float:
    return 0.3 * rgba[0] + 0.59 * rgba[1] + 0.11 * rgba[2]


def _mass(parts) -> float:
    vol = sum(float(np.prod(p.size)) for p in parts if p.collide)
    return _r(np.clip(DENSITY * vol, 0.02, 0.15))


@lru_cache(maxsize=1)
def bin_picking_objects() -> tuple[ObjectSpec, ...]:
    """The 102 objects of zero-shot bin picking (paper §4.5), the same on every call and machine.

    Each family's objects get distinct colours and lengths spread evenly over its range; the
    patterns cycle, skipping checker on round families. category = shape_kind = family.
    """
    rng = np.random.default_rng(SEED)
    names = list(PALETTE)
    fams = list(FAMILIES)
    base, extra = divmod(N_BIN_PICKING, len(fams))
    counts = [base + (k < extra) for k in range(len(fams))]
    out = []
    for fam, n in zip(fams, counts):
        gen, noun, (lo, hi), checker_ok = FAMILIES[fam]
        colours = [names[k] for k in rng.permutation(len(names))[:n]]
        lengths = np.linspace(lo, hi, n)[rng.permutation(n)]
        pats = [p for p in PATTERNS if checker_ok or p != "checker"]
        offset = int(rng.integers(len(pats)))
        for k in range(n):
            colour, pattern = colours[k], pats[(k + offset) % len(pats)]
            rgba = PALETTE[colour]
            parts, canvases, grasp = gen(_q(lengths[k]), rng, rgba)
            if pattern != "plain":
                # A second colour that contrasts with the first, so the pattern shows on camera.
                options = [m for m in names if abs(_luma(PALETTE[m]) - _luma(rgba)) > 0.3]
                c2 = PALETTE[options[int(rng.integers(len(options)))]]
                for cv in canvases:
                    parts += _decorate(pattern, cv, c2)
            i = len(out)
            display = " ".join(w for w in (PATTERN_WORDS[pattern], colour, noun) if w)
            out.append(ObjectSpec(f"bp_{i:03d}_{pattern}_{fam}", fam, "novel", display, colour,
                                  _with_pads(parts), _mass(parts), tuple(_r(g) for g in grasp),
                                  shape_kind=fam, pattern=pattern))
    return tuple(out)


# Novel-instruction objects (paper §4.6, Table 3): hand-built, fixed data.
def _watermelon() -> ObjectSpec:
    a, b = 0.0425, 0.03  # semi-axes: 8.5 cm long, 6 cm round
    light, dark = (0.36, 0.66, 0.26, 1.0), (0.07, 0.30, 0.10, 1.0)
    parts = [Part("ellipsoid", (a, b, b), (0.0, 0.0, b), light, collide=False),
             Part("box", (0.07, 0.058, 0.056), (0.0, 0.0, 0.028), _hidden(light))]
    # Each thin ellipsoid, rotated about the long axis, pokes through the skin as two stripes;
    # the pi/8 offset keeps every stripe above the table.
    for k in range(4):
        parts.append(Part("ellipsoid", (a, 0.3 * b, 1.06 * b), (0.0, 0.0, b), dark,
                          rpy=(_r(np.pi / 8 + k * np.pi / 4), 0.0, 0.0), collide=False))
    parts.append(Part("sphere", (0.004,), (a - 0.002, 0.0, b), (0.45, 0.35, 0.15, 1.0),
                      collide=False))
    return ObjectSpec("watermelon", "fruit", "novel", "watermelon", "green", _with_pads(parts),
                      0.15, (0.0, 0.0, 0.03), shape_kind="melon", pattern="striped")


def _lemonade() -> ObjectSpec:
    r, h = 0.026, 0.075
    body, white, cap = (0.99, 0.92, 0.45, 1.0), (0.96, 0.96, 0.92, 1.0), (0.2, 0.6, 0.25, 1.0)
    parts = [Part("cylinder", (r, h), (0.0, 0.0, h / 2), body, collide=False),
             Part("box", (0.048, 0.048, h), (0.0, 0.0, h / 2), _hidden(body)),
             Part("cylinder", (0.018, 0.012), (0.0, 0.0, h + 0.006), body, collide=False),
             Part("cylinder", (0.011, 0.02), (0.0, 0.0, h + 0.022), body, collide=False),
             Part("box", (0.02, 0.02, 0.032), (0.0, 0.0, h + 0.016), _hidden(body)),
             Part("cylinder", (0.012, 0.008), (0.0, 0.0, h + 0.036), cap, collide=False),
             # The label: a white band with a lemon on it, on the side facing +x.
             Part("cylinder", (r + 0.0008, 0.035), (0.0, 0.0, 0.036), white, collide=False),
             Part("ellipsoid", (0.004, 0.011, 0.008), (r - 0.001, 0.0, 0.036),
                  (0.98, 0.85, 0.1, 1.0), collide=False)]
    return ObjectSpec("lemonade", "drink", "novel", "lemonade", "yellow", _with_pads(parts), 0.12,
                      (0.0, 0.0, 0.035), shape_kind="bottle", pattern="label")


def _blue_paper_trash() -> ObjectSpec:
    shades = [(0.20, 0.35, 0.85, 1.0), (0.30, 0.45, 0.90, 1.0), (0.15, 0.28, 0.72, 1.0)]
    # Crumpled sheets: overlapping tilted slabs inside one collision box.
    sheets = [((0.03, 0.026, 0.012), (0.004, 0.003, 0.0135), (0.3, 0.2, 0.4)),
              ((0.028, 0.024, 0.01), (-0.006, -0.004, 0.0155), (-0.4, 0.3, -0.6)),
              ((0.026, 0.022, 0.01), (0.006, -0.006, 0.0215), (0.5, -0.3, 1.1)),
              ((0.024, 0.024, 0.008), (-0.004, 0.007, 0.0235), (-0.2, -0.5, 0.3)),
              ((0.022, 0.02, 0.01), (0.0, 0.0, 0.0275), (0.7, 0.4, -0.2)),
              ((0.02, 0.018, 0.008), (0.008, 0.004, 0.0095), (-0.6, 0.1, 0.9))]
    parts = [Part("box", size, xyz, shades[k % 3], rpy=rpy, collide=False)
             for k, (size, xyz, rpy) in enumerate(sheets)]
    parts.append(Part("box", (0.04, 0.036, 0.036), (0.0, 0.0, 0.018), _hidden(shades[0])))
    return ObjectSpec("blue_paper_trash", "trash", "novel", "blue paper trash", "blue",
                      _with_pads(parts), 0.02, (0.0, 0.0, 0.018), shape_kind="crumpled_paper",
                      pattern="crumpled")


def _red_pepper() -> ObjectSpec:
    red, green = (0.82, 0.08, 0.06, 1.0), (0.18, 0.50, 0.15, 1.0)
    parts = [Part("ellipsoid", (0.026, 0.026, 0.03), (0.0, 0.0, 0.03), red, collide=False)]
    # Three lobes round the body, as on a bell pepper.
    for k in range(3):
        ang = 2 * np.pi * k / 3
        xyz = (_r(0.008 * np.cos(ang)), _r(0.008 * np.sin(ang)), 0.026)
        parts.append(Part("sphere", (0.02,), xyz, red, collide=False))
    parts += [Part("box", (0.054, 0.054, 0.056), (0.0, 0.0, 0.028), _hidden(red)),
              Part("ellipsoid", (0.01, 0.01, 0.003), (0.0, 0.0, 0.06), green, collide=False),
              Part("cylinder", (0.0035, 0.016), (0.0, 0.0, 0.068), green, collide=False)]
    return ObjectSpec("red_pepper", "vegetable", "novel", "red pepper", "red", _with_pads(parts),
                      0.1, (0.0, 0.0, 0.03), shape_kind="pepper", pattern="plain")


_NOVEL: tuple[ObjectSpec, ...] = (_watermelon(), _lemonade(), _blue_paper_trash(), _red_pepper())


def novel_instruction_objects() -> dict[str, ObjectSpec]:
    """The novel-instruction objects (paper §4.6, Table 3), keyed by name; a fresh dict."""
    return {o.name: o for o in _NOVEL}


# Measurements, for reports and tests.
def _rotation(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    # Drake's RollPitchYaw: R = Rz(yaw) Ry(pitch) Rx(roll).
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def part_bounds(p: Part) -> tuple[np.ndarray, np.ndarray]:
    """The part's exact axis-aligned bounds in the object frame, rotations included."""
    R = _rotation(p.rpy)
    if p.shape == "box":
        ext = np.abs(R) @ (np.asarray(p.size) / 2)
    elif p.shape == "cylinder":
        r, length = p.size
        u = np.abs(R[:, 2])  # the axis
        ext = r * np.sqrt(np.clip(1 - u**2, 0, 1)) + length / 2 * u
    elif p.shape == "sphere":
        ext = np.full(3, p.size[0])
    else:  # ellipsoid
        ext = np.sqrt((R**2) @ np.asarray(p.size, float) ** 2)
    return np.asarray(p.xyz) - ext, np.asarray(p.xyz) + ext


def bounds(spec: ObjectSpec, *, collide_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    boxes = [part_bounds(p) for p in spec.parts if p.collide or not collide_only]
    return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)


def size_m(spec: ObjectSpec) -> float:
    """Largest extent of the object's (visual) bounding box, metres."""
    lo, hi = bounds(spec)
    return float(np.max(hi - lo))


def grasp_width(spec: ObjectSpec, *, finger_half_width: float = 0.008) -> float:
    """Conservative span the fingers must close across: the y extent of all collision boxes
    within the fingers' x band around the grasp point, metres."""
    gx = spec.grasp_xyz[0]
    spans = [part_bounds(p) for p in spec.parts if p.collide]
    spans = [(lo[1], hi[1]) for lo, hi in spans
             if lo[0] < gx + finger_half_width and hi[0] > gx - finger_half_width]
    return float(max(s[1] for s in spans) - min(s[0] for s in spans)) if spans else 0.0


def describe(spec: ObjectSpec) -> dict:
    """A report row: name, family, colour, pattern, size_cm (largest extent), mass (kg)."""
    return {"name": spec.name, "display": spec.display, "family": spec.shape_kind or spec.category,
            "colour": spec.color, "pattern": spec.pattern or "plain",
            "size_cm": round(100 * size_m(spec), 1), "mass": spec.mass}

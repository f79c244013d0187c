"""Shapes shared by every task's scene: the Drake shape of an object part, and the footed solid
box that rests still under point contact.

Parts follow divla_drake.objects: an object is a tuple of `Part`s in its own frame (origin on
the table under its centre, +z up).
"""

from __future__ import annotations

from divla_drake.objects import Part

# Under point contact a box touches a flat surface in ONE point (the deepest), which jumps
# between its corners: a box resting on the table sinks up to its own height into it and turns
# slowly (measured: a 1.8 cm marker 1.9 cm deep). Four small collision feet under each object give
# four contact points, and it rests still at z = 0.
FOOT = (0.006, 0.003)  # side, height
LIFT = 0.002  # the body's own collision box starts this high, over the feet


HIDDEN = (0.0, 0.0, 0.0, 0.0)  # a collision part with this colour gets no visual geometry


def part_shape(part: Part):
    """The pydrake Shape (Box, Cylinder, Sphere or Ellipsoid) of a part."""
    from pydrake.geometry import Box, Cylinder, Ellipsoid, Sphere

    if part.shape == "box":
        return Box(*part.size)
    if part.shape == "cylinder":
        return Cylinder(*part.size)
    if part.shape == "sphere":
        return Sphere(part.size[0])
    if part.shape == "ellipsoid":
        return Ellipsoid(*part.size)
    raise ValueError(f"unknown part shape {part.shape!r}")


def feet(sx, sy, rgba) -> tuple[Part, ...]:
    """The four collision feet under the corners of an sx by sy footprint."""
    f, h = FOOT
    return tuple(Part("box", (f, f, h), (ix * (sx / 2 - f / 2), iy * (sy / 2 - f / 2), h / 2), rgba)
                 for ix in (-1, 1) for iy in (-1, 1))


def footed(parts: tuple[Part, ...]) -> tuple[Part, ...]:
    """The parts with every collision box that stands on the table (bottom at z = 0) raised onto
    four feet: the box keeps its look (a visual-only copy) and collides as a hidden box from
    LIFT up, over four hidden feet at its corners. Other parts are unchanged.

    The sorting library's objects are built from such boxes; without feet they touch the table in
    one corner point that hops, sink 8-15 mm and keep rocking, so a settled pile never rests and
    SAP keeps solving it (docs/experiments/contact.md).
    """
    out: list[Part] = []
    for p in parts:
        bottom = p.xyz[2] - p.size[2] / 2 if p.shape == "box" else None
        if not p.collide or bottom is None or abs(bottom) > 1e-6 or any(p.rpy) or p.size[2] <= 2 * LIFT:
            out.append(p)
            continue
        sx, sy, sz = p.size
        x, y = p.xyz[0], p.xyz[1]
        if p.rgba != HIDDEN:
            out.append(Part("box", p.size, p.xyz, p.rgba, collide=False))
        out.append(Part("box", (sx, sy, sz - LIFT), (x, y, LIFT + (sz - LIFT) / 2), HIDDEN))
        out.extend(Part("box", f.size, (x + f.xyz[0], y + f.xyz[1], f.xyz[2]), HIDDEN) for f in feet(sx, sy, HIDDEN))
    return tuple(out)


def solid_parts(size, rgba, *, visible=True) -> tuple[Part, ...]:
    """A collision box standing on its feet, bottom of the feet at z = 0."""
    sx, sy, sz = size
    body = Part("box", (sx, sy, sz - LIFT), (0, 0, LIFT + (sz - LIFT) / 2), rgba if visible else HIDDEN)
    return (body,) + feet(sx, sy, rgba if visible else HIDDEN)

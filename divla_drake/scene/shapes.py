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


def solid_parts(size, rgba, *, visible=True) -> tuple[Part, ...]:
    """A collision box standing on its feet, bottom of the feet at z = 0."""
    sx, sy, sz = size
    body = Part("box", (sx, sy, sz - LIFT), (0, 0, LIFT + (sz - LIFT) / 2), rgba if visible else HIDDEN)
    return (body,) + feet(sx, sy, rgba if visible else HIDDEN)

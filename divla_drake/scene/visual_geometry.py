"""Visual geometry with both roles: meshcat (illustration) and cameras (perception).

Drake's `RegisterVisualGeometry(body, X, shape, name, rgba)` sets both from a colour; a texture
(the background variants, divla_drake/visual.py) needs the perception properties set by hand.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pydrake.geometry import PerceptionProperties


def illustration_properties(rgba):
    """Illustration (meshcat) properties: colour only; Drake ignores diffuse_map there."""
    from pydrake.geometry import IllustrationProperties, Rgba

    props = IllustrationProperties()
    props.AddProperty("phong", "diffuse", Rgba(*rgba))
    return props


def perception_properties(rgba, texture: str | None = None) -> "PerceptionProperties":
    """Camera properties: ("phong", "diffuse") and, if given, ("phong", "diffuse_map").

    RenderEngineVtk stretches the texture once over each face of a Box and multiplies it by the
    diffuse colour, so pass white to show the texture's own colours.
    """
    from pydrake.geometry import PerceptionProperties, Rgba

    props = PerceptionProperties()
    props.AddProperty("phong", "diffuse", Rgba(*rgba))
    if texture is not None:
        props.AddProperty("phong", "diffuse_map", str(texture))
    return props


def register_visual(plant, body, X_BG, shape, name: str, rgba, texture: str | None = None):
    """Registers visual geometry with both roles; returns its GeometryId.

    A GeometryInstance given only illustration properties gets no perception role and is
    invisible to cameras, so both are set here.
    """
    from pydrake.geometry import GeometryInstance

    instance = GeometryInstance(X_BG, shape, name)
    instance.set_illustration_properties(illustration_properties(rgba))
    instance.set_perception_properties(perception_properties(rgba, texture))
    return plant.RegisterVisualGeometry(body, instance)

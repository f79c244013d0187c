"""Perception nets: the heatmap localizer that finds each object in each camera view."""

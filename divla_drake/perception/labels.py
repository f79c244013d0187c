"""What an object is called: its identity from a body name."""

from __future__ import annotations

import re


def identity(body_name: str) -> str:
    """An object's identity from its body name: the spec name without the layout's index."""
    return re.sub(r"_\d+$", "", body_name)

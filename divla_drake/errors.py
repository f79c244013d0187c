"""Errors shared by scenarios and their parts, kept apart so every module can import them."""

import difflib


class ScenarioError(ValueError):
    """A scenario file or field is wrong; the message names the field and the fix."""


def nearest(name: str, choices) -> str:
    """Returns ' (did you mean X?)' for the closest of choices, or ''."""
    match = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.4)
    return f" (did you mean {match[0]!r}?)" if match else ""

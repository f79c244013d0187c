"""Resolving a --policy spec into a run-time policy, and the run-time policies themselves."""

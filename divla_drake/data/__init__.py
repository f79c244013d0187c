"""Recorded demonstrations: the episode index and the training dataset over it."""

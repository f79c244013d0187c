"""Baselines that are not DiVLA's network: the slot policies over object poses (the privileged MLP
policy and DiVLA's LM over object tokens) and their checkpoints. Diffusion Policy is a DiVLA
preset (``divla/presets.py``, ``{name}-dp``), since it is DiVLA's encoder and decoder without the LM."""

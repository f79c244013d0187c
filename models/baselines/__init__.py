"""The slot-token models and their checkpoints: the slot policies over object poses (the privileged
MLP, Diffusion Policy over slots or image tokens, slot_dp.py; DiVLA's LM over object tokens,
object_divla.py), and, sharing that LM and decoder with another prefix, the pixel DiVLA over a
frozen encoder's image tokens (pixel_divla.py), which is the paper's model and the sorting default.
The DiVLA-preset Diffusion Policy (``divla/presets.py``, ``{name}-dp``) is DiVLA's encoder and
decoder without the LM."""

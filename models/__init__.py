"""DiVLA (DiffusionVLA, ICML 2025) in pure torch: configs, backbones, decoder, policy.

Installed as ``divla_drake.models``. Nothing here imports pydrake: the Drake side wraps
:class:`DiVLAPolicy` in a LeafSystem (``divla_drake.systems``).

The packages, each depending only on the ones above it:

- ``common/``: the text tokenizers, normalization statistics, config (de)serialization.
- ``divla/``: the DiVLA network: configuration and presets (Diffusion Policy is the ``-dp``
  preset), the backbones (built-in ViT + LM, Qwen2-VL), the action decoder (U-Net or MLP
  denoiser, reasoning injection), the policy, checkpoints, adaptation to a new embodiment, the
  vision-pretraining heads and the test stand-ins (``divla/testing.py``).
- ``baselines/``: the slot policies over object poses (the privileged MLP policy and DiVLA's LM
  over object tokens), their configs and checkpoints.
- ``perception/``: the heatmap localizer that finds each object in each view.

Typical use::

    from divla_drake.models import DiVLAPolicy, make_untrained_checkpoint
    path = make_untrained_checkpoint("/tmp/ckpt", vocab_texts=[...])
    policy = DiVLAPolicy.from_checkpoint(path)
    out = policy.infer({"images": {...}, "state": q, "instruction": "sort the toys"})
"""

from .common.config_io import ConfigError
from .common.normalization import MissingStatisticsError, Normalizer, compute_stats
from .common.tokenizer import (
    HFTokenizer,
    TextTokenizer,
    WordTokenizer,
    collate_text,
    load_tokenizer,
)
from .divla.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .divla.configuration import (
    BackboneConfig,
    DecoderConfig,
    DiVLAConfig,
    EmbodimentConfig,
    Qwen2VLArch,
)
from .divla.modeling import DiVLA, build_model
from .divla.policy import DiVLAPolicy
from .divla.presets import CONFIGS, get_config
from .divla.testing import make_untrained_checkpoint, make_untrained_model

__all__ = [
    "CONFIGS",
    "BackboneConfig",
    "CheckpointError",
    "ConfigError",
    "DecoderConfig",
    "DiVLA",
    "DiVLAConfig",
    "DiVLAPolicy",
    "EmbodimentConfig",
    "HFTokenizer",
    "MissingStatisticsError",
    "Normalizer",
    "Qwen2VLArch",
    "TextTokenizer",
    "WordTokenizer",
    "build_model",
    "collate_text",
    "compute_stats",
    "get_config",
    "load_checkpoint",
    "load_tokenizer",
    "make_untrained_checkpoint",
    "make_untrained_model",
    "save_checkpoint",
]

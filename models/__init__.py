"""DiVLA (DiffusionVLA, ICML 2025) in pure torch: configs, backbones, decoder, policy.

Installed as ``divla_drake.models``. Nothing here imports pydrake: the Drake side wraps
:class:`DiVLAPolicy` in a LeafSystem (``divla_drake.systems``).

Typical use::

    from divla_drake.models import DiVLAPolicy, make_untrained_checkpoint
    path = make_untrained_checkpoint("/tmp/ckpt", vocab_texts=[...])
    policy = DiVLAPolicy.from_checkpoint(path)
    out = policy.infer({"images": {...}, "state": q, "instruction": "sort the toys"})
"""

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .config import (
    CONFIGS,
    BackboneConfig,
    ConfigError,
    DecoderConfig,
    DiVLAConfig,
    EmbodimentConfig,
    Qwen2VLArch,
    get_config,
)
from .divla import DiVLA, build_model
from .normalization import MissingStatisticsError, Normalizer, compute_stats
from .policy import DiVLAPolicy
from .testing import make_untrained_checkpoint, make_untrained_model
from .tokenizer import HFTokenizer, TextTokenizer, WordTokenizer, collate_text, load_tokenizer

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

"""Named DiVLA sizes: ``CONFIGS`` and :func:`get_config`, which suggests the nearest name on a typo.

The Diffusion Policy baseline is a preset too (``{name}-dp``): DiVLA's image encoder and U-Net
with ``BackboneConfig.kind = "vision_only"``, so it shares every line of the decoder.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
from typing import Any

from .configuration import BackboneConfig, DecoderConfig, DiVLAConfig, Qwen2VLArch

# Real Qwen2-VL numbers (Qwen/Qwen2-VL-{2B,7B,72B}-Instruct config.json). Positional order:
# hidden, intermediate, layers, heads, kv heads, vocab.
QWEN2VL_ARCHS: dict[str, Qwen2VLArch] = {
    "2b": Qwen2VLArch(1536, 8960, 28, 12, 2, 151936, tie_word_embeddings=True),
    "7b": Qwen2VLArch(3584, 18944, 28, 28, 4, 152064, tie_word_embeddings=False),
    "72b": Qwen2VLArch(8192, 29568, 80, 64, 8, 152064, tie_word_embeddings=False),
    # A random-weights toy with the same structure, for tests; special ids moved into its vocab.
    "tiny": Qwen2VLArch(
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        vocab_size=512,
        tie_word_embeddings=True,
        vision_depth=2,
        vision_embed_dim=32,
        vision_num_heads=2,
        mrope_section=(2, 3, 3),
        max_position_embeddings=1024,
        image_token_id=508,
        video_token_id=509,
        vision_start_token_id=510,
        vision_end_token_id=511,
    ),
}


def _gpu_decoder() -> DecoderConfig:
    # Diffusion Policy's own U-Net widths, for the GPU-sized models.
    return DecoderConfig(
        latent_action_dim=64, down_dims=(256, 512, 1024), diffusion_step_embed_dim=128,
        state_embed_dim=64, head_hidden_dim=256, injection_hidden_dim=256,
    )  # fmt: skip


def _tiny() -> DiVLAConfig:
    # ~9M parameters, sized for 2 CPU cores (see bench.py for the measured query latency).
    return DiVLAConfig(name="tiny")


def _tiny_kp() -> DiVLAConfig:
    # tiny with a conv stem and 32 spatial-softmax keypoints per view: the shipped tiny learned
    # the task's phases and sectors but missed objects by ~6 cm, so this targets localization.
    return DiVLAConfig(
        name="tiny-kp", backbone=BackboneConfig(vit_stem="conv", num_keypoints=32)
    )


def _tiny_pt() -> DiVLAConfig:
    # tiny with the 36 patch tokens of each view passed straight to the LM (no resampler): 108
    # visual tokens instead of 48. Meant to start from a pretrained ViT (pretrain_vision).
    return DiVLAConfig(
        name="tiny-pt", backbone=BackboneConfig(visual_tokens="patches", num_visual_tokens=36)
    )


def _tiny_hr() -> DiVLAConfig:
    # tiny with the views at 224 px inside the ViT instead of 96 (196 patches per view, still 16
    # tokens after the resampler): at 96 px one 16 px patch spans ~13 cm of the front view, more
    # than an object, and from the home pose the 96 px model cannot tell which objects are on the
    # table. A step costs ~1.9x tiny's on 2 CPU threads.
    return DiVLAConfig(name="tiny-hr", backbone=BackboneConfig(internal_image_size=224))


def _small() -> DiVLAConfig:
    # A larger built-in model for a GPU: 160 px internal, 8-layer 512-wide LM, DP-sized U-Net.
    backbone = BackboneConfig(
        internal_image_size=160, vit_patch_size=16, vit_width=384, vit_depth=6, vit_heads=6,
        num_visual_tokens=32, resampler_depth=2, lm_width=512, lm_depth=8, lm_heads=8,
        lm_max_seq_len=384,
    )  # fmt: skip
    return DiVLAConfig(
        name="small", backbone=backbone, decoder=_gpu_decoder(), num_action_tokens=16,
        projection_dim=128, max_text_len=128, max_reasoning_tokens=64,
    )  # fmt: skip


def _qwen(size: str) -> DiVLAConfig:
    # Qwen2-VL at 224 px gives (224/28)^2 = 64 visual tokens per view, so N is fixed by the size.
    # The toy runs at 56 px (4 tokens per view) with the tiny decoder, to keep tests fast.
    toy = size == "tiny"
    backbone = BackboneConfig(
        kind="qwen2vl", internal_image_size=56 if toy else 224,
        qwen=copy.deepcopy(QWEN2VL_ARCHS[size]), dtype="float32" if toy else "bfloat16",
    )  # fmt: skip
    return DiVLAConfig(
        name=f"qwen2vl-{size}", backbone=backbone,
        decoder=DecoderConfig() if toy else _gpu_decoder(), projection_dim=64 if toy else 128,
        max_text_len=128, max_reasoning_tokens=16 if toy else 64,
    )  # fmt: skip


def _no_injection(cfg: DiVLAConfig) -> DiVLAConfig:
    # Paper Table 8: same model and training, reasoning still generated, but not injected.
    return dataclasses.replace(cfg, name=cfg.name + "-no-injection", reasoning_injection=False)


def _diffusion_policy(cfg: DiVLAConfig) -> DiVLAConfig:
    # The paper's DP column: image encoder + U-Net, no LM (so L_ntp = 0), no reasoning.
    backbone = dataclasses.replace(cfg.backbone, kind="vision_only")
    return dataclasses.replace(
        cfg, name=cfg.name + "-dp", backbone=backbone, reasoning_injection=False, ntp_weight=0.0
    )


_BASES = {
    "tiny": _tiny,
    "tiny-kp": _tiny_kp,
    "tiny-pt": _tiny_pt,
    "tiny-hr": _tiny_hr,
    "small": _small,
    "qwen2vl-tiny": lambda: _qwen("tiny"),
    "qwen2vl-2b": lambda: _qwen("2b"),
    "qwen2vl-7b": lambda: _qwen("7b"),
    "qwen2vl-72b": lambda: _qwen("72b"),
}

CONFIGS: dict[str, Any] = {}
for _name, _factory in _BASES.items():
    CONFIGS[_name] = _factory
    CONFIGS[_name + "-no-injection"] = lambda f=_factory: _no_injection(f())
    if not _name.startswith("qwen"):
        CONFIGS[_name + "-dp"] = lambda f=_factory: _diffusion_policy(f())


def get_config(name: str) -> DiVLAConfig:
    """Returns a fresh copy of the named config.

    Args:
        name: one of ``CONFIGS`` (e.g. "tiny", "tiny-dp", "tiny-no-injection", "qwen2vl-2b").

    Raises:
        KeyError: unknown name; the message suggests the closest known names.
    """
    if name not in CONFIGS:
        close = difflib.get_close_matches(name, list(CONFIGS), n=3, cutoff=0.4)
        hint = f" Did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
        raise KeyError(f"unknown config {name!r}.{hint} Known: {sorted(CONFIGS)}")
    return CONFIGS[name]()

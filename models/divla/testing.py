"""Cheap stand-ins for tests and integration: untrained models, checkpoints, fake data.

``make_untrained_checkpoint`` is what the Drake integration test uses: it builds a fresh tiny
model (random weights, a word vocabulary from the given texts, dummy normalization statistics)
and saves it, so a full episode can run without any training.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..common.tokenizer import collate_text
from .checkpoint import save_checkpoint
from .configuration import DecoderConfig, DiVLAConfig
from .modeling import DiVLA, build_model
from .presets import get_config

DEFAULT_TEXTS = (
    "pick up the red cube and place it in the blue bin",
    "sort the objects into the bins",
    "the gripper is open. move above the red cube, then grasp it.",
    "the cube is grasped. lift it and move to the blue bin, then release.",
    "task done.",
)

# Franka Panda joint limits (rad) and gripper width (m): plausible "dummy" action/state ranges.
_FRANKA_LO = [-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973, 0.0]
_FRANKA_HI = [2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973, 0.08]


def dummy_stats(dim: int, mode: str, embodiment: str = "", repeat: int = 1) -> dict[str, np.ndarray]:
    """Placeholder statistics for an untrained model (Franka limits when the width matches),
    tiled ``repeat`` times for statistics per chunk step."""
    if embodiment == "franka" and dim == 8:
        lo, hi = np.array(_FRANKA_LO, np.float32), np.array(_FRANKA_HI, np.float32)
    else:
        lo, hi = np.full(dim, -np.pi, np.float32), np.full(dim, np.pi, np.float32)
    lo, hi = np.tile(lo, repeat), np.tile(hi, repeat)
    if mode == "min_max":
        return {"min": lo, "max": hi}
    return {"mean": (lo + hi) / 2, "std": (hi - lo) / 4}


def micro_config(name: str = "tiny", **overrides) -> DiVLAConfig:
    """A much smaller variant of a named config (same structure), for fast tests.

    Kwargs override top-level DiVLAConfig fields.
    """
    cfg = get_config(name)
    patches = cfg.backbone.visual_tokens == "patches"
    backbone = dataclasses.replace(
        cfg.backbone,
        internal_image_size=32,
        vit_patch_size=8,
        vit_width=32,
        vit_depth=1,
        vit_heads=2,
        # Patch tokens pass every patch of the 4 x 4 grid on.
        num_visual_tokens=(32 // 8) ** 2 if patches else 2,
        lm_width=32,
        lm_depth=2,
        lm_heads=2,
        lm_max_seq_len=160 + (3 * 16 if patches else 0),
    )
    decoder = DecoderConfig(
        latent_action_dim=16,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        state_embed_dim=8,
        head_hidden_dim=16,
        injection_hidden_dim=16,
    )
    fields = {
        "backbone": backbone,
        "decoder": decoder,
        "image_size": 64,
        "projection_dim": 16,
        "num_action_tokens": 4,
        "name": cfg.name + "-micro",
    }
    fields.update(overrides)
    return dataclasses.replace(cfg, **fields)


def make_untrained_model(
    config: DiVLAConfig | str = "tiny",
    vocab_texts: Sequence[str] = DEFAULT_TEXTS,
    *,
    seed: int = 0,
    with_stats: bool = True,
) -> DiVLA:
    """A fresh model with a word tokenizer over ``vocab_texts`` and (optionally) dummy stats."""
    cfg = get_config(config) if isinstance(config, str) else config
    torch.manual_seed(seed)
    model = build_model(cfg, vocab_texts=vocab_texts)
    if with_stats:
        for e in model.config.embodiments:
            model.set_normalization(
                e.name,
                action=dummy_stats(e.action_dim, cfg.action_norm, e.name,
                                   repeat=cfg.decoder.horizon if cfg.action_norm_per_step else 1),
                state=dummy_stats(e.state_dim, cfg.state_norm, e.name),
            )
    return model.eval()


def make_untrained_checkpoint(
    path: str | Path,
    vocab_texts: Sequence[str] = DEFAULT_TEXTS,
    *,
    config: DiVLAConfig | str = "tiny",
    seed: int = 0,
) -> Path:
    """Builds an untrained model and saves it as a checkpoint directory at ``path``.

    Args:
        path: checkpoint directory to create.
        vocab_texts: instruction/reasoning texts the tokenizer vocabulary is built from.
        config: a config or a name from ``models.divla.presets.CONFIGS``.
        seed: weight-initialisation seed.

    Returns:
        The checkpoint directory (load it with ``DiVLAPolicy.from_checkpoint``).
    """
    model = make_untrained_model(config, vocab_texts, seed=seed)
    return save_checkpoint(model, path, metadata={"untrained": True, "seed": seed})


def fake_obs(
    config: DiVLAConfig,
    *,
    seed: int = 0,
    embodiment: str | None = None,
    instruction: str = DEFAULT_TEXTS[0],
) -> dict:
    """A random observation in the format ``DiVLAPolicy.infer`` expects."""
    rng = np.random.default_rng(seed)
    spec = config.embodiment(embodiment or config.embodiments[0].name)
    s = config.image_size
    return {
        "images": {n: rng.integers(0, 256, (s, s, 3), dtype=np.uint8) for n in config.camera_names},
        "state": rng.uniform(-0.5, 0.5, spec.state_dim).astype(np.float32),
        "instruction": instruction,
    }


def fake_batch(
    model: DiVLA,
    batch_size: int = 2,
    *,
    seed: int = 0,
    embodiment: str | None = None,
    image_size: int | None = None,
) -> dict:
    """A random training batch in the format ``DiVLA.compute_loss`` expects (raw units)."""
    cfg = model.config
    g = torch.Generator().manual_seed(seed)
    emb = embodiment or cfg.embodiments[0].name
    spec = cfg.embodiment(emb)
    s = image_size or cfg.image_size
    h = cfg.decoder.horizon
    text = collate_text(
        model.tokenizer,
        [DEFAULT_TEXTS[i % 2] for i in range(batch_size)],
        [DEFAULT_TEXTS[2 + i % 3] for i in range(batch_size)],
        max_len=cfg.max_text_len,
    )
    is_pad = torch.zeros(batch_size, h, dtype=torch.bool)
    is_pad[0, h - 3 :] = True  # one chunk runs past its episode end.
    batch = {
        "images": torch.randint(
            0, 256, (batch_size, len(cfg.camera_names), 3, s, s), generator=g, dtype=torch.uint8
        ),
        "state": torch.rand(batch_size, spec.state_dim, generator=g) - 0.5,
        "actions": torch.rand(batch_size, h, spec.action_dim, generator=g) - 0.5,
        "action_is_pad": is_pad,
        "embodiment": emb,
        **text,
    }
    # Drawn last, so the other tensors are those of batches from before the subgoal loss.
    batch["subgoal"] = torch.rand(batch_size, spec.action_dim, generator=g) - 0.5
    return batch

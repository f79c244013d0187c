"""Fast adaptation to a new embodiment (paper §3.1, §4.7): a fresh output head, everything else kept.

:func:`adapt_to_embodiment` takes a trained model (a Franka checkpoint, say) and prepares it for
fine-tuning on another robot:

* the embodiment's adapters (``decoder.embodiments[name]``: the MLP output head plus the input
  and state lifts, see action_decoder.py) are freshly initialised, whether the checkpoint already
  had (untrained) adapters of that name or not;
* with a word tokenizer, words of the new data that the vocabulary lacks are appended, and the
  token embedding and LM output head grow by that many rows (new rows initialised as the LM
  initialises its weights); the old rows, and so every old token id, are unchanged. Qwen's BPE
  tokenizer covers any text, so it is left alone;
* the camera slots can be renamed (same count), since the new robot's cameras have other names
  but the vision weights are per slot.

Every other tensor (vision encoder, LM, action tokens, projection, U-Net, reasoning injection,
other embodiments' adapters) is carried over bit for bit; :func:`carried_over` checks that.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence

import torch
from torch import nn

from ..common.tokenizer import WordTokenizer
from .action_decoder import EmbodimentIO
from .configuration import EmbodimentConfig
from .modeling import DiVLA


def adapt_to_embodiment(model: DiVLA, embodiment: str, action_dim: int, state_dim: int | None = None,
                        *, texts: Iterable[str] = (), camera_names: Sequence[str] | None = None,
                        action_frame: str | None = None, seed: int = 0) -> dict:
    """Gives ``model`` (in place) a fresh head for ``embodiment``; see the module docstring.

    Args:
        model: a trained DiVLA model.
        embodiment: the new robot's name (e.g. "bimanual").
        action_dim, state_dim: its action and state widths (state default: action_dim).
        texts: instructions and reasoning of the new data (new words join a word vocabulary).
        camera_names: the new robot's views, in slot order (default: keep the model's).
        action_frame: "absolute" or "relative" for the fresh head (default: the old head's of
            that name, else "absolute"); see EmbodimentConfig.
        seed: seed of the fresh weights.

    Returns:
        A report: ``new_words`` (list) and ``renamed_cameras`` ({old: new}).
    """
    state_dim = action_dim if state_dim is None else state_dim
    cfg = model.config
    gen_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    try:
        device = model.device
        io = EmbodimentIO(cfg.decoder, action_dim, state_dim).to(device)
        model.decoder.embodiments[embodiment] = io
        names = [e.name for e in cfg.embodiments]
        if action_frame is None:
            action_frame = (cfg.embodiment(embodiment).action_frame if embodiment in names
                            else "absolute")
        spec = EmbodimentConfig(embodiment, action_dim, state_dim, action_frame)
        cfg.embodiments = (tuple(spec if e.name == embodiment else e for e in cfg.embodiments)
                           if embodiment in names else (*cfg.embodiments, spec))
        # Statistics of the old head (if any) describe other data: the new ones come from set_stats.
        model.normalizer.stats.pop(embodiment, None)
        model.normalizer.add_embodiment(embodiment, {"action": model.action_stats_width(action_dim),
                                                     "state": state_dim})
        new_words = _extend_vocabulary(model, texts)
    finally:
        torch.random.set_rng_state(gen_state)
    renamed = {}
    if camera_names is not None and tuple(camera_names) != cfg.camera_names:
        if len(camera_names) != len(cfg.camera_names):
            raise ValueError(f"the checkpoint has {len(cfg.camera_names)} camera slots "
                             f"{list(cfg.camera_names)}, the new data {len(camera_names)} "
                             f"{list(camera_names)}; record the same number of views")
        renamed = dict(zip(cfg.camera_names, camera_names))
        model.config = dataclasses.replace(cfg, camera_names=tuple(camera_names))
    return {"new_words": new_words, "renamed_cameras": renamed}


def _extend_vocabulary(model: DiVLA, texts: Iterable[str]) -> list[str]:
    tok = model.tokenizer
    if not isinstance(tok, WordTokenizer) or not model.config.has_lm:
        return []
    seen = set(tok.itos)
    new = []
    for text in texts:
        for w in WordTokenizer.split(text):
            if w not in seen:
                seen.add(w)
                new.append(w)
    if not new:
        return []
    grown = WordTokenizer(tok.itos[len(WordTokenizer.SPECIALS):] + new)
    lm = model.backbone
    lm.tok_embed = _grow(lm.tok_embed, len(new))
    lm.lm_head = _grow(lm.lm_head, len(new))
    model.tokenizer = lm.tokenizer = grown
    return new


def _grow(module: nn.Module, extra: int) -> nn.Module:
    """An Embedding or bias-free Linear with ``extra`` new output rows, the old rows copied."""
    old = module.weight
    rows = torch.empty(extra, old.shape[1], dtype=old.dtype, device=old.device).normal_(0.0, 0.02)
    weight = torch.cat([old.detach(), rows])
    if isinstance(module, nn.Embedding):
        new = nn.Embedding(weight.shape[0], weight.shape[1], device=old.device, dtype=old.dtype)
    else:
        new = nn.Linear(weight.shape[1], weight.shape[0], bias=False, device=old.device, dtype=old.dtype)
    with torch.no_grad():
        new.weight.copy_(weight)
    return new


def carried_over(before: dict[str, torch.Tensor], model: DiVLA, embodiment: str) -> dict[str, list]:
    """Compares a state dict from before adaptation with the adapted model.

    Returns ``{"changed": [...], "missing": [...]}``: keys (outside the new embodiment's adapters)
    whose values differ, or that are gone. Grown vocabulary matrices count as unchanged when their
    first rows equal the old ones. Both lists are empty after a correct adaptation.
    """
    after = model.state_dict()
    fresh = f"decoder.embodiments.{embodiment}."
    changed, missing = [], []
    for key, old in before.items():
        if key.startswith(fresh):
            continue
        if key not in after:
            missing.append(key)
            continue
        new = after[key]
        if new.shape != old.shape:
            if new.shape[1:] != old.shape[1:] or not torch.equal(new[: old.shape[0]], old):
                changed.append(key)
        elif not torch.equal(new, old):
            changed.append(key)
    return {"changed": changed, "missing": missing}

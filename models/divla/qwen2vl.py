"""Qwen2-VL as the DiVLA vision-language backbone (paper §3.1 and Appendix: LoRA, frozen vision).

The HF model is used piecewise rather than through its top-level ``forward``, because DiVLA
appends learned action-token embeddings (no vocabulary ids) and needs the hidden states at the
eos and action tokens:

1. views -> our own patchify (same layout as ``Qwen2VLImageProcessor``) -> the frozen vision tower
   and merger -> ``(S / 28)^2`` tokens per view, a fixed N for a fixed image size;
2. ids ``[<vision_start> <image_pad>*N <vision_end>]*V + text + placeholders*K`` -> input
   embeddings; image features are scattered into the ``<image_pad>`` slots and the action tokens
   replace the placeholders;
3. M-RoPE positions from ``get_rope_index`` (this is where transformers 5 needs
   ``mm_token_type_ids``), then the language model with an HF ``DynamicCache``.

Weights come from a LOCAL directory (``qwen_path``; Hub ids are rejected, nothing is downloaded)
or are random from a :class:`~models.divla.configuration.Qwen2VLArch` (tests, benchmarks).
"""

from __future__ import annotations

import inspect
import json
import re
from pathlib import Path

import torch

from ..common.tokenizer import TextTokenizer, WordTokenizer
from .backbone import BackboneOutput, GenerationState, VLMBackbone
from .configuration import BackboneConfig, Qwen2VLArch
from .vision import images_to_float, resize_views

# Qwen2-VL's image processor normalizes with OpenAI CLIP statistics.
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


def resolve_local_dir(path: str | Path) -> Path:
    """Returns ``path`` if it is a local model directory; never downloads.

    Raises:
        ValueError: ``path`` looks like a Hugging Face Hub id, or is not a directory with a
            config.json.
    """
    p = Path(path).expanduser()
    if p.is_dir() and (p / "config.json").is_file():
        return p
    if not p.exists() and _HUB_ID.match(str(path)):
        raise ValueError(
            f"qwen_path={str(path)!r} looks like a Hugging Face Hub id. This project never "
            "downloads weights: fetch the model elsewhere (e.g. `hf download "
            f"{path} --local-dir DIR`) and set qwen_path to that local DIR."
        )
    raise ValueError(f"qwen_path={str(path)!r} is not a local directory containing config.json")


def _processor_stats(qwen_path: str | None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Image mean/std from a local processor config, else Qwen2-VL's defaults (OpenAI CLIP)."""
    if qwen_path is not None:
        path = Path(qwen_path) / "preprocessor_config.json"
        if path.is_file():
            data = json.loads(path.read_text())
            return tuple(data.get("image_mean", CLIP_MEAN)), tuple(data.get("image_std", CLIP_STD))
    return CLIP_MEAN, CLIP_STD


def arch_to_hf_config(arch: Qwen2VLArch, vocab_size: int | None = None):
    """Builds a ``transformers.Qwen2VLConfig`` from architecture numbers."""
    from transformers import Qwen2VLConfig

    vocab = vocab_size or arch.vocab_size
    text = {
        "vocab_size": vocab,
        "hidden_size": arch.hidden_size,
        "intermediate_size": arch.intermediate_size,
        "num_hidden_layers": arch.num_hidden_layers,
        "num_attention_heads": arch.num_attention_heads,
        "num_key_value_heads": arch.num_key_value_heads,
        "rms_norm_eps": arch.rms_norm_eps,
        "max_position_embeddings": arch.max_position_embeddings,
        "rope_parameters": {
            "rope_type": "default",
            "rope_theta": arch.rope_theta,
            "mrope_section": list(arch.mrope_section),
        },
    }
    vision = {
        "depth": arch.vision_depth,
        "embed_dim": arch.vision_embed_dim,
        "hidden_size": arch.hidden_size,
        "num_heads": arch.vision_num_heads,
        "mlp_ratio": arch.vision_mlp_ratio,
        "patch_size": arch.patch_size,
        "spatial_merge_size": arch.spatial_merge_size,
        "temporal_patch_size": arch.temporal_patch_size,
    }
    # Qwen's bos/eos ids (151643/151645) exist only in the real vocabularies; a toy has none.
    if vocab <= 151645:
        text.update(bos_token_id=None, eos_token_id=None)
    return Qwen2VLConfig(
        text_config=text,
        vision_config=vision,
        tie_word_embeddings=arch.tie_word_embeddings,
        image_token_id=arch.image_token_id,
        video_token_id=arch.video_token_id,
        vision_start_token_id=arch.vision_start_token_id,
        vision_end_token_id=arch.vision_end_token_id,
    )


def patchify(
    images: torch.Tensor, patch_size: int, merge_size: int, temporal_patch_size: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Flattens normalized images into Qwen2-VL's patch layout.

    Same ordering as ``Qwen2VLImageProcessor.patchify``: patches grouped by merge window, each
    patch repeated ``temporal_patch_size`` times because a still image is a 1-frame video.

    Args:
        images: (N, C, H, W) normalized float; H and W multiples of patch_size * merge_size.

    Returns:
        ``(pixel_values, grid_thw)``: (N * gh * gw, C * T * P * P) and (N, 3) long [1, gh, gw].
    """
    n, c, h, w = images.shape
    gh, gw = h // patch_size, w // patch_size
    x = images.reshape(
        n, c, gh // merge_size, merge_size, patch_size, gw // merge_size, merge_size, patch_size
    )
    x = x.permute(0, 2, 5, 3, 6, 1, 4, 7)  # (n, gh/m, gw/m, m, m, c, p, p)
    x = x.unsqueeze(6).expand(-1, -1, -1, -1, -1, -1, temporal_patch_size, -1, -1)
    pixel_values = x.reshape(n * gh * gw, c * temporal_patch_size * patch_size * patch_size)
    grid = torch.tensor([[1, gh, gw]] * n, dtype=torch.long, device=images.device)
    return pixel_values, grid


class Qwen2VLBackbone(VLMBackbone):
    """Qwen2-VL with a frozen vision tower and LoRA on the language model."""

    def __init__(
        self,
        cfg: BackboneConfig,
        num_views: int,
        tokenizer: TextTokenizer,
        hf_config=None,
    ):
        """Builds the backbone.

        Args:
            cfg: backbone config (kind "qwen2vl").
            num_views: number of camera views.
            tokenizer: the text tokenizer (its ids must not collide with the vision ids).
            hf_config: a saved ``Qwen2VLConfig`` (checkpoint reload: random init, then the
                checkpoint's weights are loaded over it); else ``cfg.qwen_path`` or ``cfg.qwen``.
        """
        super().__init__()
        from transformers import Qwen2VLForConditionalGeneration

        self.cfg = cfg
        self.tokenizer = tokenizer
        dtype = _DTYPES[cfg.dtype]
        if hf_config is not None:
            hf = Qwen2VLForConditionalGeneration._from_config(hf_config, dtype=dtype)
        elif cfg.qwen_path is not None:
            hf = Qwen2VLForConditionalGeneration.from_pretrained(
                str(resolve_local_dir(cfg.qwen_path)), local_files_only=True, dtype=dtype
            )
        else:
            hf = Qwen2VLForConditionalGeneration._from_config(
                arch_to_hf_config(cfg.qwen), dtype=dtype
            )
        self.hf = hf
        hc = hf.config
        vc = hc.vision_config
        self.hidden_size = hc.text_config.hidden_size
        self.image_token_id = hc.image_token_id
        vision_ids = (
            hc.image_token_id,
            hc.video_token_id,
            hc.vision_start_token_id,
            hc.vision_end_token_id,
        )
        if tokenizer.vocab_size > hc.text_config.vocab_size:
            raise ValueError(
                f"{tokenizer.vocab_size=} exceeds the LM's {hc.text_config.vocab_size=}"
            )
        if isinstance(tokenizer, WordTokenizer) and tokenizer.vocab_size > min(vision_ids):
            raise ValueError(
                f"word vocabulary of {tokenizer.vocab_size} would overlap Qwen's vision token ids "
                f"{vision_ids}; use a smaller vocabulary or a larger arch vocab_size"
            )
        self.patch_size, self.merge = vc.patch_size, vc.spatial_merge_size
        self.temporal = vc.temporal_patch_size
        grid = cfg.internal_image_size // self.patch_size
        self.tokens_per_view = (grid // self.merge) ** 2
        self.num_views = num_views
        block = [hc.vision_start_token_id] + [hc.image_token_id] * self.tokens_per_view
        self.register_buffer(
            "vision_ids",
            torch.tensor((block + [hc.vision_end_token_id]) * num_views),
            persistent=False,
        )
        mean, std = _processor_stats(cfg.qwen_path if hf_config is None else None)
        # Persistent, so a checkpoint keeps the statistics of the processor it was built with.
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1))
        # Paper Appendix: "The visual encoder and VLM are frozen. We apply LoRA on VLM".
        for p in hf.parameters():
            p.requires_grad_(False)
        if cfg.lora_rank > 0:
            from peft import LoraConfig, inject_adapter_in_model

            names = "|".join(re.escape(m) for m in cfg.lora_target_modules)
            lora = LoraConfig(
                r=cfg.lora_rank,
                lora_alpha=cfg.lora_alpha,
                lora_dropout=cfg.lora_dropout,
                # Regex: only the language model's projections, never the vision tower's.
                target_modules=rf".*language_model.*\.({names})",
            )
            inject_adapter_in_model(lora, hf)
            for n, p in hf.named_parameters():
                p.requires_grad_("lora_" in n)
        else:
            for p in hf.model.language_model.parameters():
                p.requires_grad_(True)
            for p in hf.lm_head.parameters():
                p.requires_grad_(True)
        params = inspect.signature(type(hf.model.language_model).forward).parameters
        self._cache_kw = "cache" if "cache" in params else "past_key_values"

    @property
    def embed_dtype(self) -> torch.dtype:
        return self.hf.model.language_model.embed_tokens.weight.dtype

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        return self.hf.model.language_model.embed_tokens(ids)

    def save_extra(self, directory: Path) -> None:
        """Saves the HF architecture config so a checkpoint rebuilds without ``qwen_path``."""
        self.hf.config.save_pretrained(str(directory))

    def _visual_features(self, images: torch.Tensor) -> torch.Tensor:
        """(B, V, 3, H, W) -> (B * V * N, d) merged vision tokens (frozen tower)."""
        x = resize_views(images_to_float(images), self.cfg.internal_image_size)
        x = (x - self.mean) / self.std
        pixel_values, grid = patchify(x, self.patch_size, self.merge, self.temporal)
        out = self.hf.model.get_image_features(pixel_values.to(self.embed_dtype), grid)
        return torch.cat(out.pooler_output, dim=0), grid

    def _sequence(self, images, input_ids, attention_mask, action_embeds):
        """Builds embeddings, mask, ids and M-RoPE positions for a full sequence."""
        b, v = images.shape[:2]
        if v != self.num_views:
            raise ValueError(f"expected {self.num_views} camera views, got {v}")
        dev = input_ids.device
        vis_ids = self.vision_ids.to(dev).expand(b, -1)
        ids = [vis_ids, input_ids]
        if action_embeds is not None:
            k = action_embeds.shape[1]
            ids.append(torch.full((b, k), self.tokenizer.pad_id, dtype=torch.long, device=dev))
        ids = torch.cat(ids, 1)
        mask = torch.cat(
            [
                torch.ones_like(vis_ids),
                attention_mask.long(),
                torch.ones_like(ids[:, vis_ids.shape[1] + input_ids.shape[1] :]),
            ],
            1,
        )
        embeds = self.embed_tokens(ids)
        feats, grid = self._visual_features(images)
        image_slots = (ids == self.image_token_id)[..., None]
        embeds = embeds.masked_scatter(image_slots, feats.to(embeds.dtype))
        if action_embeds is not None:
            embeds = torch.cat([embeds[:, :-k], action_embeds.to(embeds.dtype)], 1)
        mm_types = (ids == self.image_token_id).int()
        pos, _ = self.hf.model.get_rope_index(
            ids, mm_token_type_ids=mm_types, image_grid_thw=grid, attention_mask=mask
        )
        return embeds, mask, pos

    def _lm(self, embeds, mask, pos, cache):
        kwargs = {self._cache_kw: cache}
        out = self.hf.model.language_model(
            inputs_embeds=embeds,
            attention_mask=mask,
            position_ids=pos,
            use_cache=cache is not None,
            **kwargs,
        )
        return out.last_hidden_state

    def forward(self, images, input_ids, attention_mask, action_embeds=None) -> BackboneOutput:
        """Shapes: images (B, V, 3, H, W), input_ids (B, L), action_embeds (B, K, d)."""
        embeds, mask, pos = self._sequence(images, input_ids, attention_mask, action_embeds)
        hidden = self._lm(embeds, mask, pos, None)
        nv, n_text = self.vision_ids.numel(), input_ids.shape[1]
        text_hidden = hidden[:, nv : nv + n_text]
        action_hidden = hidden[:, nv + n_text :] if action_embeds is not None else None
        return BackboneOutput(self.hf.lm_head(text_hidden), text_hidden, action_hidden)

    def prefill(self, images, input_ids, attention_mask):
        """Shapes: images (B, V, 3, H, W), input_ids (B, L) -> logits (B, L, vocab), state."""
        from transformers import DynamicCache

        embeds, mask, pos = self._sequence(images, input_ids, attention_mask, None)
        cache = DynamicCache(config=self.hf.config.text_config)
        hidden = self._lm(embeds, mask, pos, cache)
        # Text after the images continues at max(position) + 1 (Qwen's rope_deltas).
        next_pos = pos.amax(dim=(0, 2)) + 1
        state = GenerationState(cache=cache, mask=mask, next_pos=next_pos)
        return self.hf.lm_head(hidden[:, self.vision_ids.numel() :]), state

    def extend(self, embeds, mask, state):
        """Shapes: embeds (B, T, d), mask (B, T) -> hidden (B, T, d), logits (B, T, vocab)."""
        mask = mask.long()
        pos = (state.next_pos[:, None] + mask.cumsum(1) - 1).clamp(min=0)
        full_mask = torch.cat([state.mask, mask], 1)
        hidden = self._lm(
            embeds.to(self.embed_dtype), full_mask, pos[None].expand(3, -1, -1), state.cache
        )
        state.mask = full_mask
        state.next_pos = state.next_pos + mask.sum(1)
        return hidden, self.hf.lm_head(hidden)

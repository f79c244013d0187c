"""DiVLA: vision-language backbone -> action tokens -> projection -> diffusion decoder (§3).

Sequence (paper §3.1): ``[visual tokens][instruction][reasoning][eos][K action tokens]``. The LM
is trained with next-token prediction on the reasoning, the decoder with the denoising loss,
``L = L_diff + alpha * L_ntp`` with alpha = 10 (§3.2). At inference the reasoning is generated
greedily (KV cache, length cap), then the eos and the action tokens run through the LM; the action
tokens' final hidden states, projected, condition the U-Net, and the eos hidden state (the
reasoning embedding) modulates it through FiLM (reasoning injection).

The Diffusion Policy baseline (backbone kind "vision_only") replaces the LM by per-view pooled
visual tokens plus a mean-of-embeddings instruction encoder, a stand-in for the DistilBERT
instruction encoder the paper's DP used (Appendix), with no download.

Training batch format (:meth:`DiVLA.compute_loss`), all tensors on the model's device:

* ``images``: (B, V, 3, H, W) uint8 or float in [0, 1], views in ``config.camera_names`` order,
  H = W = ``config.image_size``;
* ``state``: (B, S) raw robot state;
* ``actions``: (B, H, D) raw action chunk (H = ``config.decoder.horizon``);
* ``action_is_pad``: (B, H) bool, True for steps past the episode end (optional). Their error
  terms are dropped from L_diff; fill those steps by repeating the episode's last action (the
  Diffusion Policy / LeRobot convention), since the U-Net's convolutions still see their values;
* ``input_ids``, ``attention_mask``, ``labels``: (B, L) from
  :func:`models.common.tokenizer.collate_text` (left padded, ending with the eos token);
* ``embodiment``: str, one embodiment per batch (default: the first in the config);
* ``subgoal``: (B, D) raw targets at the end of each sample's subtask (only read, and then
  required, when ``config.subgoal_weight > 0``).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..common.data_parallel import WHOLE, Shard
from ..common.normalization import Normalizer
from ..common.tokenizer import IGNORE_INDEX, HFTokenizer, TextTokenizer, WordTokenizer, collate_text
from .action_decoder import ActionDecoder
from .backbone import VLMBackbone
from .configuration import DiVLAConfig, EmbodimentConfig
from .lm import BuiltinBackbone
from .vision import VisionEncoder, center_crop_views


class ActionTokenProjection(nn.Module):
    """Two MLP layers with LayerNorm, LLaVA-style, from LM width to the decoder's (paper §3.1)."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_dim, out_dim),
            nn.LayerNorm(out_dim),
            nn.GELU(),
            nn.Linear(out_dim, out_dim),
            nn.LayerNorm(out_dim),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, T, in_dim) -> (B, T, out_dim)."""
        return self.net(x)


class InstructionEncoder(nn.Module):
    """Mean of learned word embeddings over the instruction (DP baseline only)."""

    def __init__(self, vocab_size: int, dim: int):
        super().__init__()
        self.embed = nn.Embedding(vocab_size, dim)

    def forward(self, ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """ids, mask: (B, L) -> (B, dim)."""
        m = mask.float()[..., None]
        return (self.embed(ids) * m).sum(1) / m.sum(1).clamp(min=1.0)


def build_backbone(cfg: DiVLAConfig, tokenizer: TextTokenizer, hf_config=None) -> VLMBackbone:
    """The configured backbone (built-in LM or Qwen2-VL)."""
    if cfg.backbone.kind == "builtin":
        return BuiltinBackbone(cfg.backbone, len(cfg.camera_names), tokenizer)
    from .qwen2vl import Qwen2VLBackbone  # transformers is only needed here.

    return Qwen2VLBackbone(cfg.backbone, len(cfg.camera_names), tokenizer, hf_config=hf_config)


def build_model(
    config: DiVLAConfig,
    *,
    vocab_texts: Sequence[str] | None = None,
    tokenizer: TextTokenizer | None = None,
) -> DiVLA:
    """A fresh model with the right tokenizer (the usual entry point before training).

    Args:
        config: model config.
        vocab_texts: all instruction and reasoning strings of the dataset, for the word
            tokenizer of the built-in and Diffusion Policy backbones.
        tokenizer: an explicit tokenizer instead. For Qwen2-VL with a local ``qwen_path`` the
            default is that directory's tokenizer.

    Raises:
        ValueError: no tokenizer can be made (no texts and no local Qwen directory).
    """
    if tokenizer is None:
        if config.backbone.kind == "qwen2vl" and config.backbone.qwen_path is not None:
            tokenizer = HFTokenizer.from_directory(config.backbone.qwen_path)
        elif vocab_texts is not None:
            tokenizer = WordTokenizer.build(vocab_texts)
        else:
            raise ValueError(
                "build_model needs vocab_texts (the dataset's instructions and reasonings) or a "
                "tokenizer"
            )
    return DiVLA(config, tokenizer)


class DiVLA(nn.Module):
    """The DiVLA network (and, by config, its no-injection and Diffusion Policy baselines)."""

    def __init__(self, config: DiVLAConfig, tokenizer: TextTokenizer, *, hf_config=None):
        """Builds the backbone (or the DP image encoder), projection, decoder and normalizer.

        Args:
            config: model config (copied; :meth:`add_embodiment` extends the copy).
            tokenizer: built from the dataset text (models.common.tokenizer.WordTokenizer.build) or Qwen's.
            hf_config: saved Qwen2VLConfig when reloading a Qwen checkpoint (see checkpoint.py).
        """
        super().__init__()
        self.config = copy.deepcopy(config)
        cfg = self.config
        self.tokenizer = tokenizer
        n_views = len(cfg.camera_names)
        if cfg.has_lm:
            self.backbone = build_backbone(cfg, tokenizer, hf_config)
            width = self.backbone.hidden_size
            # K learnable action tokens appended after the reasoning (paper §3.1).
            self.action_tokens = nn.Parameter(torch.randn(cfg.num_action_tokens, width) * 0.02)
            n_cond = cfg.num_action_tokens
        else:
            width = cfg.backbone.lm_width
            self.vision = VisionEncoder(cfg.backbone, n_views, width)
            self.instruction_encoder = InstructionEncoder(tokenizer.vocab_size, width)
            n_cond = n_views + 1  # one pooled token per view + the instruction.
        self.projection = ActionTokenProjection(width, cfg.projection_dim)
        cond_dim = cfg.projection_dim * (n_cond if cfg.cond_pooling == "flatten" else 1)
        reasoning_dim = width if (cfg.reasoning_injection and cfg.has_lm) else None
        self.decoder = ActionDecoder(cfg.decoder, cond_dim, reasoning_dim, cfg.embodiments)
        self._cond_dim = cond_dim
        # The optional subgoal head (config.subgoal_weight), one per robot like the action heads.
        self.subgoal_heads = nn.ModuleDict(
            {e.name: self._subgoal_head(e.action_dim) for e in cfg.embodiments}
        ) if cfg.subgoal_weight > 0 else None
        self.normalizer = Normalizer(
            {"action": cfg.action_norm, "state": cfg.state_norm},
            {e.name: {"action": self.action_stats_width(e.action_dim), "state": e.state_dim}
             for e in cfg.embodiments},
        )

    def _subgoal_head(self, action_dim: int) -> nn.Module:
        hidden = self.config.decoder.head_hidden_dim
        return nn.Sequential(nn.Linear(self._cond_dim, hidden), nn.Mish(), nn.Linear(hidden, action_dim))

    # ------------------------------------------------------------------ setup
    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def set_normalization(self, embodiment: str, *, action: dict, state: dict) -> None:
        """Stores statistics (``{"min","max"}`` or ``{"mean","std"}`` arrays) for one robot."""
        self.normalizer.set_stats(embodiment, "action", action)
        self.normalizer.set_stats(embodiment, "state", state)

    def add_embodiment(self, name: str, action_dim: int, state_dim: int | None = None) -> None:
        """Adds a robot with fresh adapters/head; all existing weights stay (paper §3.1).

        Args:
            name: new embodiment name.
            action_dim: its action width D.
            state_dim: its state width S (default: ``action_dim``).
        """
        state_dim = action_dim if state_dim is None else state_dim
        spec = EmbodimentConfig(name, action_dim, state_dim)
        self.decoder.add_embodiment(name, action_dim, state_dim)
        if self.subgoal_heads is not None:
            self.subgoal_heads[name] = self._subgoal_head(action_dim).to(self.device)
        self.config.embodiments = (*self.config.embodiments, spec)
        self.normalizer.add_embodiment(name, {"action": self.action_stats_width(action_dim), "state": state_dim})

    def action_stats_width(self, action_dim: int) -> int:
        """How many action statistics a robot of width D has: D, or H x D per chunk step."""
        return action_dim * (self.config.decoder.horizon if self.config.action_norm_per_step else 1)

    def normalize_actions(self, chunks: torch.Tensor, embodiment: str, inverse: bool = False) -> torch.Tensor:
        """(B, H, D) chunks in the robot's action frame <-> normalized, per joint or per step."""
        return self.normalizer.normalize_chunks(chunks, embodiment, per_step=self.config.action_norm_per_step,
                                                inverse=inverse)

    def to_action_frame(self, actions: torch.Tensor, state: torch.Tensor, embodiment: str) -> torch.Tensor:
        """Raw (B, H, D) robot actions -> the frame the robot's head models (its action_frame)."""
        if self.config.embodiment(embodiment).action_frame == "relative":
            return actions.float() - state.float()[:, None, :]
        return actions

    def actions_from_normalized(self, x: torch.Tensor, state: torch.Tensor, embodiment: str) -> torch.Tensor:
        """Decoder output (B, H, D), normalized, -> raw robot actions, given the raw (B, S) state."""
        a = self.normalize_actions(x, embodiment, inverse=True)
        if self.config.embodiment(embodiment).action_frame == "relative":
            a = a + state.float().to(a.device)[:, None, :]
        return a

    # ------------------------------------------------------------------ conditioning
    def _pool(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, T, d) condition tokens -> projected and pooled (B, cond_dim) float32."""
        z = self.projection(tokens.float())
        return z.flatten(1) if self.config.cond_pooling == "flatten" else z.mean(1)

    def _dp_condition(self, images, input_ids, prompt_mask) -> torch.Tensor:
        v = len(self.config.camera_names)
        vis = self.vision(images)  # (B, V * N, d)
        per_view = vis.reshape(vis.shape[0], v, -1, vis.shape[-1]).mean(2)  # (B, V, d)
        instr = self.instruction_encoder(input_ids, prompt_mask)[:, None]  # (B, 1, d)
        return self._pool(torch.cat([per_view, instr], 1))

    def _check_images(self, images: torch.Tensor) -> None:
        v, s = len(self.config.camera_names), self.config.image_size
        if images.ndim != 5 or tuple(images.shape[1:]) != (v, 3, s, s):
            raise ValueError(
                f"images must be (B, {v}, 3, {s}, {s}) for cameras {self.config.camera_names}, "
                f"got {tuple(images.shape)}"
            )

    # ------------------------------------------------------------------ training
    def compute_loss(
        self, batch: dict[str, Any], generator: torch.Generator | None = None,
        diffusion_repeats: int = 1, shard: Shard = WHOLE,
    ) -> dict[str, torch.Tensor]:
        """Training loss ``L = L_diff + alpha * L_ntp`` (paper §3.2), plus
        ``subgoal_weight * L_subgoal`` when the config asks for it (not in the paper).

        Args:
            batch: see the module docstring for keys and shapes.
            generator: RNG for diffusion noise and timesteps (None: global RNG).
            diffusion_repeats: noise draws per sample for L_diff (ActionDecoder.loss).
            shard: this process's part of a data-parallel batch: per-sample noise is drawn for
                the global batch and token means are taken over it
                (models/common/data_parallel.py). The returned losses are this process's
                share; their mean over the processes is the global batch's loss.

        Returns:
            dict of scalars: ``loss`` (to backprop), ``diffusion_loss``, ``ntp_loss`` (0 without an
            LM or without labels), ``subgoal_loss`` (0 unless configured).
        """
        cfg = self.config
        emb = batch.get("embodiment", cfg.embodiments[0].name)
        images, ids, mask = batch["images"], batch["input_ids"], batch["attention_mask"]
        self._check_images(images)
        state = self.normalizer.normalize(batch["state"], emb, "state")
        actions = self.normalize_actions(self.to_action_frame(batch["actions"], batch["state"], emb), emb)
        if actions.shape[1] != cfg.decoder.horizon:
            raise ValueError(
                f"actions must have horizon {cfg.decoder.horizon}, got {actions.shape}"
            )
        labels = batch.get("labels")
        ntp = actions.new_zeros(())
        reasoning = None
        if cfg.has_lm:
            if not bool((ids[:, -1] == self.tokenizer.eos_id).all()):
                raise ValueError(
                    "every text row must end with the end-of-reasoning token (the reasoning "
                    "embedding is read there); build batches with collate_text(..., add_eos=True)"
                )
            b = ids.shape[0]
            out = self.backbone(images, ids, mask, self.action_tokens.expand(b, -1, -1))
            if labels is not None:
                logits = out.logits[:, :-1].float()
                target = labels[:, 1:]
                if shard.world > 1:  # every process joins the count's all-reduce
                    ntp = shard.mean(F.cross_entropy(logits.reshape(-1, logits.shape[-1]),
                                                     target.reshape(-1), ignore_index=IGNORE_INDEX,
                                                     reduction="sum"),
                                     (target != IGNORE_INDEX).sum())
                elif bool((target != IGNORE_INDEX).any()):
                    ntp = F.cross_entropy(
                        logits.reshape(-1, logits.shape[-1]),
                        target.reshape(-1),
                        ignore_index=IGNORE_INDEX,
                    )
            cond = self._pool(out.action_hidden)
            if self.decoder.injection is not None:
                reasoning = out.text_hidden[:, -1].float()
        else:
            prompt = mask.bool() if labels is None else mask.bool() & (labels == IGNORE_INDEX)
            cond = self._dp_condition(images, ids, prompt)
        diff = self.decoder.loss(
            actions, batch.get("action_is_pad"), cond, state, reasoning, emb, generator,
            diffusion_repeats, shard,
        )
        loss = diff + cfg.ntp_weight * ntp
        subgoal = actions.new_zeros(())
        if self.subgoal_heads is not None:
            if "subgoal" not in batch:
                raise ValueError(f"config.subgoal_weight={cfg.subgoal_weight} needs batch['subgoal'] "
                                 "(B, D), the targets at the end of each sample's subtask")
            target = self.normalizer.normalize(
                self.to_action_frame(batch["subgoal"][:, None], batch["state"], emb), emb, "action")
            subgoal = F.mse_loss(self.subgoal_heads[emb](cond), target[:, 0].float())
            loss = loss + cfg.subgoal_weight * subgoal
        return {"loss": loss, "diffusion_loss": diff, "ntp_loss": ntp, "subgoal_loss": subgoal}

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_action_chunk(
        self,
        images: torch.Tensor,
        state: torch.Tensor,
        instructions: list[str],
        *,
        embodiment: str | None = None,
        reasoning: list | None = None,
        generate_reasoning: bool = True,
        max_reasoning_tokens: int | None = None,
        generator: torch.Generator | None = None,
        num_inference_steps: int | None = None,
        use_cache: bool = True,
    ) -> dict[str, Any]:
        """Reasoning (generated or given) and a sampled action chunk.

        Args:
            images: (B, V, 3, H, W) uint8 or float in [0, 1].
            state: (B, S) raw state.
            instructions: B instruction strings.
            embodiment: robot name (default: the config's first).
            reasoning: per row, reasoning text or token ids to reuse (the reasoning cache);
                generation is skipped when given.
            generate_reasoning: False uses an empty reasoning (the "no reasoning" timing mode).
            max_reasoning_tokens: generation cap (default: config).
            generator: RNG for the initial diffusion noise.
            num_inference_steps: DDIM steps (default: config).
            use_cache: KV cache during generation.

        Returns:
            dict with ``actions`` (B, H, D) raw float32, ``actions_normalized`` (B, H, D),
            ``reasoning_ids`` (list of id lists) and ``reasoning`` (list of str).
        """
        cfg = self.config
        emb = embodiment or cfg.embodiments[0].name
        self._check_images(images)
        images = center_crop_views(images, cfg.eval_crop_area)  # the scale training saw
        state_n = self.normalizer.normalize(state, emb, "state")
        text = collate_text(
            self.tokenizer, instructions, reasoning, max_len=cfg.max_text_len, add_eos=False
        )
        ids = text["input_ids"].to(self.device)
        mask = text["attention_mask"].to(self.device)
        reasoning_emb = None
        reasoning_ids: list[list[int]] = [[] for _ in instructions]
        if cfg.has_lm:
            cap = max_reasoning_tokens or cfg.max_reasoning_tokens
            n_new = cap if (generate_reasoning and reasoning is None) else 0
            b = ids.shape[0]
            gen = self.backbone.generate(
                images,
                ids,
                mask,
                self.action_tokens.expand(b, -1, -1),
                max_new_tokens=n_new,
                use_cache=use_cache,
            )
            if reasoning is not None:
                reasoning_ids = [self._as_ids(r) for r in reasoning]
            else:
                reasoning_ids = gen.reasoning_ids
            cond = self._pool(gen.action_hidden)
            if self.decoder.injection is not None:
                reasoning_emb = gen.eos_hidden.float()
        else:
            cond = self._dp_condition(images, ids, mask.bool())
        x = self.decoder.sample(cond, state_n, reasoning_emb, emb, generator, num_inference_steps)
        return {
            "actions": self.actions_from_normalized(x, state, emb),
            "actions_normalized": x,
            "reasoning_ids": reasoning_ids,
            "reasoning": [self.tokenizer.decode(r) for r in reasoning_ids],
        }

    def _as_ids(self, r) -> list[int]:
        if r is None:
            return []
        if isinstance(r, str):
            return self.tokenizer.encode_reasoning(r)
        return [int(i) for i in np.asarray(r).reshape(-1)]

    def num_parameters(self, trainable_only: bool = False) -> int:
        """Parameter count (all, or only those with requires_grad)."""
        return sum(p.numel() for p in self.parameters() if p.requires_grad or not trainable_only)

"""Built-in vision-language backbone: multi-view ViT encoder + a small causal LM with a KV cache.

This stands in for Qwen2-VL (paper §3.1) when training from scratch on a CPU. The LM is
nanoGPT-like: pre-LN blocks, learned absolute positions, GELU MLPs, untied output head.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..common.tokenizer import TextTokenizer
from .backbone import BackboneOutput, GenerationState, VLMBackbone
from .configuration import BackboneConfig
from .vision import VisionEncoder

KVCache = list[tuple[torch.Tensor, torch.Tensor] | None]  # one (k, v) per layer: (B, h, S, hd).


class CausalSelfAttention(nn.Module):
    """Multi-head self-attention over the new tokens and any cached keys/values."""

    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.dropout = dropout

    def forward(
        self,
        x: torch.Tensor,
        allowed: torch.Tensor,
        past: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """x: (B, T, d); allowed: (B, 1, T, S) bool with S = past + T -> ((B, T, d), (k, v))."""
        b, t, d = x.shape
        q, k, v = self.qkv(x).view(b, t, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        if past is not None:
            k = torch.cat([past[0], k], dim=2)
            v = torch.cat([past[1], v], dim=2)
        p = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, dropout_p=p)
        return self.proj(y.transpose(1, 2).reshape(b, t, d)), (k, v)


class Block(nn.Module):
    """Pre-LN transformer block."""

    def __init__(self, width: int, heads: int, mlp_ratio: int, dropout: float):
        super().__init__()
        self.ln1 = nn.LayerNorm(width)
        self.attn = CausalSelfAttention(width, heads, dropout)
        self.ln2 = nn.LayerNorm(width)
        self.mlp = nn.Sequential(
            nn.Linear(width, width * mlp_ratio),
            nn.GELU(),
            nn.Linear(width * mlp_ratio, width),
            nn.Dropout(dropout),
        )

    def forward(self, x, allowed, past):
        """x: (B, T, d) -> ((B, T, d), (k, v))."""
        a, kv = self.attn(self.ln1(x), allowed, past)
        x = x + a
        return x + self.mlp(self.ln2(x)), kv


class BuiltinBackbone(VLMBackbone):
    """ViT + resampler visual tokens, then a causal LM over visual, text and action tokens."""

    def __init__(self, cfg: BackboneConfig, num_views: int, tokenizer: TextTokenizer):
        super().__init__()
        self.cfg = cfg
        self.tokenizer = tokenizer
        self.hidden_size = cfg.lm_width
        self.vision = VisionEncoder(cfg, num_views, cfg.lm_width)
        self.num_visual_tokens = num_views * cfg.num_visual_tokens
        self.tok_embed = nn.Embedding(tokenizer.vocab_size, cfg.lm_width)
        self.pos_embed = nn.Embedding(cfg.lm_max_seq_len, cfg.lm_width)
        self.blocks = nn.ModuleList(
            Block(cfg.lm_width, cfg.lm_heads, cfg.mlp_ratio, cfg.dropout)
            for _ in range(cfg.lm_depth)
        )
        self.ln_f = nn.LayerNorm(cfg.lm_width)
        self.lm_head = nn.Linear(cfg.lm_width, tokenizer.vocab_size, bias=False)
        self.apply(init_weights)

    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        return self.tok_embed(ids)

    def _run(
        self, x: torch.Tensor, mask: torch.Tensor, state: GenerationState | None
    ) -> torch.Tensor:
        """Runs the LM on new input embeddings.

        Args:
            x: (B, T, d) input embeddings (no positions yet).
            mask: (B, T) long, 1 for real tokens.
            state: cache to read and extend, or None for a cache-free pass.

        Returns:
            (B, T, d) final hidden states.
        """
        return run_causal(self.blocks, self.pos_embed, self.ln_f, x, mask, state, self.cfg.lm_max_seq_len,
                          "self.cfg.lm_max_seq_len", "; shorten the text (max_text_len, max_reasoning_tokens) "
                          "or raise lm_max_seq_len")

    def _sequence(self, images, input_ids, attention_mask, action_embeds):
        vis = self.vision(images)  # (B, Nv, d)
        parts = [vis, self.tok_embed(input_ids)]
        masks = [
            torch.ones(vis.shape[:2], dtype=torch.long, device=vis.device),
            attention_mask.long(),
        ]
        if action_embeds is not None:
            parts.append(action_embeds)
            masks.append(torch.ones(action_embeds.shape[:2], dtype=torch.long, device=vis.device))
        return torch.cat(parts, 1), torch.cat(masks, 1)

    def forward(self, images, input_ids, attention_mask, action_embeds=None) -> BackboneOutput:
        """Shapes: images (B, V, 3, H, W), input_ids (B, L), action_embeds (B, K, d)."""
        x, mask = self._sequence(images, input_ids, attention_mask, action_embeds)
        hidden = self._run(x, mask, None)
        nv, n_text = self.num_visual_tokens, input_ids.shape[1]
        text_hidden = hidden[:, nv : nv + n_text]
        action_hidden = hidden[:, nv + n_text :] if action_embeds is not None else None
        return BackboneOutput(self.lm_head(text_hidden), text_hidden, action_hidden)

    def prefill(self, images, input_ids, attention_mask):
        """Shapes: images (B, V, 3, H, W), input_ids (B, L) -> logits (B, L, vocab), state."""
        x, mask = self._sequence(images, input_ids, attention_mask, None)
        b = x.shape[0]
        state = GenerationState(
            cache=[None] * len(self.blocks),
            mask=mask[:, :0],
            next_pos=torch.zeros(b, dtype=torch.long, device=x.device),
        )
        hidden = self._run(x, mask, state)
        return self.lm_head(hidden[:, self.num_visual_tokens :]), state

    def extend(self, embeds, mask, state):
        """Shapes: embeds (B, T, d), mask (B, T) -> hidden (B, T, d), logits (B, T, vocab)."""
        hidden = self._run(embeds, mask, state)
        return hidden, self.lm_head(hidden)


def run_causal(blocks, pos_embed: nn.Embedding, ln_f: nn.Module, x: torch.Tensor, mask: torch.Tensor,
               state: GenerationState | None, max_positions: int, name: str, hint: str = "") -> torch.Tensor:
    """Final hidden states (B, T, d) of new input embeddings ``x`` through causal ``blocks``, after
    the keys cached in ``state`` (None: a cache-free pass), which grows by them.

    ``mask`` (B, T): 1 for real tokens. Positions count real tokens only, so padding anywhere in
    the sequence moves nothing; padding never attends or is attended. A position past
    ``max_positions`` is a ValueError naming the bound (``name``) and what to do (``hint``).
    """
    b, t, _ = x.shape
    mask = mask.long()
    start = state.next_pos if state is not None else torch.zeros(b, dtype=torch.long)
    pos = start.to(x.device)[:, None] + mask.cumsum(1) - 1
    pos = pos.clamp(min=0)  # padding never attends or is attended; any valid index will do.
    if int(pos.max()) >= max_positions:
        raise ValueError(f"sequence position {int(pos.max())} exceeds {name}={max_positions}{hint}")
    x = x + pos_embed(pos)
    past_mask = state.mask if state is not None else mask[:, :0]
    key_mask = torch.cat([past_mask, mask], dim=1).bool()  # (B, S)
    s = key_mask.shape[1]
    q_idx = torch.arange(s - t, s, device=x.device)[:, None]
    k_idx = torch.arange(s, device=x.device)[None, :]
    allowed = (k_idx <= q_idx)[None] & key_mask[:, None, :]
    # Every query may see itself, so a padding row is never fully masked (SDPA would NaN).
    allowed = (allowed | (k_idx == q_idx)[None])[:, None]  # (B, 1, T, S)
    cache: KVCache = state.cache if state is not None else [None] * len(blocks)
    for i, block in enumerate(blocks):
        x, cache[i] = block(x, allowed, cache[i])
    if state is not None:
        state.mask = key_mask.long()
        state.next_pos = start + mask.sum(1)
    return ln_f(x)


def init_weights(module: nn.Module) -> None:
    # GPT-2 initialisation: small normal weights, zero biases.
    if isinstance(module, (nn.Linear, nn.Embedding)):
        nn.init.normal_(module.weight, std=0.02)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)

"""The vision-language backbone interface and the reasoning-generation loop shared by backbones.

A backbone reads ``[visual tokens][prompt + reasoning + eos][K action tokens]`` (paper §3.1) and
returns the LM's next-token logits over the text, the hidden state at the end-of-reasoning token
(the reasoning embedding for the injection module) and the hidden states of the action tokens
(which the projection layer maps to the diffusion decoder's condition).

Text batches are left padded (see tokenizer.py), so the eos token is the last text column and the
action tokens follow it in every row. Position ids come from the cumulative attention mask, so
padding in the middle of a sequence is equivalent to padding at its start.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from ..common.tokenizer import TextTokenizer


@dataclass
class BackboneOutput:
    """Teacher-forced pass over a full sequence."""

    logits: torch.Tensor  # (B, L, vocab): logits[:, t] predicts text token t + 1.
    text_hidden: torch.Tensor  # (B, L, d); text_hidden[:, -1] is the eos (reasoning) embedding.
    action_hidden: torch.Tensor | None  # (B, K, d), or None when no action tokens were given.


@dataclass
class GenerationState:
    """Incremental-decoding state owned by one generation call."""

    cache: Any  # backbone-specific KV cache.
    mask: torch.Tensor  # (B, S) long: 1 for every real token fed so far (visual tokens included).
    next_pos: torch.Tensor  # (B,) long: position id the next real token gets.


@dataclass
class GenerationOutput:
    """Result of :meth:`VLMBackbone.generate`."""

    reasoning_ids: list[list[int]]  # generated tokens per row, without the eos.
    eos_hidden: torch.Tensor  # (B, d) LM hidden state at the end-of-reasoning token.
    action_hidden: torch.Tensor  # (B, K, d) LM hidden states at the action tokens.


class VLMBackbone(nn.Module, abc.ABC):
    """Interface of a vision-language backbone (built-in or Qwen2-VL)."""

    hidden_size: int
    tokenizer: TextTokenizer

    @abc.abstractmethod
    def forward(
        self,
        images: torch.Tensor,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor,
        action_embeds: torch.Tensor | None = None,
    ) -> BackboneOutput:
        """Teacher-forced pass (training, and generation without a KV cache).

        Args:
            images: (B, V, 3, H, W) uint8 or float in [0, 1].
            input_ids: (B, L) long, left padded.
            attention_mask: (B, L), 1 for real tokens.
            action_embeds: (B, K, d) learned action tokens appended after the text, or None.
        """

    @abc.abstractmethod
    def prefill(
        self, images: torch.Tensor, input_ids: torch.Tensor, attention_mask: torch.Tensor
    ) -> tuple[torch.Tensor, GenerationState]:
        """Runs visual tokens + prompt, filling a KV cache.

        Returns:
            ``(logits, state)``: logits (B, L, vocab) over the prompt, and the decoding state.
        """

    @abc.abstractmethod
    def extend(
        self, embeds: torch.Tensor, mask: torch.Tensor, state: GenerationState
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Feeds new input embeddings through the cached LM; updates ``state`` in place.

        Args:
            embeds: (B, T, d) input embeddings.
            mask: (B, T) long, 0 for rows that feed padding at a step (finished rows).
            state: from :meth:`prefill`.

        Returns:
            ``(hidden, logits)``: (B, T, d) final-layer hidden states and (B, T, vocab) logits.
        """

    @abc.abstractmethod
    def embed_tokens(self, ids: torch.Tensor) -> torch.Tensor:
        """(B, T) long -> (B, T, d) input embeddings."""

    @torch.no_grad()
    def generate(
        self,
        images: torch.Tensor,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor,
        action_embeds: torch.Tensor,
        *,
        max_new_tokens: int,
        use_cache: bool = True,
    ) -> GenerationOutput:
        """Greedy reasoning generation, then the eos and action tokens (paper §3.1).

        The prompt may already end with reasoning tokens (a cached reasoning); ``max_new_tokens=0``
        then skips generation and only runs the eos + action-token pass.

        Args:
            images: (B, V, 3, H, W).
            input_ids: (B, L) left-padded prompt ids (no eos).
            attention_mask: (B, L).
            action_embeds: (B, K, d).
            max_new_tokens: length cap; rows that reach it get an eos appended.
            use_cache: False recomputes the full teacher-forced :meth:`forward` at every step (slow;
                used by tests to check the KV cache).
        """
        b = input_ids.shape[0]
        eos = self.tokenizer.eos_id
        pad = self.tokenizer.pad_id
        device = input_ids.device
        ids, mask = input_ids, attention_mask.long()
        state = None
        generated: list[list[int]] = [[] for _ in range(b)]
        if max_new_tokens > 0:
            if use_cache:
                logits, state = self.prefill(images, ids, mask)
            else:
                logits = self(images, ids, mask).logits
            finished = torch.zeros(b, dtype=torch.bool, device=device)
            for _ in range(max_new_tokens):
                nxt = logits[:, -1].argmax(-1)
                finished |= nxt == eos
                if bool(finished.all()):
                    break
                for row in torch.nonzero(~finished).flatten().tolist():
                    generated[row].append(int(nxt[row]))
                # Finished rows feed a masked pad so the batch stays rectangular.
                feed = torch.where(finished, torch.full_like(nxt, pad), nxt)[:, None]
                feed_mask = (~finished).long()[:, None]
                if use_cache:
                    _, logits = self.extend(self.embed_tokens(feed), feed_mask, state)
                else:
                    ids = torch.cat([ids, feed], dim=1)
                    mask = torch.cat([mask, feed_mask], dim=1)
                    logits = self(images, ids, mask).logits
        # Rows that hit the cap get their eos here, like rows that emitted it.
        eos_col = torch.full((b, 1), eos, dtype=torch.long, device=device)
        if state is not None:
            chunk = torch.cat([self.embed_tokens(eos_col), action_embeds.to(self.embed_dtype)], 1)
            ones = torch.ones(chunk.shape[:2], dtype=torch.long, device=device)
            hidden, _ = self.extend(chunk, ones, state)
            return GenerationOutput(generated, hidden[:, 0], hidden[:, 1:])
        ids = torch.cat([ids, eos_col], dim=1)
        mask = torch.cat([mask, torch.ones_like(eos_col)], dim=1)
        out = self(images, ids, mask, action_embeds)
        return GenerationOutput(generated, out.text_hidden[:, -1], out.action_hidden)

    @property
    def embed_dtype(self) -> torch.dtype:
        """dtype of the LM input embeddings (bf16 for a bf16 Qwen)."""
        return torch.float32

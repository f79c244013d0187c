"""DiVLA over object tokens: the paper's reasoning-and-action pipeline on a perception front end.

The image DiVLA-tiny (models/divla/modeling.py) must learn to see from ~100 demonstrations on a CPU, and
does not (docs/experiments/image_divla.md). This variant keeps everything of DiVLA after the vision
encoder and replaces the encoder by object tokens, one per object slot of the privileged
observation (models/baselines/slots.py: position, tool-frame offset, rotation, identity), which a
frozen perception module fills from the cameras at run time (divla_drake/localizer.py) or the
simulator gives as ground truth in training:

``[object tokens][velocity + state token][instruction][reasoning][eos][K action tokens]`` through a small
causal LM; L_ntp on the reasoning and eos (the expert's subtask phrase); the K action tokens'
final hidden states, through the two-layer LayerNorm projection, condition the diffusion decoder;
the eos hidden state (the reasoning embedding) FiLM-modulates it (reasoning injection, off for the
ablation); L = L_diff + ntp_weight * L_ntp with ntp_weight = 10 (paper §3.2). The decoder, action
frame and per-embodiment head are those of the privileged policy (the same ActionDecoder). With
``lm.slot_skip`` the decoder's condition also adds the privileged policy's MLP over the slots (a
departure from the paper, whose decoder sees the scene only through the action tokens).

Positions are counted over the real tokens only, so left padding inside the sequence does not move
them. Generation is greedy over a KV cache: the prefix and prompt run once, then one token per
step, and the eos and action tokens extend the same cache (issue #38; ``use_cache=False`` keeps
the full re-run per token as the reference the tests compare it with).
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from ..common.config_io import ConfigError
from ..common.data_parallel import WHOLE, Shard
from ..common.tokenizer import IGNORE_INDEX, TextTokenizer, collate_text
from ..divla.action_decoder import ActionDecoder
from ..divla.backbone import GenerationState
from ..divla.lm import Block, init_weights, run_causal
from ..divla.modeling import ActionTokenProjection
from .slot_config import PrivilegedConfig
from .slot_policy import SlotPolicy, slot_encoder
from .slots import OBJECT_FEATURES, order_slots


class ObjectDiVLA(SlotPolicy):
    """DiVLA's LM, action tokens, projection and reasoning injection over object tokens."""

    def __init__(self, config: PrivilegedConfig, tokenizer: TextTokenizer):
        if config.lm is None:
            raise ConfigError("ObjectDiVLA needs config.lm (an ObjectLMConfig)")
        if config.slot_order != "nearest":
            raise ConfigError("ObjectDiVLA reads one token per slot: it needs slot_order='nearest'")
        super().__init__(config)
        cfg, lm = self.config, self.config.lm
        self.tokenizer = tokenizer
        n_id = len(cfg.identities)
        self.n_slots = min(cfg.max_objects, n_id)
        self.slot_in = nn.Linear(OBJECT_FEATURES + n_id, lm.width)
        self.velocity_in = nn.Linear(cfg._extra, lm.width) if cfg._extra else None
        self.state_in = nn.Linear(cfg.embodiment.state_dim, lm.width) if lm.state_token else None
        self.tok_emb = nn.Embedding(tokenizer.vocab_size, lm.width)
        self.pos_emb = nn.Embedding(lm.max_positions, lm.width)
        self.blocks = nn.ModuleList(Block(lm.width, lm.heads, lm.mlp_ratio, 0.0) for _ in range(lm.layers))
        self.ln_f = nn.LayerNorm(lm.width)
        self.lm_head = nn.Linear(lm.width, tokenizer.vocab_size, bias=False)
        self.apply(init_weights)
        if self.state_in is not None:  # zero: a model fine-tuned from one without it starts the same
            nn.init.zeros_(self.state_in.weight)
        self.action_tokens = nn.Parameter(torch.randn(lm.num_action_tokens, lm.width) * 0.02)
        if cfg.cond_dim % lm.num_action_tokens:
            raise ConfigError(f"cond_dim ({cfg.cond_dim}) must be a multiple of lm.num_action_tokens "
                              f"({lm.num_action_tokens})")
        # Each action token projects to cond_dim / K, flattened to cond_dim: the decoder the same
        # size as the privileged policy's (a 4x wider condition doubled its CPU step).
        self.projection = ActionTokenProjection(lm.width, cfg.cond_dim // lm.num_action_tokens)
        self.decoder = ActionDecoder(cfg.decoder, cfg.cond_dim,
                                     lm.width if lm.reasoning_injection else None, (cfg.embodiment,))
        # Built last, so the other weights draw the same initialisation with or without it.
        self.slot_mlp = slot_encoder(cfg) if lm.slot_skip else None
        self.subgoal_head = None
        self._build_last()

    def _build_last(self) -> None:
        """The training-only subgoal head, built after every other layer (a subclass that adds
        layers calls this after them), so the rest draw the same initialisation without it."""
        self.subgoal_head = self._subgoal_head()

    def _subgoal_input(self, cond: torch.Tensor, h: torch.Tensor, text_end: int, obs: torch.Tensor,
                       state_n: torch.Tensor) -> torch.Tensor:
        """What the subgoal head reads: the decoder's condition (PixelDiVLA: or the pointer's values)."""
        return cond

    def _pointer_loss(self, h: torch.Tensor, text_end: int, obs: torch.Tensor, batch: dict) -> torch.Tensor:
        """The training-only loss on the pointer's attention (PixelDiVLA); 0 here."""
        return h.new_zeros((), dtype=torch.float32)

    def _yaw_loss(self, obs: torch.Tensor, batch: dict) -> torch.Tensor:
        """The training-only loss on the pointer's yaw map (PixelDiVLA); 0 here."""
        return obs.new_zeros((), dtype=torch.float32)

    # ------------------------------------------------------------------ the LM
    def _prefix(self, obs: torch.Tensor, state_n: torch.Tensor) -> torch.Tensor:
        """(B, obs_dim), normalized (B, S) state -> (B, P, d) object tokens, then one token of the
        joint velocities and the robot state."""
        z = order_slots(obs, len(self.config.identities), self.config.max_objects)
        b, w = z.shape[0], self.n_slots * (OBJECT_FEATURES + len(self.config.identities))
        tokens = [self.slot_in(z[:, :w].reshape(b, self.n_slots, -1))]
        # The state joins the velocity token (its own token without velocities): zero-initialised,
        # it leaves a model trained without it unchanged, every position included.
        extra = None if self.velocity_in is None else self.velocity_in(z[:, w:])
        if self.state_in is not None:
            extra = self.state_in(state_n) if extra is None else extra + self.state_in(state_n)
        if extra is not None:
            tokens.append(extra[:, None])
        return torch.cat(tokens, 1)

    def _run(self, obs, state_n, ids, mask, with_actions: bool) -> tuple[torch.Tensor, int, int]:
        """Hidden states (B, T, d) of [prefix][text][action tokens?] and the text span (start, end)."""
        prefix = self._prefix(obs, state_n)
        b, p = prefix.shape[:2]
        parts = [prefix, self.tok_emb(ids)]
        keep = [torch.ones(b, p, dtype=torch.bool, device=ids.device), mask.bool()]
        if with_actions:
            k = self.config.lm.num_action_tokens
            parts.append(self.action_tokens.expand(b, -1, -1))
            keep.append(torch.ones(b, k, dtype=torch.bool, device=ids.device))
        x, keep = torch.cat(parts, 1), torch.cat(keep, 1)
        t = x.shape[1]
        if t > self.config.lm.max_positions:
            raise ValueError(f"sequence of {t} tokens exceeds lm.max_positions={self.config.lm.max_positions}")
        pos = (keep.long().cumsum(1) - 1).clamp(min=0)
        x = x + self.pos_emb(pos)
        causal = torch.ones(t, t, dtype=torch.bool, device=x.device).tril()
        # A pad row attends to itself only (no NaN); real tokens never attend to pads.
        allowed = (causal[None] & keep[:, None, :]) | torch.eye(t, dtype=torch.bool, device=x.device)[None]
        allowed = allowed[:, None]
        for block in self.blocks:
            x, _ = block(x, allowed, None)
        return self.ln_f(x), p, p + ids.shape[1]

    def _extend(self, x: torch.Tensor, keep: torch.Tensor, cache: GenerationState) -> torch.Tensor:
        """Final hidden states (B, T, d) of new input embeddings ``x`` (``keep`` (B, T): the real
        ones) after the cached tokens, with the same positions and mask as :meth:`_run`; the
        cache grows by them."""
        return run_causal(self.blocks, self.pos_emb, self.ln_f, x, keep, cache, self.config.lm.max_positions,
                          "lm.max_positions")

    def _fed(self, pending: list[int | None]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 1) ids of the tokens generated but not yet fed (a pad where a row has none) and
        (B, 1) which of them are real."""
        ids = torch.tensor([[self.tokenizer.pad_id if t is None else t] for t in pending])
        return ids, torch.tensor([[t is not None] for t in pending])

    def _condition(self, h: torch.Tensor, text_end: int,
                   obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        cond = self.projection(h[:, text_end:].float()).flatten(1)
        if self.slot_mlp is not None:
            cond = cond + self._skip(obs)
        reasoning = h[:, text_end - 1].float() if self.decoder.injection is not None else None
        return cond, reasoning

    def _skip(self, obs: torch.Tensor) -> torch.Tensor:
        """The slot skip: the MLP over the ordered slots, added to the decoder's condition."""
        return self.slot_mlp(order_slots(obs, len(self.config.identities), self.config.max_objects))

    # ------------------------------------------------------------------ training
    def compute_loss(self, batch: dict, generator: torch.Generator | None = None,
                     shard: Shard = WHOLE) -> dict[str, torch.Tensor]:
        """L = L_diff + ntp_weight * L_ntp on ``obs``, ``state``, ``actions``, ``action_is_pad`` as the
        privileged policy's, plus ``input_ids``, ``attention_mask``, ``labels`` from
        :func:`models.common.tokenizer.collate_text` (left padded, ending with eos). ``shard``:
        this process's part of a data-parallel batch (models/common/data_parallel.py). With a
        subgoal head (PrivilegedConfig.subgoal_weight; ``subgoal`` (B, D) raw rows in the batch)
        ``loss`` adds subgoal_weight * ``subgoal_loss``, and with lm.pointer_target_weight (PixelDiVLA;
        ``pointer_target`` (B, V) in the batch) that weight * ``pointer_loss``, and with
        lm.pointer_yaw_weight (``pointer_yaw`` (B, V, 2) too) that weight * ``yaw_loss``."""
        obs, state = batch["obs"].float(), batch["state"].float()
        self._check(obs, state)
        ids, mask, labels = batch["input_ids"], batch["attention_mask"], batch["labels"]
        if not bool((ids[:, -1] == self.tokenizer.eos_id).all()):
            raise ValueError("every text row must end with the end-of-reasoning token; build it with "
                             "collate_text(..., add_eos=True)")
        state_n = self.normalizer.normalize(state, self._emb, "state")
        h, start, end = self._run(obs, state_n, ids, mask, with_actions=True)
        logits = self.lm_head(h[:, start:end - 1]).float()
        target = labels[:, 1:]
        if shard.world > 1:  # every process joins the count's all-reduce
            ntp = shard.mean(F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.reshape(-1),
                                             ignore_index=IGNORE_INDEX, reduction="sum"),
                             (target != IGNORE_INDEX).sum())
        else:
            ntp = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.reshape(-1),
                                  ignore_index=IGNORE_INDEX) \
                if bool((target != IGNORE_INDEX).any()) else logits.new_zeros(())
        cond, reasoning = self._condition(h, end, obs)
        actions = self._norm_actions(self._to_frame(batch["actions"], state))
        diff = self.decoder.loss(actions, batch.get("action_is_pad"), cond, state_n, reasoning, self._emb, generator,
                                 shard=shard)
        sub = self._subgoal_loss(self._subgoal_input(cond, h, end, obs, state_n), batch, state)
        point, yaw = self._pointer_loss(h, end, obs, batch), self._yaw_loss(obs, batch)
        return {"loss": diff + self.config.lm.ntp_weight * ntp + self.config.subgoal_weight * sub
                + self.config.lm.pointer_target_weight * point + self.config.lm.pointer_yaw_weight * yaw,
                "diffusion_loss": diff, "ntp_loss": ntp, "subgoal_loss": sub, "pointer_loss": point,
                "yaw_loss": yaw}

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def generate_reasoning(self, obs: torch.Tensor, state: torch.Tensor, instructions: list[str],
                           use_cache: bool = True) -> list[list[int]]:
        """Greedy reasoning ids (without eos) per row for raw (B, S) states, at most
        lm.max_reasoning_tokens and what fits lm.max_text_len."""
        state_n = self.normalizer.normalize(state.float(), self._emb, "state")
        return self._generate(obs.float(), state_n, instructions, use_cache)[0]

    def _generate(self, obs, state_n, instructions, use_cache: bool = True):
        """``(ids, cache)``: greedy reasoning ids per row and, with ``use_cache``, the KV cache of
        the prefix, prompt and fed reasoning, plus each row's last token not yet fed (or None),
        for :meth:`_finish`. Without the cache the whole sequence re-runs per token (reference)."""
        lm, eos = self.config.lm, self.tokenizer.eos_id
        # Room for reasoning per row: the text cap less the prompt and the eos to come.
        room = [lm.max_text_len - len(self.tokenizer.encode_prompt(i)) - 1 for i in instructions]
        out: list[list[int]] = [[] for _ in instructions]
        done = [r <= 0 for r in room]
        pending: list[int | None] = [None] * len(instructions)
        cache = None
        if use_cache and not all(done):
            text = collate_text(self.tokenizer, instructions, None, max_len=lm.max_text_len, add_eos=False)
            prefix = self._prefix(obs, state_n)
            b, p = prefix.shape[:2]
            keep = torch.cat([torch.ones(b, p, dtype=torch.bool, device=obs.device),
                              text["attention_mask"].bool().to(obs.device)], 1)
            cache = GenerationState([None] * len(self.blocks), keep[:, :0].long(),
                                    torch.zeros(b, dtype=torch.long, device=obs.device))
            h = self._extend(torch.cat([prefix, self.tok_emb(text["input_ids"].to(obs.device))], 1), keep, cache)
        for _ in range(lm.max_reasoning_tokens):
            if all(done):
                break
            if cache is None:
                text = collate_text(self.tokenizer, instructions, out, max_len=lm.max_text_len, add_eos=False)
                h, _, end = self._run(obs, state_n, text["input_ids"], text["attention_mask"], with_actions=False)
                h = h[:, :end]
            elif any(t is not None for t in pending):  # feed last step's tokens (masked pad where none)
                feed, keep = self._fed(pending)
                h = self._extend(self.tok_emb(feed.to(obs.device)), keep.to(obs.device), cache)
                pending = [None] * len(pending)
            for i, tok in enumerate(self.lm_head(h[:, -1]).argmax(-1).tolist()):
                if done[i]:
                    continue
                if tok == eos:
                    done[i] = True
                else:
                    out[i].append(int(tok))
                    pending[i] = int(tok)
                    done[i] = len(out[i]) >= room[i]
        return out, (None if cache is None else (cache, pending))

    def _finish(self, obs, state_n, instructions, ids, cached) -> tuple[torch.Tensor, int]:
        """Hidden states ending with [eos][action tokens] and where the action tokens start: from
        the generation's cache (its unfed tokens, the eos, the action tokens), else one full pass."""
        if cached is None:
            text = collate_text(self.tokenizer, instructions, ids, max_len=self.config.lm.max_text_len, add_eos=True)
            h, _, end = self._run(obs, state_n, text["input_ids"], text["attention_mask"], with_actions=True)
            return h, end
        cache, pending = cached
        b, k, dev = obs.shape[0], self.config.lm.num_action_tokens, obs.device
        fed, real = self._fed(pending)
        last = torch.cat([fed, torch.full((b, 1), self.tokenizer.eos_id)], 1).to(dev)
        keep = torch.cat([real.to(dev), torch.ones(b, 1 + k, dtype=torch.bool, device=dev)], 1)
        h = self._extend(torch.cat([self.tok_emb(last), self.action_tokens.expand(b, -1, -1)], 1), keep, cache)
        return h, 2

    @torch.no_grad()
    def predict(self, obs: torch.Tensor, state: torch.Tensor, instructions: list[str],
                generator: torch.Generator | None = None, reasoning=None, use_cache: bool = True) -> dict:
        """Reasoning and raw (B, H, D) action chunks. ``reasoning``: None generates it; a list gives
        the ids/texts per row; a function maps the generated ids to those to act on (a policy's
        phrase hysteresis), which keeps the cache when it returns them unchanged.
        ``use_cache=False``: the cache-free reference path (the same outputs within float error).
        With a subgoal head, ``subgoal`` (B, D) is its raw row (nothing acts on it)."""
        obs, state = obs.float(), state.float()
        self._check(obs, state)
        if len(instructions) != obs.shape[0]:
            raise ValueError(f"{len(instructions)} instructions for a batch of {obs.shape[0]}")
        state_n = self.normalizer.normalize(state, self._emb, "state")
        if reasoning is None or callable(reasoning):
            ids, cached = self._generate(obs, state_n, instructions, use_cache)
            if reasoning is not None:
                chosen = [list(r) for r in reasoning(ids)]
                ids, cached = chosen, (cached if chosen == ids else None)
        else:
            ids, cached = [self.tokenizer.encode_reasoning(r) if isinstance(r, str) else list(r)
                           for r in reasoning], None
        h, end = self._finish(obs, state_n, instructions, ids, cached)
        cond, emb = self._condition(h, end, obs)
        x = self.decoder.sample(cond, state_n, emb, self._emb, generator)
        out = {"actions": self._raw_actions(x, state), "reasoning_ids": ids,
               "reasoning": [self.tokenizer.decode(r) for r in ids]}
        if self.subgoal_head is not None:  # the training-only head's row, for open-loop checks
            out["subgoal"] = self._raw_subgoal(self._subgoal_input(cond, h, end, obs, state_n), state)
        return out

    def predict_action_chunk(self, obs, state, generator=None, instructions=None):
        """Raw (B, H, D) chunks, the reasoning generated on the way (needs the instructions)."""
        if instructions is None:
            raise ValueError("ObjectDiVLA needs the instructions (one per row) to generate its reasoning")
        return self.predict(obs, state, instructions, generator)["actions"]


def clone_for_ema(model: ObjectDiVLA) -> ObjectDiVLA:
    """A frozen copy of ``model`` (of its own class: ObjectDiVLA or a subclass) for the EMA."""
    ema = type(model)(copy.deepcopy(model.config), model.tokenizer).eval().requires_grad_(False)
    ema.load_state_dict(model.state_dict())
    ema.normalizer = model.normalizer
    return ema

"""Text tokenizers and the text part of a DiVLA training batch.

Two implementations of one interface:

* :class:`WordTokenizer`: a word-level vocabulary built from the dataset's instruction and
  reasoning text, for the built-in backbone. It is tiny, deterministic and runs as a standard
  ``tokenizers`` pipeline (lower-casing, regex split, WordLevel), saved as ``tokenizer.json``.
* :class:`HFTokenizer`: a transformers tokenizer loaded from a local directory (Qwen2-VL), using
  Qwen's chat markers as prompt delimiters and ``<|im_end|>`` as the end-of-reasoning token.

The text layout of one example is ``prompt(instruction) + reasoning + [eos]``; the model puts the
visual tokens before it and the K action tokens after it (paper §3.1). Batches are LEFT padded so
that the end-of-reasoning token sits at the same index (-1) for every row, and the action tokens
that follow it too.
"""

from __future__ import annotations

import abc
import collections
import json
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path

import torch
from tokenizers import Regex, Tokenizer, decoders, normalizers, pre_tokenizers
from tokenizers.models import WordLevel

IGNORE_INDEX = -100  # label value for tokens that are not predicted (instruction, padding).
_DESCRIPTOR = "divla_tokenizer.json"  # HFTokenizer's, and WordTokenizer's before tokenizer.json
WORD_TOKENIZER_FILE = "tokenizer.json"  # WordTokenizer's: a standard `tokenizers` file
# Numbers (with decimals), words (with apostrophes), or single punctuation marks; what matches
# none of them (spaces, letters outside a-z after lower-casing) is dropped. Written for
# Oniguruma (the `tokenizers` regex engine) so that it splits as Python's re did with
# r"\d+(?:\.\d+)?|[a-z0-9_']+|[^\s\w]": Python's \w is [\p{L}\p{N}_] (Oniguruma's also holds the
# marks), and Python's \s also holds \x1c-\x1f (str.isspace), which Unicode's White_Space does not.
_SPACE = r"[\s\x1c-\x1f]"
_WORD_CHAR = r"[\p{L}\p{N}_]"
_WORD_RE = rf"\d+(?:\.\d+)?|[a-z0-9_']+|(?:(?!{_SPACE})(?!{_WORD_CHAR}).)"
_NORMALIZER = normalizers.Lowercase()
_PRE_TOKENIZER = pre_tokenizers.Sequence([
    pre_tokenizers.Split(Regex(f"{_SPACE}+"), behavior="removed"),
    pre_tokenizers.Split(Regex(rf"(?:(?![a-z0-9_'])(?!\d){_WORD_CHAR})+"), behavior="removed"),
    pre_tokenizers.Split(Regex(_WORD_RE), behavior="isolated"),
])
# Words joined by spaces, none before closing punctuation (". , ; : ! ? ) ]"). WordPiece's
# decoder with a prefix no token holds (a space) puts a space before every token but the first.
_DECODER = decoders.Sequence(
    [decoders.WordPiece(prefix=" ", cleanup=False)] + [decoders.Replace(" " + c, c) for c in ".,;:!?)]"]
)


def word_level_tokenizer(itos: Sequence[str], unk: str) -> Tokenizer:
    """The ``tokenizers`` pipeline of :class:`WordTokenizer` over the vocabulary ``itos`` (id order).

    The special tokens are plain vocabulary entries, not added tokens: text never encodes to them
    (``"<eos>"`` in an instruction is three tokens), as before the switch to ``tokenizers``.
    """
    tok = Tokenizer(WordLevel({w: i for i, w in enumerate(itos)}, unk_token=unk))
    tok.normalizer = _NORMALIZER
    tok.pre_tokenizer = _PRE_TOKENIZER
    tok.decoder = _DECODER
    return tok


class TextTokenizer(abc.ABC):
    """What the model needs from a tokenizer."""

    pad_id: int
    eos_id: int  # end of reasoning; the LM hidden state at this token is the reasoning embedding.

    @property
    @abc.abstractmethod
    def vocab_size(self) -> int:
        """Number of ids this tokenizer can produce (the LM vocabulary must be at least this)."""

    @abc.abstractmethod
    def encode_prompt(self, instruction: str) -> list[int]:
        """Token ids of the instruction with its delimiters (reasoning follows directly)."""

    @abc.abstractmethod
    def encode_reasoning(self, reasoning: str) -> list[int]:
        """Token ids of the reasoning text, without the end-of-reasoning token."""

    @abc.abstractmethod
    def decode(self, ids: Sequence[int]) -> str:
        """Text of ``ids``, special tokens dropped."""

    @abc.abstractmethod
    def save(self, directory: str | Path) -> None:
        """Writes everything :func:`load_tokenizer` needs into ``directory``."""


class WordTokenizer(TextTokenizer):
    """Lower-cased word-level tokenizer with a fixed vocabulary.

    Ids 0..5 are the special tokens; the rest are words sorted by descending frequency, then
    alphabetically, so building from the same texts always gives the same ids. Encoding and
    decoding run the ``tokenizers`` pipeline in :attr:`hf` (:func:`word_level_tokenizer`), which
    is what :meth:`save` writes; :meth:`decode` drops the special tokens, which a bare
    ``tokenizers`` decode of the file spells out.
    """

    SPECIALS = ("<pad>", "<bos>", "<eos>", "<unk>", "<sep>", "<act>")

    def __init__(self, words: Sequence[str]):
        """Creates a tokenizer from a vocabulary.

        Args:
            words: the non-special vocabulary, in id order (ids start after SPECIALS).
        """
        overlap = set(words) & set(self.SPECIALS)
        if overlap:
            raise ValueError(f"vocabulary words collide with special tokens: {sorted(overlap)}")
        self.itos = list(self.SPECIALS) + list(words)
        self.stoi = {w: i for i, w in enumerate(self.itos)}
        if len(self.stoi) != len(self.itos):
            raise ValueError("vocabulary has duplicate words")
        self.pad_id, self.bos_id, self.eos_id, self.unk_id, self.sep_id, self.action_id = range(6)
        self.hf = word_level_tokenizer(self.itos, self.SPECIALS[self.unk_id])

    @staticmethod
    def split(text: str) -> list[str]:
        """Splits lower-cased text into words and punctuation marks."""
        return [w for w, _ in _PRE_TOKENIZER.pre_tokenize_str(_NORMALIZER.normalize_str(text))]

    @classmethod
    def from_file(cls, path: str | Path) -> WordTokenizer:
        """Loads a ``tokenizer.json`` written by :meth:`save`.

        Raises:
            ValueError: the file is not this tokenizer's pipeline (another model, normalizer,
                pre-tokenizer or decoder), or its first ids are not ``SPECIALS``.
        """
        hf = Tokenizer.from_file(str(path))
        vocab = hf.get_vocab(with_added_tokens=False)
        itos = sorted(vocab, key=vocab.get)
        if [vocab[w] for w in itos] != list(range(len(itos))) or tuple(itos[: len(cls.SPECIALS)]) != cls.SPECIALS:
            raise ValueError(f"{path}: ids must run 0..{len(itos) - 1} and start with {cls.SPECIALS}")
        tok = cls(itos[len(cls.SPECIALS) :])
        if json.loads(hf.to_str()) != json.loads(tok.hf.to_str()):
            raise ValueError(f"{path} is not a WordTokenizer's tokenizer.json (its pipeline differs); "
                             "save one with WordTokenizer.save")
        return tok

    @classmethod
    def build(
        cls, texts: Iterable[str], *, min_freq: int = 1, max_size: int | None = None
    ) -> WordTokenizer:
        """Builds a vocabulary from instruction and reasoning texts.

        Args:
            texts: all instruction and reasoning strings of the dataset.
            min_freq: words seen fewer times map to ``<unk>``.
            max_size: keep at most this many words (most frequent first).
        """
        counts = collections.Counter(w for t in texts for w in cls.split(t))
        words = sorted(
            (w for w, c in counts.items() if c >= min_freq), key=lambda w: (-counts[w], w)
        )
        return cls(words[:max_size] if max_size is not None else words)

    @property
    def vocab_size(self) -> int:
        return len(self.itos)

    def _ids(self, text: str) -> list[int]:
        return self.hf.encode(text, add_special_tokens=False).ids

    def encode_prompt(self, instruction: str) -> list[int]:
        # <sep> marks where the instruction ends and reasoning begins, so the LM knows when to
        # start generating (the spec's specials plus this one delimiter).
        return [self.bos_id, *self._ids(instruction), self.sep_id]

    def encode_reasoning(self, reasoning: str) -> list[int]:
        return self._ids(reasoning)

    def decode(self, ids: Sequence[int]) -> str:
        words = [int(i) for i in ids if len(self.SPECIALS) <= i < len(self.itos)]
        return self.hf.decode(words, skip_special_tokens=False)

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.hf.save(str(directory / WORD_TOKENIZER_FILE))


class HFTokenizer(TextTokenizer):
    """A transformers tokenizer (Qwen2-VL's) behind :class:`TextTokenizer`.

    The prompt follows Qwen's chat markers so a pretrained checkpoint sees a familiar layout;
    ``<|im_end|>`` ends the reasoning, ``<|endoftext|>`` pads.
    """

    def __init__(self, hf_tokenizer):
        self.hf = hf_tokenizer
        vocab = hf_tokenizer.get_vocab()
        for tok in ("<|im_start|>", "<|im_end|>", "<|endoftext|>"):
            if tok not in vocab:
                raise ValueError(
                    f"tokenizer lacks {tok!r}; it does not look like a Qwen2 tokenizer"
                )
        self.eos_id = vocab["<|im_end|>"]
        self.pad_id = vocab["<|endoftext|>"]

    @classmethod
    def from_directory(cls, directory: str | Path) -> HFTokenizer:
        """Loads with ``local_files_only`` (never downloads)."""
        from transformers import AutoTokenizer

        return cls(AutoTokenizer.from_pretrained(str(directory), local_files_only=True))

    @property
    def vocab_size(self) -> int:
        return len(self.hf)

    def _ids(self, text: str) -> list[int]:
        return list(self.hf(text, add_special_tokens=False)["input_ids"])

    def encode_prompt(self, instruction: str) -> list[int]:
        return self._ids(f"<|im_start|>user\n{instruction}<|im_end|>\n<|im_start|>assistant\n")

    def encode_reasoning(self, reasoning: str) -> list[int]:
        return self._ids(reasoning)

    def decode(self, ids: Sequence[int]) -> str:
        return self.hf.decode(list(ids), skip_special_tokens=True)

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.hf.save_pretrained(str(directory / "hf"))
        (directory / _DESCRIPTOR).write_text(json.dumps({"type": "hf"}))


def load_tokenizer(directory: str | Path) -> TextTokenizer:
    """Loads a tokenizer saved by ``TextTokenizer.save``: a word tokenizer's ``tokenizer.json``,
    or the ``divla_tokenizer.json`` descriptor (Qwen's tokenizer, and word tokenizers saved
    before ``tokenizer.json``, such as the shipped checkpoints').

    Raises:
        FileNotFoundError: the directory has no tokenizer.
    """
    path = Path(directory) / _DESCRIPTOR
    if not path.is_file() and (Path(directory) / WORD_TOKENIZER_FILE).is_file():
        return WordTokenizer.from_file(Path(directory) / WORD_TOKENIZER_FILE)
    if not path.is_file():
        raise FileNotFoundError(
            f"no tokenizer at {path}. Fix: save one with tokenizer.save(dir) (checkpoints do this "
            "in models.divla.checkpoint.save_checkpoint)."
        )
    payload = json.loads(path.read_text())
    if payload["type"] == "word":
        return WordTokenizer(payload["words"])
    if payload["type"] == "hf":
        return HFTokenizer.from_directory(Path(directory) / "hf")
    raise ValueError(f"unknown tokenizer type {payload['type']!r} in {path}")


def encode_example(
    tokenizer: TextTokenizer,
    instruction: str,
    reasoning: str | Sequence[int] | None,
    *,
    max_len: int,
    add_eos: bool = True,
) -> tuple[list[int], list[int]]:
    """Token ids and ntp labels of one example.

    Args:
        tokenizer: the model's tokenizer.
        instruction: the task instruction.
        reasoning: reasoning text, already-encoded reasoning ids, or None for no reasoning.
        max_len: total length cap; the reasoning tail is cut first (the eos token is kept), then
            the instruction's (with a warning, since that loses task information).
        add_eos: append the end-of-reasoning token (training, and the final inference pass).

    Returns:
        ``(ids, labels)``: labels equal ids on reasoning and eos tokens (what L_ntp predicts) and
        ``IGNORE_INDEX`` on the prompt.
    """
    prompt = tokenizer.encode_prompt(instruction)
    if reasoning is None:
        reason: list[int] = []
    elif isinstance(reasoning, str):
        reason = tokenizer.encode_reasoning(reasoning)
    else:
        reason = list(reasoning)
    tail = [tokenizer.eos_id] if add_eos else []
    if len(prompt) + len(tail) > max_len - 1:
        warnings.warn(
            f"instruction of {len(prompt)} tokens truncated to fit {max_len=}", stacklevel=2
        )
        prompt = prompt[: max(max_len - 1 - len(tail), 1)]
    reason = reason[: max_len - len(prompt) - len(tail)]
    ids = prompt + reason + tail
    labels = [IGNORE_INDEX] * len(prompt) + reason + tail
    return ids, labels


def collate_text(
    tokenizer: TextTokenizer,
    instructions: Sequence[str],
    reasonings: Sequence[str | Sequence[int] | None] | None,
    *,
    max_len: int,
    add_eos: bool = True,
) -> dict[str, torch.Tensor]:
    """Left-padded text batch for :meth:`DiVLA.compute_loss` and generation.

    Returns:
        dict with ``input_ids`` (B, L) long, ``attention_mask`` (B, L) long (1 = real token) and
        ``labels`` (B, L) long (``IGNORE_INDEX`` where not predicted). L is the longest row.
    """
    if reasonings is None:
        reasonings = [None] * len(instructions)
    if len(reasonings) != len(instructions):
        raise ValueError(f"{len(instructions)=} != {len(reasonings)=}")
    rows = [
        encode_example(tokenizer, i, r, max_len=max_len, add_eos=add_eos)
        for i, r in zip(instructions, reasonings, strict=True)
    ]
    length = max(len(ids) for ids, _ in rows)
    batch = len(rows)
    input_ids = torch.full((batch, length), tokenizer.pad_id, dtype=torch.long)
    attention_mask = torch.zeros((batch, length), dtype=torch.long)
    labels = torch.full((batch, length), IGNORE_INDEX, dtype=torch.long)
    for b, (ids, lab) in enumerate(rows):
        n = len(ids)
        input_ids[b, length - n :] = torch.tensor(ids)
        attention_mask[b, length - n :] = 1
        labels[b, length - n :] = torch.tensor(lab)
    return {"input_ids": input_ids, "attention_mask": attention_mask, "labels": labels}

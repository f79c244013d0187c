"""Word tokenizer and the left-padded text batch."""

from divla_drake.models.common.tokenizer import (
    IGNORE_INDEX,
    WordTokenizer,
    collate_text,
    load_tokenizer,
)

TEXTS = ["Pick up the red cube.", "the cube is grasped, move to bin 2.5"]


def test_build_is_deterministic_and_round_trips(tmp_path):
    tok = WordTokenizer.build(TEXTS)
    assert tok.itos == WordTokenizer.build(list(reversed(TEXTS))).itos
    ids = tok.encode_reasoning("the cube is grasped, move to bin 2.5")
    assert tok.decode(ids) == "the cube is grasped, move to bin 2.5"
    assert tok.encode_reasoning("a purple cube")[:2] == [tok.unk_id, tok.unk_id]
    tok.save(tmp_path)
    assert load_tokenizer(tmp_path).itos == tok.itos


def test_collate_left_pads_and_labels_reasoning_only():
    tok = WordTokenizer.build(TEXTS)
    batch = collate_text(tok, ["pick up the cube", "pick"], ["move to bin", None], max_len=32)
    ids, mask, labels = batch["input_ids"], batch["attention_mask"], batch["labels"]
    assert ids.shape == mask.shape == labels.shape
    assert (ids[:, -1] == tok.eos_id).all()  # eos is the last column of every row
    # row 1 is shorter: padded on the left
    assert ids[1, 0] == tok.pad_id and mask[1, 0] == 0
    prompt_len = len(tok.encode_prompt("pick up the cube"))
    assert (labels[0, :prompt_len] == IGNORE_INDEX).all()
    assert labels[0, prompt_len:].tolist() == tok.encode_reasoning("move to bin") + [tok.eos_id]
    # no reasoning: only the eos is predicted
    assert (labels[1] != IGNORE_INDEX).sum() == 1


def test_truncation_keeps_eos():
    tok = WordTokenizer.build(TEXTS)
    batch = collate_text(tok, ["pick"], ["the cube " * 50], max_len=10)
    assert batch["input_ids"].shape == (1, 10)
    assert batch["input_ids"][0, -1] == tok.eos_id


def test_word_tokenizer_saves_a_standard_tokenizer_json_that_round_trips(tmp_path):
    from tokenizers import Tokenizer

    from divla_drake.models.common.tokenizer import WORD_TOKENIZER_FILE

    tok = WordTokenizer.build(TEXTS)
    tok.save(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [WORD_TOKENIZER_FILE]
    again = load_tokenizer(tmp_path)
    assert isinstance(again, WordTokenizer) and again.itos == tok.itos
    # Any `tokenizers` user reads the same ids from the file alone, and the same text where no
    # word is unknown (the specials are plain vocabulary entries, so it spells out "<unk>").
    hf = Tokenizer.from_file(str(tmp_path / WORD_TOKENIZER_FILE))
    for text in [*TEXTS, "Move the <eos> cube (left); then 3.5 cm!"]:
        ids = tok.encode_reasoning(text)
        assert again.encode_reasoning(text) == ids == hf.encode(text, add_special_tokens=False).ids
        assert again.decode(ids) == tok.decode(ids)
    for text in TEXTS:
        assert hf.decode(tok.encode_reasoning(text)) == tok.decode(tok.encode_reasoning(text))


def test_word_tokenizer_still_loads_the_old_word_list(tmp_path):
    import json

    (tmp_path / "divla_tokenizer.json").write_text(json.dumps({"type": "word", "words": ["cube", "the"]}))
    tok = load_tokenizer(tmp_path)
    assert tok.itos[len(WordTokenizer.SPECIALS) :] == ["cube", "the"]
    assert tok.encode_reasoning("The cube") == [7, 6]


def test_a_foreign_tokenizer_json_is_refused(tmp_path):
    import pytest
    from tokenizers import Tokenizer
    from tokenizers.models import WordLevel
    from tokenizers.pre_tokenizers import Whitespace

    vocab = {w: i for i, w in enumerate([*WordTokenizer.SPECIALS, "cube"])}
    other = Tokenizer(WordLevel(vocab, unk_token="<unk>"))
    other.pre_tokenizer = Whitespace()
    other.save(str(tmp_path / "tokenizer.json"))
    with pytest.raises(ValueError, match="pipeline differs"):
        load_tokenizer(tmp_path)

"""Greedy reasoning generation: the KV cache changes nothing but speed."""

import copy

import torch

from divla_drake.models.common.tokenizer import collate_text
from divla_drake.models.divla.testing import fake_batch


def _prompt(model, instructions):
    text = collate_text(
        model.tokenizer, instructions, None, max_len=model.config.max_text_len, add_eos=False
    )
    return text["input_ids"], text["attention_mask"]


def _generate(model, images, instructions, use_cache, n=12):
    ids, mask = _prompt(model, instructions)
    act = model.action_tokens.expand(len(instructions), -1, -1)
    return model.backbone.generate(images, ids, mask, act, max_new_tokens=n, use_cache=use_cache)


def test_kv_cache_matches_full_recompute(tiny_model):
    model = copy.deepcopy(tiny_model)
    with torch.no_grad():  # eos logit 0 < the max of the others: all 12 steps are generated
        model.backbone.lm_head.weight[model.tokenizer.eos_id] = 0
    # Prompts of different lengths, so left padding is exercised too.
    instructions = ["pick up the red cube and place it in the blue bin", "sort"]
    images = fake_batch(model, 2)["images"]
    cached = _generate(model, images, instructions, use_cache=True)
    full = _generate(model, images, instructions, use_cache=False)
    assert cached.reasoning_ids == full.reasoning_ids
    assert all(len(r) == 12 for r in cached.reasoning_ids)  # the length cap
    # The no-cache path is the training forward on [prompt + reasoning + eos + actions], so
    # this also checks that inference conditions the decoder exactly like training does.
    torch.testing.assert_close(cached.eos_hidden, full.eos_hidden, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(cached.action_hidden, full.action_hidden, atol=1e-4, rtol=1e-4)


def test_batched_generation_matches_single_rows(tiny_model):
    instructions = ["pick up the red cube", "sort the objects into the bins please"]
    images = fake_batch(tiny_model, 2)["images"]
    both = _generate(tiny_model, images, instructions, use_cache=True, n=6)
    for row in range(2):
        one = _generate(tiny_model, images[row : row + 1], instructions[row : row + 1], True, n=6)
        assert one.reasoning_ids[0] == both.reasoning_ids[row]
        torch.testing.assert_close(
            one.action_hidden[0], both.action_hidden[row], atol=1e-4, rtol=1e-4
        )


def test_rows_finishing_at_different_steps(micro_model):
    # Bias the LM head so the eos wins whenever hidden feature 0 is large: rows then stop at
    # different steps, which exercises the masked-padding path for finished rows.
    model = micro_model
    eos = model.tokenizer.eos_id
    with torch.no_grad():
        model.backbone.lm_head.weight[eos] = 0
        model.backbone.lm_head.weight[eos, 0] = 1e4
    images = fake_batch(model, 2)["images"]
    pairs = [
        ["pick", "sort"],
        ["pick up the red cube", "sort"],
        ["the cube", "sort the bins"],
        ["place it", "move to the bin"],
        ["lift it", "release"],
    ]
    ragged = 0
    for pair in pairs:
        out = _generate(model, images, pair, use_cache=True, n=5)
        ref = _generate(model, images, pair, use_cache=False, n=5)
        assert out.reasoning_ids == ref.reasoning_ids
        assert all(eos not in r for r in out.reasoning_ids)
        torch.testing.assert_close(out.action_hidden, ref.action_hidden, atol=1e-4, rtol=1e-4)
        lengths = [len(r) for r in out.reasoning_ids]
        ragged += lengths[0] != lengths[1] and min(lengths) < 5
    assert ragged >= 1, "no pair stopped at different steps; pick other prompts"

"""The Qwen2-VL backbone, on a tiny random Qwen2-VL built in code (no download)."""

import numpy as np
import pytest
import torch

from divla_drake.models.common.tokenizer import HFTokenizer, WordTokenizer, collate_text
from divla_drake.models.divla.checkpoint import load_checkpoint, save_checkpoint
from divla_drake.models.divla.modeling import build_model
from divla_drake.models.divla.policy import DiVLAPolicy
from divla_drake.models.divla.presets import get_config
from divla_drake.models.divla.qwen2vl import (
    CLIP_MEAN,
    CLIP_STD,
    Qwen2VLBackbone,
    arch_to_hf_config,
    patchify,
)
from divla_drake.models.divla.testing import dummy_stats, fake_batch, fake_obs, make_untrained_model


@pytest.fixture(scope="module")
def qwen_model():
    return make_untrained_model("qwen2vl-tiny", seed=0)


def test_forward_and_loss(qwen_model):
    batch = fake_batch(qwen_model, 2)
    out = qwen_model.compute_loss(batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(out["loss"]) and out["ntp_loss"] > 0
    cfg = qwen_model.config
    with torch.no_grad():
        bb = qwen_model.backbone(
            batch["images"],
            batch["input_ids"],
            batch["attention_mask"],
            qwen_model.action_tokens.expand(2, -1, -1),
        )
    assert bb.action_hidden.shape == (2, cfg.num_action_tokens, cfg.backbone.qwen.hidden_size)
    assert qwen_model.backbone.tokens_per_view == (56 // 28) ** 2


def test_lora_only_lora_and_heads_get_gradients(qwen_model):
    qwen_model.zero_grad(set_to_none=True)
    qwen_model.compute_loss(fake_batch(qwen_model, 2))["loss"].backward()
    hf = qwen_model.backbone.hf
    assert all(not p.requires_grad for p in hf.model.visual.parameters())  # frozen vision tower
    assert all(p.grad is None for p in hf.model.visual.parameters())
    for name, p in hf.named_parameters():
        assert (p.grad is not None) == ("lora_" in name), name
    assert any("lora_" in n for n, _ in hf.named_parameters())
    for name, p in qwen_model.named_parameters():
        if not name.startswith("backbone."):  # action tokens, projection, decoder
            assert p.grad is not None or "bimanual" in name, name
    qwen_model.zero_grad(set_to_none=True)


def test_patchify_matches_the_hf_image_processor():
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
        Qwen2VLImageProcessorPil,
    )

    img = np.random.default_rng(0).integers(0, 256, (56, 84, 3), dtype=np.uint8)
    ref = Qwen2VLImageProcessorPil()(images=[img], do_resize=False, return_tensors="pt")
    x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255
    x = (x - torch.tensor(CLIP_MEAN).view(1, 3, 1, 1)) / torch.tensor(CLIP_STD).view(1, 3, 1, 1)
    pixel_values, grid = patchify(x, 14, 2, 2)
    assert torch.equal(grid, ref["image_grid_thw"])
    torch.testing.assert_close(pixel_values, ref["pixel_values"], atol=1e-5, rtol=0)


def test_kv_cache_generation_matches_full_recompute(qwen_model):
    images = fake_batch(qwen_model, 2)["images"]
    text = collate_text(
        qwen_model.tokenizer, ["pick up the red cube", "sort"], None, max_len=64, add_eos=False
    )
    act = qwen_model.action_tokens.expand(2, -1, -1)
    args = (images, text["input_ids"], text["attention_mask"], act)
    a = qwen_model.backbone.generate(*args, max_new_tokens=6, use_cache=True)
    b = qwen_model.backbone.generate(*args, max_new_tokens=6, use_cache=False)
    assert a.reasoning_ids == b.reasoning_ids
    torch.testing.assert_close(a.action_hidden, b.action_hidden, atol=1e-4, rtol=1e-4)


def test_hub_ids_and_missing_dirs_are_rejected(tmp_path):
    cfg = get_config("qwen2vl-tiny").backbone
    tok = WordTokenizer.build(["pick"])
    for path, msg in [
        ("Qwen/Qwen2-VL-2B-Instruct", "Hub id.*never downloads"),
        (str(tmp_path / "absent"), "not a local directory"),
    ]:
        cfg.qwen_path = path
        with pytest.raises(ValueError, match=msg):
            Qwen2VLBackbone(cfg, 3, tok)


def _write_local_qwen(directory):
    """A tiny random Qwen2-VL + a byte-level BPE tokenizer with Qwen's chat markers, saved."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen2VLForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
        Qwen2VLImageProcessorPil,
    )

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=300,
        special_tokens=["<|endoftext|>", "<|im_start|>", "<|im_end|>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    bpe.train_from_iterator(["pick up the red cube", "user assistant", "move to the bin"], trainer)
    PreTrainedTokenizerFast(
        tokenizer_object=bpe, eos_token="<|im_end|>", pad_token="<|endoftext|>"
    ).save_pretrained(directory)
    hf_cfg = arch_to_hf_config(get_config("qwen2vl-tiny").backbone.qwen)
    Qwen2VLForConditionalGeneration(hf_cfg).save_pretrained(directory)
    # The image processor, with non-default statistics the backbone must pick up.
    Qwen2VLImageProcessorPil(image_mean=[0.5] * 3, image_std=[0.25] * 3).save_pretrained(directory)


def test_local_directory_with_hf_tokenizer_round_trips(tmp_path):
    _write_local_qwen(tmp_path / "qwen")
    cfg = get_config("qwen2vl-tiny")
    cfg.backbone.qwen_path, cfg.backbone.qwen = str(tmp_path / "qwen"), None
    model = build_model(cfg)  # tokenizer and processor statistics from the local directory
    assert model.backbone.std.flatten().tolist() == [0.25] * 3
    for e in model.config.embodiments:
        model.set_normalization(
            e.name,
            action=dummy_stats(e.action_dim, "min_max"),
            state=dummy_stats(e.state_dim, "min_max"),
        )
    obs = fake_obs(cfg)
    first = DiVLAPolicy(model.eval(), max_reasoning_tokens=3).infer(obs)
    save_checkpoint(model, tmp_path / "ckpt")
    loaded = load_checkpoint(tmp_path / "ckpt")  # rebuilt from backbone/config.json, no qwen_path
    assert isinstance(loaded.tokenizer, HFTokenizer)
    for k, v in model.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    again = DiVLAPolicy(loaded, max_reasoning_tokens=3).infer(obs)
    assert first["reasoning"] == again["reasoning"]
    np.testing.assert_array_equal(first["actions"], again["actions"])

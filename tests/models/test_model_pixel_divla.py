"""The pixel DiVLA's pieces, pure torch: the category encoder's image tokens, its loss, and the
language model over them (models/baselines/pixel_divla.py)."""

import numpy as np
import pytest
import torch

from divla_drake.models.baselines.checkpoint import load_privileged, save_privileged
from divla_drake.models.baselines.object_divla import clone_for_ema
from divla_drake.models.baselines.pixel_divla import PixelDiVLA
from divla_drake.models.baselines.slot_config import ObjectLMConfig, PrivilegedConfig
from divla_drake.models.common.config_io import ConfigError, config_to_dict, from_dict
from divla_drake.models.common.tokenizer import WordTokenizer, collate_text
from divla_drake.models.divla.configuration import DecoderConfig
from divla_drake.models.perception.category_encoder import (
    CategoryEncoder,
    encoder_loss,
    read_tokens,
)

CATS = ("toy_car", "knit_glove", "stuffed_toy", "hex_key")
INSTRUCTION = "Sort all items into corresponding areas"


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def test_tokens_are_the_heatmap_peaks_strongest_first_with_their_category_and_offset():
    c, g = len(CATS), 8
    heat = torch.full((1, c, g, g), -9.0)
    heat[0, 2, 5, 3] = 3.0  # a stuffed toy at cell (x=3, y=5)
    heat[0, 0, 1, 6] = 1.0  # a weaker toy car at (x=6, y=1)
    offset = torch.full((1, 2, g, g), 0.25)
    feat = torch.randn(1, 5, g, g)
    tok = read_tokens({"heat": heat, "offset": offset, "feat": feat}, k=3)
    assert tok.shape == (1, 3, 3 + c + 5)
    np.testing.assert_allclose(tok[0, 0, :2], [(3 + 0.25) / g, (5 + 0.25) / g], atol=1e-6)
    np.testing.assert_allclose(tok[0, 1, :2], [(6 + 0.25) / g, (1 + 0.25) / g], atol=1e-6)
    assert tok[0, 0, 2] > tok[0, 1, 2] > tok[0, 2, 2]
    assert tok[0, 0, 3:3 + c].argmax() == 2 and tok[0, 1, 3:3 + c].argmax() == 0


def test_the_encoder_learns_a_fixed_scene_and_its_tokens_find_the_object():
    torch.manual_seed(0)
    net = CategoryEncoder(len(CATS), 3, 1, width=8, feat_dim=4, tokens_per_view=2)
    img = torch.zeros(1, 1, 3, 64, 64, dtype=torch.uint8)
    img[..., 36:44, 20:28] = 255  # a white square centred at (24, 40) px: cell (6, 10) of 16
    g = 16
    ax = np.arange(g) + 0.5
    heat = np.zeros((1, len(CATS), g, g), np.float32)
    heat[0, 1] = np.exp(-((ax[None] - 6) ** 2 + (ax[:, None] - 10) ** 2) / 4.5)
    heat[0, 1, 10, 6] = 1.0
    target = {"heat": torch.from_numpy(heat), "view": torch.tensor([0]), "cell": torch.tensor([10 * g + 6]),
              "offset": torch.tensor([[0.0, 0.0]]), "colour": torch.tensor([2]), "rot": torch.zeros(1, 4)}
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss = encoder_loss(net, net(img), target)["loss"]
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.3 * first
    net.eval()  # batch norm on its running statistics, as when frozen
    tok = net.tokens(img)[0, 0, 0]
    assert abs(float(tok[0]) * 64 - 24) <= 4 and abs(float(tok[1]) * 64 - 40) <= 4
    assert int(tok[3:3 + len(CATS)].argmax()) == 1


def _pixel_model(injection=True, skip=False):
    cfg = PrivilegedConfig(identities=CATS, image_tokens=(3, 2, 11), slot_order="nearest",
                           decoder=DecoderConfig(prediction_type="sample", denoiser="mlp", horizon=8,
                                                 mlp_width=32, mlp_depth=2),
                           n_action_steps=4,
                           lm=ObjectLMConfig(width=32, layers=1, heads=2, num_action_tokens=2,
                                             reasoning_injection=injection, slot_skip=skip))
    tok = WordTokenizer.build([INSTRUCTION, "grabbing the red toy car", "placing it in the toy car area"])
    torch.manual_seed(0)
    model = PixelDiVLA(cfg, tok)
    d = cfg.embodiment.action_dim
    model.set_normalization(action={"min": [-1.0] * d, "max": [1.0] * d},
                            state={"min": [-1.0] * cfg.embodiment.state_dim, "max": [1.0] * cfg.embodiment.state_dim})
    return model


def _batch(model, b=4):
    cfg = model.config
    text = collate_text(model.tokenizer, [INSTRUCTION] * b, ["grabbing the red toy car"] * b,
                        max_len=cfg.lm.max_text_len, add_eos=True)
    g = torch.Generator().manual_seed(1)
    return {"obs": torch.rand(b, cfg.obs_dim, generator=g), "state": torch.rand(b, 8, generator=g),
            "actions": torch.rand(b, cfg.decoder.horizon, 8, generator=g),
            "action_is_pad": torch.zeros(b, cfg.decoder.horizon, dtype=torch.bool),
            **{k: text[k] for k in ("input_ids", "attention_mask", "labels")}}


@pytest.mark.parametrize("injection,skip", [(True, False), (False, False), (True, True)])
def test_pixel_divla_trains_on_image_tokens_and_its_loss_is_diffusion_plus_ten_ntp(injection, skip):
    model = _pixel_model(injection, skip)
    assert model.config.obs_dim == 3 * 2 * 11
    out = model.compute_loss(_batch(model), generator=torch.Generator().manual_seed(0))
    assert torch.isclose(out["loss"], out["diffusion_loss"] + 10.0 * out["ntp_loss"])
    out["loss"].backward()
    assert model.slot_in.weight.grad.abs().sum() > 0 and model.view_emb.weight.grad.abs().sum() > 0
    assert (model.decoder.injection is not None) == injection
    assert (model.slot_mlp is not None) == skip


def test_the_image_tokens_decide_the_actions_and_a_wrong_width_is_named():
    model = _pixel_model().eval()
    b = _batch(model, 2)
    a = model.predict(b["obs"], b["state"], [INSTRUCTION] * 2, generator=torch.Generator().manual_seed(0),
                      reasoning=["grabbing the red toy car"] * 2)["actions"]
    obs2 = b["obs"].clone()
    obs2[:, :11] += 1.0  # move one image token of the first view
    a2 = model.predict(obs2, b["state"], [INSTRUCTION] * 2, generator=torch.Generator().manual_seed(0),
                       reasoning=["grabbing the red toy car"] * 2)["actions"]
    assert a.shape == (2, 8, 8) and not torch.allclose(a, a2)
    with pytest.raises(ValueError, match="3 views x 2 image tokens x 11"):
        model.predict(b["obs"][:, :-1], b["state"], [INSTRUCTION] * 2)


def test_a_pixel_checkpoint_round_trips_and_its_ema_copy_is_a_pixel_model(tmp_path):
    model = _pixel_model().eval()
    assert type(clone_for_ema(model)) is PixelDiVLA
    save_privileged(model, tmp_path)
    assert (tmp_path / "policy.json").is_file() and not (tmp_path / "privileged.json").exists()
    back = load_privileged(tmp_path)
    assert type(back) is PixelDiVLA and back.config.image_tokens == (3, 2, 11)
    b = _batch(model, 2)
    kw = dict(reasoning=["grabbing the red toy car"] * 2)
    x = model.predict(b["obs"], b["state"], [INSTRUCTION] * 2, generator=torch.Generator().manual_seed(3), **kw)
    y = back.predict(b["obs"], b["state"], [INSTRUCTION] * 2, generator=torch.Generator().manual_seed(3), **kw)
    torch.testing.assert_close(x["actions"], y["actions"])
    assert from_dict(PrivilegedConfig, config_to_dict(model.config), "").image_tokens == (3, 2, 11)


def test_bad_image_token_configs_are_named():
    with pytest.raises(ConfigError, match="views, tokens per view, token width"):
        PrivilegedConfig(identities=CATS, image_tokens=(3, 0, 11), lm=ObjectLMConfig())


def test_diffusion_policy_over_the_same_image_tokens_has_no_language_model():
    from divla_drake.models.baselines.slot_dp import SlotDiffusionPolicy

    cfg = PrivilegedConfig(identities=CATS, image_tokens=(3, 2, 11), slot_order="nearest",
                           decoder=DecoderConfig(prediction_type="sample", denoiser="mlp", horizon=8,
                                                 mlp_width=32, mlp_depth=2), n_action_steps=4)
    net = SlotDiffusionPolicy(cfg)
    d = cfg.embodiment.action_dim
    net.set_normalization(action={"min": [-1.0] * d, "max": [1.0] * d},
                          state={"min": [-1.0] * cfg.embodiment.state_dim, "max": [1.0] * cfg.embodiment.state_dim})
    obs = torch.rand(2, cfg.obs_dim)
    assert net.encode(obs).shape == (2, cfg.cond_dim)
    assert net.predict_action_chunk(obs, torch.rand(2, 8), torch.Generator().manual_seed(0)).shape == (2, 8, 8)
    with pytest.raises(ValueError, match="3 views x 2 image tokens x 11"):
        net.predict_action_chunk(obs[:, 1:], torch.rand(2, 8))


def test_the_kv_cache_gives_the_full_rerun_s_reasoning_and_chunk():
    """Cached generation (prefix and prompt once, a token per step, then eos and action tokens on
    the same cache) against the cache-free reference: rows of different prompt lengths, stopping
    by eos at different steps or at the cap."""
    model = _pixel_model(injection=True, skip=True).eval()
    instructions = [INSTRUCTION, "Sort all items", INSTRUCTION]
    b = _batch(model, 3)
    state = b["state"]
    obs = b["obs"]
    obs[2] += 0.5  # a third scene
    first = model.generate_reasoning(obs, state, instructions, use_cache=False)
    assert {len(r) for r in first} == {model.config.lm.max_reasoning_tokens}  # all stop at the cap
    assert model.generate_reasoning(obs, state, instructions) == first
    # An eos wherever the row-0 phrase's third token would win: rows stop at different steps.
    with torch.no_grad():
        model.lm_head.weight[model.tokenizer.eos_id] = 2 * model.lm_head.weight[first[0][2]]
    ref = model.generate_reasoning(obs, state, instructions, use_cache=False)
    lengths = {len(r) for r in ref}
    assert len(lengths) > 1 and min(lengths) < model.config.lm.max_reasoning_tokens, ref
    assert model.generate_reasoning(obs, state, instructions) == ref
    fast = model.predict(obs, state, instructions, generator=torch.Generator().manual_seed(0))
    slow = model.predict(obs, state, instructions, generator=torch.Generator().manual_seed(0), use_cache=False)
    assert fast["reasoning_ids"] == slow["reasoning_ids"] == ref
    torch.testing.assert_close(fast["actions"], slow["actions"], rtol=1e-5, atol=1e-5)
    # A phrase chosen from the generated one (a policy's hysteresis) acts like a given phrase.
    held = model.predict(obs, state, instructions, generator=torch.Generator().manual_seed(0),
                         reasoning=lambda ids: [ids[0]] * 3)
    given = model.predict(obs, state, instructions, generator=torch.Generator().manual_seed(0),
                          reasoning=[ref[0]] * 3)
    torch.testing.assert_close(held["actions"], given["actions"], rtol=1e-5, atol=1e-5)
    same = model.predict(obs, state, instructions, generator=torch.Generator().manual_seed(0),
                         reasoning=lambda ids: ids)
    torch.testing.assert_close(same["actions"], slow["actions"], rtol=1e-5, atol=1e-5)

"""DiVLA over object tokens: it learns to name and reach the object, pads do not move it, its
checkpoint round-trips, and its config rejects what it cannot build."""

import dataclasses

import numpy as np
import pytest
import torch

from divla_drake.models.baselines.checkpoint import load_privileged, save_privileged
from divla_drake.models.baselines.object_divla import ObjectDiVLA
from divla_drake.models.baselines.slot_config import ObjectLMConfig, PrivilegedConfig
from divla_drake.models.baselines.slots import OBJECT_FEATURES
from divla_drake.models.common.config_io import ConfigError
from divla_drake.models.common.normalization import compute_stats
from divla_drake.models.common.tokenizer import WordTokenizer, collate_text
from divla_drake.models.divla.configuration import DecoderConfig

SMALL = DecoderConfig(horizon=4, latent_action_dim=16, down_dims=(32,), diffusion_step_embed_dim=16,
                      state_embed_dim=8, head_hidden_dim=32, prediction_type="sample", denoiser="mlp",
                      mlp_width=64, mlp_depth=2)
LM = ObjectLMConfig(width=32, layers=2, heads=2, num_action_tokens=2, max_text_len=16)
INSTRUCTION = "sort the items"
TOKENIZER = WordTokenizer.build([INSTRUCTION, "grab the cube", "grab the key"])


def _config(**kw):
    kw = {"lm": LM, **kw}
    return PrivilegedConfig(identities=("cube", "key"), decoder=SMALL, hidden_dim=32, cond_dim=16,
                            n_action_steps=2, slot_order="nearest", max_objects=2, **kw)


def _toy(n, gen):
    """One present object of a random identity at a random place; the reasoning names it and the
    chunk is its position (constant rows)."""
    which = torch.randint(0, 2, (n,), generator=gen)
    xy = torch.rand(n, 2, generator=gen) * 2 - 1
    obs = torch.zeros(n, 2 * OBJECT_FEATURES)
    for i in range(n):
        s = int(which[i]) * OBJECT_FEATURES
        obs[i, s] = 1.0
        obs[i, s + 1:s + 3] = xy[i]
        obs[i, s + 4:s + 6] = xy[i]  # its tool-frame offset: nearest-first sorts by it
        obs[i, s + 7], obs[i, s + 11] = 1.0, 1.0  # identity rotation columns
    actions = torch.cat([xy, torch.zeros(n, 6)], 1)[:, None].expand(n, 4, 8).contiguous()
    names = ["grab the cube" if int(w) == 0 else "grab the key" for w in which]
    return obs, actions, names


def _model(seed=0, **kw):
    torch.manual_seed(seed)
    model = ObjectDiVLA(_config(**kw), TOKENIZER)
    lo, hi = -np.ones(8, np.float32), np.ones(8, np.float32)
    model.set_normalization(action=compute_stats(np.stack([lo, hi]), "min_max"),
                            state=compute_stats(np.stack([lo, hi]), "min_max"))
    return model


@pytest.mark.slow
def test_it_learns_to_name_the_object_and_to_reach_where_it_lies():
    model = _model()
    gen = torch.Generator().manual_seed(0)
    # The transformer finds the slot token's position suddenly, after 900-1400 steps depending on
    # the initialisation (seeds 0-2; before that it stays ~0.65 off): 1600 leaves a margin.
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for _ in range(1600):
        obs, actions, names = _toy(64, gen)
        text = collate_text(TOKENIZER, [INSTRUCTION] * 64, names, max_len=16)
        out = model.compute_loss({"obs": obs, "state": torch.zeros(64, 8), "actions": actions, **text},
                                 generator=gen)
        assert set(out) == {"loss", "diffusion_loss", "ntp_loss", "subgoal_loss", "pointer_loss", "yaw_loss"}
        assert float(out["subgoal_loss"]) == float(out["pointer_loss"]) == float(out["yaw_loss"]) == 0.0  # the paper's loss
        torch.testing.assert_close(out["loss"], out["diffusion_loss"] + 10.0 * out["ntp_loss"])
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
    model.eval()
    obs, actions, names = _toy(32, gen)
    pred = model.predict(obs, torch.zeros(32, 8), [INSTRUCTION] * 32, generator=torch.Generator().manual_seed(1))
    assert pred["reasoning"] == names
    err = (pred["actions"][:, :, :2] - actions[:, :, :2]).abs().mean()
    assert err < 0.15, err  # positions lie in [-1, 1]: an untrained model is ~0.5 off


def test_left_padding_does_not_move_a_row():
    model = _model().eval()
    obs, _, _ = _toy(2, torch.Generator().manual_seed(3))
    alone = model.predict(obs[:1], torch.zeros(1, 8), [INSTRUCTION], reasoning=["grab the cube"],
                          generator=torch.Generator().manual_seed(0))
    # Next to a longer row, the first is left padded by three tokens.
    both = model.predict(obs, torch.zeros(2, 8), [INSTRUCTION] * 2,
                         reasoning=["grab the cube", "grab the key the key the key"],
                         generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(both["actions"][:1], alone["actions"], atol=1e-5, rtol=1e-5)


def test_the_ablation_has_no_injection_and_the_checkpoint_round_trips(tmp_path):
    assert _model().decoder.injection is not None
    model = _model(seed=1)
    off = ObjectDiVLA(dataclasses.replace(_config(), lm=dataclasses.replace(LM, reasoning_injection=False)),
                      TOKENIZER)
    assert off.decoder.injection is None
    save_privileged(model, tmp_path / "ck")
    again = load_privileged(tmp_path / "ck")
    assert isinstance(again, ObjectDiVLA) and again.tokenizer.itos == TOKENIZER.itos
    obs, _, _ = _toy(3, torch.Generator().manual_seed(5))
    a = model.eval().predict(obs, torch.zeros(3, 8), [INSTRUCTION] * 3, generator=torch.Generator().manual_seed(2))
    b = again.predict(obs, torch.zeros(3, 8), [INSTRUCTION] * 3, generator=torch.Generator().manual_seed(2))
    assert a["reasoning"] == b["reasoning"]
    torch.testing.assert_close(a["actions"], b["actions"])
    with pytest.raises(ValueError, match="instructions"):
        again.predict_action_chunk(obs, torch.zeros(3, 8))


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="multiple of lm.heads"):
        ObjectLMConfig(width=30, heads=4)
    with pytest.raises(ConfigError, match="needs config.lm"):
        ObjectDiVLA(dataclasses.replace(_config(), lm=None), TOKENIZER)
    with pytest.raises(ConfigError, match="slot_order"):
        ObjectDiVLA(dataclasses.replace(_config(), slot_order="identity"), TOKENIZER)
    with pytest.raises(ConfigError, match="num_action_tokens"):
        ObjectDiVLA(dataclasses.replace(_config(), cond_dim=15), TOKENIZER)


def test_the_state_token_starts_at_zero_so_an_older_model_fine_tunes_from_where_it_was():
    # With joint velocities the state joins their token (without, it is a token of its own).
    vel = dict(velocity_scale=(1.0,) * 8)
    old = ObjectDiVLA(_config(**vel, lm=dataclasses.replace(LM, state_token=False)), TOKENIZER)
    new = _model(**vel)
    assert new.config.lm.state_token and old.state_in is None
    missing = new.load_state_dict(old.state_dict(), strict=False).missing_keys
    assert sorted(missing) == ["state_in.bias", "state_in.weight"]
    new.normalizer = old.normalizer = _model().normalizer
    obs, _, _ = _toy(3, torch.Generator().manual_seed(4))
    obs = torch.cat([obs, torch.rand(3, 8)], 1)
    state = torch.rand(3, 8)
    a, b = (m.eval().predict(obs, state, [INSTRUCTION] * 3, reasoning=["grab the key"] * 3,
                             generator=torch.Generator().manual_seed(0))["actions"] for m in (old, new))
    torch.testing.assert_close(a, b)
    # Once trained, what the LM reads changes with the state (the gripper's width, say).
    with torch.no_grad():
        new.state_in.weight.normal_()
    h1, _, _ = new._run(obs, state, torch.tensor([[1, 2, 3]] * 3), torch.ones(3, 3), with_actions=True)
    h2, _, _ = new._run(obs, state * 0, torch.tensor([[1, 2, 3]] * 3), torch.ones(3, 3), with_actions=True)
    assert not torch.allclose(h1[:, -1], h2[:, -1])


def _reach_error(model, steps, seed=0):
    """Mean position error of the given-reasoning chunk after ``steps`` of the toy."""
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for _ in range(steps):
        obs, actions, names = _toy(64, gen)
        text = collate_text(TOKENIZER, [INSTRUCTION] * 64, names, max_len=16)
        loss = model.compute_loss({"obs": obs, "state": torch.zeros(64, 8), "actions": actions, **text},
                                  generator=gen)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    obs, actions, names = _toy(32, gen)
    pred = model.eval().predict(obs, torch.zeros(32, 8), [INSTRUCTION] * 32, reasoning=names,
                                generator=torch.Generator().manual_seed(1))
    return float((pred["actions"][:, :, :2] - actions[:, :, :2]).abs().mean())


@pytest.mark.slow
def test_the_slot_skip_lets_the_decoder_read_where_the_object_lies_before_the_lm_does():
    skip = _model(lm=dataclasses.replace(LM, slot_skip=True))
    plain = _model()
    assert skip.slot_mlp is not None and plain.slot_mlp is None
    # Built last: every other weight starts as without it.
    for k, v in plain.state_dict().items():
        assert torch.equal(v, skip.state_dict()[k]), k
    # Measured at 400 steps, seeds 0-2: 0.52-0.55 without the skip (the LM has not found the slot
    # token yet), 0.008 with it.
    assert _reach_error(skip, 300) < 0.1
    assert _reach_error(plain, 300) > 0.3


def test_a_model_without_the_slot_skip_initialises_one_with_it(tmp_path):
    old = _model(seed=2)
    save_privileged(old, tmp_path / "old")
    new = ObjectDiVLA(dataclasses.replace(_config(), lm=dataclasses.replace(LM, slot_skip=True)), TOKENIZER)
    missing = new.load_state_dict(load_privileged(tmp_path / "old").state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("slot_mlp.") for k in missing)
    assert load_privileged(tmp_path / "old").config.lm.slot_skip is False

"""DiVLAPolicy.infer: format, determinism, reasoning cache, input validation, NaN handling."""

import numpy as np
import pytest
import torch

from divla_drake.models.divla.policy import DiVLAPolicy
from divla_drake.models.divla.testing import fake_obs


@pytest.fixture()
def policy(micro_model):
    return DiVLAPolicy(micro_model, max_reasoning_tokens=4)


def test_infer_output_format(policy):
    out = policy.infer(fake_obs(policy.config))
    assert isinstance(out["reasoning"], str)
    assert out["actions"].shape == (policy.horizon, policy.action_dim) == (16, 8)
    assert out["actions"].dtype == np.float32 and np.isfinite(out["actions"]).all()
    assert out["nan_count"] == 0 and out["query_index"] == 0
    assert policy.n_action_steps == 8


def test_infer_is_deterministic_given_a_seed(policy):
    obs = fake_obs(policy.config)
    policy.reset(seed=3)
    first = [policy.infer(obs)["actions"] for _ in range(2)]
    policy.reset(seed=3)
    again = [policy.infer(obs)["actions"] for _ in range(2)]
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(first[0], first[1])  # the generator advances between queries
    policy.reset(seed=4)
    assert not np.array_equal(policy.infer(obs)["actions"], first[0])


def test_reasoning_cache_regenerates_every_n_queries(micro_model):
    policy = DiVLAPolicy(micro_model, reasoning_every=3, max_reasoning_tokens=4)
    obs = fake_obs(policy.config)
    flags = [policy.infer(obs)["reasoning_regenerated"] for _ in range(7)]
    assert flags == [True, False, False, True, False, False, True]
    obs2 = dict(obs, instruction="sort the objects into the bins")
    assert policy.infer(obs2)["reasoning_regenerated"]  # a new instruction invalidates the cache


def test_wrong_image_size_or_count_is_a_clear_error(policy):
    obs = fake_obs(policy.config)
    s = policy.image_size
    bad = dict(obs, images={**obs["images"], "wrist": np.zeros((32, 32, 3), np.uint8)})
    with pytest.raises(ValueError, match=rf"'wrist': expected a \({s}, {s}, 3\) uint8 image, got"):
        policy.infer(bad)
    two = {k: v for k, v in obs["images"].items() if k != "side"}
    with pytest.raises(
        ValueError, match=r"expected 3 images named \['front', 'side', 'wrist'\], got 2"
    ):
        policy.infer(dict(obs, images=two))
    renamed = {("top" if k == "front" else k): v for k, v in obs["images"].items()}
    with pytest.raises(ValueError, match="got 3: \\['side', 'top', 'wrist'\\]"):
        policy.infer(dict(obs, images=renamed))
    with pytest.raises(ValueError, match=r"state: expected shape \(8,\)"):
        policy.infer(dict(obs, state=np.zeros(7)))
    floats = {k: v.astype(np.float32) for k, v in obs["images"].items()}
    with pytest.raises(ValueError, match="uint8"):
        policy.infer(dict(obs, images=floats))


def test_nan_actions_are_reported_and_clipped(micro_model):
    with torch.no_grad():
        micro_model.decoder.embodiments["franka"].action_out[-1].bias[3] = float("nan")
    policy = DiVLAPolicy(micro_model, max_reasoning_tokens=2)
    with pytest.warns(RuntimeWarning, match="non-finite"):
        out = policy.infer(fake_obs(policy.config))
    assert out["nan_count"] > 0 and policy.nan_total == out["nan_count"]
    assert np.isfinite(out["actions"]).all()
    lo, hi = (micro_model.normalizer.stats["franka"]["action"][k].numpy() for k in ("min", "max"))
    assert (out["actions"] >= lo - 1e-6).all() and (out["actions"] <= hi + 1e-6).all()

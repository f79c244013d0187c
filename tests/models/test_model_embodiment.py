"""add_embodiment: a fresh head and adapters, every other weight unchanged (paper §3.1)."""

import torch

from divla_drake.models.divla.checkpoint import load_checkpoint, save_checkpoint
from divla_drake.models.divla.testing import dummy_stats, fake_batch


def test_add_embodiment_keeps_other_weights(tmp_path, micro_model):
    before = {k: v.clone() for k, v in micro_model.state_dict().items()}
    micro_model.add_embodiment("ur5", action_dim=7, state_dim=6)
    after = micro_model.state_dict()
    new = sorted(set(after) - set(before))
    assert new and all(k.startswith("decoder.embodiments.ur5.") for k in new)
    for k, v in before.items():
        assert torch.equal(v, after[k]), k
    assert micro_model.config.embodiment("ur5").action_dim == 7

    micro_model.set_normalization(
        "ur5", action=dummy_stats(7, "min_max"), state=dummy_stats(6, "min_max")
    )
    batch = fake_batch(micro_model, 2, embodiment="ur5")
    assert batch["actions"].shape[-1] == 7
    micro_model.compute_loss(batch)["loss"].backward()
    out = micro_model.predict_action_chunk(
        batch["images"], batch["state"], ["pick", "pick"], embodiment="ur5", max_reasoning_tokens=2
    )
    assert out["actions"].shape == (2, 16, 7)

    # The added robot is part of the checkpoint.
    save_checkpoint(micro_model, tmp_path)
    loaded = load_checkpoint(tmp_path)
    assert loaded.config.embodiment("ur5").state_dim == 6
    assert torch.equal(
        loaded.decoder.embodiments["ur5"].action_in.weight,
        micro_model.decoder.embodiments["ur5"].action_in.weight,
    )


def test_bimanual_head_is_14d(micro_model):
    batch = fake_batch(micro_model, 2, embodiment="bimanual")
    assert batch["actions"].shape[-1] == 14
    out = micro_model.predict_action_chunk(
        batch["images"],
        batch["state"],
        ["fold", "fold"],
        embodiment="bimanual",
        max_reasoning_tokens=2,
    )
    assert out["actions"].shape == (2, 16, 14)

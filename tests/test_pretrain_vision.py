"""Vision pretraining on recorded object poses, and training on top of the pretrained encoder."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from divla_drake import collect, pretrain_vision, train
from divla_drake.data.dataset import EpisodeDataset
from divla_drake.models.baselines.slots import REL_SCALE
from divla_drake.models.divla.checkpoint import load_checkpoint
from divla_drake.models.divla.object_head import ObjectQueryHead, object_loss
from divla_drake.models.divla.testing import micro_config
from divla_drake.perception.labels import identity
from divla_drake.scenario import load_scenario
from divla_drake.sorting_scene import sample_layout
from divla_drake.training import divla as divla_trainer
from divla_drake.training import vision

SEED = 100_003  # a two-object `seen` layout (grey knit glove, pink bunny)


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def expert_dir(tmp_path_factory):
    out = tmp_path_factory.getbasetemp() / "expert_for_vision"
    summary = collect.run("sorting", episodes=1, settings="seen", seed=SEED, out=out,
                          progress=False, quiet=True)
    assert summary["ok"] == 1
    return out


def test_identity_strips_the_layout_index():
    assert identity("white_knit_glove_0") == "white_knit_glove"
    assert identity("toy_car_red_12") == "toy_car_red"


def test_head_shapes_and_loss_ignores_absent_positions():
    head = ObjectQueryHead(5, 32)
    logits, xyz = head(torch.randn(2, 7, 32))
    assert logits.shape == (2, 5) and xyz.shape == (2, 5, 3)
    present = torch.zeros(2, 5, dtype=torch.bool)
    present[0, 1] = True
    target = torch.zeros(2, 5, 3)
    far = target.clone()
    far[1] = 100.0  # only absent slots differ: the position term must not see them
    a = object_loss(logits, xyz, present, target)
    b = object_loss(logits, xyz, present, far)
    assert torch.equal(a["position"], b["position"]) and a["loss"] > 0


@pytest.mark.slow
def test_labels_follow_the_recorded_objects(expert_dir):
    ds = EpisodeDataset(expert_dir, image_size=32, progress=False)
    cameras = load_scenario("sorting").cameras
    identities, present, pos, uv = vision.object_labels(ds, cameras=cameras)
    assert uv.shape == (len(ds), 3, len(identities), 2)
    # At the home pose the fixed cameras see every object, inside the image.
    assert not np.isnan(uv[0, :2]).any() and ((uv[0, :2] >= 0) & (uv[0, :2] < 1)).all()
    classes, offsets = vision.dense_targets(uv[:1], 6)
    for v in range(2):  # each identity's patch, once per fixed view
        assert sorted(c for c in classes[0, v] if c < len(identities)) == list(range(len(identities)))
    assert ((offsets >= 0) & (offsets <= 1)).all()
    layout = sample_layout(load_scenario("sorting"), SEED)  # `seen`
    assert identities == sorted(identity(o.body_name) for o in layout.objects)
    assert present.shape == (len(ds), len(identities)) and present[0].all()
    # At the first sample (after the settle period) every object still lies where it was placed.
    xyz = vision.to_metres(pos[0])
    for o in layout.objects:
        j = identities.index(identity(o.body_name))
        assert np.linalg.norm(xyz[j, :2] - np.asarray(o.xyz[:2])) < 0.01
    # The TCP-frame coordinates are a rotation of the offset from the TCP: the same length
    # wherever they are not clipped (the grasps bring every object within 60 cm).
    from divla_drake.kinematics import PandaKinematics

    kin = PandaKinematics()
    world = vision.to_metres(pos)
    tcp = np.stack([kin.fk(ds.episodes[0]["state"][k][:7])[:3, 3] for k in ds.samples[:, 1]])
    offset = np.linalg.norm(world - tcp[:, None], axis=-1)
    rel = np.linalg.norm(pos[..., 3:], axis=-1) * REL_SCALE
    unclipped = np.abs(pos[..., 3:]).max(-1) < 2
    assert unclipped.mean() > 0.5 and offset[unclipped].min() < 0.05
    np.testing.assert_allclose(rel[unclipped], offset[unclipped], atol=1e-4)
    # Sorted objects end in the box, inside the workspace, away from where they started.
    assert present[-1].all() and np.linalg.norm(pos[-1] - pos[0], axis=-1).min() > 0.1


@pytest.mark.slow
def test_pretrained_encoder_is_loaded_and_frozen_in_training(expert_dir, tmp_path):
    cfg = micro_config()
    enc_dir = tmp_path / "vision"
    metrics = vision.run(expert_dir, config=cfg, steps=3, out=enc_dir, batch_size=4,
                                  val_episodes=0, log_every=1, warmup_steps=1, cache="frames",
                                  progress=False)
    assert metrics["step"] == 3 and np.isfinite(metrics["train"]["median_cm"])
    assert set(metrics["train"]["patch_hit"]) == {"front", "side", "wrist"}
    assert json.loads((enc_dir / "metrics.json").read_text())["identities"] == metrics["identities"]
    saved = torch.load(enc_dir / vision.VISION_FILE, weights_only=False)

    args = dict(config=cfg, steps=3, batch_size=4, log_every=1, progress=False, quiet=True,
                cache="frames")
    train.run(expert_dir, out=tmp_path / "frozen", vision_init=enc_dir, freeze_vision=True, **args)
    train.run(expert_dir, out=tmp_path / "tuned", vision_init=enc_dir, **args)
    frozen = vision.vision_encoder(load_checkpoint(tmp_path / "frozen")).state_dict()
    tuned = vision.vision_encoder(load_checkpoint(tmp_path / "tuned")).state_dict()
    assert all(torch.equal(frozen[k], v) for k, v in saved["vision"].items())
    assert any(not torch.equal(tuned[k], v) for k, v in saved["vision"].items())
    state = torch.load(tmp_path / "frozen" / divla_trainer.STATE_FILE, weights_only=False)
    assert state["options"]["freeze_vision"] and state["options"]["vision_init"]
    # A resumed frozen run continues (same options) and keeps the encoder fixed.
    train.run(expert_dir, out=tmp_path / "frozen", resume=True, vision_init=enc_dir,
              freeze_vision=True, **{**args, "steps": 3})
    with pytest.raises(train.UsageError, match="freeze_vision differ"):
        train.run(expert_dir, out=tmp_path / "frozen", resume=True, vision_init=enc_dir, **args)

    with pytest.raises(train.UsageError, match="does not exist; run `python -m divla_drake.pretrain_vision"):
        train.run(expert_dir, out=tmp_path / "bad", vision_init=tmp_path / "none", **args)
    bad = tmp_path / "corrupt" / vision.VISION_FILE
    bad.parent.mkdir()
    bad.write_bytes(b"not a torch file")
    with pytest.raises(train.UsageError, match="is not a readable pretrained encoder"):
        train.run(expert_dir, out=tmp_path / "bad", vision_init=bad.parent, **args)
    wider = dataclasses.replace(cfg, backbone=dataclasses.replace(cfg.backbone, vit_width=48))
    with pytest.raises(train.UsageError, match="pretrain with the same --config"):
        train.run(expert_dir, out=tmp_path / "bad", vision_init=enc_dir, **{**args, "config": wider})


def test_vision_flags_are_checked(tmp_path, capsys):
    with pytest.raises(train.UsageError, match="--freeze-vision keeps a pretrained encoder"):
        train.run(tmp_path, steps=1, out=tmp_path / "o", freeze_vision=True)
    with pytest.raises(train.UsageError, match="--init already brings its encoder"):
        train.run(tmp_path, steps=1, out=tmp_path / "o", vision_init=tmp_path, init=tmp_path)
    assert pretrain_vision.main(["--data", str(tmp_path), "--steps", "0", "--out", str(tmp_path / "v")]) == 2
    assert "--steps" in capsys.readouterr().err
    assert pretrain_vision.main(["--data", str(tmp_path / "none"), "--steps", "1",
                                 "--out", str(tmp_path / "v")]) == 2
    assert "--data" in capsys.readouterr().err


def test_a_vit_pretrained_under_tiny_starts_tiny_pt_with_a_fresh_trainable_projection(tmp_path):
    from divla_drake.models.divla.testing import make_untrained_model

    source = vision.vision_encoder(make_untrained_model(micro_config(), seed=1))
    torch.save({"config_name": "tiny-micro", "vision": source.state_dict()},
               tmp_path / vision.VISION_FILE)
    model = make_untrained_model(micro_config("tiny-pt"), seed=2)
    enc = vision.vision_encoder(model)
    proj_before = {k: v.clone() for k, v in enc.patch_proj.state_dict().items()}
    record = vision.load_vision(model, tmp_path, freeze=True)
    assert record["fresh"] == ["patch_proj"] and record["frozen"]
    for k, v in source.vit.state_dict().items():
        assert torch.equal(enc.vit.state_dict()[k], v)
    assert torch.equal(enc.view_embed, source.view_embed)
    assert all(torch.equal(enc.patch_proj.state_dict()[k], v) for k, v in proj_before.items())
    assert not any(p.requires_grad for p in enc.vit.parameters()) and not enc.view_embed.requires_grad
    assert all(p.requires_grad for p in enc.patch_proj.parameters())
    # The other way round: a tiny-pt file starts tiny's ViT and leaves its resampler fresh.
    torch.save({"config_name": "tiny-pt-micro", "vision": enc.state_dict()},
               tmp_path / vision.VISION_FILE)
    back = make_untrained_model(micro_config(), seed=3)
    assert vision.load_vision(back, tmp_path, freeze=False)["fresh"] == ["resampler"]
    assert torch.equal(vision.vision_encoder(back).vit.pos_embed, source.vit.pos_embed)
    # A ViT of another size is still refused.
    wide = micro_config("tiny-pt")
    wide = dataclasses.replace(wide, backbone=dataclasses.replace(wide.backbone, vit_width=48))
    torch.save({"config_name": "tiny-micro", "vision": source.state_dict()},
               tmp_path / vision.VISION_FILE)
    with pytest.raises(train.UsageError, match="pretrain with the same --config"):
        vision.load_vision(make_untrained_model(wide, seed=0), tmp_path, freeze=True)

"""Training on a real recorded episode with micro models: logs, EMA checkpoint, exact resume, CLI."""

import csv
import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from divla_drake import train
from divla_drake.data.dataset import EpisodeDataset
from divla_drake.models.divla.checkpoint import load_checkpoint, read_metadata
from divla_drake.models.divla.policy import DiVLAPolicy
from divla_drake.models.divla.testing import micro_config
from divla_drake.training import common, divla, divla_config

ONE_OBJECT_SEED = 100_001  # see tests/test_collect.py


@pytest.fixture(autouse=True)
def _one_thread():
    # As tests/models/conftest.py: one thread is fast and predictable on a shared 2-core machine.
    torch.set_num_threads(1)


def _train(data, out, **kw):
    args = dict(config=micro_config(), steps=4, batch_size=4, log_every=1, progress=False, quiet=True)
    return divla.run(data, out=out, **{**args, **kw})


@pytest.mark.slow
def test_train_logs_and_exports_a_loadable_ema_checkpoint(expert_dir, tmp_path):
    out = tmp_path / "ckpt"
    summary = _train(expert_dir, out, ckpt_every=2)
    assert summary["step"] == 4 and summary["n_episodes"] == 1
    with (out / "train_log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4]
    assert list(rows[0]) == ["step", "loss", "diffusion_loss", "ntp_loss", "lr", "wall_time"]
    for r in rows:
        assert np.isfinite([float(r[k]) for k in ("loss", "diffusion_loss", "ntp_loss")]).all()
        assert float(r["ntp_loss"]) > 0 and float(r["lr"]) > 0
    assert (out / "loss.png").stat().st_size > 1000
    assert read_metadata(out)["weights"] == "ema" and read_metadata(out)["step"] == 4

    model = load_checkpoint(out)
    state = torch.load(out / divla.STATE_FILE, weights_only=False)
    exported = load_file(str(out / "model.safetensors"))
    assert all(torch.equal(exported[k], v) for k, v in state["ema"].items())
    assert any(not torch.equal(exported[k], v) for k, v in state["model"].items())
    assert model.normalizer.has_stats("franka", "action")

    policy = DiVLAPolicy.from_checkpoint(out, seed=0)
    s = policy.image_size
    obs = {"images": {c: np.zeros((s, s, 3), np.uint8) for c in policy.camera_names},
           "state": np.full(8, 0.1), "instruction": "Sort all items into corresponding areas"}
    result = policy.infer(obs)
    assert result["actions"].shape == (16, 8) and np.isfinite(result["actions"]).all()


@pytest.mark.slow
def test_resume_is_exact(expert_dir, tmp_path):
    # State dropout draws from the global RNG, which a resumed run must restore exactly.
    _train(expert_dir, tmp_path / "straight", steps=6, state_dropout=0.3)
    _train(expert_dir, tmp_path / "resumed", steps=6, stop_at=3, state_dropout=0.3)
    assert torch.load(tmp_path / "resumed" / divla.STATE_FILE, weights_only=False)["step"] == 3
    _train(expert_dir, tmp_path / "resumed", steps=6, resume=True, state_dropout=0.3)
    a, b = (torch.load(tmp_path / d / divla.STATE_FILE, weights_only=False) for d in ("straight", "resumed"))
    assert b["step"] == 6
    for key in ("model", "ema"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key])
    logs = [(tmp_path / d / "train_log.csv").read_text().splitlines() for d in ("straight", "resumed")]
    strip = [[line.rsplit(",", 1)[0] for line in log] for log in logs]  # wall_time differs
    assert strip[0] == strip[1] and len(strip[0]) == 7

    with pytest.raises(train.UsageError, match="batch_size"):
        _train(expert_dir, tmp_path / "resumed", steps=6, resume=True, batch_size=2, state_dropout=0.3)


@pytest.mark.slow
def test_dp_baseline_trains_without_ntp(expert_dir, tmp_path):
    out = tmp_path / "dp"
    _train(expert_dir, out, config=micro_config("tiny-dp"), steps=2)
    with (out / "train_log.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert all(float(r["ntp_loss"]) == 0.0 for r in rows)
    assert load_checkpoint(out).config.backbone.kind == "vision_only"


def test_flags_build_the_right_configs():
    cfg = divla_config.resolve_config("tiny")
    assert cfg.name == "tiny" and cfg.reasoning_injection and cfg.has_lm
    cfg = divla_config.resolve_config("tiny", no_injection=True)
    assert cfg.name == "tiny-no-injection" and not cfg.reasoning_injection and cfg.has_lm
    cfg = divla_config.resolve_config("tiny", baseline="dp")
    assert cfg.name == "tiny-dp" and cfg.backbone.kind == "vision_only" and cfg.ntp_weight == 0
    with pytest.raises(train.UsageError, match="no reasoning to inject"):
        divla_config.resolve_config("tiny", no_injection=True, baseline="dp")
    assert train.build_parser().parse_args(["--data", "d", "--steps", "1", "--out", "o"]).threads == 1


def test_schedules():
    assert common.lr_factor(0, 10, 100) == pytest.approx(0.1)
    assert common.lr_factor(9, 10, 100) == pytest.approx(1.0)
    assert common.lr_factor(55, 10, 100) == pytest.approx(0.5)
    assert common.lr_factor(100, 10, 100) == pytest.approx(0.0)
    assert common.ema_decay(0, 0.75) == 0.0
    assert 0.9 < common.ema_decay(1000, 0.75) < common.ema_decay(10_000, 0.75) <= 0.9999


def _cli_error(argv, capsys):
    assert train.main(argv + ["--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    return err


def test_cli_errors_are_one_line(tmp_path, capsys):
    out = ["--out", str(tmp_path / "ckpt"), "--steps", "2"]
    assert "does not exist" in _cli_error(["--data", str(tmp_path / "nope")] + out, capsys)
    (tmp_path / "empty").mkdir()
    assert "no episodes" in _cli_error(["--data", str(tmp_path / "empty")] + out, capsys)
    (tmp_path / "failed").mkdir()
    (tmp_path / "failed" / "index.jsonl").write_text(json.dumps(
        {"file": None, "seed": 1, "setting": "seen", "ok": False, "error": "x"}) + "\n")
    assert "is ok" in _cli_error(["--data", str(tmp_path / "failed")] + out, capsys)
    assert "did you mean 'tiny'" in _cli_error(
        ["--data", str(tmp_path / "empty"), "--config", "tiyn"] + out, capsys).lower()
    assert not (tmp_path / "ckpt").exists()  # bad data is reported before --out is created
    # Data that passes the index check (the checks below come before any episode is read).
    (tmp_path / "listed").mkdir()
    (tmp_path / "listed" / "a.mcap").write_bytes(b"")
    (tmp_path / "listed" / "index.jsonl").write_text(json.dumps(
        {"file": "a.mcap", "seed": 1, "setting": "seen", "ok": True, "error": None}) + "\n")
    data = ["--data", str(tmp_path / "listed")]
    assert "cannot be written" in _cli_error(data + ["--out", "/proc/nope/ckpt", "--steps", "2"], capsys)
    assert "--resume" in _cli_error(data + ["--resume"] + out, capsys)
    (tmp_path / "ckpt").mkdir()
    (tmp_path / "ckpt" / divla.STATE_FILE).write_bytes(b"")
    assert "pass --resume" in _cli_error(data + out, capsys)


@pytest.mark.slow
def test_init_adapts_a_trained_checkpoint_to_a_new_head(expert_dir, tmp_path):
    franka = tmp_path / "franka"
    _train(expert_dir, franka, steps=2)
    before = load_file(str(franka / "model.safetensors"))
    out = tmp_path / "adapted"
    # The same recordings stand in for a new robot's: what is tested is what --init keeps.
    summary = _train(expert_dir, out, steps=3, stop_at=2, init=franka, embodiment="panda_b",
                     config="no-such-config")
    assert summary["step"] == 2
    meta = read_metadata(out)
    assert meta["embodiment"] == "panda_b" and meta["init"] == str(franka.resolve())
    after = load_file(str(out / "model.safetensors"))
    # Both robots' heads exist; the franka head was not trained (batches are panda_b's; the EMA
    # of an unchanged weight may differ from it by rounding).
    assert {k for k in after if ".panda_b." in k} and all(
        torch.allclose(after[k], before[k], atol=1e-6) for k in before if ".franka." in k)
    policy = DiVLAPolicy.from_checkpoint(out)
    assert policy.embodiment == "panda_b"  # from meta.json
    assert DiVLAPolicy.from_checkpoint(out, embodiment="franka").embodiment == "franka"
    # Resuming an --init run needs the same --init.
    with pytest.raises(train.UsageError, match="init"):
        _train(expert_dir, out, steps=3, resume=True, embodiment="panda_b")
    _train(expert_dir, out, steps=3, resume=True, init=franka, embodiment="panda_b")
    assert read_metadata(out)["step"] == 3


@pytest.mark.slow
def test_action_frame_flag_sets_the_trained_head(expert_dir, tmp_path):
    rel = tmp_path / "rel"
    _train(expert_dir, rel, steps=2, action_frame="relative")
    model = load_checkpoint(rel)
    assert model.config.embodiment("franka").action_frame == "relative"
    assert model.config.embodiment("bimanual").action_frame == "absolute"
    # Relative statistics: a chunk's targets minus its state straddle 0, unlike joint 4's absolute
    # targets (-2.8 to -1.4 rad on the Panda).
    lo, hi = (float(model.normalizer.stats["franka"]["action"][k][3]) for k in ("min", "max"))
    assert lo <= 0.0 <= hi
    # --init with a new frame: the head is fresh, so it may change; other heads keep theirs.
    out = tmp_path / "init_rel"
    _train(expert_dir, out, steps=2, init=tmp_path / "rel", embodiment="franka",
           action_frame="absolute", config="unused")
    assert load_checkpoint(out).config.embodiment("franka").action_frame == "absolute"
    with pytest.raises(train.UsageError, match="--action-frame must be one of"):
        _train(expert_dir, tmp_path / "bad", action_frame="delta")


@pytest.mark.slow
def test_keep_head_continues_a_finished_run_with_its_head_and_statistics(expert_dir, tmp_path):
    first = tmp_path / "first"
    _train(expert_dir, first, steps=2, action_frame="relative")
    before = load_file(str(first / "model.safetensors"))
    out = tmp_path / "more"
    _train(expert_dir, out, steps=2, init=first, embodiment="franka", keep_head=True,
           diffusion_repeats=2, config="unused")
    model, old = load_checkpoint(out), load_checkpoint(first)
    assert model.config.embodiment("franka").action_frame == "relative"
    for key in ("min", "max"):
        assert torch.equal(model.normalizer.stats["franka"]["action"][key],
                           old.normalizer.stats["franka"]["action"][key])
    after = load_file(str(out / "model.safetensors"))
    head = [k for k in before if ".franka.action_out." in k]
    # Trained on from the checkpoint's head (a fresh head would be far from it).
    assert head and all(not torch.equal(after[k], before[k]) for k in head)
    assert all((after[k] - before[k]).abs().max() < 0.05 for k in head)
    with pytest.raises(train.UsageError, match="diffusion_repeats"):
        _train(expert_dir, out, steps=2, resume=True, init=first, embodiment="franka", keep_head=True)
    with pytest.raises(train.UsageError, match="pass --init"):
        _train(expert_dir, tmp_path / "x", keep_head=True)
    with pytest.raises(train.UsageError, match="drop --action-frame"):
        _train(expert_dir, tmp_path / "x", init=first, keep_head=True, action_frame="absolute")
    with pytest.raises(train.UsageError, match="--diffusion-repeats must be >= 1"):
        _train(expert_dir, tmp_path / "x", diffusion_repeats=0)


def test_init_refuses_model_flags_and_missing_checkpoints(tmp_path):
    with pytest.raises(train.UsageError, match="drop --no-reasoning-injection"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", init=tmp_path, baseline="dp")
    with pytest.raises(train.UsageError, match="--init: checkpoint directory"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", init=tmp_path / "missing")
    with pytest.raises(train.UsageError, match="not in config"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", embodiment="walker")


@pytest.mark.slow
def test_prediction_type_flag_sets_what_the_unet_regresses(expert_dir, tmp_path):
    out = tmp_path / "x0"
    _train(expert_dir, out, steps=3, stop_at=2, prediction_type="sample")
    policy = DiVLAPolicy.from_checkpoint(out)
    assert policy.model.config.decoder.prediction_type == "sample"
    assert policy.model.decoder.infer_scheduler.config.prediction_type == "sample"
    sample = EpisodeDataset(expert_dir, image_size=policy.config.image_size,
                            camera_names=policy.config.camera_names, augment=False, progress=False)[0]
    obs = {"images": {c: sample["images"][v].permute(1, 2, 0).numpy()
                      for v, c in enumerate(policy.config.camera_names)},
           "state": sample["state"].numpy(), "instruction": sample["instruction"]}
    assert np.isfinite(policy.infer(obs)["actions"]).all()
    # The choice is part of the run: resuming with another one is refused.
    with pytest.raises(train.UsageError, match="config"):
        _train(expert_dir, out, steps=3, resume=True)
    _train(expert_dir, out, steps=3, resume=True, prediction_type="sample")


@pytest.mark.slow
def test_denoiser_flag_trains_and_infers_with_the_mlp_denoiser(expert_dir, tmp_path):
    from divla_drake.models.divla.mlp_denoiser import ConditionalMLPDenoiser

    out = tmp_path / "mlp"
    summary = _train(expert_dir, out, steps=3, stop_at=2, denoiser="mlp")
    assert np.isfinite(float(summary["last"]["diffusion_loss"]))
    policy = DiVLAPolicy.from_checkpoint(out, seed=0)
    assert policy.model.config.decoder.denoiser == "mlp"
    assert isinstance(policy.model.decoder.unet, ConditionalMLPDenoiser)
    s = policy.image_size
    obs = {"images": {c: np.zeros((s, s, 3), np.uint8) for c in policy.camera_names},
           "state": np.full(8, 0.1), "instruction": "Sort all items into corresponding areas"}
    assert np.isfinite(policy.infer(obs)["actions"]).all()
    # The denoiser is part of the run's config: resuming without the flag is refused.
    with pytest.raises(train.UsageError, match="config"):
        _train(expert_dir, out, steps=3, resume=True)
    assert _train(expert_dir, out, steps=3, resume=True, denoiser="mlp")["step"] == 3


@pytest.mark.slow
def test_eval_crop_follows_the_augmentation_and_old_runs_still_resume(expert_dir, tmp_path):
    from divla_drake.models.divla.configuration import TRAIN_CROP_AREA

    out = tmp_path / "crop"
    _train(expert_dir, out, steps=3, stop_at=2)
    assert load_checkpoint(out).config.eval_crop_area == TRAIN_CROP_AREA < 1
    # A run saved before the field existed (its options lack it) resumes, and exports the crop.
    state = torch.load(out / divla.STATE_FILE, weights_only=False)
    del state["options"]["config"]["eval_crop_area"]
    torch.save(state, out / divla.STATE_FILE)
    _train(expert_dir, out, steps=3, resume=True)
    assert load_checkpoint(out).config.eval_crop_area == TRAIN_CROP_AREA
    _train(expert_dir, tmp_path / "plain", steps=1, augment=False)
    assert load_checkpoint(tmp_path / "plain").config.eval_crop_area == 1.0


@pytest.mark.slow
def test_subgoal_weight_flag_trains_the_head_and_is_checked(expert_dir, tmp_path):
    out = tmp_path / "sg"
    summary = _train(expert_dir, out, steps=2, subgoal_weight=1.0)
    model = load_checkpoint(out)
    assert model.config.subgoal_weight == 1.0 and set(model.subgoal_heads) == {"franka", "bimanual"}
    with (out / "train_log.csv").open() as f:
        rows = list(csv.DictReader(f))
    # The logged loss holds the subgoal term on top of L_diff + alpha * L_ntp.
    alpha = model.config.ntp_weight
    assert all(float(r["loss"]) > float(r["diffusion_loss"]) + alpha * float(r["ntp_loss"]) + 1e-6
               for r in rows)
    assert summary["step"] == 2
    with pytest.raises(train.UsageError, match="--subgoal-weight must be >= 0"):
        _train(expert_dir, tmp_path / "bad", subgoal_weight=-1.0)
    with pytest.raises(train.UsageError, match="--subgoal-weight adds a head"):
        _train(expert_dir, tmp_path / "bad", init=out, subgoal_weight=1.0)


def test_prediction_type_flag_errors(tmp_path):
    from divla_drake.models.divla import configuration as config

    # divla_config mirrors these to stay importable without torch; they must not drift apart.
    assert ((divla_config.PREDICTION_TYPES, divla_config.ACTION_FRAMES, divla_config.DENOISERS)
            == (config.PREDICTION_TYPES, config.ACTION_FRAMES, config.DENOISERS))
    with pytest.raises(train.UsageError, match="--prediction-type must be one of"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", prediction_type="v")
    with pytest.raises(train.UsageError, match="an --init checkpoint keeps its own"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", init=tmp_path, prediction_type="sample")
    with pytest.raises(train.UsageError, match="--denoiser must be one of"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", denoiser="transformer")
    with pytest.raises(train.UsageError, match="an --init checkpoint keeps its own"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", init=tmp_path, denoiser="mlp")


@pytest.mark.slow
def test_state_dropout_flag_sets_the_decoder_and_is_checked(expert_dir, tmp_path):
    _train(expert_dir, tmp_path / "sd", steps=1, state_dropout=1.0)
    assert load_checkpoint(tmp_path / "sd").config.decoder.state_dropout == 1.0
    for bad in (-0.5, 2.0):
        with pytest.raises(train.UsageError, match="--state-dropout must be in"):
            divla.run(tmp_path, steps=1, out=tmp_path / "o", state_dropout=bad)
    with pytest.raises(train.UsageError, match="an --init checkpoint keeps its own"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", init=tmp_path, state_dropout=0.5)


@pytest.mark.slow
def test_action_norm_flags_set_per_step_statistics_and_are_checked(expert_dir, tmp_path):
    _train(expert_dir, tmp_path / "ps", steps=1, action_norm="mean_std", per_step_norm=True,
           action_frame="relative")
    model = load_checkpoint(tmp_path / "ps")
    cfg = model.config
    assert cfg.action_norm == "mean_std" and cfg.action_norm_per_step and cfg.decoder.clip_sample_range == 5.0
    assert model.normalizer.stats["franka"]["action"]["std"].shape == (cfg.decoder.horizon * 8,)
    with pytest.raises(train.UsageError, match="--action-norm must be"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", action_norm="quantile")
    with pytest.raises(train.UsageError, match="an --init checkpoint keeps its own"):
        divla.run(tmp_path, steps=1, out=tmp_path / "o", init=tmp_path, per_step_norm=True)
    with pytest.raises(train.UsageError, match="subgoal"):
        divla.run(expert_dir, steps=1, out=tmp_path / "o", config=micro_config(), per_step_norm=True,
                  subgoal_weight=1.0, progress=False, quiet=True)


@pytest.mark.slow
def test_openloop_scores_a_checkpoint_against_the_recorded_expert(expert_dir, tmp_path, monkeypatch,
                                                                  capsys):
    from divla_drake import openloop
    from divla_drake.models.divla.modeling import DiVLA

    ckpt = tmp_path / "ckpt"
    _train(expert_dir, ckpt, steps=2)
    s = openloop.run(ckpt, expert_dir, samples=6, steps=(1, 8), out=tmp_path / "ol.json")
    assert json.loads((tmp_path / "ol.json").read_text()) == s
    assert s["samples"] == 6 and s["steps"] == [1, 8] and 0.0 <= s["reasoning_exact"] <= 1.0
    for key in ("median_model_cm", "median_hold_cm", "median_model_rad", "median_hold_rad"):
        assert len(s[key]) == 2 and np.isfinite(s[key]).all() and min(s[key]) >= 0
    # The expert moves on, so holding still is off by more later in the chunk.
    assert s["median_hold_cm"][1] > s["median_hold_cm"][0]
    assert "policy TCP error cm" in capsys.readouterr().out
    # --at-tick: one frame per episode, the first at that tick or later (0: the home pose).
    n_episodes = sum(json.loads(line)["ok"] for line in (expert_dir / "index.jsonl").read_text().splitlines())
    s0 = openloop.run(ckpt, expert_dir, at_tick=0, steps=(1,), quiet=True)
    assert s0["samples"] == n_episodes and s0["at_tick"] == 0
    assert "first frames at tick >= 0" in openloop.format_summary(s0)
    with pytest.raises(openloop.UsageError, match="no episode .* is that long"):
        openloop.run(ckpt, expert_dir, at_tick=10 ** 6, quiet=True)

    # A network that predicts "hold the measured state" scores exactly the hold baseline.
    def hold(self, images, state, instructions, **kw):
        chunk = state[:, None].expand(-1, self.config.decoder.horizon, -1).float()
        return {"actions": chunk, "reasoning": [""] * len(instructions)}

    monkeypatch.setattr(DiVLA, "predict_action_chunk", hold)
    s = openloop.run(ckpt, expert_dir, samples=6, steps=(1, 8), quiet=True)
    assert s["median_model_cm"] == s["median_hold_cm"]
    assert s["median_model_rad"] == s["median_hold_rad"]
    assert s["reasoning_exact"] == 0.0
    # Per subtask (the label's first word) too; the groups partition the frames.
    assert set(s["by_subtask"]) <= {"grabbing", "placing", "(none)", "all"} and s["by_subtask"]
    assert sum(p["samples"] for p in s["by_subtask"].values()) == 6
    for part in s["by_subtask"].values():
        assert part["median_model_cm"] == part["median_hold_cm"]


@pytest.mark.slow
def test_openloop_swap_views_predicts_again_under_another_episodes_views(expert_dir, tmp_path, monkeypatch):
    import shutil

    from divla_drake import openloop
    from divla_drake.models.divla.modeling import DiVLA

    ckpt = tmp_path / "ckpt"
    _train(expert_dir, ckpt, steps=1)
    with pytest.raises(openloop.UsageError, match="another episode; .* holds one"):
        openloop.run(ckpt, expert_dir, samples=2, swap_views=True, quiet=True)
    # Two copies of one episode: each frame's nearest-state frame of the other episode is its twin.
    twins = tmp_path / "twins"
    twins.mkdir()
    entry = json.loads((expert_dir / "index.jsonl").read_text().splitlines()[0])
    lines = []
    for i, name in enumerate(("a.mcap", "b.mcap")):
        shutil.copy(expert_dir / entry["file"], twins / name)
        lines.append(json.dumps({**entry, "file": name, "seed": entry["seed"] + i}))
    (twins / "index.jsonl").write_text("\n".join(lines) + "\n")
    s = openloop.run(ckpt, twins, samples=4, steps=(1, 8), swap_views=True, quiet=True)
    # The same views, state and noise seed: the prediction does not move, nor does the expert's motion.
    assert s["median_moved_cm"] == [0.0, 0.0] and s["median_differs_cm"] == [0.0, 0.0]
    assert s["reasoning_follows_views"] == s["reasoning_exact"] and s["median_state_gap_rad"] == 0.0
    assert s["median_state_gap_cm"] == 0.0
    assert "prediction moved cm" in openloop.format_summary(s)

    # A network whose every call drifts further moves by the drift: the second call is what is scored.
    calls = []

    def drifting(self, images, state, instructions, **kw):
        calls.append(1)
        chunk = state[:, None].expand(-1, self.config.decoder.horizon, -1).float() + 0.05 * len(calls)
        return {"actions": chunk, "reasoning": [""] * len(instructions)}

    monkeypatch.setattr(DiVLA, "predict_action_chunk", drifting)
    s = openloop.run(ckpt, twins, samples=4, steps=(1, 8), swap_views=True, quiet=True)
    assert len(calls) == 8
    assert min(s["median_moved_rad"]) == pytest.approx(0.05, abs=1e-6) and min(s["median_moved_cm"]) > 0


def test_openloop_errors_name_the_problem(tmp_path, capsys):
    from divla_drake import openloop

    assert openloop.main(["--policy", str(tmp_path / "none"), "--data", str(tmp_path)]) == 2
    assert "--policy" in capsys.readouterr().err
    assert openloop.main(["--policy", "x", "--data", "y", "--steps", "1,a"]) == 2
    assert "comma-separated integers" in capsys.readouterr().err
    with pytest.raises(openloop.UsageError, match="--samples must be >= 1"):
        openloop.run(tmp_path, tmp_path, samples=0)
    with pytest.raises(openloop.UsageError, match="--at-tick must be >= 0"):
        openloop.run(tmp_path, tmp_path, at_tick=-1)


@pytest.mark.parametrize("field, value, words", [
    ("steps", 0, "--steps must be >= 1, got steps=0"),
    ("batch_size", -2, "--batch-size must be >= 1, got batch_size=-2"),
    ("lr", 0.0, "--lr must be > 0, got 0.0"),
    ("stop_at", 9, "--stop-at must be in [1, --steps=4], got 9"),
    ("cache", "png", "--cache must be one of"),
    ("action_frame", "delta", "--action-frame must be one of"),
    ("freeze_vision", True, "--freeze-vision keeps a pretrained encoder"),
])
def test_train_config_names_the_bad_field_in_one_line(tmp_path, capsys, field, value, words):
    with pytest.raises(train.UsageError) as e:
        divla_config.TrainConfig(**{"data": tmp_path, "steps": 4, "out": tmp_path / "o", field: value})
    assert words in str(e.value) and "\n" not in str(e.value)
    # The CLI prints the same message as one line and exits 2.
    flag = "--" + field.replace("_", "-")
    argv = ["--data", str(tmp_path), "--out", str(tmp_path / "o")]
    argv += [flag] if value is True else [flag, str(value)]
    argv += [] if field == "steps" else ["--steps", "4"]
    if field in ("cache", "action_frame"):  # argparse's choices refuse these first
        return
    assert words in _cli_error(argv, capsys)
    assert not (tmp_path / "o").exists()


def test_resume_refuses_a_changed_field_and_reads_runs_saved_before_newer_fields(tmp_path):
    cfg = micro_config()
    c = divla_config.TrainConfig(data=tmp_path, steps=4, out=tmp_path / "o")
    from divla_drake.models.common.config_io import config_to_dict

    options = c.saved_options(config_to_dict(cfg), "franka")
    divla.check_resume({"options": dict(options)}, options, cfg, tmp_path)  # the same run
    changed = divla_config.TrainConfig(data=tmp_path, steps=4, out=tmp_path / "o", lr=3e-4)
    with pytest.raises(train.UsageError, match=r"--resume: lr differ .* \(it used lr=0.0001\)"):
        divla.check_resume({"options": options}, changed.saved_options(options["config"], "franka"),
                           cfg, tmp_path)
    # The cache format may change; an old run's options lack the fields added later (and its
    # embodiment), which then take the values it was trained with.
    old = {k: v for k, v in options.items() if k not in divla_config.ADDED_LATER and k != "embodiment"}
    divla.check_resume({"options": {**old, "cache": "jpeg"}}, options, cfg, tmp_path)
    with pytest.raises(train.UsageError, match="diffusion_repeats differ .*diffusion_repeats=1"):
        divla.check_resume({"options": old}, {**options, "diffusion_repeats": 2}, cfg, tmp_path)
    with pytest.raises(train.UsageError, match="embodiment differ"):
        divla.check_resume({"options": old}, {**options, "embodiment": "bimanual"}, cfg, tmp_path)


def test_run_takes_a_train_config_or_keywords(tmp_path):
    c = divla_config.TrainConfig(data=tmp_path / "none", steps=1, out=tmp_path / "o")
    with pytest.raises(train.UsageError, match="--data"):
        divla.run(c)
    with pytest.raises(TypeError, match="no other options"):
        divla.run(c, steps=2)


def test_the_loss_plot_leaves_the_callers_backend_alone(tmp_path):
    # A training run started from a notebook must not switch the kernel to Agg (its figures vanish).
    import csv

    import matplotlib

    from divla_drake.training.common import LOG_FIELDS, plot_losses

    log = tmp_path / "train_log.csv"
    with log.open("w", newline="") as f:
        w = csv.DictWriter(f, LOG_FIELDS)
        w.writeheader()
        for step, loss in ((10, 1.0), (20, 0.5)):
            w.writerow(dict(step=step, loss=2 * loss, diffusion_loss=loss, ntp_loss=loss, lr=1e-3, wall_time=step))
    before = matplotlib.get_backend()
    matplotlib.use("pdf")
    try:
        plot_losses(log, tmp_path / "loss.png")
        assert matplotlib.get_backend() == "pdf"
        assert (tmp_path / "loss.png").read_bytes()[:4] == b"\x89PNG"
    finally:
        matplotlib.use(before)

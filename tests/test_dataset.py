"""The training dataset on a real recorded expert episode: labels, timing, caches, augmentation."""

import json
from itertools import islice

import cv2
import numpy as np
import pytest
import torch

from divla_drake.data.dataset import (
    Collate,
    DatasetError,
    EpisodeDataset,
    StreamSampler,
    augment_views,
    cache_paths,
    load_index,
)
from divla_drake.models.common.tokenizer import IGNORE_INDEX, WordTokenizer
from divla_drake.systems.mcap_recorder import read_episode

ONE_OBJECT_SEED = 100_001  # see tests/test_collect.py
SIZE = 64  # micro models' image size; the recording is 224 px, so resizing is exercised too
pytestmark = pytest.mark.slow  # the fixture records a real episode (when no other module did)


@pytest.fixture(scope="module")
def recorded(expert_dir):
    return read_episode(expert_dir / f"seen_seed{ONE_OBJECT_SEED}.mcap")


@pytest.fixture(scope="module")
def dataset(expert_dir):
    return EpisodeDataset(expert_dir, image_size=SIZE, progress=False)


def _at(times, values, t):
    """The last recorded value at or before t."""
    return values[np.searchsorted(times, t + 1e-9, side="right") - 1]


def test_sample_shapes_and_dtypes(dataset):
    s = dataset[0]
    assert s["images"].shape == (3, 3, SIZE, SIZE) and s["images"].dtype == torch.uint8
    assert s["state"].shape == (8,) and s["state"].dtype == torch.float32
    assert s["actions"].shape == (16, 8) and s["actions"].dtype == torch.float32
    assert s["action_is_pad"].shape == (16,) and s["action_is_pad"].dtype == torch.bool
    assert s["instruction"] == "Sort all items into corresponding areas"


def test_settle_skipped_and_labels_match_the_recording(dataset, recorded):
    first = dataset[0]
    # The policy starts after the 0.6 s settle; its first tick is the first sample.
    assert first["t"] == pytest.approx(0.6) and first["reasoning"] == "grabbing the red toy car"
    assert len(dataset) == len(recorded["images"]["front"]["t"]) - 6
    act_t, act = recorded["action"]["t"], recorded["action"]["action"]
    js = recorded["joint_state"]
    for i in (0, 17, len(dataset) // 2):
        s = dataset[i]
        np.testing.assert_array_equal(s["state"], _at(js["t"], js["position"], s["t"]).astype(np.float32))
        for j in range(4):  # the chunk is the 10 Hz command stream: what tick t + 0.1 j sent
            want = _at(act_t, act, s["t"] + 0.1 * j + 0.05).astype(np.float32)
            np.testing.assert_array_equal(s["actions"][j], want)
    # Each reasoning change is logged 10 ms after the tick that produced it; that tick has it.
    changes = [(t, text) for t, text in recorded["reasoning"] if t > 0.65]
    assert [text for _, text in changes] == ["placing the red toy car in the toy car sector",
                                             "all items are sorted"]
    by_time = {round(dataset[i]["t"], 2): dataset[i]["reasoning"] for i in range(len(dataset))}
    for t_change, text in changes:
        tick = round(t_change - 0.01, 2)
        assert by_time[tick] == text and by_time[round(tick - 0.1, 2)] != text


def test_pad_mask_repeats_the_last_action(dataset):
    last, before = dataset[len(dataset) - 1], dataset[len(dataset) - 4]
    assert last["action_is_pad"].tolist() == [False] + [True] * 15
    assert torch.equal(last["actions"], last["actions"][:1].expand(16, 8))
    assert before["action_is_pad"].tolist() == [False] * 4 + [True] * 12
    assert torch.equal(before["actions"][4:], before["actions"][3:4].expand(12, 8))
    assert not dataset[0]["action_is_pad"].any()


def test_subgoal_is_the_command_at_the_end_of_the_subtask(dataset):
    from divla_drake.data.dataset import subtask_ends

    assert subtask_ends(np.array(["a", "a", "b", "a"])).tolist() == [1, 1, 2, 3]
    samples = [dataset[i] for i in range(len(dataset))]
    grab = [s for s in samples if s["reasoning"] == "grabbing the red toy car"]
    last = grab[-1]
    # Every tick of the subtask points at its last tick's command: the lifted grasp (closed).
    for s in grab:
        assert torch.equal(s["subgoal"], last["actions"][0])
    assert last["subgoal"][7] < 0.01 < grab[0]["state"][7]
    place = [s for s in samples if s["reasoning"].startswith("placing")]
    assert torch.equal(place[0]["subgoal"], place[-1]["actions"][0]) and place[-1]["subgoal"][7] > 0.03
    assert not torch.equal(place[0]["subgoal"], last["subgoal"])


def test_frames_cache_is_the_resized_recording_and_jpeg_cache_agrees(expert_dir, dataset, recorded):
    k = dataset[5]["frame"]
    for v, cam in enumerate(("front", "side", "wrist")):
        want = cv2.resize(recorded["images"][cam]["frames"][k], (SIZE, SIZE), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(dataset[5]["images"][v].numpy().transpose(1, 2, 0), want)
    jpeg = EpisodeDataset(expert_dir, image_size=SIZE, cache="jpeg", progress=False)
    assert torch.equal(jpeg[5]["images"], dataset[5]["images"])
    # Built once: a second dataset reuses the cache files.
    _, meta = cache_paths(expert_dir / "cache", f"seen_seed{ONE_OBJECT_SEED}.mcap", SIZE, "frames")
    mtime = meta.stat().st_mtime_ns
    EpisodeDataset(expert_dir, image_size=SIZE, progress=False)
    assert meta.stat().st_mtime_ns == mtime


def test_a_dataset_without_views_has_the_same_ticks_and_writes_no_cache(expert_dir, dataset, recorded, tmp_path):
    plain = read_episode(expert_dir / f"seen_seed{ONE_OBJECT_SEED}.mcap", images=False)
    for cam, views in recorded["images"].items():
        assert plain["images"][cam]["frames"] is None
        np.testing.assert_array_equal(plain["images"][cam]["t"], views["t"])
    meta = EpisodeDataset(expert_dir, image_size=SIZE, cache="none", cache_dir=tmp_path / "c", progress=False)
    assert not (tmp_path / "c").exists()
    assert meta.fingerprint() == dataset.fingerprint() and np.array_equal(meta.samples, dataset.samples)
    (a,), (b,) = meta.episodes, dataset.episodes
    for key in ("t", "state", "actions", "reasoning", "start", "instruction", "subtask_end"):
        np.testing.assert_array_equal(a[key], b[key])
    assert meta.texts() == dataset.texts()
    with pytest.raises(DatasetError, match="without views"):
        meta[0]


def test_augmentation_changes_pixels_keeps_shape_and_is_seeded(expert_dir):
    train = EpisodeDataset(expert_dir, image_size=SIZE, augment=True, progress=False)
    plain = EpisodeDataset(expert_dir, image_size=SIZE, progress=False)[3]["images"]
    a, b, c = train[(3, 7)]["images"], train[(3, 7)]["images"], train[(3, 8)]["images"]
    assert a.shape == plain.shape and a.dtype == torch.uint8
    assert torch.equal(a, b) and not torch.equal(a, c) and not torch.equal(a, plain)
    # A crop of ~95 % resized back stays close to the original (same scene, small shift).
    assert (a.float() - plain.float()).abs().mean() < 40
    out = augment_views(plain, torch.Generator().manual_seed(0))
    assert out.shape == plain.shape and out.dtype == torch.uint8


def test_collate_builds_the_model_batch(dataset):
    tok = WordTokenizer.build(dataset.texts())
    batch = Collate(tok, max_text_len=96)([dataset[0], dataset[len(dataset) - 1]])
    assert batch["images"].shape == (2, 3, 3, SIZE, SIZE) and batch["images"].dtype == torch.uint8
    assert batch["actions"].shape == (2, 16, 8) and batch["action_is_pad"].shape == (2, 16)
    assert batch["embodiment"] == "franka" and batch["subgoal"].shape == (2, 8)
    assert (batch["input_ids"][:, -1] == tok.eos_id).all()
    predicted = batch["labels"][0][batch["labels"][0] != IGNORE_INDEX].tolist()
    assert tok.decode(predicted) == "grabbing the red toy car"


def test_normalization_stats_cover_the_samples(dataset):
    stats = dataset.normalization_stats("min_max", "mean_std")
    assert stats["action"]["min"].shape == (8,) and stats["state"]["std"].shape == (8,)
    actions = torch.stack([dataset[i]["actions"][0] for i in range(len(dataset))]).numpy()
    np.testing.assert_array_equal(stats["action"]["min"], actions.min(0))
    np.testing.assert_array_equal(stats["action"]["max"], actions.max(0))
    assert stats["action"]["max"][7] == pytest.approx(0.08) and stats["action"]["min"][7] == 0.0


def test_relative_stats_cover_every_chunk_step_minus_its_state(dataset):
    stats = dataset.normalization_stats("min_max", "min_max", action_frame="relative")
    deltas = torch.cat([dataset[i]["actions"] - dataset[i]["state"] for i in range(len(dataset))]).numpy()
    np.testing.assert_allclose(stats["action"]["min"], deltas.min(0), atol=1e-7)
    np.testing.assert_allclose(stats["action"]["max"], deltas.max(0), atol=1e-7)
    np.testing.assert_array_equal(stats["state"]["min"], dataset.normalization_stats()["state"]["min"])
    with pytest.raises(ValueError, match="unknown action_frame"):
        dataset.normalization_stats(action_frame="delta")


def test_per_step_stats_are_those_of_each_chunk_step(dataset):
    stats = dataset.normalization_stats("mean_std", "min_max", action_frame="relative", per_step=True)
    chunks = torch.stack([dataset[i]["actions"] - dataset[i]["state"] for i in range(len(dataset))]).numpy()
    h, d = chunks.shape[1:]
    assert stats["action"]["std"].shape == (h * d,)
    np.testing.assert_allclose(stats["action"]["mean"].reshape(h, d), chunks.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["action"]["std"].reshape(h, d), chunks.std(0), atol=1e-6)
    # The first step of a chunk moves less than its last.
    std = stats["action"]["std"].reshape(h, d)[:, :7]
    assert (std[0] < std[-1]).all()


def test_stream_sampler_resumes_the_same_stream():
    def flat(sampler, n_batches):
        return [x for batch in islice(iter(sampler), n_batches) for x in batch]

    full = flat(StreamSampler(10, 4, seed=3), 6)
    assert sorted(i for i, _ in full[:10]) == list(range(10))  # an epoch is a permutation
    assert flat(StreamSampler(10, 4, seed=3, start=8), 4) == full[8:24]
    assert len({seed for _, seed in full}) == len(full)  # every position its own augmentation
    assert flat(StreamSampler(10, 4, seed=4), 1) != full[:4]


def test_index_errors_and_failed_episodes_are_excluded(tmp_path, expert_dir):
    with pytest.raises(DatasetError, match="does not exist"):
        load_index(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no episodes"):
        load_index(tmp_path)
    line = json.loads((expert_dir / "index.jsonl").read_text())
    (tmp_path / "index.jsonl").write_text(json.dumps({**line, "ok": False}) + "\n")
    with pytest.raises(DatasetError, match="none of the 1 indexed episodes is ok"):
        load_index(tmp_path)
    good = {**line, "file": "../" + expert_dir.name + "/" + line["file"], "seed": 1}
    (tmp_path / "index.jsonl").write_text("\n".join(json.dumps(x) for x in [{**line, "ok": False}, good]))
    assert [e["seed"] for e in load_index(tmp_path)] == [1]

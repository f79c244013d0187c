"""Damaged checkpoints, pipeline directories, data indexes and episode logs (issue #37, "Why" items
3 and 5): each CLI that reads one answers with one line and exit 2, never a traceback, and leaves
the damaged files as they were.

Every case copies a tiny untrained checkpoint (or a shipped one) into tmp_path, damages the copy
(truncates, deletes, cuts, corrupts bytes) and runs the CLI in a subprocess. None of them starts an
episode: the damage is found before.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

# Each case starts a CLI that loads a (damaged copy of a) checkpoint: 3-6 s apiece, 54 of them.
pytestmark = pytest.mark.slow

SHIPPED = Path(__file__).resolve().parents[2] / "divla_drake" / "checkpoints"
TIMEOUT_S = 240


def run_cli(module: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", f"divla_drake.{module}", *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=TIMEOUT_S)


def tree_hashes(root: Path) -> dict[str, str]:
    """Every file and directory under root, with a sha256 for files."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
    return out


def assert_one_line(result: subprocess.CompletedProcess, *fragments: str) -> str:
    """Exit 2, no traceback, stderr is one 'error: ...' line holding every fragment."""
    assert "Traceback" not in result.stderr, result.stderr
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, (result.returncode, result.stderr[-3000:])
    assert len(lines) == 1, result.stderr
    line = lines[0]
    assert line.startswith("error:"), line
    for fragment in fragments:
        assert fragment in line, (fragment, line)
    return line


def check(module: str, args: list, damaged: Path, *fragments: str, cwd: Path) -> str:
    """Runs the CLI on the damaged directory; asserts one clean line and that nothing changed."""
    before = tree_hashes(damaged)
    line = assert_one_line(run_cli(module, *args, cwd=cwd), *fragments)
    assert tree_hashes(damaged) == before, "the CLI changed the damaged directory"
    return line


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    from divla_drake.models.divla.testing import make_untrained_checkpoint

    return make_untrained_checkpoint(tmp_path_factory.mktemp("tiny") / "ckpt")


@pytest.fixture
def ckpt(tiny_ckpt, tmp_path) -> Path:
    """A fresh copy of the tiny checkpoint, to damage."""
    return Path(shutil.copytree(tiny_ckpt, tmp_path / "ckpt"))


def cut(file: Path, fraction: float = 0.5) -> None:
    data = file.read_bytes()
    file.write_bytes(data[: int(len(data) * fraction)])


def edit_json(file: Path, **changes) -> None:
    file.write_text(json.dumps(json.loads(file.read_text()) | changes))


def drop_a_weight(file: Path) -> None:
    from safetensors.torch import load_file, save_file

    tensors = load_file(str(file))
    tensors.pop(sorted(tensors)[0])
    save_file(tensors, str(file))


def nan_statistic(file: Path) -> None:
    norm = json.loads(file.read_text())
    norm["stats"]["franka"]["action"]["min"][0] = float("nan")
    file.write_text(json.dumps(norm))  # json writes NaN, which json reads back


def corrupt_header(file: Path) -> None:
    data = bytearray(file.read_bytes())
    data[8:40] = b"\xff" * 32  # inside the JSON header that follows its 8-byte length
    file.write_bytes(bytes(data))


# (case id, damage applied to the checkpoint directory, fragments the one line must hold)
DIVLA_DAMAGE = [
    ("empty_dir", lambda d: [p.unlink() if p.is_file() else shutil.rmtree(p) for p in list(d.iterdir())],
     ["is empty", "Fix"]),
    ("weights_cut", lambda d: cut(d / "model.safetensors"), ["model.safetensors", "Fix"]),
    ("weights_empty", lambda d: (d / "model.safetensors").write_bytes(b""), ["model.safetensors", "Fix"]),
    ("weights_header_corrupt", lambda d: corrupt_header(d / "model.safetensors"), ["model.safetensors", "Fix"]),
    ("weights_key_missing", lambda d: drop_a_weight(d / "model.safetensors"), ["model.safetensors", "Fix"]),
    ("normalization_missing", lambda d: (d / "normalization.json").unlink(), ["normalization.json", "Fix"]),
    ("normalization_cut", lambda d: cut(d / "normalization.json"), ["normalization.json", "Fix"]),
    ("normalization_list", lambda d: (d / "normalization.json").write_text("[1, 2]"),
     ["normalization.json", "JSON object", "Fix"]),
    ("normalization_nan", lambda d: nan_statistic(d / "normalization.json"), ["normalization.json", "Fix"]),
    ("normalization_no_stats", lambda d: edit_json(d / "normalization.json", stats={}), ["franka"]),
    ("config_cut", lambda d: cut(d / "config.json"), ["config.json", "Fix"]),
    ("config_list", lambda d: (d / "config.json").write_text("[]"), ["config.json", "JSON object", "Fix"]),
    ("meta_format_version", lambda d: edit_json(d / "meta.json", format_version=99), ["format_version=99"]),
    ("meta_cut", lambda d: cut(d / "meta.json"), ["meta.json", "Fix"]),
    ("meta_unknown_embodiment", lambda d: edit_json(d / "meta.json", embodiment="hexapod"),
     ["meta.json", "hexapod", "Fix"]),
    ("tokenizer_missing", lambda d: shutil.rmtree(d / "tokenizer"), ["tokenizer", "Fix"]),
    ("tokenizer_cut", lambda d: [cut(p) for p in (d / "tokenizer").iterdir()], ["tokenizer", "Fix"]),
]


@pytest.mark.parametrize("damage, fragments", [c[1:] for c in DIVLA_DAMAGE], ids=[c[0] for c in DIVLA_DAMAGE])
def test_eval_on_a_damaged_divla_checkpoint(ckpt, tmp_path, damage, fragments):
    damage(ckpt)
    check("eval", ["sorting", "--policy", ckpt, "--episodes", "1", "--workers", "1", "--no-progress",
                   "--out", tmp_path / "out"], ckpt, *fragments, cwd=tmp_path)
    assert not (tmp_path / "out").exists()


def test_eval_on_a_config_missing_a_key(ckpt, tmp_path):
    config = json.loads((ckpt / "config.json").read_text())
    config.pop("num_action_tokens")
    (ckpt / "config.json").write_text(json.dumps(config))
    check("eval", ["sorting", "--policy", ckpt, "--episodes", "1", "--no-progress", "--out", tmp_path / "out"],
          ckpt, "num_action_tokens", "Fix", cwd=tmp_path)


@pytest.fixture
def slot_ckpt(tmp_path) -> Path:
    """A copy of the shipped slot (privileged-format) policy."""
    return Path(shutil.copytree(SHIPPED / "localizer_slot_dp" / "policy", tmp_path / "slot"))


SLOT_DAMAGE = [
    ("weights_cut", lambda d: cut(d / "model.safetensors"), ["model.safetensors", "Fix"]),
    ("weights_missing", lambda d: (d / "model.safetensors").unlink(), ["model.safetensors", "missing"]),
    ("config_cut", lambda d: cut(d / "policy.json"), ["policy.json", "Fix"]),
    ("normalization_cut", lambda d: cut(d / "normalization.json"), ["normalization.json", "Fix"]),
]


@pytest.mark.parametrize("damage, fragments", [c[1:] for c in SLOT_DAMAGE], ids=[c[0] for c in SLOT_DAMAGE])
def test_eval_on_a_damaged_slot_policy(slot_ckpt, tmp_path, damage, fragments):
    damage(slot_ckpt)
    check("eval", ["sorting", "--policy", slot_ckpt, "--episodes", "1", "--no-progress",
                   "--out", tmp_path / "out"], slot_ckpt, *fragments, cwd=tmp_path)


@pytest.fixture
def pipeline(tmp_path) -> Path:
    """A copy of the shipped camera-only pipeline (pipeline.json, policy/, localizer/)."""
    return Path(shutil.copytree(SHIPPED / "localizer_slot_policy", tmp_path / "pipeline"))


def test_eval_on_a_pipeline_with_cut_policy_weights(pipeline, tmp_path):
    cut(pipeline / "policy" / "model.safetensors")
    check("eval", ["sorting", "--policy", pipeline, "--episodes", "1", "--no-progress",
                   "--out", tmp_path / "out"], pipeline, "model.safetensors", "Fix", cwd=tmp_path)


def test_eval_on_a_pipeline_with_a_cut_localizer(pipeline, tmp_path):
    cut(pipeline / "localizer" / "localizer.pt")
    check("eval", ["sorting", "--policy", pipeline, "--episodes", "1", "--no-progress",
                   "--out", tmp_path / "out"], pipeline, "localizer", "damaged", cwd=tmp_path)


def test_eval_on_a_cut_pipeline_file(pipeline, tmp_path):
    cut(pipeline / "pipeline.json")
    check("eval", ["sorting", "--policy", pipeline, "--episodes", "1", "--no-progress",
                   "--out", tmp_path / "out"], pipeline, "pipeline.json", "not a policy pipeline", cwd=tmp_path)


def test_eval_on_a_pipeline_whose_localizer_is_gone(pipeline, tmp_path):
    shutil.rmtree(pipeline / "localizer")
    check("eval", ["sorting", "--policy", pipeline, "--episodes", "1", "--no-progress",
                   "--out", tmp_path / "out"], pipeline, "localizer", "does not exist", cwd=tmp_path)


def test_eval_on_a_slot_policy_with_a_cut_localizer_option(slot_ckpt, pipeline, tmp_path):
    cut(pipeline / "localizer" / "localizer.pt", 0.3)
    spec = f"{slot_ckpt}?localizer={pipeline / 'localizer'}"
    check("eval", ["sorting", "--policy", spec, "--episodes", "1", "--no-progress", "--out", tmp_path / "out"],
          pipeline, "localizer", "damaged", cwd=tmp_path)


# --- serve ----------------------------------------------------------------------------------------
def test_serve_on_a_pipeline_with_a_cut_localizer(pipeline, tmp_path):
    # A localizer pipeline is served (the client sends the station's calibration); a damaged one is not.
    cut(pipeline / "localizer" / "localizer.pt")
    check("serve", ["--policy", pipeline, "--port", "0"], pipeline, "localizer", "damaged", cwd=tmp_path)


def test_serve_says_a_slot_policy_over_true_poses_cannot_be_served(slot_ckpt, tmp_path):
    check("serve", ["--policy", slot_ckpt, "--port", "0"], slot_ckpt, "slot policy", "true poses",
          "?localizer=LOC", cwd=tmp_path)


@pytest.mark.parametrize("name", ["weights_cut", "weights_header_corrupt", "normalization_cut", "empty_dir",
                                  "tokenizer_missing"])
def test_serve_on_a_damaged_checkpoint(ckpt, tmp_path, name):
    damage, fragments = next(c[1:] for c in DIVLA_DAMAGE if c[0] == name)
    damage(ckpt)
    check("serve", ["--policy", ckpt, "--port", "0"], ckpt, *fragments, cwd=tmp_path)


# --- train --init, openloop, follow ---------------------------------------------------------------
@pytest.mark.parametrize("name", ["weights_cut", "config_cut", "normalization_list"])
def test_train_init_from_a_damaged_checkpoint(ckpt, tmp_path, name):
    damage, fragments = next(c[1:] for c in DIVLA_DAMAGE if c[0] == name)
    damage(ckpt)
    check("train", ["--data", tmp_path / "no_data", "--steps", "1", "--out", tmp_path / "run",
                    "--init", ckpt, "--no-progress"], ckpt, "--init", *fragments, cwd=tmp_path)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("name", ["normalization_cut", "meta_unknown_embodiment", "weights_key_missing"])
def test_openloop_on_a_damaged_checkpoint(ckpt, tmp_path, name):
    damage, fragments = next(c[1:] for c in DIVLA_DAMAGE if c[0] == name)
    damage(ckpt)
    check("openloop", ["--policy", ckpt, "--data", tmp_path / "no_data"], ckpt, "--policy", *fragments,
          cwd=tmp_path)


@pytest.mark.parametrize("name", ["weights_cut", "meta_unknown_embodiment"])
def test_follow_on_a_damaged_checkpoint(ckpt, tmp_path, name):
    damage, fragments = next(c[1:] for c in DIVLA_DAMAGE if c[0] == name)
    damage(ckpt)
    check("follow", ["--policy", ckpt, "--episodes", "1"], ckpt, *fragments, cwd=tmp_path)


# --- data indexes and recorded episodes -----------------------------------------------------------
GOOD_ENTRY = {"file": "seen_seed0.mcap", "seed": 0, "setting": "seen", "ok": True, "error": None}

BAD_INDEX_LINES = [
    ("a_list", "[1, 2]", ["line 2", "not an episode entry", "Fix"]),
    ("a_string", '"seen_seed1.mcap"', ["line 2", "not an episode entry", "Fix"]),
    ("missing_fields", '{"seed": 1}', ["line 2", "setting", "Fix"]),
    ("seed_not_a_number", '{"file": "x.mcap", "seed": "one", "setting": "seen", "ok": true}',
     ["line 2", "seed", "Fix"]),
]


def write_data(root: Path, bad_line: str | None, mcap_bytes: bytes = b"\x89MCAP0\r\n not really") -> Path:
    root.mkdir()
    (root / "seen_seed0.mcap").write_bytes(mcap_bytes)
    lines = [json.dumps(GOOD_ENTRY)] + ([bad_line] if bad_line is not None else [])
    (root / "index.jsonl").write_text("\n".join(lines) + "\n")
    return root


@pytest.mark.parametrize("bad_line, fragments", [c[1:] for c in BAD_INDEX_LINES], ids=[c[0] for c in BAD_INDEX_LINES])
def test_train_on_an_index_with_a_bad_line(tmp_path, bad_line, fragments):
    data = write_data(tmp_path / "data", bad_line)
    check("train", ["--data", data, "--steps", "1", "--out", tmp_path / "run", "--no-progress"], data,
          "--data", "index.jsonl", *fragments, cwd=tmp_path)


@pytest.mark.parametrize("bad_line, fragments", [c[1:] for c in BAD_INDEX_LINES[:2]], ids=[c[0] for c in BAD_INDEX_LINES[:2]])
def test_collect_into_an_index_with_a_bad_line(tmp_path, bad_line, fragments):
    data = write_data(tmp_path / "data", bad_line)
    check("collect", ["sorting", "--out", data, "--no-progress"], data, "index.jsonl", *fragments, cwd=tmp_path)


@pytest.mark.parametrize("content", [b"", b"not an mcap file at all", b"\x89MCAP0\r\n" + b"\x00" * 64],
                         ids=["empty", "text", "magic_then_zeros"])
def test_train_on_an_unreadable_mcap(tmp_path, content):
    data = write_data(tmp_path / "data", None, content)
    check("train", ["--data", data, "--steps", "1", "--out", tmp_path / "run", "--no-progress"], data,
          "--data", "seen_seed0.mcap", "not a readable MCAP", cwd=tmp_path)


def test_openloop_on_an_unreadable_mcap(tiny_ckpt, tmp_path):
    data = write_data(tmp_path / "data", None, b"garbage")
    check("openloop", ["--policy", tiny_ckpt, "--data", data], data, "seen_seed0.mcap",
          "not a readable MCAP", cwd=tmp_path)


# --- eval --resume on an episode log --------------------------------------------------------------
@pytest.mark.parametrize("record", [{"setting": "seen", "seed": 0, "policy": "expert"},
                                    {"setting": "seen", "seed": 0, "policy": "expert", "n_correct": 1}],
                         ids=["bare", "partial"])
def test_eval_resume_on_a_record_missing_fields(tmp_path, record, manifest_header):
    out = tmp_path / "out"
    out.mkdir()
    (out / "episodes.jsonl").write_text(manifest_header() + json.dumps(record) + "\n")
    check("eval", ["sorting", "--policy", "expert", "--setting", "seen", "--episodes", "1", "--resume", "--no-progress",
                   "--out", out], out, "episodes.jsonl line 2", "n_objects", "delete that line", cwd=tmp_path)

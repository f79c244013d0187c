"""Runs that know what they are (issue #37, "What to build" 3): the manifest on the first line of
episodes.jsonl and in summary.json, --resume refusing another run's episodes, and an --out that
holds results refused without --resume or --overwrite.

Each refusal runs `python -m divla_drake.eval` in a subprocess on an --out prepared here (a
manifest line written by `results.run_manifest`, and episode records), and asserts exit 2, one
`error:` line naming the field, and that every file in --out is byte for byte as it was. None of
them simulates: a refused run stops before its first episode, and a resumed run whose episodes
are all present runs none.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest
from cli_checks import assert_exit_2

from divla_drake.results import (
    checkpoint_hash,
    manifest_differences,
    read_episodes,
    read_manifest,
    run_manifest,
)
from divla_drake.scenario import load_scenario

SHORT = "sorting:\n  time_limit_base: 1.0\n  time_limit_per_object: 1.0\n"
TIMEOUT_S = 180


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


def record(seed: int) -> dict:
    return {"seed": seed, "task": "sorting", "setting": "seen", "policy": "expert", "n_objects": 1, "n_correct": 1,
            "success": True, "objects": [{"name": "x", "body": "x_0", "category": "toy_car", "split": "seen",
                                          "goal": "toy_car", "outcome": "correct"}], "reasoning_trace": [],
            "sim_time_s": 3.0, "wall_time_s": 1.0, "policy_queries": 0, "nan_actions": 0, "clipped_actions": 0,
            "error": None}


@pytest.fixture()
def short(tmp_path):
    path = tmp_path / "short.yaml"
    path.write_text(SHORT)
    return path


def previous_run(tmp_path: Path, header: str, *, summary: bool = True) -> Path:
    """An --out holding a finished two-episode run (seeds 1, 2) under `header`."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "episodes.jsonl").write_text(header + "".join(json.dumps(record(s)) + "\n" for s in (1, 2)))
    if summary:
        (out / "summary.json").write_text('{"rows": []}\n')
    return out


def eval_cli(out: Path, *args, scenario_file: Path | None = None, policy: str = "expert"):
    cmd = [sys.executable, "-m", "divla_drake.eval", "sorting", "--policy", policy, "--setting", "seen",
           "--episodes", "2", "--seed", "1", "--out", str(out), "--no-progress", *map(str, args)]
    if scenario_file is not None:
        cmd += ["--scenario-file", str(scenario_file)]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)


def assert_refused(proc: subprocess.CompletedProcess, out: Path, before: dict, *words: str) -> str:
    line = assert_exit_2(proc, *words)
    assert tree_hashes(out) == before, "a refused run changed --out"
    return line


# -- an --out that holds results, without --resume ---------------------------------------------------
@pytest.mark.parametrize("held", ["both", "episodes_only", "summary_only"])
def test_an_out_holding_results_is_refused_without_resume(held, tmp_path, short, manifest_header):
    out = previous_run(tmp_path, manifest_header(short), summary=held != "episodes_only")
    if held == "summary_only":
        (out / "episodes.jsonl").unlink()
    before = tree_hashes(out)
    names = {"both": "episodes.jsonl, summary.json", "episodes_only": "episodes.jsonl",
             "summary_only": "summary.json"}[held]
    assert_refused(eval_cli(out, scenario_file=short), out, before, f"already holds the results of a run ({names})",
                   "--resume", "--overwrite", "another --out")


def test_resume_and_overwrite_together_are_refused(tmp_path, short, manifest_header):
    out = previous_run(tmp_path, manifest_header(short))
    before = tree_hashes(out)
    assert_refused(eval_cli(out, "--resume", "--overwrite", scenario_file=short), out, before,
                   "--resume continues", "--overwrite replaces", "pass one of them")


def test_an_empty_or_foreign_out_is_no_run(tmp_path, short):
    """An empty episodes.jsonl (a run killed before its header) or files of the user's are no
    results: the run starts (refused here only by the bad --episodes, before it writes)."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "episodes.jsonl").write_text("")
    (out / "notes.txt").write_text("mine\n")
    before = tree_hashes(out)
    proc = eval_cli(out, "--episodes", "0", scenario_file=short)
    assert_refused(proc, out, before, "--episodes must be a positive")


# -- --resume against another run ---------------------------------------------------------------------
def edited(header: str, **changes) -> str:
    """The manifest line with fields replaced (dotted paths for nested ones)."""
    manifest = json.loads(header)["manifest"]
    for path, value in changes.items():
        node, *keys = path.split("__")
        target = manifest
        for key in [node, *keys][:-1]:
            target = target[key]
        target[[node, *keys][-1]] = value
    return json.dumps({"manifest": manifest}) + "\n"


# (id, how the previous run's manifest differs, extra flags of the new run, words)
DIFFERENT_RUNS = [
    ("visual", {}, ["--visual", "lighting"], ["visual was 'none', now 'lighting'"]),
    ("intervention", {}, ["--intervene", "swap"], ["intervene was None, now 'swap'"]),
    ("n_action_steps", {}, ["--n-action-steps", "4"], ["n_action_steps was None, now 4"]),
    ("drake_version", {"versions__drake": "1.40.0"}, [], ["versions.drake was '1.40.0', now '1.51.1'"]),
    ("torch_version", {"versions__torch": "2.0.0"}, [], ["versions.torch was '2.0.0'"]),
    ("numpy_version", {"versions__numpy": "1.26.4"}, [], ["versions.numpy was '1.26.4'"]),
    ("task", {"task": "bin_picking"}, [], ["task was 'bin_picking', now 'sorting'"]),
    ("policy", {"policy": "/some/checkpoint"}, [], ["policy was '/some/checkpoint', now 'expert'"]),
    ("checkpoint_hash", {"checkpoint_sha256": "0" * 64}, [], ["checkpoint_sha256 was '000", "now None"]),
    ("friction", {"scenario__physics__friction": 0.5}, [], ["scenario.physics.friction was 0.5, now 1.0"]),
    ("time_limit", {"scenario__time_limit_base": 8.0}, [], ["scenario.time_limit_base was 8.0, now 1.0"]),
    ("box_size", {"scenario__box_size": 0.3}, [], ["scenario.box_size was 0.3"]),
    ("policy_rate", {"scenario__policy_rate_hz": 5.0}, [], ["scenario.policy_rate_hz was 5.0, now 10.0"]),
    ("camera_width", {"scenario__cameras": "edit"}, [], ["scenario.cameras[0].width was 64, now 224"]),
    ("many_fields", {"scenario__settle_time": 1.0, "scenario__velocity_scale": 0.5,
                     "scenario__jerk_scale": 0.2, "scenario__monitor_period": 0.1},
     [], ["(and 1 more)", "pass the same flags and scenario, another --out, or --overwrite"]),
]


@pytest.mark.parametrize("changes, flags, words", [c[1:] for c in DIFFERENT_RUNS], ids=[c[0] for c in DIFFERENT_RUNS])
def test_resume_refuses_another_runs_episodes(changes, flags, words, tmp_path, short, manifest_header):
    header = manifest_header(short)
    if changes.get("scenario__cameras") == "edit":
        manifest = json.loads(header)["manifest"]
        manifest["scenario"]["cameras"][0]["width"] = 64
        header, changes = json.dumps({"manifest": manifest}) + "\n", {}
    out = previous_run(tmp_path, edited(header, **changes))
    before = tree_hashes(out)
    line = assert_refused(eval_cli(out, "--resume", *flags, scenario_file=short), out, before,
                          f"--resume: {out / 'episodes.jsonl'} is another run:", *words)
    assert len(line) < 600


def test_resume_refuses_another_scenario_file(tmp_path, short, manifest_header):
    out = previous_run(tmp_path, manifest_header(short))
    other = tmp_path / "other.yaml"
    other.write_text(SHORT + "  physics: {friction: 0.8}\n")
    before = tree_hashes(out)
    assert_refused(eval_cli(out, "--resume", scenario_file=other), out, before,
                   "scenario.physics.friction was 1.0, now 0.8")


def test_resume_refuses_a_camera_shift(tmp_path, manifest_header):
    out = previous_run(tmp_path, manifest_header())
    before = tree_hashes(out)
    assert_refused(eval_cli(out, "--resume", "--camera-shift"), out, before,
                   "camera_shift was False, now True", "scenario.cameras[0].xyz")


# An episodes.jsonl without a manifest on its first line: a run from before manifests, or a file
# put together by hand. Whether its episodes match cannot be checked, so it is refused.
NO_MANIFEST = [
    ("old_run", lambda header: ""),
    ("garbage_first_line", lambda header: "not json at all\n"),
    ("cut_manifest", lambda header: header[: len(header) // 2] + "\n"),
    ("manifest_not_first", lambda header: json.dumps(record(3)) + "\n" + header),
    ("manifest_is_a_list", lambda header: '{"manifest": [1, 2]}\n'),
    ("json_list_line", lambda header: "[1, 2, 3]\n"),
]


@pytest.mark.parametrize("first", [c[1] for c in NO_MANIFEST], ids=[c[0] for c in NO_MANIFEST])
def test_resume_refuses_an_episode_log_without_a_manifest(first, tmp_path, short, manifest_header):
    out = previous_run(tmp_path, first(manifest_header(short)))
    before = tree_hashes(out)
    assert_refused(eval_cli(out, "--resume", scenario_file=short), out, before, "has no run manifest",
                   "cannot be checked", "--overwrite")


@pytest.mark.parametrize("changes", [{"git_revision": "0" * 40}, {"episode_timeout_s": 60.0},
                                     {"python": "3.11.0"}], ids=["git_revision", "episode_timeout", "python"])
def test_resume_goes_on_across_fields_that_do_not_change_outcomes(changes, tmp_path, short, manifest_header):
    """Those are recorded, not compared: a documentation commit must not refuse a resume."""
    out = previous_run(tmp_path, edited(manifest_header(short), **changes))
    log = (out / "episodes.jsonl").read_bytes()
    proc = eval_cli(out, "--resume", scenario_file=short)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert (out / "episodes.jsonl").read_bytes() == log  # both episodes kept, none run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resumed_episodes"] == 2 and summary["rows"][0]["episodes"] == 2
    assert summary["manifest"]["policy"] == "expert"


# -- the manifest itself (no subprocess) ----------------------------------------------------------------
def test_the_manifest_names_everything_that_changes_an_outcome(short):
    scenario = load_scenario("sorting", filename=short)
    m = run_manifest(task="sorting", scenario=scenario.with_visual("lighting"), policy="expert", visual="lighting",
                     camera_shift=False, intervene="swap", n_action_steps=4, episode_timeout_s=60.0)
    assert m["scenario"]["time_limit_base"] == 1.0 and m["scenario"]["visual"]["mode"] == "lighting"
    assert "setting" not in m["scenario"]  # each record names its own: a resume may add settings
    assert (m["visual"], m["intervene"], m["n_action_steps"], m["checkpoint_sha256"]) == ("lighting", "swap", 4, None)
    assert set(m["versions"]) >= {"drake", "torch", "numpy"} and m["versions"]["drake"]
    assert m["git_revision"] is None or len(m["git_revision"]) == 40
    assert json.loads(json.dumps(m)) == m
    assert manifest_differences(m, json.loads(json.dumps(m))) == []


def test_checkpoint_hash_follows_the_files_a_policy_loads(tmp_path):
    ckpt = tmp_path / "ckpt"
    (ckpt / "sub").mkdir(parents=True)
    (ckpt / "model.safetensors").write_bytes(b"weights")
    (ckpt / "sub" / "config.json").write_text("{}")
    (ckpt / "MODEL_CARD.md").write_text("notes")
    first = checkpoint_hash(str(ckpt))
    assert len(first) == 64
    (ckpt / "MODEL_CARD.md").write_text("other notes")  # documentation: not what the policy does
    assert checkpoint_hash(str(ckpt)) == first
    (ckpt / "model.safetensors").write_bytes(b"weightz")
    assert checkpoint_hash(str(ckpt)) != first
    loc = tmp_path / "loc"
    loc.mkdir()
    (loc / "localizer.pt").write_bytes(b"a")
    with_loc = checkpoint_hash(f"{ckpt}?localizer={loc}")
    (loc / "localizer.pt").write_bytes(b"b")
    assert checkpoint_hash(f"{ckpt}?localizer={loc}") != with_loc
    assert checkpoint_hash("expert") is None and checkpoint_hash("ws://127.0.0.1:1") is None
    assert checkpoint_hash(object()) is None


def test_a_pipelines_hash_covers_its_parts_outside_it(tmp_path):
    policy, loc, pipe = tmp_path / "policy", tmp_path / "loc", tmp_path / "pipe"
    for d in (policy, loc, pipe):
        d.mkdir()
    (policy / "w.bin").write_bytes(b"1")
    (loc / "localizer.pt").write_bytes(b"2")
    (pipe / "pipeline.json").write_text('{"policy": "../policy", "localizer": "../loc"}')
    first = checkpoint_hash(str(pipe))
    (policy / "w.bin").write_bytes(b"3")
    assert checkpoint_hash(str(pipe)) != first


def test_readers_skip_the_manifest_line(tmp_path, manifest_header):
    jsonl = tmp_path / "episodes.jsonl"
    jsonl.write_text(manifest_header() + json.dumps(record(1)) + "\n" + '{"seed": 2, "sett')
    assert [r["seed"] for r in read_episodes(jsonl)] == [1]
    assert read_manifest(jsonl)["policy"] == "expert"


# -- runs that write (slow: they simulate) ------------------------------------------------------------
@pytest.mark.slow
def test_overwrite_replaces_the_old_run_and_a_new_run_carries_its_manifest(tmp_path, short, manifest_header):
    out = previous_run(tmp_path, manifest_header(short, visual="lighting"))
    (out / "mcap").mkdir()
    (out / "mcap" / "seen_seed7.mcap").write_bytes(b"an old recording")
    (out / "notes.txt").write_text("mine\n")
    proc = eval_cli(out, "--overwrite", "--episodes", "1", scenario_file=short)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = (out / "episodes.jsonl").read_text().splitlines()
    manifest = json.loads(lines[0])["manifest"]
    assert manifest["visual"] == "none" and manifest["scenario"]["time_limit_base"] == 1.0
    assert [r["seed"] for r in read_episodes(out / "episodes.jsonl")] == [1]
    assert json.loads((out / "summary.json").read_text())["manifest"] == manifest
    assert not (out / "mcap" / "seen_seed7.mcap").exists()  # the old run's recordings went with it
    assert (out / "notes.txt").read_text() == "mine\n"  # what is not a result stays


@pytest.mark.slow
def test_resume_continues_the_same_run_and_keeps_its_manifest(tmp_path, short):
    out = tmp_path / "out"
    first = eval_cli(out, "--episodes", "1", scenario_file=short)
    assert first.returncode == 0, first.stderr[-3000:]
    header = (out / "episodes.jsonl").read_text().splitlines()[0]
    proc = eval_cli(out, "--resume", scenario_file=short)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert lines[0] == header and [json.loads(x)["seed"] for x in lines[1:]] == [1, 2]
    rec = json.loads(lines[2])
    assert rec["worker_rss_mb"] > 50 and isinstance(rec["worker_pid"], int)

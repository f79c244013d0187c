"""Benchmarks: ``python -m divla_drake.bench [sim|render|policy|decoder|eval|collect|all] [--json FILE]``.

Each benchmark is an entry of :data:`BENCHMARKS`: a function that adds its options to an argparse
sub-parser and a function ``run(args) -> dict`` that prints a table and returns a JSON-ready
summary. ``all`` runs every one. ``--quick`` makes every figure cheap (fewer repeats, shorter
simulations, shorter episodes): it checks that the benchmarks run, its numbers mean little. Every
figure is the median of ``--repeats`` runs (default 3), because the machine is shared and noisy.

``sim``: real-time factor (simulated s / wall s) of the sorting scene (setting "seen", layout
``--scene-seed``, the scripted expert sorting it), with no cameras and with its three cameras
rendered at their 10 Hz. Each is measured in the same run as a *bare* Drake diagram: the same
plant, contact settings, renderer and cameras, built with the same builders, but the robot held
by a ConstantVectorSource instead of the project's interpolator, policy and monitor. "overhead"
is project wall time / bare wall time for the same simulated time (median of the per-repeat
ratios): what the project's own systems cost. Both loops advance in 0.1 s steps and, with
cameras, evaluate every image port at each step: in an episode the recorder or the policy pulls
the images, here the loop does, so both diagrams render exactly the same frames. The bare robot
holds its home pose while the project's expert moves and grasps, so the ratio also holds the
extra contact work of a working robot, not only the cost of the Python systems.

``render``: time of one frame per camera (and of the three together, one 10 Hz tick), in the bare
diagram; the first frame (VTK start-up) is reported apart.

``policy``: latency of one :meth:`DiVLAPolicy.infer` query (batch 1, random weights, which is
what matters for timing), in three modes: generating the reasoning, reusing a cached reasoning,
and no reasoning. "actions/s" is what the robot receives when it executes ``n_action_steps`` of
each predicted chunk per query: ``n_action_steps / median latency``.

``decoder``: the diffusion decoder alone (``--config``'s, on a 10-D tool-pose chunk and a 128-wide
condition), per denoiser (the U-Net and the residual MLP, ``DecoderConfig.denoiser``): one
training step (loss, backward, AdamW) at ``--batch-size`` and one DDIM sampling at batch 1, with
the MLP's speed-up over the U-Net, both from the same run.

``eval``: evaluation throughput, episodes per minute of ``divla_drake.eval.run`` with the expert
on setting "seen", seeds 0.., serially and with ``--workers 2`` (pool start-up included).

``collect``: collection throughput. Collection means expert episodes recorded to MCAP; there is
no separate collect command, so this is ``eval --record`` with the expert (three 224 px cameras
JPEG-encoded at 10 Hz, joint states at 100 Hz), serially and with ``--workers 2``.
"""

from __future__ import annotations

import os

# Before torch loads OpenMP: with the default (active) wait policy, 2 intra-op threads on a
# 2-core machine that another process is also using spin against it. Measured: a tiny query
# went from ~0.12 s to 6-9 s; with PASSIVE it stays ~0.16 s. setdefault keeps a user's choice.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse
import datetime
import json
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import version
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm


@dataclass
class Benchmark:
    """A named benchmark: its CLI options and its runner."""

    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], dict[str, Any]]


def _machine() -> dict[str, Any]:
    """Date and hardware, for the README line that goes with a table."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "drake": version("drake"), "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None}


def _print_table(rows: list[dict[str, Any]], header: str, cols: list[tuple[str, str, str]]) -> None:
    """Prints rows under `header`; cols are (title, key, format)."""
    table = [[c[0] for c in cols]] + [[fmt.format(r[key]) for _, key, fmt in cols] for r in rows]
    widths = [max(len(row[i]) for row in table) for i in range(len(cols))]
    print(header)
    for j, row in enumerate(table):
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=True)))
        if j == 0:
            print("  ".join("-" * w for w in widths))


def _repeats(args: argparse.Namespace) -> int:
    return args.repeats or (1 if args.quick else 3)


POLICY_COLUMNS = [("config", "config", "{}"), ("device", "device", "{}"), ("dtype", "dtype", "{}"),
                  ("mode", "mode", "{}"), ("tokens", "reasoning_tokens", "{:.1f}"),
                  ("median ms", "median_ms", "{:.1f}"), ("p90 ms", "p90_ms", "{:.1f}"),
                  ("queries/s", "queries_per_s", "{:.1f}"), ("actions/s", "actions_per_s", "{:.0f}")]


# --------------------------------------------------------------------------- policy
def _build_model(config: str, device: str, dtype: str | None):
    """An untrained model (random weights, dummy stats) built directly on ``device``."""
    from divla_drake.models.divla.presets import get_config
    from divla_drake.models.divla.testing import DEFAULT_TEXTS, make_untrained_model

    cfg = get_config(config)
    if dtype is not None and cfg.backbone.kind == "qwen2vl":
        cfg.backbone.dtype = dtype
    with torch.device(device):  # allocates a 2B model on the GPU instead of initialising on CPU
        model = make_untrained_model(cfg, DEFAULT_TEXTS)
    if cfg.has_lm:
        # Random weights may emit the eos after a token or two. Zeroing its output row makes its
        # logit 0, below the max of the others, so "reasoning" rows time exactly the cap.
        bb = model.backbone
        head = bb.lm_head if hasattr(bb, "lm_head") else bb.hf.lm_head
        with torch.no_grad():
            head.weight[model.tokenizer.eos_id] = 0
    return model.to(device)


def _time_mode(policy, obs, *, queries: int, warmup: int, mode: str, bar) -> dict[str, Any]:
    sync = torch.cuda.synchronize if policy.model.device.type == "cuda" else (lambda: None)
    policy.reset(seed=0)
    if mode == "cached reasoning":
        policy.infer(obs)  # the first query of an episode fills the cache; not timed
    latencies, tokens = [], []
    for i in range(warmup + queries):
        sync()
        t0 = time.perf_counter()
        policy.infer(obs)
        sync()
        dt = time.perf_counter() - t0
        if i >= warmup:
            latencies.append(dt)
            tokens.append(len(policy._cached_ids or []))
            bar.update(1)
    med = statistics.median(latencies)
    return {"median_ms": 1e3 * med, "p90_ms": 1e3 * float(np.percentile(latencies, 90)),
            "queries_per_s": len(latencies) / sum(latencies), "actions_per_s": policy.n_action_steps / med,
            "reasoning_tokens": float(np.mean(tokens)), "n": len(latencies)}


def bench_policy(config: str = "tiny", *, device: str = "cpu", dtype: str | None = None,
                 reasoning_tokens: int = 12, queries: int = 20, warmup: int = 2,
                 progress: bool = True) -> list[dict[str, Any]]:
    """Times policy queries for one config on one device, in the three reasoning modes.

    Returns:
        One row per mode: config, device, dtype, mode and the timing fields of the table.
    """
    from divla_drake.models.divla.policy import DiVLAPolicy
    from divla_drake.models.divla.testing import fake_obs

    model = _build_model(config, device, dtype)
    obs = fake_obs(model.config)
    has_lm = model.config.has_lm
    modes = {
        f"reasoning ({reasoning_tokens} tok)": {"reasoning_every": 1},
        "cached reasoning": {"reasoning_every": 10**9},
        "no reasoning": {"generate_reasoning": False},
    }
    if not has_lm:
        modes = {"no reasoning": modes["no reasoning"]}
    rows = []
    bar = tqdm(total=len(modes) * queries, desc=f"{config} on {device}", disable=not progress, leave=False)
    for mode, kwargs in modes.items():
        policy = DiVLAPolicy(model, max_reasoning_tokens=reasoning_tokens, **kwargs)
        stats = _time_mode(policy, obs, queries=queries, warmup=warmup, mode=mode, bar=bar)
        dtype_name = model.config.backbone.dtype if model.config.backbone.kind == "qwen2vl" else "float32"
        rows.append({"config": config, "device": device, "dtype": dtype_name, "mode": mode, **stats})
    bar.close()
    return rows


def configure_policy(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="tiny", help="CPU config to time (default: tiny)")
    p.add_argument("--qwen-config", default="qwen2vl-2b", help="Qwen2-VL config for the GPU rows")
    p.add_argument("--qwen-device", default=None,
                   help="device for the Qwen rows (default: cuda if available, else skipped)")
    p.add_argument("--reasoning-tokens", type=int, default=12)
    p.add_argument("--queries", type=int, default=None, help="timed queries per mode (20; --quick: 3)")
    p.add_argument("--warmup", type=int, default=None, help="untimed queries per mode (2; --quick: 1)")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (machine: 2 cores)")


def run_policy(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    common = {"reasoning_tokens": args.reasoning_tokens, "queries": args.queries or (3 if args.quick else 20),
              "warmup": args.warmup if args.warmup is not None else (1 if args.quick else 2),
              "progress": not args.no_progress}
    rows = bench_policy(args.config, device="cpu", **common)
    notes = []
    qdev = args.qwen_device or ("cuda" if torch.cuda.is_available() else None)
    if qdev is None:
        notes.append(f"{args.qwen_config} skipped: CUDA is not available on this machine")
    else:
        dtype = "bfloat16" if qdev == "cuda" else None
        rows += bench_policy(args.qwen_config, device=qdev, dtype=dtype, **common)
    from divla_drake.models.divla.presets import get_config

    cfg = get_config(args.config)
    header = (
        f"policy query latency, batch 1, random weights; torch {torch.__version__}, "
        f"{torch.get_num_threads()} CPU threads; horizon {cfg.decoder.horizon}, "
        f"n_action_steps {cfg.n_action_steps}, DDIM {cfg.decoder.num_inference_steps} steps"
    )
    _print_table(rows, header, POLICY_COLUMNS)
    for n in notes:
        print(f"note: {n}")
    return {"benchmark": "policy", "machine": _machine(), "rows": rows, "notes": notes}


# --------------------------------------------------------------------------- decoder
DECODER_COLUMNS = [("denoiser", "denoiser", "{}"), ("params", "params", "{:,}"),
                   ("train step ms", "train_step_ms", "{:.1f}"), ("samples/s", "samples_per_s", "{:.0f}"),
                   ("DDIM ms", "ddim_ms", "{:.1f}"), ("train speed-up", "train_speedup", "{:.1f}x")]


def _time_decoder(cfg, emb, cond_dim: int, batch_size: int, steps: int, repeats: int, bar) -> dict[str, Any]:
    from divla_drake.models.divla.action_decoder import ActionDecoder

    torch.manual_seed(0)
    dec = ActionDecoder(cfg, cond_dim, None, (emb,))
    opt = torch.optim.AdamW(dec.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)
    actions = torch.rand(batch_size, cfg.horizon, emb.action_dim, generator=g) * 2 - 1
    cond, state = torch.randn(batch_size, cond_dim, generator=g), torch.randn(batch_size, emb.state_dim, generator=g)

    def train_step():
        loss = dec.loss(actions, None, cond, state, None, emb.name, generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    train_step()  # warm-up (allocations, diffusers' first call)
    step_s, ddim_s = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            train_step()
        step_s.append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        dec.sample(cond[:1], state[:1], None, emb.name, generator=g)
        ddim_s.append(time.perf_counter() - t0)
        bar.update(1)
    step = statistics.median(step_s)
    return {"params": sum(p.numel() for p in dec.parameters()), "batch_size": batch_size,
            "train_step_ms": 1e3 * step, "samples_per_s": batch_size / step,
            "ddim_ms": 1e3 * statistics.median(ddim_s), "train_step_s": step_s}


def bench_decoder(config: str = "tiny", *, batch_size: int = 256, steps: int = 5, repeats: int = 3,
                  progress: bool = True) -> list[dict[str, Any]]:
    """Median training-step and batch-1 sampling times of the config's decoder, per denoiser."""
    import dataclasses

    from divla_drake.models.divla.configuration import DENOISERS, EmbodimentConfig
    from divla_drake.models.divla.presets import get_config

    base = dataclasses.replace(get_config(config).decoder, prediction_type="sample")
    emb, cond_dim = EmbodimentConfig("franka", 10, 10, action_frame="relative"), 128
    rows = []
    bar = tqdm(total=len(DENOISERS) * repeats, desc="decoder", disable=not progress, leave=False)
    for denoiser in DENOISERS:
        rows.append({"denoiser": denoiser, **_time_decoder(dataclasses.replace(base, denoiser=denoiser), emb,
                                                            cond_dim, batch_size, steps, repeats, bar)})
    bar.close()
    unet = next(r for r in rows if r["denoiser"] == "unet")
    for r in rows:
        r["train_speedup"] = unet["train_step_ms"] / r["train_step_ms"]
    return rows


def configure_decoder(p: argparse.ArgumentParser) -> None:
    p.add_argument("--batch-size", type=int, default=None, help="decoder training batch (256; --quick: 32)")
    # Shared with `policy` (under `all`, one option serves both).
    if "--config" not in p._option_string_actions:
        p.add_argument("--config", default="tiny", help="whose decoder settings to time (default: tiny)")
        p.add_argument("--threads", type=int, default=2, help="torch CPU threads (machine: 2 cores)")


def run_decoder(args: argparse.Namespace) -> dict[str, Any]:
    torch.set_num_threads(args.threads)
    batch = args.batch_size or (32 if args.quick else 256)
    rows = bench_decoder(args.config, batch_size=batch, steps=1 if args.quick else 5, repeats=_repeats(args),
                         progress=not args.no_progress)
    _print_table(rows, f"diffusion decoder of '{args.config}': training step at batch {batch} (loss, backward, "
                       f"AdamW) and DDIM sampling at batch 1; {torch.get_num_threads()} CPU threads, median of "
                       f"{_repeats(args)} runs", DECODER_COLUMNS)
    return {"benchmark": "decoder", "machine": _machine(), "rows": rows}


# --------------------------------------------------------------------------- simulation, rendering
def _scene(args: argparse.Namespace):
    from divla_drake.scenario import load_scenario
    from divla_drake.sorting_scene import sample_layout

    scenario = load_scenario("sorting").replace(setting="seen")
    return scenario, sample_layout(scenario, args.scene_seed)


def _bare_diagram(scenario, layout, *, cameras: bool):
    """Drake alone: the station's plant, contact settings, renderer and cameras, robot held still.

    Returns:
        (diagram, initialize(context)); the diagram exports "{camera}_image" like the station.
    """
    from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource

    from divla_drake.robots import panda as panda_robot
    from divla_drake.sorting_scene import add_object, add_table_and_box, initial_pose
    from divla_drake.station import RENDERER, _add_camera

    builder = DiagramBuilder()
    physics = scenario.physics
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=physics.time_step, discrete_contact_approximation="sap",
                             sap_near_rigid_threshold=physics.sap_near_rigid_threshold), builder)
    panda = panda_robot.add_panda(plant)
    add_table_and_box(plant, scenario)
    bodies = [add_object(plant, placed, scenario) for placed in layout.objects]
    plant.Finalize()
    # Registered even without cameras, as the station does: the renderer alone costs per step.
    scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(RenderEngineVtkParams()))
    for spec in scenario.cameras if cameras else []:
        sensor = _add_camera(builder, plant, scene_graph, spec)
        builder.ExportOutput(sensor.color_image_output_port(), f"{spec.name}_image")
    hold = builder.AddSystem(ConstantVectorSource(panda_robot.desired_state(panda_robot.Q_HOME, 0.08)))
    builder.Connect(hold.get_output_port(), plant.get_desired_state_input_port(panda))
    diagram = builder.Build()

    def initialize(context):
        plant_ctx = plant.GetMyMutableContextFromRoot(context)
        panda_robot.set_panda_positions(plant, plant_ctx, panda, panda_robot.Q_HOME, 0.08)
        for body, placed in zip(bodies, layout.objects):
            plant.SetFreeBodyPose(plant_ctx, body, initial_pose(placed))

    return diagram, initialize


def _project_diagram(scenario, layout, *, cameras: bool):
    """The evaluation diagram of an expert episode; without cameras, the scenario has none."""
    from divla_drake.station import make_sorting_diagram

    station = make_sorting_diagram(scenario if cameras else scenario.replace(cameras=[]), layout, "expert")
    return station.diagram, station.initialize


def _advance(diagram, initialize, *, duration: float, cameras: list[str], period: float,
             frame_ms: dict[str, list[float]] | None = None) -> tuple[float, float]:
    """Simulates `duration` s in `period` steps, evaluating every camera's image after each.

    Returns:
        (wall seconds of the loop, wall seconds of the untimed first frame of every camera).
    """
    from pydrake.systems.analysis import Simulator

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    initialize(context)
    simulator.Initialize()
    ports = {name: diagram.GetOutputPort(f"{name}_image") for name in cameras}
    t0 = time.perf_counter()
    for port in ports.values():
        port.Eval(context)  # VTK start-up (~0.36 s, FACTS): not part of the rate
    startup = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(1, max(1, round(duration / period)) + 1):
        simulator.AdvanceTo(k * period)
        for name, port in ports.items():
            t1 = time.perf_counter()
            port.Eval(context)
            if frame_ms is not None:
                frame_ms[name].append(1e3 * (time.perf_counter() - t1))
    return time.perf_counter() - t0, startup


def configure_scene(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene-seed", type=int, default=0,
                   help="layout seed of setting 'seen' (0: four objects)")
    p.add_argument("--duration", type=float, default=None,
                   help="simulated seconds per sim run (10; --quick: 0.5)")
    p.add_argument("--frames", type=int, default=None, help="timed frames per render run (30; --quick: 5)")


def run_sim(args: argparse.Namespace) -> dict[str, Any]:
    scenario, layout = _scene(args)
    duration = args.duration or (0.5 if args.quick else 10.0)
    period, repeats = 1.0 / scenario.cameras[0].rate_hz, _repeats(args)
    configs = [("no cameras", []),
               (f"{len(scenario.cameras)} cameras @ {scenario.cameras[0].rate_hz:g} Hz",
                [c.name for c in scenario.cameras])]
    rows = []
    bar = tqdm(total=2 * len(configs) * repeats, desc="sim", leave=False, disable=args.no_progress)
    for label, cameras in configs:
        bare, project = [], []
        for _ in range(repeats):
            # Interleaved, so the two diagrams of one repeat see the same machine load.
            for walls, build in ((bare, _bare_diagram), (project, _project_diagram)):
                diagram, initialize = build(scenario, layout, cameras=bool(cameras))
                walls.append(_advance(diagram, initialize, duration=duration, cameras=cameras,
                                      period=period)[0])
                bar.update(1)
        rows.append({"scene": label, "objects": len(layout.objects), "sim_s": duration, "repeats": repeats,
                     "bare_rtf": duration / statistics.median(bare),
                     "project_rtf": duration / statistics.median(project),
                     "overhead": statistics.median(p / b for p, b in zip(project, bare)),
                     "bare_wall_s": bare, "project_wall_s": project})
    bar.close()
    _print_table(rows, f"simulation real-time factor: sorting scene 'seen' seed {args.scene_seed}, SAP "
                       f"{scenario.physics.time_step * 1e3:g} ms, median of {repeats}; overhead = project "
                       f"wall / bare Drake wall",
                 [("scene", "scene", "{}"), ("objects", "objects", "{}"), ("sim s", "sim_s", "{:g}"),
                  ("bare RTF", "bare_rtf", "{:.2f}"), ("project RTF", "project_rtf", "{:.2f}"),
                  ("overhead", "overhead", "{:.2f}x")])
    return {"benchmark": "sim", "machine": _machine(), "rows": rows}


def run_render(args: argparse.Namespace) -> dict[str, Any]:
    scenario, layout = _scene(args)
    frames, repeats = args.frames or (5 if args.quick else 30), _repeats(args)
    period = 1.0 / scenario.cameras[0].rate_hz
    names = [c.name for c in scenario.cameras]
    frame_ms: dict[str, list[float]] = {n: [] for n in names}
    startups = []
    for _ in tqdm(range(repeats), desc="render", leave=False, disable=args.no_progress):
        diagram, initialize = _bare_diagram(scenario, layout, cameras=True)
        startups.append(_advance(diagram, initialize, duration=frames * period, cameras=names,
                                 period=period, frame_ms=frame_ms)[1])
    rows = [{"camera": c.name, "size": f"{c.width}x{c.height}", "frames": len(frame_ms[c.name]),
             "median_ms": statistics.median(frame_ms[c.name]),
             "p90_ms": float(np.percentile(frame_ms[c.name], 90))} for c in scenario.cameras]
    ticks = [sum(t) for t in zip(*frame_ms.values())]
    rows.append({"camera": f"all {len(names)} (one tick)", "size": "", "frames": len(ticks),
                 "median_ms": statistics.median(ticks), "p90_ms": float(np.percentile(ticks, 90))})
    first_ms = 1e3 * statistics.median(startups)
    _print_table(rows, f"render time per frame (RenderEngineVtk, RGB), bare diagram, {repeats} x {frames} "
                       f"frames; first frame (VTK start-up, all cameras) {first_ms:.0f} ms",
                 [("camera", "camera", "{}"), ("size", "size", "{}"), ("frames", "frames", "{}"),
                  ("median ms", "median_ms", "{:.1f}"), ("p90 ms", "p90_ms", "{:.1f}")])
    return {"benchmark": "render", "machine": _machine(), "rows": rows,
            "first_frame_ms": first_ms}


# --------------------------------------------------------------------------- eval, collect
# --quick: episodes end after 0.6 + 1 + 1 s per object of simulated time, sorted or not.
_QUICK_SCENARIO = "sorting:\n  time_limit_base: 1.0\n  time_limit_per_object: 1.0\n"


def configure_throughput(p: argparse.ArgumentParser) -> None:
    p.add_argument("--episodes", type=int, default=None,
                   help="expert episodes per eval/collect run, seeds 0.. of 'seen' (4; --quick: 2)")


def _throughput(args: argparse.Namespace, *, record: bool) -> list[dict[str, Any]]:
    from divla_drake import eval as divla_eval

    episodes, repeats = args.episodes or (2 if args.quick else 4), _repeats(args)
    figure = "collection (eval --record)" if record else "evaluation"
    rows = []
    with tempfile.TemporaryDirectory(prefix="divla_bench_") as tmp:
        scenario_file = None
        if args.quick:
            scenario_file = Path(tmp) / "quick.yaml"
            scenario_file.write_text(_QUICK_SCENARIO)
        for workers in (1, 2):
            walls, sim_s, mib = [], [], []
            for r in tqdm(range(repeats), desc=f"{figure}, {workers} worker(s)", leave=False,
                          disable=args.no_progress):
                out = Path(tmp) / f"w{workers}_r{r}"
                t0 = time.perf_counter()
                result = divla_eval.run("sorting", policy="expert", setting="seen", episodes=episodes, seed=0,
                                        workers=workers, out=out, record=record, scenario_file=scenario_file,
                                        progress=False, quiet=True)
                walls.append(time.perf_counter() - t0)
                sim_s.append(sum(e["sim_time_s"] for e in result["episodes"]) / episodes)
                if record:
                    size = sum(f.stat().st_size for f in (out / "mcap").glob("*.mcap"))
                    mib.append(size / 2**20 / episodes)
            rows.append({"figure": figure, "workers": workers, "episodes": episodes, "repeats": repeats,
                         "wall_s": statistics.median(walls), "sim_s_per_episode": statistics.median(sim_s),
                         "episodes_per_min": statistics.median(60 * episodes / w for w in walls),
                         "mib_per_episode": statistics.median(mib) if mib else None, "wall_s_runs": walls})
    return rows


_THROUGHPUT_COLUMNS = [("figure", "figure", "{}"), ("workers", "workers", "{}"),
                       ("episodes", "episodes", "{}"), ("sim s/ep", "sim_s_per_episode", "{:.1f}"),
                       ("wall s", "wall_s", "{:.1f}"), ("episodes/min", "episodes_per_min", "{:.1f}")]


def run_eval(args: argparse.Namespace) -> dict[str, Any]:
    rows = _throughput(args, record=False)
    _print_table(rows, f"evaluation throughput: expert, setting 'seen', median of {_repeats(args)} runs "
                       f"(process start-up included)", _THROUGHPUT_COLUMNS)
    return {"benchmark": "eval", "machine": _machine(), "rows": rows}


def run_collect(args: argparse.Namespace) -> dict[str, Any]:
    rows = _throughput(args, record=True)
    _print_table(rows, f"collection throughput: expert episodes to MCAP (eval --record: 3 cameras 224 px "
                       f"JPEG at 10 Hz), median of {_repeats(args)} runs",
                 _THROUGHPUT_COLUMNS + [("MiB/ep", "mib_per_episode", "{:.1f}")])
    return {"benchmark": "collect", "machine": _machine(), "rows": rows}


def run_all(args: argparse.Namespace) -> dict[str, Any]:
    results = {}
    for name in ("sim", "render", "policy", "decoder", "eval", "collect"):
        results[name] = BENCHMARKS[name].run(args)
        print()
    return {"benchmark": "all", "machine": _machine(), "results": results}


BENCHMARKS: dict[str, Benchmark] = {
    "sim": Benchmark("simulation real-time factor, project vs bare Drake", configure_scene, run_sim),
    "render": Benchmark("render time per frame and camera", configure_scene, run_render),
    "policy": Benchmark("DiVLA policy query latency", configure_policy, run_policy),
    "decoder": Benchmark("diffusion decoder training step and sampling, U-Net vs MLP", configure_decoder,
                         run_decoder),
    "eval": Benchmark("evaluation throughput, serial and 2 workers", configure_throughput, run_eval),
    "collect": Benchmark("collection (eval --record) throughput", configure_throughput, run_collect),
}
BENCHMARKS["all"] = Benchmark("every benchmark above", lambda p: None, run_all)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m divla_drake.bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="name", required=True)
    for name, bench in BENCHMARKS.items():
        p = sub.add_parser(name, help=bench.help)
        # `all` takes every benchmark's options; sim and render share theirs.
        benches = BENCHMARKS.values() if name == "all" else [bench]
        for configure in dict.fromkeys(b.configure for b in benches):
            configure(p)
        p.add_argument("--quick", action="store_true", help="fewer repeats, shorter runs (a smoke test)")
        p.add_argument("--repeats", type=int, default=None,
                       help="runs per figure, reported as the median (3; --quick: 1)")
        p.add_argument("--json", type=Path, default=None, help="also write the summary here")
        p.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    for name in ("repeats", "episodes", "frames", "queries", "batch_size"):
        value = getattr(args, name, None)
        if value is not None and value < 1:
            print(f"error: --{name} must be >= 1, got {value}", file=sys.stderr)
            return 2
    if getattr(args, "duration", None) is not None and args.duration <= 0:
        print(f"error: --duration must be > 0 s, got {args.duration}", file=sys.stderr)
        return 2
    m = _machine()
    print(f"divla_drake bench {args.name}{' --quick' if args.quick else ''}: {m['date']}, {m['cpu']}, "
          f"{m['cores']} cores, Python {m['python']}, drake {m['drake']}, torch {m['torch']}\n")
    summary = BENCHMARKS[args.name].run(args)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(summary, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

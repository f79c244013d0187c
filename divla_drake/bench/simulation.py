"""``sim`` and ``render``: the sorting scene's real-time factor against bare Drake, and frame times."""

from __future__ import annotations

import argparse
import functools
import statistics
import time
from dataclasses import replace
from typing import Any

import numpy as np
from tqdm import tqdm

from divla_drake.bench.common import machine, print_table, repeat_count


def _scene(args: argparse.Namespace):
    from divla_drake.scenario import load_scenario
    from divla_drake.sorting_scene import sample_layout

    scenario = load_scenario("sorting").replace(setting="seen")
    return scenario, sample_layout(scenario, args.scene_seed)


def _bare_diagram(scenario, layout, *, cameras: bool, commands=None):
    """Drake alone: the station's plant, contact settings, renderer and cameras, the robot held
    still or, with ``commands`` ((T,) times, (T, 18) values from :func:`_record_commands`),
    driven by a C++ TrajectorySource replaying the plant's desired-state input of a project run.

    Returns:
        (diagram, initialize(context)); the diagram exports "{camera}_image" like the station.
    """
    from pydrake.geometry import MakeRenderEngineVtk, RenderEngineVtkParams
    from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource

    from divla_drake.robots import panda as panda_robot
    from divla_drake.scene.camera_meshes import merge_camera_meshes
    from divla_drake.scene.layout import initial_pose
    from divla_drake.sorting_scene import add_sorting_objects, add_table_and_box
    from divla_drake.station import RENDERER, add_camera

    builder = DiagramBuilder()
    physics = scenario.physics
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=physics.time_step, discrete_contact_approximation="sap",
                             sap_near_rigid_threshold=physics.sap_near_rigid_threshold), builder)
    panda = panda_robot.add_panda(plant)
    add_table_and_box(plant, scenario)
    bodies = add_sorting_objects(plant, layout, scenario)
    merge_camera_meshes(plant, scene_graph, scenario.render)  # The station's cameras draw these.
    plant.Finalize()
    # Registered even without cameras, as the station does: the renderer alone costs per step.
    scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(RenderEngineVtkParams()))
    for spec in scenario.cameras if cameras else []:
        sensor = add_camera(builder, plant, scene_graph, spec)
        builder.ExportOutput(sensor.color_image_output_port(), f"{spec.name}_image")
    if commands is None:
        hold = builder.AddSystem(ConstantVectorSource(panda_robot.desired_state(panda_robot.Q_HOME, 0.08)))
    else:
        from pydrake.systems.primitives import TrajectorySource
        from pydrake.trajectories import PiecewisePolynomial

        hold = builder.AddSystem(TrajectorySource(PiecewisePolynomial.FirstOrderHold(commands[0], commands[1].T)))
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


def _record_commands(scenario, layout, duration: float):
    """The plant's desired-state input at every physics step of a project run (expert, no
    cameras): ``(times (T,), values (T, 18))``, so a bare diagram can replay the same motion and
    contact, and the time difference is the project's own systems (untimed recording pass)."""
    from pydrake.systems.analysis import Simulator

    from divla_drake.station import make_sorting_diagram

    station = make_sorting_diagram(scenario.replace(cameras=[]), layout, "expert")
    simulator = Simulator(station.diagram)
    context = simulator.get_mutable_context()
    station.initialize(context)
    simulator.Initialize()
    port = station.plant.get_desired_state_input_port(station.panda)
    plant_ctx = station.plant.GetMyContextFromRoot(context)
    h = scenario.physics.time_step
    times, values = [], []
    for k in range(round(duration / h) + 2):
        simulator.AdvanceTo(k * h)  # the value the plant's update at t = k h reads
        times.append(k * h)
        values.append(np.array(port.Eval(plant_ctx)))
    return np.array(times), np.array(values)


def _advance(diagram, initialize, *, duration: float, cameras: list[str], period: float,
             frame_ms: dict[str, list[float]] | None = None,
             frame_cpu_ms: dict[str, list[float]] | None = None) -> tuple[float, float]:
    """Simulates `duration` s in `period` steps, evaluating every camera's image after each.

    frame_ms / frame_cpu_ms, when given, get each frame's wall / process CPU time (all threads:
    Mesa's rasterizer threads included), per camera.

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
        port.Eval(context)  # VTK start-up (~0.36 s, docs/stack_facts.md): not part of the rate
    startup = time.perf_counter() - t0
    t0 = time.perf_counter()
    for k in range(1, max(1, round(duration / period)) + 1):
        simulator.AdvanceTo(k * period)
        for name, port in ports.items():
            t1, c1 = time.perf_counter(), time.process_time()
            port.Eval(context)
            if frame_ms is not None:
                frame_ms[name].append(1e3 * (time.perf_counter() - t1))
            if frame_cpu_ms is not None:
                frame_cpu_ms[name].append(1e3 * (time.process_time() - c1))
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
    period, repeats = 1.0 / scenario.cameras[0].rate_hz, repeat_count(args)
    configs = [("no cameras", []),
               (f"{len(scenario.cameras)} cameras @ {scenario.cameras[0].rate_hz:g} Hz",
                [c.name for c in scenario.cameras])]
    commands = _record_commands(scenario, layout, duration)
    replay = functools.partial(_bare_diagram, commands=commands)
    rows = []
    bar = tqdm(total=3 * len(configs) * repeats, desc="sim", leave=False, disable=args.no_progress)
    for label, cameras in configs:
        bare, replayed, project = [], [], []
        for _ in range(repeats):
            # Interleaved, so the diagrams of one repeat see the same machine load.
            for walls, build in ((bare, _bare_diagram), (replayed, replay), (project, _project_diagram)):
                diagram, initialize = build(scenario, layout, cameras=bool(cameras))
                walls.append(_advance(diagram, initialize, duration=duration, cameras=cameras,
                                      period=period)[0])
                bar.update(1)
        rows.append({"scene": label, "objects": len(layout.objects), "sim_s": duration, "repeats": repeats,
                     "bare_rtf": duration / statistics.median(bare),
                     "replay_rtf": duration / statistics.median(replayed),
                     "project_rtf": duration / statistics.median(project),
                     "overhead": statistics.median(p / b for p, b in zip(project, replayed)),
                     "overhead_vs_still": statistics.median(p / b for p, b in zip(project, bare)),
                     "bare_wall_s": bare, "replay_wall_s": replayed, "project_wall_s": project})
    bar.close()
    print_table(rows, f"simulation real-time factor: sorting scene 'seen' seed {args.scene_seed}, SAP "
                       f"{scenario.physics.time_step * 1e3:g} ms, median of {repeats}; overhead = project "
                       f"wall / the wall of bare Drake replaying the project run's commands (same motion and "
                       f"contact); vs still: against bare Drake holding the robot still",
                 [("scene", "scene", "{}"), ("objects", "objects", "{}"), ("sim s", "sim_s", "{:g}"),
                  ("still RTF", "bare_rtf", "{:.2f}"), ("replay RTF", "replay_rtf", "{:.2f}"),
                  ("project RTF", "project_rtf", "{:.2f}"), ("overhead", "overhead", "{:.2f}x"),
                  ("vs still", "overhead_vs_still", "{:.2f}x")])
    return {"benchmark": "sim", "machine": machine(), "rows": rows}


def run_render(args: argparse.Namespace) -> dict[str, Any]:
    """Frame times of the bare diagram as Drake tessellates its parts and with the merged camera
    meshes the station draws (divla_drake/scene/camera_meshes.py), interleaved per repeat."""

    scenario, layout = _scene(args)
    frames, repeats = args.frames or (5 if args.quick else 30), repeat_count(args)
    period = 1.0 / scenario.cameras[0].rate_hz
    names = [c.name for c in scenario.cameras]
    kinds = {"parts": replace(scenario.render, merge_meshes=False), "merged": replace(scenario.render, merge_meshes=True)}
    wall = {k: {n: [] for n in names} for k in kinds}
    cpu = {k: {n: [] for n in names} for k in kinds}
    startups = []
    for _ in tqdm(range(repeats), desc="render", leave=False, disable=args.no_progress):
        for kind, spec in kinds.items():  # Interleaved: both see the same machine load.
            diagram, initialize = _bare_diagram(scenario.replace(render=spec), layout, cameras=True)
            startups.append(_advance(diagram, initialize, duration=frames * period, cameras=names,
                                     period=period, frame_ms=wall[kind], frame_cpu_ms=cpu[kind])[1])

    def row(camera, size, per_frame):  # per_frame(kind, table) -> that kind's frame times
        med = {f"{k}_{unit}": statistics.median(per_frame(k, t))
               for k in kinds for unit, t in (("ms", wall), ("cpu_ms", cpu))}
        merged = per_frame("merged", wall)
        return {"camera": camera, "size": size, "frames": len(merged), **med,
                "median_ms": med["merged_ms"], "p90_ms": float(np.percentile(merged, 90)),
                "speedup": med["parts_ms"] / med["merged_ms"]}

    rows = [row(c.name, f"{c.width}x{c.height}", lambda k, t, n=c.name: t[k][n]) for c in scenario.cameras]
    rows.append(row(f"all {len(names)} (one tick)", "",
                    lambda k, t: [sum(frame) for frame in zip(*t[k].values())]))
    first_ms = 1e3 * statistics.median(startups)
    spec = kinds["merged"]
    print_table(rows, f"render time per frame (RenderEngineVtk, RGB), bare diagram, {repeats} x {frames} frames "
                       f"each way, median; parts = Drake's own shapes, merged = one mesh per body and colour "
                       f"(max chord error {spec.max_chord_error * 1e3:g} mm), as the station draws; cpu = process "
                       f"CPU time; first frame (VTK start-up, all cameras) {first_ms:.0f} ms",
                 [("camera", "camera", "{}"), ("size", "size", "{}"), ("frames", "frames", "{}"),
                  ("parts ms", "parts_ms", "{:.1f}"), ("merged ms", "merged_ms", "{:.1f}"),
                  ("speed-up", "speedup", "{:.2f}x"), ("parts cpu ms", "parts_cpu_ms", "{:.1f}"),
                  ("merged cpu ms", "merged_cpu_ms", "{:.1f}"), ("merged p90 ms", "p90_ms", "{:.1f}")])
    return {"benchmark": "render", "machine": machine(), "rows": rows, "first_frame_ms": first_ms,
            "render": {"max_chord_error": spec.max_chord_error}}

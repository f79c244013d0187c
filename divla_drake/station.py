"""Builds the station of every task and the full evaluation diagram.

`make_station(scenario, layout, policy)` returns a `Station` holding a Drake Diagram with a
`MultibodyPlant` (SAP, PD actuators) holding the scenario's robot (`robot: panda` or `aloha`,
divla_drake/robots/rig.py), the task's scene of `layout` (divla_drake/tasks), RenderEngineVtk
cameras, the robot's Ruckig interpolators (one per arm), the policy system, the task monitor and
(optionally) the MCAP recorder; the visual variant and camera poses come from the scenario. The
policy is an argument: "expert" builds the task's privileged expert; any other policy gets the
adapter that divla_drake/policies/adapters.py names for it (a ready `PolicyAdapterBase` system is
used as is).

Exported diagram ports: "{camera}_image", "joint_state", "reasoning", "action", "outcomes",
"done", "body_poses". The action is the rig's (8-D Panda, 14-D ALOHA); "joint_state" is its
positions then velocities.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (
    ClippingRange,
    ColorRenderCamera,
    DepthRange,
    DepthRenderCamera,
    MakeRenderEngineVtk,
    RenderCameraCore,
    RenderEngineVtkParams,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, MatrixGain, Multiplexer
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from divla_drake.perception.camera import camera_pose
from divla_drake.policies.adapters import make_policy_system
from divla_drake.robots.rig import PandaRig, make_rig
from divla_drake.scenario import CameraSpec, StationScenario
from divla_drake.scene.camera_meshes import merge_camera_meshes
from divla_drake.scene.layout import initial_pose
from divla_drake.systems.lifetime import release_python_systems
from divla_drake.systems.policy_system import PolicyAdapterBase
from divla_drake.systems.ruckig_interpolator import RuckigInterpolator
from divla_drake.systems.task_monitor import TaskMonitor
from divla_drake.tasks.base import TaskScene, footprint_keepout

RENDERER = "vtk"
# The Panda's 8-D robot interface: 7 arm joints and the gripper's finger gap.
ACTION_DIM = PandaRig.action_dim


def action_limits() -> tuple[np.ndarray, np.ndarray]:
    """The Panda's action limits (the default robot's)."""
    return PandaRig().action_limits()


def home_action() -> np.ndarray:
    """The Panda's home action (the default robot's)."""
    return PandaRig().home_action()


def add_camera(builder, plant, scene_graph, spec: CameraSpec) -> RgbdSensor:
    """Adds the RGB-D camera `spec` (on the world or a robot body) and connects its query port."""
    if spec.parent == "world":
        parent = scene_graph.world_frame_id()
    elif "/" in spec.parent:  # "model_instance/body", for robots with several arms (ALOHA)
        instance, body = spec.parent.split("/", 1)
        parent = plant.GetBodyFrameIdOrThrow(
            plant.GetBodyByName(body, plant.GetModelInstanceByName(instance)).index())
    else:
        parent = plant.GetBodyFrameIdOrThrow(plant.GetBodyByName(spec.parent).index())
    core = RenderCameraCore(RENDERER, CameraInfo(spec.width, spec.height, np.deg2rad(spec.fov_y_deg)),
                            ClippingRange(0.01, 5.0), RigidTransform())
    sensor = builder.AddNamedSystem(
        f"camera_{spec.name}",
        RgbdSensor(parent, camera_pose(spec), ColorRenderCamera(core, False),
                   DepthRenderCamera(core, DepthRange(0.02, 4.5))))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    return sensor


@dataclass
class Station:
    """The built diagram and handles to its parts."""

    diagram: object
    plant: object
    scene_graph: object
    panda: object  # the robot's first model instance (the Panda; ALOHA's left arm)
    interpolator: RuckigInterpolator  # the first arm's
    policy: PolicyAdapterBase
    monitor: TaskMonitor
    recorder: object | None
    layout: object
    scenario: StationScenario
    object_bodies: list
    scene: TaskScene
    variant: object | None = None
    # (body, PlacedObject) of objects out of play until an intervention swaps them in.
    reserve: list = dataclasses.field(default_factory=list)
    # The robot rig (divla_drake/robots/rig.py) and its interpolators, one per arm.
    rig: object = dataclasses.field(default_factory=PandaRig)
    interpolators: list = dataclasses.field(default_factory=list)
    visualizer: object | None = None  # the MeshcatVisualizer, when built with a meshcat

    @property
    def robot_instances(self) -> tuple:
        return tuple(self.rig.instances)

    @property
    def placed_objects(self) -> list:
        """Every scored object's placement, in monitor order: the layout's, then the reserve."""
        return list(self.layout.objects) + [placed for _, placed in self.reserve]

    @property
    def instruction(self) -> str:
        return layout_instruction(self.scenario, self.layout)

    def initialize(self, context, *, q_arm: np.ndarray | None = None) -> None:
        """Puts robot and objects at their start and primes the interpolators and policy.

        q_arm: the Panda's 7 arm joints (gripper open), or ALOHA's full 14-D action; None: home.
        """
        q0 = self.rig.initial_action(q_arm)
        plant_ctx = self.plant.GetMyMutableContextFromRoot(context)
        self.rig.set_positions(self.plant, plant_ctx, q0)
        for body, placed in zip(self.object_bodies, self.placed_objects):
            self.plant.SetFreeBodyPose(plant_ctx, body, initial_pose(placed))
        if self.scene.initialize is not None:
            self.scene.initialize(self.plant, plant_ctx)
        for interpolator, part in zip(self.interpolators or [self.interpolator], self.rig.split(q0)):
            interpolator.set_initial_position(interpolator.GetMyMutableContextFromRoot(context), part)
        self.policy.set_initial_action(self.policy.GetMyMutableContextFromRoot(context), q0)

    def release(self) -> int:
        """Lets the diagram and its Python systems be freed once the episode is over (they are
        unusable afterwards); without it each episode's station stays in the process, ~10 MB
        (systems/lifetime.py). Returns how many Python systems it released."""
        return release_python_systems(self.diagram)


# The sorting-era names, kept for notebooks and scripts.
SortingDiagram = Station


def layout_instruction(scenario: StationScenario, layout) -> str:
    """The episode's instruction: the layout's when the task varies it, else the scenario's."""
    return getattr(layout, "instruction", "") or scenario.instruction


def make_station(scenario: StationScenario, layout, policy="expert", *, record: bool = False,
                 n_action_steps: int | None = None, intervene: str | None = None,
                 meshcat=None) -> Station:
    """Builds the evaluation diagram of any task for one episode layout.

    Args:
        scenario: the station's settings; `scenario.task` selects the scene, expert and monitor.
        layout: the episode's objects and poses (the task's `sample_layout`).
        policy: "expert", an object with `infer(obs)`/`reset(seed)`, or a PolicyAdapterBase.
        record: add an McapRecorder (call `recorder.open(path)` before simulating).
        n_action_steps: rows of each chunk executed per query (default: the checkpoint's, else 8).
        intervene: "swap" adds the reserve objects of the swap intervention (sorting only).
        meshcat: a pydrake Meshcat to draw the scene graph's illustration geometry in, live.
    """
    builder = DiagramBuilder()
    plant, scene_graph, rig, scene, variant, reserve = _add_plant(builder, scenario, layout, intervene)
    goals = list(scene.goals) + [placed.spec.category for _, placed in reserve]
    active = [True] * len(scene.goals) + [False] * len(reserve)
    bodies = list(scene.bodies) + [body for body, _ in reserve]
    cameras = {spec.name: add_camera(builder, plant, scene_graph, spec) for spec in scenario.cameras}
    ports = rig.connect(builder, plant, scenario)
    lower, upper = rig.action_limits()
    start_time = scenario.settle_time
    common = dict(camera_names=list(cameras), state_dim=2 * rig.action_dim, action_lower=lower,
                  action_upper=upper, initial_action=rig.home_action(),
                  period=1.0 / scenario.policy_rate_hz, start_time=start_time)
    if isinstance(policy, str) and policy == "expert":
        policy_system = scene.make_expert(rig.make_kinematics(), **common)
    else:
        policy_system = make_policy_system(policy, bodies=bodies, n_action_steps=n_action_steps, **common)
    instruction = _connect_policy(builder, plant, cameras, ports, policy_system,
                                  layout_instruction(scenario, layout))

    n_goal = sum(g is not None for g in scene.goals)
    monitor = builder.AddNamedSystem("monitor", TaskMonitor(
        body_indices=[int(b.index()) for b in bodies], goals=goals, region_at=scene.region_at,
        start_time=start_time, time_limit=scenario.time_limit(n_goal), period=scenario.monitor_period,
        active=active))
    builder.Connect(plant.get_body_poses_output_port(), monitor.GetInputPort("body_poses"))

    recorder = None
    if record:
        recorder = _add_recorder(builder, plant, scene_graph, bodies, list(layout.objects) + [p for _, p in reserve],
                                 cameras, rig, ports, policy_system, instruction, scenario)
    visualizer = None
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer

        visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat)
    _export_ports(builder, plant, cameras, ports, policy_system, monitor)
    diagram = builder.Build()
    diagram.set_name(f"{scenario.task}_station")
    return Station(diagram, plant, scene_graph, rig.instances[0], ports.interpolators[0], policy_system,
                   monitor, recorder, layout, scenario, bodies, scene, variant, reserve, rig,
                   list(ports.interpolators), visualizer)


def _add_plant(builder, scenario: StationScenario, layout, intervene: str | None):
    """The plant with the robot, the visual variant's distractors, the task's scene and the swap
    reserve, finalized, and the scene graph with its renderer."""
    from divla_drake.tasks import get_task

    task = get_task(scenario.task)
    physics = scenario.physics
    plant, scene_graph = AddMultibodyPlant(
        MultibodyPlantConfig(time_step=physics.time_step, discrete_contact_approximation="sap",
                             sap_near_rigid_threshold=physics.sap_near_rigid_threshold), builder)
    rig = make_rig(scenario.robot)
    rig.add(plant, scenario)
    variant = None
    if scenario.visual.mode != "none":
        from divla_drake.visual import add_distractors, sample_visual

        # Its own random stream: the task's objects and poses are those of the plain episode.
        variant = sample_visual(scenario.visual, layout.seed, keepout=footprint_keepout(layout))
        add_distractors(plant, variant)
    scene = task.build_scene(plant, scenario, layout, variant)
    reserve = []
    if intervene == "swap":
        from divla_drake.intervention import add_swap_reserve

        reserve = add_swap_reserve(plant, scenario)
    elif intervene is not None:
        raise ValueError(f"unknown intervention {intervene!r}; the one there is: swap")
    merge_camera_meshes(plant, scene_graph, scenario.render)
    plant.Finalize()
    if variant is not None:
        from divla_drake.visual import render_engine_params

        params = render_engine_params(variant)
    else:
        params = RenderEngineVtkParams()
    scene_graph.AddRenderer(RENDERER, MakeRenderEngineVtk(params))
    return plant, scene_graph, rig, scene, variant, reserve


def _connect_policy(builder, plant, cameras, ports, policy_system, instruction_text: str):
    """Adds the policy system and its instruction source and wires their ports; returns the
    instruction source."""
    builder.AddNamedSystem("policy", policy_system)
    for name, sensor in cameras.items():
        builder.Connect(sensor.color_image_output_port(), policy_system.GetInputPort(f"{name}_image"))
    builder.Connect(ports.joint_state, policy_system.GetInputPort("joint_state"))
    instruction = builder.AddNamedSystem(
        "instruction", ConstantValueSource(AbstractValue.Make(instruction_text)))
    builder.Connect(instruction.get_output_port(), policy_system.GetInputPort("instruction"))
    builder.Connect(policy_system.GetOutputPort("action"), ports.action_input)
    if policy_system.HasInputPort("body_poses"):
        builder.Connect(plant.get_body_poses_output_port(), policy_system.GetInputPort("body_poses"))
    return instruction


def _export_ports(builder, plant, cameras, ports, policy_system, monitor) -> None:
    """The diagram's stable port names (module docstring)."""
    for name, sensor in cameras.items():
        builder.ExportOutput(sensor.color_image_output_port(), f"{name}_image")
    builder.ExportOutput(ports.joint_state, "joint_state")
    builder.ExportOutput(policy_system.GetOutputPort("reasoning"), "reasoning")
    builder.ExportOutput(policy_system.GetOutputPort("action"), "action")
    builder.ExportOutput(monitor.GetOutputPort("outcomes"), "outcomes")
    builder.ExportOutput(monitor.GetOutputPort("done"), "done")
    builder.ExportOutput(plant.get_body_poses_output_port(), "body_poses")


def make_sorting_diagram(scenario, layout, policy="expert", **kwargs) -> Station:
    """`make_station` under its sorting-era name."""
    return make_station(scenario, layout, policy, **kwargs)


def _object_pose_selector() -> np.ndarray:
    """(7 x 13): a free body's state [quat wxyz, xyz, w, v] -> [xyz, quat wxyz]."""
    M = np.zeros((7, 13))
    M[0:3, 4:7] = np.eye(3)
    M[3:7, 0:4] = np.eye(4)
    return M


def _add_recorder(builder, plant, scene_graph, bodies, placed, cameras, rig, ports, policy_system,
                  instruction, scenario):
    from divla_drake.foxglove_scene import recorder_scene
    from divla_drake.systems.mcap_recorder import McapRecorder

    names = [p.body_name for p in placed]
    recorder = builder.AddNamedSystem("recorder", McapRecorder(
        camera_names=list(cameras), joint_names=rig.joint_names, action_dim=rig.action_dim,
        object_names=names,
        image_period=1.0 / scenario.cameras[0].rate_hz,
        **recorder_scene(plant, scene_graph, scenario.cameras, list(zip(bodies, names)))))
    builder.Connect(plant.get_body_poses_output_port(), recorder.GetInputPort("body_poses"))
    for name, sensor in cameras.items():
        builder.Connect(sensor.color_image_output_port(), recorder.GetInputPort(f"{name}_image"))
    builder.Connect(ports.joint_state, recorder.GetInputPort("joint_state"))
    builder.Connect(ports.desired_state, recorder.GetInputPort("desired_state"))
    builder.Connect(policy_system.GetOutputPort("action"), recorder.GetInputPort("action"))
    builder.Connect(policy_system.GetOutputPort("reasoning"), recorder.GetInputPort("reasoning"))
    builder.Connect(instruction.get_output_port(), recorder.GetInputPort("instruction"))
    if bodies:
        mux = builder.AddNamedSystem("object_pose_mux", Multiplexer([7] * len(bodies)))
        for k, body in enumerate(bodies):
            sel = builder.AddNamedSystem(f"pose_of_{names[k]}", MatrixGain(_object_pose_selector()))
            builder.Connect(plant.get_state_output_port(body.model_instance()), sel.get_input_port())
            builder.Connect(sel.get_output_port(), mux.get_input_port(k))
        builder.Connect(mux.get_output_port(), recorder.GetInputPort("object_poses"))
    return recorder

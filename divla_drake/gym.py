"""The tasks as gymnasium environments: ``import divla_drake.gym`` registers one id per task.

    import gymnasium, divla_drake.gym
    env = gymnasium.make("divla_drake/Sorting-v0", setting="seen", render_mode="rgb_array")
    obs, info = env.reset(seed=1000)        # the layout of `eval sorting --seed 1000`'s episode 0
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Without the import, ``gymnasium.make("divla_drake.gym:divla_drake/Sorting-v0")`` imports this
module first (gymnasium 1.x has no plugin discovery). The ids are `ENV_IDS` (Sorting-v0,
BinPicking-v0, Multitask-v0, NovelInstructions-v0, Bussing-v0); `setting` is one of the task's
`eval --setting` values (default: its first).

Each episode is the station that `eval` builds (`make_station`) for the layout of its seed, with
the policy system replaced by `CommandedActionSystem`. One `step` is one control period,
1 / `policy_rate_hz` (10 Hz): the action is the policy's action port, the robot's joint target
(Panda: 7 arm joints in rad, then the finger gap in m; ALOHA: [left q (6), left opening,
right q (6), right opening]), which the Ruckig interpolators turn into the plant's desired state
every `interpolator_period` (10 ms). `reset` simulates
the settle period (`settle_time`, the robot holding its start) and returns the observation the
policy of an `eval` episode sees at its first query.

Observations use lerobot's names: ``observation.images.<camera>`` (H x W x 3 uint8),
``observation.state`` (joint positions, the action's layout), ``observation.velocity`` (their
rates) and ``task`` (the instruction). The reward is the change in the number of goal objects
in their goal region, so an episode's return is its final `n_correct`. ``terminated`` is the task
monitor's end (every goal object placed or dropped, and still); ``truncated`` is its time limit.
``info`` holds the monitor's outcomes, the episode's score (`episode.score`), its seed and time.
"""

from __future__ import annotations

import string
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from divla_drake.episode import episode_objects, score
from divla_drake.errors import nearest
from divla_drake.robots.rig import make_rig
from divla_drake.scenario import load_scenario
from divla_drake.systems.commanded_action import CommandedAction
from divla_drake.systems.ruckig_interpolator import checked_joint_targets
from divla_drake.tasks import TASKS, get_task

NAMESPACE = "divla_drake"
# Instructions are printable ASCII; the Text space needs a bound and a character set.
_TEXT_MAX_LENGTH = 1000
_VISUAL = ("none", "distractors", "background", "lighting")
# An unseeded reset draws its episode seed at or above collect's first training seed, clear of
# every evaluation split (development 0..4999, test 10000..10199; docs/experiments/pixel_divla.md).
UNSEEDED_FROM = 100_000


def env_id(task: str) -> str:
    """The gymnasium id of a task: sorting -> divla_drake/Sorting-v0."""
    return f"{NAMESPACE}/{''.join(p.capitalize() for p in task.split('_'))}-v0"


ENV_IDS: dict[str, str] = {task: env_id(task) for task in TASKS}


class DivlaEnv(gymnasium.Env):
    """One task of divla_drake as a gymnasium environment (module docstring).

    Args:
        task: a task of `eval` (divla_drake.tasks.TASKS).
        setting: one of its settings; None: the first.
        render_mode: None or "rgb_array" (`render` returns `render_camera`'s current image).
        render_camera: the camera `render` shows; None: the scenario's first.
        images: False leaves the camera images out of the observations (no rendering per step,
            for state-based policies); `render` still draws.
        visual: the visual variant, as `eval --visual` (none, distractors, background, lighting).
        camera_shift: the scenario's shifted cameras, as `eval --camera-shift`.
        scenario_file, scenario_name: as `eval --scenario-file/--scenario`.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, task: str = "sorting", setting: str | None = None, *, render_mode: str | None = None,
                 render_camera: str | None = None, images: bool = True, visual: str = "none",
                 camera_shift: bool = False, scenario_file: str | None = None,
                 scenario_name: str | None = None):
        self._task = get_task(task)  # an unknown task names the nearest
        setting = self._task.settings[0] if setting is None else setting
        if setting not in self._task.settings:
            raise ValueError(f"unknown setting {setting!r} of task {task}{nearest(setting, self._task.settings)}; "
                             f"choose one of {', '.join(self._task.settings)}")
        if visual not in _VISUAL:
            raise ValueError(f"unknown visual {visual!r}{nearest(visual, _VISUAL)}; choose one of {', '.join(_VISUAL)}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        scenario = load_scenario(task, name=scenario_name, filename=scenario_file)
        if camera_shift:
            scenario = scenario.with_camera_shift()
        if visual != "none":
            scenario = scenario.with_visual(visual)
        self.scenario = scenario.replace(setting=setting)
        self.render_mode = render_mode
        cameras = [c.name for c in self.scenario.cameras]
        self.render_camera = cameras[0] if render_camera is None else render_camera
        if self.render_camera not in cameras:
            raise ValueError(f"render_camera {self.render_camera!r} is not a camera of the scenario"
                             f"{nearest(self.render_camera, cameras)}; its cameras: {', '.join(cameras)}")
        self.metadata = {**self.metadata, "render_fps": self.scenario.policy_rate_hz}
        rig = make_rig(self.scenario.robot)
        self._lower, self._upper = (np.asarray(x, float) for x in rig.action_limits())
        self.action_space = spaces.Box(self._lower, self._upper, dtype=np.float64)
        n = rig.action_dim
        self._images = bool(images)
        obs = {f"observation.images.{c.name}": spaces.Box(0, 255, (c.height, c.width, 3), np.uint8)
               for c in self.scenario.cameras if self._images}
        obs["observation.state"] = spaces.Box(-np.inf, np.inf, (n,), np.float64)
        obs["observation.velocity"] = spaces.Box(-np.inf, np.inf, (n,), np.float64)
        obs["task"] = spaces.Text(max_length=_TEXT_MAX_LENGTH, charset=string.printable)
        self.observation_space = spaces.Dict(obs)
        self.dt = 1.0 / self.scenario.policy_rate_hz
        self._episode_seed = None
        self.close()  # no episode until reset()

    # -- gymnasium API ------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        """Starts the episode of `seed`, the one `eval --seed SEED` runs first.

        Without a seed, the episode seed is drawn from ``self.np_random`` (seeded by the last
        `seed` given, so a sequence of resets is reproducible), in [UNSEEDED_FROM, 2**31): never
        an evaluation seed, and distinct across a vector env's copies. ``info["seed"]`` is the
        episode's seed, for `eval --seed`.
        """
        from pydrake.systems.analysis import Simulator

        from divla_drake.station import make_station

        if options:
            raise ValueError(f"reset takes no options, got {sorted(options)}; pass the setting to gymnasium.make")
        if seed is not None and not 0 <= int(seed) < 2 ** 63:
            raise ValueError(f"seed must be >= 0 (an eval --seed), got {seed}")
        super().reset(seed=seed)
        if seed is not None:
            episode_seed = int(seed)
        else:
            episode_seed = int(self.np_random.integers(UNSEEDED_FROM, 2 ** 31))
        self.close()
        layout = self._task.sample_layout(self.scenario, episode_seed)
        self.station = station = make_station(self.scenario, layout, CommandedAction())
        self._simulator = Simulator(station.diagram)
        self._context = self._simulator.get_mutable_context()
        station.initialize(self._context)
        self._policy_ctx = station.policy.GetMyMutableContextFromRoot(self._context)
        self._monitor_ctx = station.monitor.GetMyContextFromRoot(self._context)
        self._command(station.rig.initial_action(None))
        self._simulator.Initialize()
        # Step k ends exactly on the k-th policy tick (Drake's k * period), whose update then runs
        # first in the next AdvanceTo, with the action given to that step.
        self._tick = int(np.ceil(self.scenario.settle_time / self.dt - 1e-9))
        self._advance(self._tick * self.dt)
        self._episode_seed = episode_seed
        self._done = False
        info = self._info()
        self._n_correct = info["n_correct"]
        return self._observation(), info

    def step(self, action) -> tuple[dict, float, bool, bool, dict]:
        """Holds `action` (a joint target, `action_space`) for one control period."""
        if self.station is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended (terminated or truncated); call reset()")
        action = np.asarray(action, float)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape} (the robot's joint targets), "
                             f"got {action.shape}")
        self._command(checked_joint_targets(action, self._lower, self._upper, who="action",
                                            fix="send finite joint targets within action_space"))
        self._tick += 1
        self._advance(min(self._tick * self.dt, self.station.monitor.time_limit))
        info = self._info()
        reward = float(info["n_correct"] - self._n_correct)
        self._n_correct = info["n_correct"]
        terminated = self.station.monitor.is_finished(self._monitor_ctx)
        truncated = not terminated and self.station.monitor.is_done(self._monitor_ctx)
        self._done = terminated or truncated
        return self._observation(), reward, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The render camera's current RGB image (H x W x 3 uint8) in "rgb_array" mode, else None."""
        if self.render_mode is None:
            return None
        if self.station is None:
            raise RuntimeError("call reset() before render()")
        return self._image(self.render_camera)

    def close(self) -> None:
        """Drops the episode's simulator and diagram, and frees them (Station.release: without it
        pydrake 1.51 would keep each episode's ~10 MB station in the process)."""
        station = getattr(self, "station", None)  # None, or unset when close() comes before reset()
        self.station = self._simulator = self._context = self._policy_ctx = self._monitor_ctx = None
        if station is not None:
            station.release()

    # -- helpers ------------------------------------------------------------------------------------
    def _command(self, action: np.ndarray) -> None:
        self.station.policy.commanded_action_port.FixValue(self._policy_ctx, action)

    def _advance(self, t: float) -> None:
        try:
            self._simulator.AdvanceTo(t)
        except SystemExit as e:  # a failed Drake check exits; in a training loop it must raise
            raise RuntimeError(f"the simulator stopped at t={self._context.get_time():.3f} s: {e}") from None

    def _image(self, camera: str) -> np.ndarray:
        image = self.station.diagram.GetOutputPort(f"{camera}_image").Eval(self._context)
        return np.array(image.data[:, :, :3], copy=True)

    def _observation(self) -> dict[str, Any]:
        joint_state = np.array(self.station.diagram.GetOutputPort("joint_state").Eval(self._context), float)
        n = self.action_space.shape[0]
        obs = {f"observation.images.{c.name}": self._image(c.name) for c in self.scenario.cameras
               if self._images}
        obs["observation.state"] = joint_state[:n]
        obs["observation.velocity"] = joint_state[n:]
        obs["task"] = self.station.instruction
        return obs

    def _info(self) -> dict[str, Any]:
        station = self.station
        outcomes = station.monitor.outcomes(self._monitor_ctx)
        objects = episode_objects(station.placed_objects, station.monitor.goals, outcomes)
        arrivals = station.monitor.arrival_times(self._monitor_ctx)
        result = score(objects, ordered=station.scene.ordered, arrivals=arrivals)
        return {"seed": self._episode_seed, "task": self.scenario.task, "setting": self.scenario.setting,
                "instruction": station.instruction, "outcomes": outcomes, "objects": objects, **result,
                "is_success": result["success"], "sim_time_s": self._context.get_time()}


def register_envs() -> None:
    """Registers `ENV_IDS` with gymnasium (run on import; registering again replaces them)."""
    for task, name in ENV_IDS.items():
        gymnasium.register(id=name, entry_point=f"{__name__}:DivlaEnv", kwargs={"task": task},
                           disable_env_checker=False)


register_envs()

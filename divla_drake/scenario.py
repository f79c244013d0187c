"""Typed scenario configuration, loaded from YAML with `pydrake.common.yaml.yaml_load_typed`.

Named scenarios live in `divla_drake/scenarios/*.yaml`; each top-level key is one scenario and
they share parts through YAML anchors. Every field has a comment saying what it is.

No `from __future__ import annotations` here: `yaml_load_typed` reads the field types (of
`VisualSpec` among them) as real type objects.
"""

import dataclasses
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from divla_drake.errors import ScenarioError, nearest  # noqa: F401 - re-exported
from divla_drake.scenario_checks import check_area_fits, check_keys, check_numbers, check_range
from divla_drake.scene.camera_meshes import RenderSpec

SORTING_SETTINGS: tuple[str, ...] = ("seen", "mixed", "cluttered_seen", "cluttered_mixed")
# The robots a station can hold (divla_drake/robots/rig.py: RIGS).
ROBOTS: tuple[str, ...] = ("panda", "aloha")
# The visual-generalization variants (paper §4.2; divla_drake/visual.py samples and applies them).
VISUAL_MODES: tuple[str, ...] = ("none", "distractors", "background", "lighting")
# VisualSpec's [min, max] fields and scalars, with the bounds validate() allows.
_VISUAL_RANGES = {"n_distractors": (0, 20), "n_lights": (1, 6), "distractor_size": (0.005, 0.3),
           "distractor_area_x": (-3.0, 3.0), "distractor_area_y": (-3.0, 3.0),
           "light_intensity": (0.05, 10.0), "light_saturation": (0.3, 1.0)}
_VISUAL_SCALARS = {"distractor_gap": (0.0, 0.5), "texture_probability": (0.0, 1.0),
            "texture_size": (16, 2048), "n_textures": (1, 100_000)}


@dataclass
class VisualSpec:
    """Scenario field choosing and bounding an episode's visual variant (paper §4.2)."""

    # One of VISUAL_MODES. "none" renders the task's own scene unchanged.
    mode: str = "none"
    # "distractors": number of extra objects per episode [min, max], inclusive.
    n_distractors: list[int] = field(default_factory=lambda: [3, 6])
    # Range of a distractor primitive's extents (box sides, cylinder/sphere diameter), metres.
    distractor_size: list[float] = field(default_factory=lambda: [0.02, 0.08])
    # World x and y ranges where distractors may stand (on the table), metres.
    distractor_area_x: list[float] = field(default_factory=lambda: [0.25, 0.80])
    distractor_area_y: list[float] = field(default_factory=lambda: [-0.60, 0.55])
    # Clearance between a distractor's footprint and keepouts or other distractors, metres.
    distractor_gap: float = 0.02
    # "background": probability that the table (and, independently, the floor) is textured.
    texture_probability: float = 0.5
    # Side of a generated texture image, pixels.
    texture_size: int = 256
    # Size of the pool textures are drawn from; bounds the cache at about 0.1 MB per texture.
    n_textures: int = 500
    # "lighting": number of lights [min, max]; the first is always directional.
    n_lights: list[int] = field(default_factory=lambda: [1, 3])
    # Total intensity of all lights [min, max]; Drake's default headlight has 1.
    light_intensity: list[float] = field(default_factory=lambda: [0.7, 1.5])
    # HSV saturation of light colours [min, max]; >= 0.3 keeps them clearly non-white.
    light_saturation: list[float] = field(default_factory=lambda: [0.4, 0.9])

    def __post_init__(self):
        self.validate()

    def validate(self):
        if self.mode not in VISUAL_MODES:
            raise ScenarioError(f"visual.mode: unknown mode {self.mode!r}{nearest(self.mode, VISUAL_MODES)}; "
                                f"choose one of {', '.join(VISUAL_MODES)}")
        for name, (lo_ok, hi_ok) in _VISUAL_RANGES.items():
            v = getattr(self, name)
            if len(v) != 2 or not lo_ok <= v[0] <= v[1] <= hi_ok:
                raise ScenarioError(f"visual.{name}={v} must be [min, max] with "
                                    f"{lo_ok} <= min <= max <= {hi_ok}")
        for name, (lo_ok, hi_ok) in _VISUAL_SCALARS.items():
            if not lo_ok <= getattr(self, name) <= hi_ok:
                raise ScenarioError(f"visual.{name}={getattr(self, name)} must be in [{lo_ok}, {hi_ok}]")


@dataclass
class CameraSpec:
    # Camera name; it names the policy's image input port f"{name}_image" and the MCAP topic.
    name: str = "front"
    # "world" for a fixed camera, or a robot body name (e.g. "panda_hand") for a wrist camera.
    parent: str = "world"
    # Camera position in the parent frame, metres.
    xyz: list[float] = field(default_factory=lambda: [1.2, 0.0, 0.7])
    # For world cameras: the world point the camera looks at. Ignored when rpy is given.
    look_at: list[float] = field(default_factory=lambda: [0.45, 0.0, 0.0])
    # Roll-pitch-yaw (degrees) of the camera frame (+z forward, +y down) in the parent frame.
    # Empty means "use look_at".
    rpy_deg: list[float] = field(default_factory=list)
    # Image width and height in pixels.
    width: int = 224
    height: int = 224
    # Vertical field of view in degrees.
    fov_y_deg: float = 55.0
    # Frame rate at which the recorder and policies sample this camera, Hz.
    rate_hz: float = 10.0

    def __post_init__(self):
        self.validate()

    def validate(self):
        if self.width <= 0 or self.height <= 0:
            raise ScenarioError(f"camera {self.name!r}: {self.width=} and {self.height=} must be > 0")
        if not 1.0 < self.fov_y_deg < 179.0:
            raise ScenarioError(f"camera {self.name!r}: {self.fov_y_deg=} must be in (1, 179)")
        if self.rate_hz <= 0:
            raise ScenarioError(f"camera {self.name!r}: {self.rate_hz=} must be > 0")
        if len(self.xyz) != 3 or len(self.look_at) != 3 or len(self.rpy_deg) not in (0, 3):
            raise ScenarioError(f"camera {self.name!r}: xyz and look_at need 3 numbers, "
                                f"rpy_deg 0 or 3 (got {self.xyz=}, {self.look_at=}, {self.rpy_deg=})")


def _default_cameras() -> list[CameraSpec]:
    return [
        CameraSpec(name="front", xyz=[1.0, 0.05, 0.55], look_at=[0.48, -0.05, 0.0]),
        CameraSpec(name="side", xyz=[0.5, 0.72, 0.55], look_at=[0.5, -0.02, 0.0]),
        CameraSpec(name="wrist", parent="panda_hand", xyz=[0.06, 0.0, 0.03],
                   rpy_deg=[0.0, -15.0, -90.0], fov_y_deg=75.0),
    ]


@dataclass
class PhysicsSpec:
    # Plant time step, seconds. 2 ms with SAP gives RTF ~7.7 without cameras (docs/stack_facts.md).
    time_step: float = 0.002
    # SAP near-rigid threshold; 0.1 keeps the fingers from sinking 3-6 mm into grasped objects.
    sap_near_rigid_threshold: float = 0.1
    # Coulomb friction of objects, fingers and surfaces (static = dynamic).
    friction: float = 1.0
    # Point-contact stiffness of objects, N/m. 1e5 simulates ~3x faster than 2e4 under SAP.
    point_stiffness: float = 1.0e5
    # Hunt-Crossley dissipation time scale, s.
    dissipation: float = 0.05

    def __post_init__(self):
        self.validate()

    def validate(self):
        check_numbers(self, "physics.")
        check_range(self, "time_step", 1e-4, 0.01, where="physics.", hint=" s")
        check_range(self, "friction", 0.0, 10.0, where="physics.", lo_open=True)
        check_range(self, "sap_near_rigid_threshold", 0.0, 1.0, where="physics.")
        check_range(self, "point_stiffness", 0.0, 1e9, where="physics.", lo_open=True, hint=" N/m")
        check_range(self, "dissipation", 0.0, 100.0, where="physics.", hint=" s")


@dataclass
class StationScenario:
    """What every task's station shares: robot interface, cameras, physics, rates and variants.

    Each task's scenario subclasses this (SortingScenario, BinPickingScenario, ...) and adds its
    scene's fields; `load_scenario` picks the class from the task name.
    """

    # Task name, selecting the scene builder, expert and success rule (divla_drake/tasks).
    task: str = "sorting"
    # One of the task's settings (e.g. sorting: seen, mixed, cluttered_seen, cluttered_mixed).
    setting: str = "seen"
    # The instruction given to the policy; tasks whose instruction varies per episode leave it
    # empty and put it in the layout.
    instruction: str = ""
    # The robot (divla_drake/robots/rig.py): "panda", one Franka Panda with an 8-D action, or
    # "aloha", the bimanual ViperX pair with a 14-D action.
    robot: str = "panda"
    # ALOHA only: |x| of the two arm bases, which face each other across x = 0 at y = 0.5 (m).
    # gym-aloha's is 0.469; closer bases give the top-down grasps of the ViperX more reach.
    aloha_base_x: float = 0.469
    # Plant and contact settings.
    physics: PhysicsSpec = field(default_factory=PhysicsSpec)
    # Cameras; the policy sees them in this order.
    cameras: list[CameraSpec] = field(default_factory=_default_cameras)
    # View shift (paper appendix, Table 7): with --camera-shift, each camera named here replaces
    # the camera of the same name in `cameras`.
    shifted_cameras: list[CameraSpec] = field(default_factory=list)
    # Visual-generalization variant (paper §4.2): none, distractors, background or lighting.
    visual: VisualSpec = field(default_factory=VisualSpec)
    # What the cameras draw (divla_drake/scene/camera_meshes.py): merged meshes, or Drake's parts.
    render: RenderSpec = field(default_factory=RenderSpec)
    # Time during which objects settle before the policy acts, s.
    settle_time: float = 0.6
    # Episode time limit: base + per_object * number of goal objects, simulated seconds.
    time_limit_base: float = 8.0
    time_limit_per_object: float = 12.0
    # Rate at which the policy is queried, Hz, and action-step period of its chunk, s.
    policy_rate_hz: float = 10.0
    # Period of the Ruckig interpolator's update, s.
    interpolator_period: float = 0.01
    # Fractions of the Franka's velocity, acceleration and jerk limits the interpolator enforces.
    velocity_scale: float = 0.8
    acceleration_scale: float = 0.3
    jerk_scale: float = 0.1
    # Period of the task monitor's update, s.
    monitor_period: float = 0.05

    # The task and settings this scenario class is for; subclasses override.
    TASK = ""
    SETTINGS = ()

    def __post_init__(self):
        self.validate()

    def validate(self):
        # First: NaN and inf compare False, so the range checks below would let them through.
        check_numbers(self)
        if self.TASK and self.task != self.TASK:
            raise ScenarioError(f"{self.task=} is not a {self.TASK} scenario ({type(self).__name__})")
        if self.SETTINGS and self.setting not in self.SETTINGS:
            raise ScenarioError(f"{self.task}: unknown setting {self.setting!r}{nearest(self.setting, self.SETTINGS)}; "
                                f"choose one of {', '.join(self.SETTINGS)}")
        if self.robot not in ROBOTS:
            raise ScenarioError(f"unknown robot {self.robot!r}{nearest(self.robot, ROBOTS)}; "
                                f"choose one of {', '.join(ROBOTS)}")
        if not 0.2 <= self.aloha_base_x <= 0.6:
            raise ScenarioError(f"{self.aloha_base_x=} must be within [0.2, 0.6] m")
        self.physics.validate()
        self.visual.validate()
        self.render.validate()
        for c in list(self.cameras) + list(self.shifted_cameras):
            c.validate()
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ScenarioError(f"camera names must be unique, got {names}")
        for name in ("velocity_scale", "acceleration_scale", "jerk_scale"):
            if not 0 < getattr(self, name) <= 1:
                raise ScenarioError(f"{name}={getattr(self, name)} must be in (0, 1]")
        check_range(self, "policy_rate_hz", 0.0, 1000.0, lo_open=True, hint=" Hz")
        # A zero period never updates the interpolator or the monitor (nothing is ever scored).
        check_range(self, "interpolator_period", 0.0, 0.1, lo_open=True, hint=" s")
        check_range(self, "monitor_period", 0.0, 1.0, lo_open=True, hint=" s")
        check_range(self, "settle_time", 0.0, 60.0, hint=" s")
        check_range(self, "time_limit_base", 0.0, 3600.0, lo_open=True, hint=" s")
        check_range(self, "time_limit_per_object", 0.0, 3600.0, hint=" s")

    def time_limit(self, n_objects: int) -> float:
        return self.settle_time + self.time_limit_base + self.time_limit_per_object * n_objects

    def replace(self, **changes):
        return dataclasses.replace(self, **changes)

    def with_camera_shift(self):
        """The scenario with `shifted_cameras` in place of the cameras of the same names."""
        if not self.shifted_cameras:
            raise ScenarioError(f"{self.task}: the scenario has no shifted_cameras, so --camera-shift "
                                f"has nothing to apply; add shifted_cameras to the scenario file")
        shifted = {c.name: c for c in self.shifted_cameras}
        names = [c.name for c in self.cameras]
        for name in shifted:
            if name not in names:
                raise ScenarioError(f"shifted_cameras: {name!r} is not one of the cameras {names}; "
                                    f"a shifted camera replaces the camera of the same name")
        return self.replace(cameras=[shifted.get(c.name, c) for c in self.cameras])

    def with_visual(self, mode: str):
        """The scenario with visual variant `mode` (none, distractors, background, lighting)."""
        return self.replace(visual=dataclasses.replace(self.visual, mode=mode))


@dataclass
class SortingScenario(StationScenario):
    """The factory-sorting station (paper §4.3)."""

    task: str = "sorting"
    instruction: str = "Sort all items into corresponding areas"
    # Objects on the table per setting [min, max], inclusive.
    n_objects_easy: list[int] = field(default_factory=lambda: [1, 4])
    n_objects_cluttered: list[int] = field(default_factory=lambda: [6, 11])
    # Object placement area on the table, world x and y ranges, metres.
    area_x: list[float] = field(default_factory=lambda: [0.38, 0.66])
    area_y: list[float] = field(default_factory=lambda: [-0.02, 0.32])
    # Cluttered settings sample in this smaller area, so objects touch and overlap.
    clutter_area_x: list[float] = field(default_factory=lambda: [0.42, 0.62])
    clutter_area_y: list[float] = field(default_factory=lambda: [0.04, 0.26])
    # Centre of the sorting box (x, y) and its inner side length, metres; 4 sectors of 2x2.
    box_center: list[float] = field(default_factory=lambda: [0.47, -0.33])
    box_size: float = 0.36
    # Height of the box walls and of the dividers between sectors.
    box_wall_height: float = 0.05
    # Which object the scripted expert picks next: "nearest" (to the gripper) or "highest";
    # empty: "highest" in the cluttered settings (piles come apart from the top), else "nearest".
    expert_order: str = ""
    # Share of the `seen` settings' objects replaced by procedural instances of the same
    # category (divla_drake/scene/variety.py): training data for a category-level encoder.
    # 0 in every evaluation scenario; the unseen instances never appear through it.
    variety: float = 0.0
    # Stand each object's bottom collision boxes on four small feet (scene.shapes.footed), so it
    # rests still instead of rocking on one hopping corner point and sinking 8-15 mm; false is
    # the physics every run before 2026-12-24 used (docs/experiments/contact.md).
    object_feet: bool = True
    # Corrective demonstrations: [lo, hi] metres by which the expert's hover misses each object
    # in the table plane before it corrects on the way down (ScriptedExpert hover_error; the error
    # ticks are never labels). [0, 0]: exact hovers, as in every evaluation scenario.
    expert_hover_error: list[float] = field(default_factory=lambda: [0.0, 0.0])
    # With expert_hover_error: the seeded share of grasps that err (the others hover exactly, so
    # their approaches stay labels); 1: every grasp.
    expert_error_share: float = 1.0

    TASK = "sorting"
    SETTINGS = SORTING_SETTINGS

    def validate(self):
        super().validate()
        for name in ("n_objects_easy", "n_objects_cluttered"):
            lo, hi = getattr(self, name)
            if not 1 <= lo <= hi <= 12:
                raise ScenarioError(f"{name}={[lo, hi]} must satisfy 1 <= min <= max <= 12")
        if self.expert_order not in ("", "nearest", "highest"):
            raise ScenarioError(f"expert_order={self.expert_order!r} must be 'nearest', 'highest' or "
                                "empty (by setting)")
        check_range(self, "variety", 0.0, 1.0)
        lo, hi = self.expert_hover_error
        if not 0.0 <= lo <= hi <= 0.1:
            raise ScenarioError(f"expert_hover_error={self.expert_hover_error} must be [lo, hi] metres with "
                                "0 <= lo <= hi <= 0.1, e.g. [0.015, 0.06]; [0, 0] for exact hovers")
        check_range(self, "expert_error_share", 0.0, 1.0)
        if self.variety > 0 and self.split != "seen":
            raise ScenarioError(f"variety={self.variety} needs a seen setting (seen, cluttered_seen), not "
                                f"{self.setting!r}: procedural instances are training data")
        check_range(self, "box_size", 0.1, 1.0, hint=" m")
        check_range(self, "box_wall_height", 0.0, 0.3, lo_open=True, hint=" m")
        if not self.cluttered:  # the cluttered settings pile objects on purpose
            from divla_drake.objects import library

            # sorting_scene places the easy settings' objects apart, centres anywhere in the area.
            radii = sorted((o.half_extent for o in library(None if self.split == "all" else "seen")),
                           reverse=True)[:self.n_objects_easy[1]]
            check_area_fits(f"area_x={self.area_x}, area_y={self.area_y}", self.area_x, self.area_y, radii, gap=0.015, inset=False)

    @property
    def resolved_expert_order(self) -> str:
        return self.expert_order or ("highest" if self.cluttered else "nearest")

    @property
    def cluttered(self) -> bool:
        return self.setting.startswith("cluttered")

    @property
    def split(self) -> str:
        """Which objects the setting draws from: 'seen' only, or 'all' (seen and unseen)."""
        return "seen" if self.setting in ("seen", "cluttered_seen") else "all"


def _load_yaml_typed(schema, *, filename=None, data=None, child_name=None):
    from pydrake.common.yaml import yaml_load_typed

    try:
        return yaml_load_typed(schema=schema, filename=filename, data=data, child_name=child_name)
    except ScenarioError:
        raise
    except (RuntimeError, ValueError, TypeError, KeyError) as e:
        where = filename or "scenario data"
        msg = " ".join(str(e).split())
        raise ScenarioError(f"{where}: bad scenario field: {msg}. Fix the field name or value "
                            f"(see {schema.__name__} in divla_drake/)") from None


def builtin_scenario_file(task: str) -> Path:
    return Path(str(resources.files("divla_drake.scenarios").joinpath(f"{task}.yaml")))


def load_scenario(task: str = "sorting", *, name: str | None = None,
                  filename: str | Path | None = None) -> StationScenario:
    """Loads scenario `name` (default: the task's name) from `filename` or the built-in file.

    The task's scenario class (divla_drake.tasks) is the YAML schema.
    """
    from divla_drake.tasks import get_task

    schema = get_task(task).scenario_type
    path = Path(filename) if filename is not None else builtin_scenario_file(task)
    raw = read_scenario_file(path)
    keys = [str(k) for k in raw]
    name = name or (keys[0] if filename is not None and keys else task)
    if name not in keys:
        raise ScenarioError(f"{path}: no scenario named {name!r}{nearest(name, keys)}; "
                            f"it has {', '.join(keys)}")
    if not isinstance(raw[name], dict):
        raise ScenarioError(f"{path}: scenario {name!r} must be a mapping of fields (field: value), got "
                            f"{type(raw[name]).__name__} {str(raw[name])[:40]!r}")
    try:
        check_keys(schema, raw[name])
        scenario = _load_yaml_typed(schema, filename=str(path), child_name=name)
        if scenario.task != task:
            raise ScenarioError(f"scenario {name!r} is for task {scenario.task!r}, not {task!r}")
        # yaml_load_typed assigns fields after construction, so __post_init__ saw only defaults.
        scenario.validate()
    except ScenarioError as e:
        msg = str(e)
        raise ScenarioError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
    return scenario


def read_scenario_file(path: Path) -> dict:
    """The raw YAML of a scenario file: a mapping of scenario names, or ScenarioError saying why not."""
    import yaml

    if path.is_dir():
        raise ScenarioError(f"scenario file {str(path)!r} is a directory; pass a YAML file to --scenario-file")
    if not path.is_file():
        raise ScenarioError(f"scenario file {str(path)!r} does not exist; pass an existing YAML "
                            f"file to --scenario-file")
    try:
        raw = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not a text file (not UTF-8); pass a YAML scenario file") from None
    except OSError as e:
        raise ScenarioError(f"{path}: cannot be read ({e.strerror or e}); check its permissions") from None
    except yaml.YAMLError as e:
        raise ScenarioError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from None
    if raw is None:
        raise ScenarioError(f"{path}: the file is empty; it must map scenario names to scenarios "
                            f"(e.g. 'sorting: {{task: sorting}}')")
    if not isinstance(raw, dict):
        raise ScenarioError(f"{path}: the top level is a {type(raw).__name__} ({str(raw)[:40]!r}), not a mapping of scenario "
                            f"names to scenarios (e.g. 'sorting: {{task: sorting}}')")
    return {str(k): v for k, v in raw.items()}

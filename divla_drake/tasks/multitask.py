"""Multi-task learning (paper §4.2, Table 4): five Franka tasks, one setting each.

`python -m divla_drake.eval multitask --task-id K` runs setting K (1-based, SETTINGS order, the
order of the paper's appendix table of demonstrations):

1. select_by_intent: 3-4 household objects; an intent ("I am thirsty...") names one of them
   without saying which; it goes onto the hand-over tray, the others must stay.
2. flip_pot: a pot lies on its side, opening to the left or to the right; it must end upright.
3. cube_in_lidded_box: a box with a closed hinged lid; open the lid, then put the cube inside.
4. cup_on_shelf_plate: a plate lies on one tier of a two-tier shelf; put the cup onto it.
5. cube_in_colored_box: a yellow and a blue box; put the cube into the one the instruction names.

Each episode succeeds or fails as a whole (metric "episodes"). The per-episode facts a policy
must infer from the images (intent target, pot side, tier, named colour) are in TaskScene.info.
Objects, pot, lidded box and shelf are in multitask_scene.py; the expert's lid and pot motions
in systems/multitask_expert.py.
"""

# No `from __future__ import annotations`: yaml_load_typed needs the fields' real types.

from dataclasses import dataclass, field

import numpy as np

from divla_drake.scenario import ScenarioError, StationScenario
from divla_drake.scene.fixtures import add_container, add_panel, place_apart
from divla_drake.scene.layout import Layout, PlacedObject
from divla_drake.scene.table import TABLE_TOP_Z, add_table_and_floor
from divla_drake.tasks.base import Task, TaskScene, layout_goals, rng_for
from divla_drake.tasks.multitask_scene import (
    APPLE,
    CAN,
    CUP,
    MARKER,
    POT,
    POT_BOTTOM_B,
    POT_PIVOT_B,
    RED_CUBE,
    SPONGE,
    TOY_BLOCK,
    add_lidded_box,
    add_multitask_object,
    add_stepped_shelf,
    center_of,
    lid_angle,
    pot_tilt,
    tilt,
)

SETTINGS = ("select_by_intent", "flip_pot", "cube_in_lidded_box", "cup_on_shelf_plate", "cube_in_colored_box")
# Demonstrations per task: the paper's appendix table "Summarization for the number of
# demonstrations and average trajectory length" (tab:task_summary; Table 4 itself lists only
# pre-training data). Its rows sum to 530, while §4.1 speaks of 580 multi-task trajectories.
DEMOS_PER_TASK = {"select_by_intent": 160, "flip_pot": 120, "cube_in_lidded_box": 50,
                  "cup_on_shelf_plate": 100, "cube_in_colored_box": 100}
MAX_TILT = np.deg2rad(25.0)  # "upright": an object's axis within this of world z

# Three intents (paper appendix: "three distinct instructions"), a few wordings each.
INTENTS = {
    "drink": ("I am thirsty, give me something to drink", "I'm thirsty, could you hand me something to drink?",
              "Please give me something to drink"),
    "write": ("I want to write something", "I need to write a note, hand me something to write with",
              "Give me something I can write with"),
    "clean": ("I need to clean the table", "The table is dirty, give me something to wipe it with",
              "Hand me something to clean the table with"),
}
INTENT_CATEGORIES = {"drink": ("cup", "can"), "write": ("marker",), "clean": ("sponge",)}
POT_INSTRUCTIONS = ("Flip the pot upright", "Stand the pot up on its bottom", "Turn the pot so that it stands upright")
LID_INSTRUCTIONS = ("Place the cube inside the box", "Open the box and put the cube inside",
                    "Put the cube into the box with the closed lid")
CUP_INSTRUCTIONS = ("Place the cup onto the plate", "Put the cup on the plate on the shelf",
                    "Set the cup down onto the plate")
COLOR_INSTRUCTIONS = ("Place the cube into the {} box", "Pick up the cube and put it into the {} box",
                      "Put the cube in the {} box")
BOX_RGBA = {"yellow": (0.95, 0.80, 0.12, 1.0), "blue": (0.12, 0.30, 0.85, 1.0)}
TRAY_RGBA = (0.86, 0.86, 0.82, 1.0)
LIDDED_BOX_RGBA = (0.55, 0.38, 0.22, 1.0)
LID_RGBA = (0.66, 0.47, 0.28, 1.0)


@dataclass
class MultitaskScenario(StationScenario):
    """The five multi-task tasks; one setting per task. Positions are world x, y in metres."""

    task: str = "multitask"
    setting: str = "select_by_intent"
    # Empty: every episode's instruction is the layout's.
    instruction: str = ""
    # select_by_intent: where the objects stand, and the hand-over tray (centre, size).
    intent_area_x: list[float] = field(default_factory=lambda: [0.34, 0.66])
    intent_area_y: list[float] = field(default_factory=lambda: [-0.08, 0.32])
    tray_center: list[float] = field(default_factory=lambda: [0.46, -0.27])
    tray_size: list[float] = field(default_factory=lambda: [0.20, 0.18])
    # flip_pot: the lying pot's centre: x range, and |y| range on the side its opening faces
    # (it stands up about 0.1 m toward the other side); yaw noise about +-90 deg.
    pot_x: list[float] = field(default_factory=lambda: [0.44, 0.54])
    pot_abs_y: list[float] = field(default_factory=lambda: [0.03, 0.10])
    pot_yaw_noise_deg: float = 15.0
    # The expert lets go of the pot this far before upright; it falls onto its bottom.
    pot_release_tilt_deg: float = 20.0
    # cube_in_lidded_box: box centre ranges, inner size, wall height; hinge limit, damping
    # (N m s/rad) and how far the expert opens the lid.
    lidded_box_x: list[float] = field(default_factory=lambda: [0.46, 0.52])
    lidded_box_y: list[float] = field(default_factory=lambda: [-0.16, -0.08])
    lidded_box_inner: list[float] = field(default_factory=lambda: [0.12, 0.12])
    lidded_box_wall_height: float = 0.07
    lid_open_limit_deg: float = 110.0
    lid_damping: float = 0.05
    lid_open_deg: float = 104.0
    # Where the cube starts in cube_in_lidded_box: at least the hand's half width (10 cm) from
    # the box, so grasping it never lands the hand on the box.
    cube_area_x: list[float] = field(default_factory=lambda: [0.38, 0.58])
    cube_area_y: list[float] = field(default_factory=lambda: [0.12, 0.28])
    # cup_on_shelf_plate: stepped shelf on the robot's right, lower tier in front, upper tier
    # behind it: each [x_min, x_max, height]; its centre y range and width; the plate's side.
    shelf_lower: list[float] = field(default_factory=lambda: [0.42, 0.55, 0.07])
    shelf_upper: list[float] = field(default_factory=lambda: [0.55, 0.68, 0.16])
    shelf_center_y: list[float] = field(default_factory=lambda: [-0.24, -0.16])
    shelf_width: float = 0.22
    plate_size: float = 0.12
    cup_area_x: list[float] = field(default_factory=lambda: [0.36, 0.58])
    cup_area_y: list[float] = field(default_factory=lambda: [0.06, 0.28])
    # cube_in_colored_box: the two box centres (the colours swap between them per seed), their
    # inner size and wall height (below the hand's underside while it grasps the cube beside
    # them); the cube starts between them.
    left_box_center: list[float] = field(default_factory=lambda: [0.50, 0.21])
    right_box_center: list[float] = field(default_factory=lambda: [0.50, -0.21])
    colored_box_inner: list[float] = field(default_factory=lambda: [0.13, 0.13])
    colored_box_wall_height: float = 0.05
    colored_cube_area_x: list[float] = field(default_factory=lambda: [0.40, 0.58])
    colored_cube_area_y: list[float] = field(default_factory=lambda: [-0.06, 0.06])
    # Episode time limit: StationScenario's base + per object, plus this for the two tasks with
    # a maneuver before (or instead of) the pick-and-place.
    flip_extra_time: float = 4.0
    lid_extra_time: float = 14.0

    TASK = "multitask"
    SETTINGS = SETTINGS

    def validate(self):
        super().validate()
        for name in ("intent_area_x", "intent_area_y", "tray_center", "tray_size", "pot_x", "pot_abs_y",
                     "lidded_box_x", "lidded_box_y", "lidded_box_inner", "cube_area_x", "cube_area_y",
                     "shelf_center_y", "cup_area_x", "cup_area_y", "left_box_center", "right_box_center",
                     "colored_box_inner", "colored_cube_area_x", "colored_cube_area_y"):
            if len(getattr(self, name)) != 2:
                raise ScenarioError(f"{name}={getattr(self, name)} must be two numbers")
        for name in ("shelf_lower", "shelf_upper"):
            x0, x1, h = getattr(self, name)
            if not (x0 < x1 and 0.02 <= h <= 0.3):
                raise ScenarioError(f"{name}={getattr(self, name)} must be [x_min < x_max, height in 0.02..0.3]")
        if not self.shelf_lower[2] < self.shelf_upper[2]:
            raise ScenarioError("shelf_upper must be higher than shelf_lower")
        if not 60.0 <= self.lid_open_deg < self.lid_open_limit_deg <= 135.0:
            raise ScenarioError(f"need 60 <= {self.lid_open_deg=} < {self.lid_open_limit_deg=} <= 135")
        if not 5.0 <= self.pot_release_tilt_deg <= 35.0:
            raise ScenarioError(f"{self.pot_release_tilt_deg=} must be within 5..35 (the pot falls onto "
                                f"its bottom only from below ~40 deg)")

    def time_limit(self, n_objects: int) -> float:
        extra = {"flip_pot": self.flip_extra_time, "cube_in_lidded_box": self.lid_extra_time}.get(self.setting, 0.0)
        return super().time_limit(n_objects) + extra


# -- layouts (pure numpy) -------------------------------------------------------------------------
def _rng(scenario: MultitaskScenario, seed: int, stream: int):
    return rng_for(seed, 0x4D54, SETTINGS.index(scenario.setting), stream)


def episode_facts(scenario: MultitaskScenario, seed: int) -> dict:
    """What varies per episode besides the objects' poses (fixtures, the named goal)."""
    rng = _rng(scenario, seed, 1)
    s = scenario.setting
    pick = int(rng.integers(3))  # which wording of the instruction
    if s == "select_by_intent":
        return {"intent": str(rng.choice(list(INTENTS))), "drink": str(rng.choice(["cup", "can"])),
                "extra": str(rng.choice(["none", "toy_block", "apple"])), "wording": pick}
    if s == "flip_pot":
        return {"pot_side": str(rng.choice(["left", "right"])), "wording": pick}
    if s == "cube_in_lidded_box":
        return {"box_center": [round(float(rng.uniform(*scenario.lidded_box_x)), 4),
                               round(float(rng.uniform(*scenario.lidded_box_y)), 4)], "wording": pick}
    if s == "cup_on_shelf_plate":
        return {"tier": str(rng.choice(["lower", "upper"])),
                "shelf_y": round(float(rng.uniform(*scenario.shelf_center_y)), 4), "wording": pick}
    if s == "cube_in_colored_box":
        return {"named_colour": str(rng.choice(["yellow", "blue"])),
                "yellow_side": str(rng.choice(["left", "right"])), "wording": pick}
    raise ScenarioError(f"multitask: unknown setting {s!r}")


def _placed(specs, poses) -> tuple[PlacedObject, ...]:
    return tuple(PlacedObject(spec, f"{spec.name}_{i}", xyz, yaw)
                 for i, (spec, (xyz, yaw)) in enumerate(zip(specs, poses)))


# Objects at least this tall need more room around them: the hand is 20 cm wide across its
# fingers and its underside is ~4 cm above the TCP, so it would hit them while grasping a low
# neighbour along that line.
TALL = 0.05


def _place_apart(rng, specs, area_x, area_y, *, gap=0.02, tall_gap=0.055, tries=4000):
    """Rejection-samples non-touching footprints, with `tall_gap` next to tall objects; redraws all
    of them when one finds no room (place_apart does not backtrack)."""
    for _ in range(tries):
        placed = []
        for spec in specs:
            r = spec.half_extent
            for _ in range(200):
                xy = np.array([rng.uniform(area_x[0] + r, area_x[1] - r), rng.uniform(area_y[0] + r, area_y[1] - r)])
                if all(np.linalg.norm(xy - q) > r + rq + (tall_gap if max(spec.height, hq) >= TALL else gap)
                       for q, rq, hq in placed):
                    placed.append((xy, r, spec.height))
                    break
            else:
                break
        if len(placed) == len(specs):
            return [((float(xy[0]), float(xy[1]), TABLE_TOP_Z + 0.001), float(rng.uniform(-np.pi, np.pi)))
                    for xy, _, _ in placed]
    raise RuntimeError(f"could not place {[s.name for s in specs]} apart in x {area_x}, y {area_y}; "
                       f"enlarge the area in the scenario")


def sample_layout(scenario: MultitaskScenario, seed: int) -> Layout:
    facts = episode_facts(scenario, seed)
    rng = _rng(scenario, seed, 2)
    s, k = scenario.setting, facts["wording"]
    if s == "select_by_intent":
        specs = [CUP if facts["drink"] == "cup" else CAN, MARKER, SPONGE]
        specs += {"none": [], "toy_block": [TOY_BLOCK], "apple": [APPLE]}[facts["extra"]]
        rng.shuffle(specs)
        poses = _place_apart(rng, specs, scenario.intent_area_x, scenario.intent_area_y)
        goals = tuple("tray" if sp.category in INTENT_CATEGORIES[facts["intent"]] else None for sp in specs)
        return Layout(s, int(seed), _placed(specs, poses), INTENTS[facts["intent"]][k], goals)
    if s == "flip_pot":
        sign = 1.0 if facts["pot_side"] == "left" else -1.0
        noise = np.deg2rad(scenario.pot_yaw_noise_deg)
        xyz = (float(rng.uniform(*scenario.pot_x)), sign * float(rng.uniform(*scenario.pot_abs_y)), TABLE_TOP_Z + 0.001)
        yaw = sign * np.pi / 2 + float(rng.uniform(-noise, noise))
        return Layout(s, int(seed), _placed([POT], [(xyz, yaw)]), POT_INSTRUCTIONS[k], ("upright",))
    if s in ("cube_in_lidded_box", "cube_in_colored_box"):
        ax, ay = ((scenario.cube_area_x, scenario.cube_area_y) if s == "cube_in_lidded_box"
                  else (scenario.colored_cube_area_x, scenario.colored_cube_area_y))
        poses = place_apart(rng, [RED_CUBE], ax, ay, TABLE_TOP_Z)
        if s == "cube_in_lidded_box":
            return Layout(s, int(seed), _placed([RED_CUBE], poses), LID_INSTRUCTIONS[k], ("lidded_box",))
        colour = facts["named_colour"]
        return Layout(s, int(seed), _placed([RED_CUBE], poses), COLOR_INSTRUCTIONS[k].format(colour),
                      (f"{colour}_box",))
    if s == "cup_on_shelf_plate":
        poses = place_apart(rng, [CUP], scenario.cup_area_x, scenario.cup_area_y, TABLE_TOP_Z)
        return Layout(s, int(seed), _placed([CUP], poses), CUP_INSTRUCTIONS[k], ("plate",))
    raise ScenarioError(f"multitask: unknown setting {s!r}")


# -- scenes ---------------------------------------------------------------------------------------
def _target(body, placed, place_xyz, carry_z, place_phrase, **kw):
    from divla_drake.systems.scripted_expert import ExpertTarget

    return ExpertTarget(int(body.index()), placed.spec.grasp_xyz, tuple(float(v) for v in place_xyz), float(carry_z),
                        grab_phrase=f"grabbing the {placed.spec.display}", place_phrase=place_phrase, **kw)


def _pick_and_place(targets, region_at, done_phrase):
    def make_expert(kinematics, **kwargs):
        from divla_drake.systems.scripted_expert import ScriptedExpert

        return ScriptedExpert(kinematics=kinematics, targets=targets, region_at=region_at,
                              done_phrase=done_phrase, **kwargs)
    return make_expert


def build_scene(plant, scenario: MultitaskScenario, layout: Layout, variant=None) -> TaskScene:
    props = add_table_and_floor(plant, scenario, variant)
    facts = episode_facts(scenario, layout.seed)
    info = {k: v for k, v in facts.items() if k != "wording"}
    builder = {"select_by_intent": _intent_scene, "flip_pot": _pot_scene, "cube_in_lidded_box": _lid_scene,
               "cup_on_shelf_plate": _shelf_scene, "cube_in_colored_box": _colored_scene}[scenario.setting]
    return builder(plant, props, scenario, layout, facts, info)


def _intent_scene(plant, props, scenario, layout, facts, info) -> TaskScene:
    tray = add_panel(plant, props, "handover_tray", scenario.tray_center, scenario.tray_size, TRAY_RGBA)
    bodies = [add_multitask_object(plant, placed, scenario) for placed in layout.objects]
    (lo_x, hi_x), (lo_y, hi_y) = tray.bounds()

    def region_at(X_WO):
        # On the tray: base frame just above it, or, for one that fell over (the expert only ever
        # carries objects upright), anywhere low over it.
        p = X_WO.translation()
        top = tray.top + (0.012 if tilt(X_WO) < np.deg2rad(45.0) else 0.12)
        return "tray" if lo_x <= p[0] <= hi_x and lo_y <= p[1] <= hi_y and tray.top - 0.02 <= p[2] <= top else None

    goal = next(i for i, g in enumerate(layout.goals) if g is not None)
    placed = layout.objects[goal]
    info["target"] = placed.spec.name
    # Released 2.5 cm above the tray: it enters the region only once let go.
    z = tray.top + placed.spec.grasp_xyz[2] + 0.025
    target = _target(bodies[goal], placed, (*tray.center, z), z + 0.10,
                     f"handing the {placed.spec.display} over on the tray")

    def make_expert(kinematics, **kwargs):
        from divla_drake.systems.multitask_expert import ManeuverExpert

        # Lifted well clear of the tall can or cup before the transit swings over them.
        return ManeuverExpert(kinematics=kinematics, targets=[target], region_at=region_at, lift_height=0.2,
                              done_phrase=f"the {placed.spec.display} is handed over", **kwargs)

    return TaskScene(bodies=bodies, goals=layout_goals(layout), region_at=region_at, info=info,
                     make_expert=make_expert)


def _pot_scene(plant, props, scenario, layout, facts, info) -> TaskScene:
    (placed,) = layout.objects
    body = add_multitask_object(plant, placed, scenario, true_com=True)
    bottom = np.asarray(POT_BOTTOM_B, float)

    def region_at(X_WB):
        # Upright and standing on the table: the bottom's centre is lower than it is while the
        # expert still holds the pot (tilted ~20 deg on its edge) or lifts it.
        return "upright" if pot_tilt(X_WB) < MAX_TILT and X_WB.multiply(bottom)[2] <= TABLE_TOP_Z + 0.008 else None

    release_tilt = np.deg2rad(scenario.pot_release_tilt_deg)
    side = facts["pot_side"]

    def make_expert(kinematics, **kwargs):
        from divla_drake.systems.multitask_expert import Maneuver, ManeuverExpert

        flip = Maneuver(
            int(body.index()), POT.grasp_xyz, (0.0, 1.0, 0.0), POT_PIVOT_B, (0.0, -1.0, 0.0),
            remaining=lambda X: max(0.0, pot_tilt(X) - release_tilt), done=lambda X: region_at(X) is not None,
            retreat=lambda X: np.array([0.0, 0.0, 0.04]),
            grab_phrase=f"grasping the handle of the pot, its opening faces {side}",
            move_phrase="flipping the pot upright")
        return ManeuverExpert(kinematics=kinematics, maneuvers=[flip], targets=[], region_at=region_at,
                              done_phrase="the pot stands upright", **kwargs)

    return TaskScene(bodies=[body], goals=layout_goals(layout), region_at=region_at, make_expert=make_expert,
                     info=info)


def _lid_scene(plant, props, scenario, layout, facts, info) -> TaskScene:
    box = add_lidded_box(plant, props, scenario, "lidded_box", facts["box_center"], scenario.lidded_box_inner,
                         scenario.lidded_box_wall_height, LIDDED_BOX_RGBA, LID_RGBA,
                         open_limit_deg=scenario.lid_open_limit_deg, damping=scenario.lid_damping)
    bodies = [add_multitask_object(plant, placed, scenario) for placed in layout.objects]
    inside = box.container
    (placed,) = layout.objects
    # Its middle low inside, resting on the floor (upside down or not); on the closed lid it is
    # a lid thickness above the walls.
    z_margin = inside.floor_top + placed.spec.height / 2 + 0.02 - (TABLE_TOP_Z + inside.wall_height)

    def region_at(X_WO):
        return "lidded_box" if inside.contains(center_of(X_WO, placed.spec), z_margin=z_margin) else None

    def initialize(plant, plant_context):
        box.hinge.set_angle(plant_context, 0.0)

    open_to = np.deg2rad(scenario.lid_open_deg)
    # The open lid's top edge; the hand stays above it until it is over the box.
    lid_top = float(box.hinge_z + box.lid_length * np.sin(box.open_limit))
    drop = inside.drop_point(0, height=0.04)
    drop = (inside.center[0], inside.center[1], drop[2])
    # Carried in above the lid (the hand is 20 cm wide across its fingers), then lowered
    # straight down with the fingers closing along the hinge, so the hand's narrow side faces it.
    target = _target(bodies[0], placed, drop, lid_top + 0.10, f"putting the {placed.spec.display} into the box")

    def make_expert(kinematics, **kwargs):
        from divla_drake.systems.multitask_expert import Maneuver, ManeuverExpert

        lid = Maneuver(
            int(box.lid.index()), box.handle_grasp_L(), (0.0, 1.0, 0.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0),
            remaining=lambda X: open_to - lid_angle(X), done=lambda X: lid_angle(X) > np.deg2rad(80.0),
            # Away from the lid along its outer face's normal: it still falls toward its limit.
            retreat=lambda X: 0.06 * X.rotation().matrix()[:, 2],
            grab_phrase="grasping the handle of the lid", move_phrase="opening the lid of the box",
            # Up over the open lid's edge before the arm swings back toward the cube.
            clear_z=lid_top + 0.10, leave_xy=inside.center)
        return ManeuverExpert(kinematics=kinematics, maneuvers=[lid], targets=[target], region_at=region_at,
                              done_phrase=f"the {placed.spec.display} is in the box", **kwargs)

    info["lid_hinge"] = "far edge"
    return TaskScene(bodies=bodies, goals=layout_goals(layout), region_at=region_at, make_expert=make_expert,
                     initialize=initialize, info=info)


def _shelf_scene(plant, props, scenario, layout, facts, info) -> TaskScene:
    tier = facts["tier"]
    shelf = add_stepped_shelf(plant, props, center_y=facts["shelf_y"], width=scenario.shelf_width,
                              lower=scenario.shelf_lower, upper=scenario.shelf_upper, tier=tier,
                              plate_size=scenario.plate_size)
    bodies = [add_multitask_object(plant, placed, scenario) for placed in layout.objects]

    def region_at(X_WO):
        return "plate" if shelf.on_plate(X_WO, max_tilt=MAX_TILT) else None

    (placed,) = layout.objects
    z = shelf.plate_top + placed.spec.grasp_xyz[2] + 0.018
    target = _target(bodies[0], placed, (*shelf.plate_center, z), z + 0.12,
                     f"placing the {placed.spec.display} on the plate on the {tier} tier")
    return TaskScene(bodies=bodies, goals=layout_goals(layout), region_at=region_at, info=info,
                     make_expert=_pick_and_place([target], region_at, f"the {placed.spec.display} is on the plate"))


def _colored_scene(plant, props, scenario, layout, facts, info) -> TaskScene:
    left, right = scenario.left_box_center, scenario.right_box_center
    centers = {"yellow": left, "blue": right} if facts["yellow_side"] == "left" else {"yellow": right, "blue": left}
    boxes = {c: add_container(plant, props, f"{c}_box", centers[c], scenario.colored_box_inner,
                              scenario.colored_box_wall_height, BOX_RGBA[c]) for c in ("yellow", "blue")}
    bodies = [add_multitask_object(plant, placed, scenario) for placed in layout.objects]

    def region_at(X_WO):
        p = X_WO.translation()
        return next((f"{c}_box" for c, b in boxes.items() if b.contains(p)), None)

    colour = facts["named_colour"]
    (placed,) = layout.objects
    drop = boxes[colour].drop_point(0, height=0.06)
    drop = (boxes[colour].center[0], boxes[colour].center[1], drop[2])
    target = _target(bodies[0], placed, drop, drop[2] + 0.06,
                     f"putting the {placed.spec.display} into the {colour} box")
    return TaskScene(bodies=bodies, goals=layout_goals(layout), region_at=region_at, info=info,
                     make_expert=_pick_and_place([target], region_at, f"the cube is in the {colour} box"))


TASK = Task(
    name="multitask", scenario_type=MultitaskScenario, settings=SETTINGS,
    sample_layout=sample_layout, build_scene=build_scene, metric="episodes", train_settings=SETTINGS,
    demo_counts=DEMOS_PER_TASK,
    settings_help={
        "select_by_intent": "task 1: hand over the object an intent names (drink, write, clean); 3-4 objects",
        "flip_pot": "task 2: flip a pot lying on its side (opening left or right) upright",
        "cube_in_lidded_box": "task 3: open a box's hinged lid, put the cube inside",
        "cup_on_shelf_plate": "task 4: put the cup onto the plate on one tier of a two-tier shelf",
        "cube_in_colored_box": "task 5: put the cube into the yellow or the blue box, as named",
    },
)

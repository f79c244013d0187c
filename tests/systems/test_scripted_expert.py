"""ScriptedExpert alone: fixed inputs (FixValue), its periodic update, and what it commands.

No plant and no episode: the object poses are fixed values on the `body_poses` port, so an
object never moves unless the test moves it, and each test runs in well under a second.
"""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageRgba8U

from divla_drake.kinematics import PandaKinematics
from divla_drake.robots.rig import PandaRig
from divla_drake.systems.scripted_expert import (
    CLOSED_WIDTH,
    LIFT_HEIGHT,
    MAX_ATTEMPTS,
    OPEN_WIDTH,
    PREGRASP_HEIGHT,
    ExpertTarget,
    ScriptedExpert,
)

PERIOD = 0.1
CAR = ExpertTarget(1, (0.0, 0.0, 0.0), (0.3, 0.4, 0.12), 0.17, grab_phrase="grabbing the red toy car",
                   place_phrase="placing the red toy car in the toy car sector")
DUCK = ExpertTarget(2, (0.0, 0.0, 0.0), (0.3, -0.4, 0.12), 0.17, grab_phrase="grabbing the yellow duck",
                    place_phrase="placing the yellow duck in the duck sector")
X_CAR = RigidTransform([0.5, 0.1, 0.02])
IN_BOX = 0.35  # y beyond which an object counts as in the goal region


def region_at(X_WO):
    return "box" if X_WO.translation()[1] > IN_BOX else None


@pytest.fixture(scope="module")
def kinematics():
    return PandaKinematics()


def make(kinematics, targets=(CAR,), poses=(X_CAR,), order="highest", start_time=0.0, **kwargs):
    """The expert with its inputs fixed: one camera, the arm at home, the objects at `poses`."""
    rig = PandaRig()
    lower, upper = rig.action_limits()
    system = ScriptedExpert(kinematics=kinematics, targets=list(targets), region_at=region_at, order=order,
                            done_phrase="all items are sorted", camera_names=["front"], state_dim=16,
                            action_lower=lower, action_upper=upper, initial_action=rig.home_action(),
                            period=PERIOD, start_time=start_time, **kwargs)
    ctx = system.CreateDefaultContext()
    system.GetInputPort("front_image").FixValue(ctx, AbstractValue.Make(ImageRgba8U(8, 6)))
    system.GetInputPort("joint_state").FixValue(ctx, np.append(rig.home_action(), np.zeros(8)))
    system.GetInputPort("instruction").FixValue(ctx, AbstractValue.Make("Sort all items"))
    set_poses(system, ctx, poses)
    return system, ctx, rig.home_action()


def set_poses(system, ctx, poses):
    """body_poses indexed by BodyIndex: the world body at 0, then the objects."""
    system.GetInputPort("body_poses").FixValue(ctx, AbstractValue.Make([RigidTransform(), *poses]))


def run(system, ctx, ticks, start=0):
    """Runs periodic updates `start` .. `start + ticks - 1`; returns (actions, reasonings) after each."""
    simulator = Simulator(system, ctx)
    actions, reasonings = [], []
    for k in range(start, start + ticks):
        simulator.AdvanceTo(k * PERIOD + 1e-6)
        actions.append(system.GetOutputPort("action").Eval(ctx).copy())
        reasonings.append(system.GetOutputPort("reasoning").Eval(ctx))
    return np.array(actions), reasonings


def tcp(kinematics, action):
    """World TCP position of an action (the robot base is the world frame here)."""
    return kinematics.fk(action[:7])[:3, 3]


def test_no_direct_feedthrough(kinematics):
    system, _, _ = make(kinematics)
    for i in range(system.num_input_ports()):
        for o in range(system.num_output_ports()):
            assert not system.HasDirectFeedthrough(i, o)


def test_starts_at_the_home_action_and_holds_it_until_start_time(kinematics):
    system, ctx, home = make(kinematics, start_time=0.5)
    np.testing.assert_array_equal(system.GetOutputPort("action").Eval(ctx), home)
    assert system.GetOutputPort("reasoning").Eval(ctx) == ""
    actions, reasonings = run(system, ctx, 5)  # ticks at 0.0 .. 0.4, before start_time
    np.testing.assert_array_equal(actions, np.tile(home, (5, 1)))
    assert reasonings == [""] * 5 and system.adapter_state(ctx).memory is None
    actions, reasonings = run(system, ctx, 1, start=5)
    assert reasonings == ["grabbing the red toy car"]
    assert np.abs(actions[0] - home).max() < 0.05  # the first step of a smooth move away from home


def test_outputs_read_state_only(kinematics):
    system, ctx, home = make(kinematics)
    run(system, ctx, 3)
    action = system.GetOutputPort("action").Eval(ctx).copy()
    set_poses(system, ctx, (RigidTransform([0.4, -0.2, 0.02]),))  # new inputs, no update
    system.GetInputPort("joint_state").FixValue(ctx, np.zeros(16))
    np.testing.assert_array_equal(system.GetOutputPort("action").Eval(ctx), action)
    assert system.GetOutputPort("reasoning").Eval(ctx) == "grabbing the red toy car"
    # The plan lives in the context: a fresh context of the same system starts at home again.
    np.testing.assert_array_equal(system.GetOutputPort("action").Eval(system.CreateDefaultContext()), home)


@pytest.mark.parametrize("order, first", [("highest", CAR), ("nearest", DUCK), ("listed", CAR)])
def test_reasoning_names_the_object_it_goes_for(kinematics, order, first):
    # The car sits higher than the duck; the duck's grasp point is nearer the TCP at home.
    system, ctx, _ = make(kinematics, targets=(CAR, DUCK), order=order,
                          poses=(RigidTransform([0.5, 0.1, 0.03]), RigidTransform([0.32, 0.0, 0.02])))
    actions, reasonings = run(system, ctx, 20)
    assert set(reasonings) == {first.grab_phrase}
    X = RigidTransform([0.5, 0.1, 0.03]) if first is CAR else RigidTransform([0.32, 0.0, 0.02])
    pregrasp = X.translation() + [0, 0, PREGRASP_HEIGHT]
    assert min(np.linalg.norm(tcp(kinematics, a) - pregrasp) for a in actions) < 0.005


def test_approaches_the_pregrasp_pose_then_closes_at_the_object(kinematics):
    system, ctx, home = make(kinematics)
    actions, reasonings = run(system, ctx, 34)
    grasp = X_CAR.translation()
    pregrasp = grasp + [0, 0, PREGRASP_HEIGHT]
    to_pregrasp = [np.linalg.norm(tcp(kinematics, a) - pregrasp) for a in actions]
    reached = int(np.argmax(np.array(to_pregrasp) < 0.005))
    assert to_pregrasp[reached] < 0.005 and 5 < reached < 20  # a smooth approach, not a jump
    assert np.all(np.diff(to_pregrasp[:reached + 1]) <= 1e-6)  # always closer, never away
    assert np.all(actions[:reached + 1, 7] == OPEN_WIDTH)  # the gripper stays open on the way
    closing = int(np.argmax(actions[:, 7] < OPEN_WIDTH))
    assert closing > reached  # it closes only after coming down from the pre-grasp pose
    assert np.linalg.norm(tcp(kinematics, actions[closing]) - grasp) < 0.005
    assert actions[-1, 7] == CLOSED_WIDTH
    assert np.linalg.norm(tcp(kinematics, actions[-1]) - grasp) < 0.005
    assert set(reasonings) == {"grabbing the red toy car"}


def test_a_corrective_approach_hovers_off_then_corrects_to_the_grasp(kinematics):
    system, ctx, _ = make(kinematics, hover_error=(0.04, 0.04), error_seed=7)
    actions, reasonings = run(system, ctx, 60)
    times = system.unlabelled_times()
    grasp = X_CAR.translation()
    # The deliberate error: consecutive ticks from the first of the approach, ending 4 cm off in
    # the table plane and no lower than half the pregrasp height. (The fixed object never lifts,
    # so a retry, with its own error, follows within the 60 ticks.)
    k = np.round(np.array(times) / PERIOD).astype(int)
    k = k[:int(np.argmax(np.diff(k) > 1)) + 1]
    assert k[0] == 0 and np.array_equal(k, np.arange(len(k))) and len(k) >= 6
    assert len(times) > len(k)
    end = tcp(kinematics, actions[k[-1]])
    assert np.hypot(*(end[:2] - grasp[:2])) == pytest.approx(0.04, abs=2e-3)
    assert grasp[2] + 0.5 * PREGRASP_HEIGHT - 1e-3 <= end[2] <= grasp[2] + PREGRASP_HEIGHT + 1e-3
    # Then the labelled correction reaches the grasp point, and the fingers close there.
    closing = int(np.argmax(actions[:, 7] < OPEN_WIDTH - 1e-3))
    assert closing > k[-1]
    np.testing.assert_allclose(tcp(kinematics, actions[closing]), grasp, atol=3e-3)
    assert set(reasonings[:closing]) == {"grabbing the red toy car"}
    # The error is the episode seed's: the same seed repeats it, another moves it.
    again, ctx2, _ = make(kinematics, hover_error=(0.04, 0.04), error_seed=7)
    np.testing.assert_array_equal(run(again, ctx2, 60)[0], actions)
    other, ctx3, _ = make(kinematics, hover_error=(0.04, 0.04), error_seed=8)
    assert np.abs(run(other, ctx3, 60)[0][k[-1]] - actions[k[-1]]).max() > 1e-3


def test_an_error_share_makes_a_seeded_part_of_the_grasps_err(kinematics):
    erred = []
    for seed in range(12):
        system, ctx, _ = make(kinematics, hover_error=(0.04, 0.04), error_share=0.5, error_seed=seed)
        actions, _ = run(system, ctx, 12)
        erred.append(bool(system.unlabelled_times()) and system.unlabelled_times()[0] == 0.0)
    assert 0 < sum(erred) < len(erred)
    system, ctx, _ = make(kinematics, hover_error=(0.04, 0.04), error_share=0.0, error_seed=7)
    run(system, ctx, 30)
    assert system.unlabelled_times() == []


def test_exact_hovers_have_no_unlabelled_ticks_and_a_bad_error_range_is_refused(kinematics):
    system, ctx, _ = make(kinematics)
    run(system, ctx, 30)
    assert system.unlabelled_times() == []
    with pytest.raises(ValueError, match="hover_error"):
        make(kinematics, hover_error=(0.05, 0.01))
    with pytest.raises(ValueError, match="error_share"):
        make(kinematics, hover_error=(0.01, 0.05), error_share=1.5)


def test_a_lifted_object_is_carried_to_its_place(kinematics):
    system, ctx, _ = make(kinematics)
    run(system, ctx, 34)  # approach, descend, close, hold
    actions, _ = run(system, ctx, 10, start=34)  # the lift
    assert tcp(kinematics, actions[-1])[2] > X_CAR.translation()[2] + 0.9 * LIFT_HEIGHT
    # The object came up with the hand: the next subtask places it.
    set_poses(system, ctx, (RigidTransform(X_CAR.translation() + [0, 0, LIFT_HEIGHT]),))
    actions, reasonings = run(system, ctx, 25, start=44)
    opening = int(np.argmax(actions[:, 7] > CLOSED_WIDTH))
    assert opening > 0 and np.all(actions[:opening, 7] == CLOSED_WIDTH)  # carried closed
    assert np.linalg.norm(tcp(kinematics, actions[opening]) - CAR.place_xyz) < 0.005
    assert set(reasonings[:opening + 1]) == {"placing the red toy car in the toy car sector"}
    # Released in its region, it is done with: nothing is left to pick.
    set_poses(system, ctx, (RigidTransform(CAR.place_xyz),))
    _, reasonings = run(system, ctx, 20, start=69)
    assert reasonings[-1] == "all items are sorted"
    assert system.adapter_state(ctx).memory.finished == (True,)


def test_a_grasp_that_does_not_lift_the_object_is_retried_then_given_up(kinematics):
    system, ctx, _ = make(kinematics)  # the object's pose is fixed: every lift slips
    _, reasonings = run(system, ctx, 45)
    memory = system.adapter_state(ctx).memory
    assert memory.attempts == (1,) and memory.finished == (False,)
    assert set(reasonings) == {"grabbing the red toy car"}
    _, reasonings = run(system, ctx, 120, start=45)
    memory = system.adapter_state(ctx).memory
    assert memory.attempts == (MAX_ATTEMPTS,) and memory.finished == (True,)
    assert reasonings[-1] == "all items are sorted"


def test_objects_in_their_region_are_left_alone(kinematics):
    system, ctx, home = make(kinematics, poses=(RigidTransform([0.3, 0.4, 0.05]),))
    actions, reasonings = run(system, ctx, 5)
    assert reasonings == ["all items are sorted"] * 5
    np.testing.assert_array_equal(actions, np.tile(home, (5, 1)))

"""DiVLAPolicySystem: an untrained tiny checkpoint as the policy of the sorting diagram."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from divla_drake.models.divla.policy import DiVLAPolicy
from divla_drake.models.divla.testing import make_untrained_checkpoint
from divla_drake.scenario import SortingScenario
from divla_drake.sorting_scene import sample_layout
from divla_drake.station import action_limits, home_action, make_sorting_diagram
from divla_drake.systems.divla_policy_system import DiVLAPolicySystem


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("ckpt") / "divla_tiny_untrained"
    make_untrained_checkpoint(path)
    return path


def _kwargs(cameras=("front", "side", "wrist")):
    lower, upper = action_limits()
    return dict(camera_names=list(cameras), state_dim=16, action_lower=lower, action_upper=upper,
                initial_action=home_action(), period=0.1)


def test_ports_and_no_direct_feedthrough(checkpoint):
    system = DiVLAPolicySystem.from_checkpoint(checkpoint, **_kwargs())
    names = [system.get_input_port(i).get_name() for i in range(system.num_input_ports())]
    assert names == ["front_image", "side_image", "wrist_image", "joint_state", "instruction"]
    assert [system.get_output_port(i).get_name() for i in range(system.num_output_ports())] == ["reasoning", "action"]
    for i in range(system.num_input_ports()):
        for o in range(system.num_output_ports()):
            assert not system.HasDirectFeedthrough(i, o)


def test_camera_mismatch_is_a_clear_error(checkpoint):
    with pytest.raises(ValueError, match="do not match the checkpoint's"):
        DiVLAPolicySystem.from_checkpoint(checkpoint, **_kwargs(("front", "wrist")))


@pytest.mark.slow
def test_untrained_checkpoint_runs_closed_loop_and_holds_chunks(checkpoint):
    scenario = SortingScenario(setting="seen")
    layout = sample_layout(scenario, 0)
    policy = DiVLAPolicy.from_checkpoint(checkpoint)
    policy.reset(0)
    station = make_sorting_diagram(scenario, layout, policy)
    assert isinstance(station.policy, DiVLAPolicySystem)
    simulator = Simulator(station.diagram)
    context = simulator.get_mutable_context()
    station.initialize(context)
    simulator.Initialize()
    policy_ctx = station.policy.GetMyContextFromRoot(context)
    actions = []
    t = scenario.settle_time
    for _ in range(24):  # 2.4 simulated seconds of closed loop
        t += 0.1
        simulator.AdvanceTo(t)
        actions.append(station.diagram.GetOutputPort("action").Eval(context).copy())
    state = station.policy.adapter_state(policy_ctx)
    n = policy.n_action_steps
    ticks = len(actions) + 1  # updates at settle_time, settle_time + 0.1, ..., t
    assert state.queries == int(np.ceil(ticks / n))  # one query per n executed actions
    assert state.index == (ticks - 1) % n + 1  # position in the held chunk
    lower, upper = action_limits()
    assert all(np.all(np.isfinite(a)) and np.all((a >= lower) & (a <= upper)) for a in actions)
    assert isinstance(station.diagram.GetOutputPort("reasoning").Eval(context), str)
    q = station.diagram.GetOutputPort("joint_state").Eval(context)
    assert np.all(np.isfinite(q))

"""CommandedActionSystem: the action given from outside, sampled at the policy tick only."""

import numpy as np
from pydrake.systems.analysis import Simulator

from divla_drake.systems.commanded_action import CommandedActionSystem

D = 8


def make(start_time=0.0):
    system = CommandedActionSystem(camera_names=["front"], state_dim=2 * D, action_lower=-np.ones(D),
                                   action_upper=np.ones(D), initial_action=np.zeros(D), period=0.1,
                                   start_time=start_time)
    return system, system.CreateDefaultContext()


def test_no_direct_feedthrough():
    system, _ = make()
    for i in range(system.num_input_ports()):
        for o in range(system.num_output_ports()):
            assert not system.HasDirectFeedthrough(i, o)


def test_command_takes_effect_at_the_next_tick_after_start_time():
    system, ctx = make(start_time=0.2)
    action = system.GetOutputPort("action")
    port = system.GetInputPort("commanded_action")
    simulator = Simulator(system, ctx)
    port.FixValue(ctx, np.full(D, 0.5))
    simulator.AdvanceTo(0.15)  # ticks at 0 and 0.1: still settling, the initial action holds
    np.testing.assert_array_equal(action.Eval(ctx), np.zeros(D))
    simulator.AdvanceTo(0.25)
    np.testing.assert_array_equal(action.Eval(ctx), np.full(D, 0.5))
    port.FixValue(ctx, np.full(D, -0.25))
    np.testing.assert_array_equal(action.Eval(ctx), np.full(D, 0.5))  # not before the next tick
    simulator.AdvanceTo(0.35)
    np.testing.assert_array_equal(action.Eval(ctx), np.full(D, -0.25))
    state = system.adapter_state(ctx)
    assert state.queries == 2 and state.reasoning == ""
    port.FixValue(ctx, np.full(D, 3.0))  # the adapter's safety still clips
    simulator.AdvanceTo(0.45)
    np.testing.assert_array_equal(action.Eval(ctx), np.ones(D))
    assert system.adapter_state(ctx).clipped_actions == 1

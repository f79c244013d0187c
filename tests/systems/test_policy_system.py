"""PolicySystem: chunk playback, no direct feedthrough, and the safety of its actions."""

import numpy as np
import pytest
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.sensors import ImageRgba8U

from divla_drake.systems.policy_system import PolicySystem

D = 8
LOWER, UPPER = -np.ones(D), np.ones(D)


class CountingPolicy:
    """Returns chunk k filled with rows k*100 + row/100, so played rows are identifiable."""

    def __init__(self, horizon=16, nan_row=None):
        self.calls, self.horizon, self.nan_row, self.last_obs = 0, horizon, nan_row, None

    def infer(self, obs):
        self.last_obs = obs
        k = self.calls
        self.calls += 1
        chunk = np.tile((0.01 * np.arange(self.horizon) + 0.1 * k)[:, None], (1, D))
        if self.nan_row is not None:
            chunk[self.nan_row, 2] = np.nan
        return {"reasoning": f"thought {k}", "actions": chunk}

    def reset(self, seed):
        self.calls = 0


def make(policy, n_action_steps=4, start_time=0.0):
    system = PolicySystem(policy, n_action_steps=n_action_steps, camera_names=["front", "wrist"], state_dim=16,
                          action_lower=LOWER, action_upper=UPPER, initial_action=np.zeros(D), period=0.1,
                          start_time=start_time)
    ctx = system.CreateDefaultContext()
    for name in ("front", "wrist"):
        img = ImageRgba8U(8, 6)
        img.mutable_data[:] = 100 if name == "front" else 200
        system.GetInputPort(f"{name}_image").FixValue(ctx, AbstractValue.Make(img))
    system.GetInputPort("joint_state").FixValue(ctx, np.arange(16, dtype=float) / 100)
    system.GetInputPort("instruction").FixValue(ctx, AbstractValue.Make("Sort all items"))
    return system, ctx


def tick(system, ctx, t):
    """Runs the system's periodic updates due up to time t (a Simulator over the system alone)."""
    Simulator(system, ctx).AdvanceTo(t + 1e-6)


def test_no_direct_feedthrough():
    system, _ = make(CountingPolicy())
    for i in range(system.num_input_ports()):
        for o in range(system.num_output_ports()):
            assert not system.HasDirectFeedthrough(i, o)


def test_holds_chunk_between_queries():
    policy = CountingPolicy()
    system, ctx = make(policy, n_action_steps=4)
    actions, reasonings = [], []
    for k in range(10):
        tick(system, ctx, 0.1 * k)
        actions.append(system.GetOutputPort("action").Eval(ctx)[0])
        reasonings.append(system.GetOutputPort("reasoning").Eval(ctx))
    # 10 ticks with 4 actions per chunk: queries at ticks 0, 4, 8.
    assert policy.calls == 3
    np.testing.assert_allclose(actions[:4], [0.0, 0.01, 0.02, 0.03])
    np.testing.assert_allclose(actions[4:8], [0.1, 0.11, 0.12, 0.13])
    assert reasonings[3] == "thought 0" and reasonings[4] == "thought 1"
    obs = policy.last_obs
    assert set(obs["images"]) == {"front", "wrist"}
    assert obs["images"]["front"].shape == (6, 8, 3) and obs["images"]["wrist"][0, 0, 0] == 200
    np.testing.assert_allclose(obs["state"], np.arange(8) / 100)
    assert obs["instruction"] == "Sort all items"


def test_waits_until_start_time():
    policy = CountingPolicy()
    system, ctx = make(policy, start_time=0.5)
    system.set_initial_action(ctx, np.full(D, 0.3))
    tick(system, ctx, 0.2)
    assert policy.calls == 0
    np.testing.assert_allclose(system.GetOutputPort("action").Eval(ctx), 0.3)
    tick(system, ctx, 0.5)
    assert policy.calls == 1


def test_nan_is_never_sent_and_is_counted():
    system, ctx = make(CountingPolicy(nan_row=1), n_action_steps=4)
    tick(system, ctx, 0.0)
    first = system.GetOutputPort("action").Eval(ctx).copy()
    tick(system, ctx, 0.1)
    action = system.GetOutputPort("action").Eval(ctx)
    assert np.all(np.isfinite(action))
    assert action[2] == first[2]  # the NaN joint holds its previous target
    assert system.adapter_state(ctx).nan_actions == 1


def test_out_of_range_actions_are_clipped():
    class Wild(CountingPolicy):
        def infer(self, obs):
            return {"reasoning": "", "actions": np.full((16, D), 5.0)}

    system, ctx = make(Wild())
    tick(system, ctx, 0.0)
    np.testing.assert_allclose(system.GetOutputPort("action").Eval(ctx), UPPER)
    assert system.adapter_state(ctx).clipped_actions == 1


def test_bad_chunk_shape_raises():
    class Bad(CountingPolicy):
        def infer(self, obs):
            return {"reasoning": "", "actions": np.zeros((16, 3))}

    system, ctx = make(Bad())
    with pytest.raises(ValueError, match=r"expected \(H>0, 8\)"):
        tick(system, ctx, 0.0)


def test_adapter_state_is_shared_between_contexts_and_never_edited():
    # Drake deep-copies a Python abstract state for every update and context copy; the adapter's
    # state is immutable, so the copy is the object itself, and its chunk is a read-only copy
    # (the policy's own array stays writable).
    import copy

    policy = CountingPolicy()
    returned = []
    infer = policy.infer
    policy.infer = lambda obs: returned.append(infer(obs)) or returned[-1]
    system, ctx = make(policy)
    tick(system, ctx, 0.0)
    state = system.adapter_state(ctx)
    assert copy.deepcopy(state) is state
    assert not state.chunk.flags.writeable and returned[0]["actions"].flags.writeable
    clone = ctx.Clone()
    tick(system, clone, 0.3)  # the clone plays on; the original context keeps its own state
    assert system.adapter_state(clone).index == 4 and system.adapter_state(ctx).index == 1

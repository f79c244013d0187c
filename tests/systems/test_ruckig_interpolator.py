"""Tests for RuckigInterpolator: one system, fixed inputs, dense sampling of its output."""

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator

from divla_drake.systems.ruckig_interpolator import RuckigInterpolator

N = 3
LIMITS = dict(
    q_lower=np.array([-2.0, -1.0, -3.0]),
    q_upper=np.array([2.0, 1.5, 3.0]),
    v_max=np.array([1.0, 2.0, 1.5]),
    a_max=np.array([10.0, 15.0, 8.0]),
    j_max=np.array([500.0, 1000.0, 400.0]),
)
H = 1e-3  # Output sampling step for finite differences.


def make(q0=(0.0,) * N, **kwargs):
    system = RuckigInterpolator(**LIMITS, **kwargs)
    context = system.CreateDefaultContext()
    system.set_initial_position(context, q0)
    target = system.get_input_port(0).FixValue(context, np.asarray(q0, dtype=float))
    return system, context, target


def run(targets, duration, q0=(0.0,) * N, **kwargs):
    """Simulates with `targets(t)` fixed on the input, held between 1 ms samples.

    Returns the sample times (K,) and the desired states (K, 2N).
    """
    system, context, target = make(q0, **kwargs)
    simulator = Simulator(system, context)
    simulator.Initialize()
    times, states = [], []
    for k in range(int(round(duration / H)) + 1):
        t = k * H
        target.GetMutableData().set_value(targets(t))
        simulator.AdvanceTo(t)
        times.append(t)
        states.append(system.get_output_port(0).Eval(context).copy())
    return np.array(times), np.array(states)


def line_stream(start, end, t_end, rate=10.0):
    """A policy streaming targets at `rate` Hz along a line, reaching `end` at t_end."""
    start, end = np.asarray(start, float), np.asarray(end, float)

    def targets(t):
        s = min(np.floor(t * rate + 1e-9) / rate / t_end, 1.0)
        return start + s * (end - start)

    return targets


def assert_within_limits(states):
    p, v = states[:, :N], states[:, N:]
    v_fd = np.diff(p, axis=0) / H
    a_fd = np.diff(v, axis=0) / H
    j_fd = np.diff(v, n=2, axis=0) / H**2
    assert np.all(np.abs(v) <= LIMITS["v_max"] * (1 + 1e-6))
    assert np.all(np.abs(v_fd) <= LIMITS["v_max"] * (1 + 1e-6))
    assert np.all(np.abs(a_fd) <= LIMITS["a_max"] * (1 + 1e-3))
    assert np.all(np.abs(j_fd) <= LIMITS["j_max"] * (1 + 1e-3))
    # The reported velocity is the derivative of the reported position.
    np.testing.assert_allclose(v_fd, 0.5 * (v[1:] + v[:-1]), atol=LIMITS["j_max"].max() * H**2)


def test_reaches_target_at_rest():
    goal = np.array([1.2, -0.7, 2.5])
    times, states = run(lambda t: goal, 4.0)
    np.testing.assert_allclose(states[-1, :N], goal, atol=1e-6)
    np.testing.assert_allclose(states[-1, N:], 0.0, atol=1e-9)
    assert_within_limits(states)


def test_respects_limits_through_jumps_and_streams():
    stream = line_stream([0.0, 0.0, 0.0], [1.5, 1.2, -2.0], t_end=1.5)
    # A stream, then a jump back mid-motion (the new segment starts from a moving state).
    times, states = run(lambda t: stream(t) if t < 1.0 else np.array([-1.5, -0.5, 1.0]), 5.0)
    assert_within_limits(states)
    np.testing.assert_allclose(states[-1, :N], [-1.5, -0.5, 1.0], atol=1e-6)


def test_streamed_line_has_no_stop_and_go():
    end = np.array([0.2, -0.15, 0.1])  # Steps small enough to stop between targets.
    times, states = run(line_stream(np.zeros(N), end, t_end=2.0), 3.5)
    v = states[:, N:]
    nominal = np.abs(end) / 2.0
    moving = (times > 0.4) & (times < 2.0)
    # Velocity feed-forward keeps every joint moving near the nominal speed mid-way.
    assert np.all(np.abs(v[moving]) > 0.9 * nominal)
    assert np.all(np.abs(v[moving]) < 1.1 * nominal)
    np.testing.assert_allclose(states[-1, :N], end, atol=1e-6)
    np.testing.assert_allclose(v[-1], 0.0, atol=1e-9)
    assert_within_limits(states)


def test_streaming_into_a_joint_limit_stays_inside_it():
    # Joint 0 streams at its velocity limit right up to its upper limit.
    end = LIMITS["q_upper"] * np.array([1.0, 0.0, 0.0])
    times, states = run(line_stream(np.zeros(N), end, t_end=2.0), 4.0)
    assert np.all(states[:, 0] <= LIMITS["q_upper"][0] + 1e-9)
    assert_within_limits(states)


def test_no_direct_feedthrough():
    system, _, _ = make()
    assert not system.HasDirectFeedthrough(
        system.GetInputPort("target").get_index(),
        system.GetOutputPort("desired_state").get_index())
    assert not system.HasAnyDirectFeedthrough()


def test_output_reads_state_and_time_only():
    system, context, target = make()
    before = system.get_output_port(0).Eval(context).copy()
    target.GetMutableData().set_value(np.ones(N))  # Not seen until the next update.
    np.testing.assert_array_equal(system.get_output_port(0).Eval(context), before)


@pytest.mark.parametrize("bad, pattern", [
    (np.array([0.0, np.nan, 0.0]), r"target\[1\] = nan is not finite"),
    (np.array([0.0, 0.0, np.inf]), r"target\[2\] = inf is not finite"),
    (np.array([0.0, 1.6, 0.0]), r"target\[1\] = 1\.6 is outside the joint limits \[-1, 1\.5\]"
                                r".*must clip"),
])
def test_bad_target_raises(bad, pattern):
    system, context, target = make()
    target.GetMutableData().set_value(bad)
    simulator = Simulator(system, context)
    with pytest.raises(ValueError, match=pattern):
        simulator.AdvanceTo(0.05)
    with pytest.raises(ValueError, match=pattern):
        system.set_initial_position(system.CreateDefaultContext(), bad)


def test_target_within_rounding_of_a_limit_is_clipped():
    goal = LIMITS["q_upper"] + 1e-9
    times, states = run(lambda t: goal, 4.0)
    np.testing.assert_allclose(states[-1, :N], LIMITS["q_upper"], atol=1e-6)
    assert np.all(states[:, :N] <= LIMITS["q_upper"] + 1e-12)


def test_ruckig_failure_is_a_runtime_error():
    system, context, _ = make()
    x = context.get_discrete_state_vector().value().copy()
    x[0] = np.nan  # A corrupted segment start.
    context.SetDiscreteState(x)
    with pytest.raises(RuntimeError, match="Ruckig rejected the segment"):
        system.get_output_port(0).Eval(context)


def test_constructor_validates_limits():
    with pytest.raises(ValueError, match="q_lower < q_upper"):
        RuckigInterpolator(**{**LIMITS, "q_lower": LIMITS["q_upper"]})
    with pytest.raises(ValueError, match="must be > 0"):
        RuckigInterpolator(**{**LIMITS, "j_max": np.zeros(N)})


def test_deterministic():
    stream = line_stream(np.zeros(N), [1.0, 1.0, -1.0], t_end=1.0)
    _, first = run(stream, 2.0)
    _, second = run(stream, 2.0)
    np.testing.assert_array_equal(first, second)


def test_a_bad_target_after_a_long_hold_still_raises():
    # Repeated targets skip the limit check and the idle updates (memoised on their bytes);
    # a new bad target must still be checked.
    system, context, target = make()
    simulator = Simulator(system, context)
    simulator.AdvanceTo(0.2)  # twenty idle updates at the same target
    target.GetMutableData().set_value(np.array([0.0, 1.6, 0.0]))
    with pytest.raises(ValueError, match=r"target\[1\] = 1\.6 is outside"):
        simulator.AdvanceTo(0.25)


def test_the_same_target_in_another_context_is_tracked_from_that_context():
    # The idle memo is keyed by the state too: a second context at another position with the
    # same target must still move (a memo keyed by the target alone would freeze it).
    system, first, target = make()
    Simulator(system, first).AdvanceTo(0.1)
    second = system.CreateDefaultContext()
    system.set_initial_position(second, [1.0, 1.0, 1.0])
    system.get_input_port(0).FixValue(second, np.zeros(N))
    Simulator(system, second).AdvanceTo(2.0)
    np.testing.assert_allclose(system.get_output_port(0).Eval(second)[:N], np.zeros(N), atol=1e-9)

"""Jerk-limited joint-target interpolation with Ruckig, as a Drake LeafSystem."""

from __future__ import annotations

import atexit
import weakref

import numpy as np
from pydrake.systems.framework import BasicVector, Context, DiscreteValues, LeafSystem
from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

from divla_drake.systems.lifetime import weak_method

# How far beyond a joint limit a target may lie before it is an error rather than rounding
# noise from the policy adapter's own clipping; targets inside this band are clipped.
_LIMIT_TOLERANCE = 1e-6


def checked_joint_targets(q: np.ndarray, lower: np.ndarray, upper: np.ndarray, *, who: str,
                          fix: str) -> np.ndarray:
    """``q`` clipped into [lower, upper] when it is finite and at most ``_LIMIT_TOLERANCE`` outside.

    Otherwise raises a ValueError naming the first bad entry, ``who[i] = value``, the limits and ``fix``.
    """
    if np.all(q >= lower - _LIMIT_TOLERANCE) and np.all(q <= upper + _LIMIT_TOLERANCE):
        return np.minimum(np.maximum(q, lower), upper)  # The fast path; False for NaN too.
    for i in np.flatnonzero(~np.isfinite(q)):
        raise ValueError(f"{who}[{i}] = {q[i]} is not finite; {fix}.")
    bad = (q < lower - _LIMIT_TOLERANCE) | (q > upper + _LIMIT_TOLERANCE)
    i = int(np.flatnonzero(bad)[0])
    raise ValueError(f"{who}[{i}] = {q[i]:.6g} is outside the joint limits [{lower[i]:.6g}, "
                     f"{upper[i]:.6g}]; {fix}.")


class _RuckigHandles:
    """The Ruckig objects of one interpolator, plus the memo of its last trajectory."""

    def __init__(self, n: int):
        self.otg = Ruckig(n)  # No delta_time: offline `calculate` only.
        self.inp = InputParameter(n)
        self.memo_key: bytes | None = None
        self.memo_traj: Trajectory | None = None
        # The last target that passed the limit check, as raw bytes and clipped: a 10 Hz policy
        # holds its target for ten 100 Hz updates, so nine checks in ten repeat the last one.
        self.checked_key: bytes | None = None
        self.checked: np.ndarray | None = None
        # (target, state) bytes of the last update that changed nothing and whose segment ends
        # at rest: the same pair changes nothing again, whatever the time.
        self.idle_key: bytes | None = None


# pydrake keeps Python systems alive until interpreter exit, after which nanobind (ruckig's
# binding library) prints "leaked instance" warnings for every Ruckig object still held.
# Dropping them in an atexit hook keeps those warnings from burying real errors.
_LIVE_HANDLES: weakref.WeakSet[_RuckigHandles] = weakref.WeakSet()


@atexit.register
def _release_ruckig_handles() -> None:
    for handles in list(_LIVE_HANDLES):
        handles.__dict__.clear()


class RuckigInterpolator(LeafSystem):
    """Turns a (possibly jumpy, 10 Hz) joint-position target into a smooth desired state.

    .. pydrake_system::

        name: RuckigInterpolator
        input_ports:
        - target
        output_ports:
        - desired_state

    ``target`` (n) holds joint-position targets. ``desired_state`` (2n) holds positions then
    velocities and stays within the velocity, acceleration and jerk limits.

    The state is one segment: a Ruckig state-to-state trajectory from (p0, v0, a0) at time t0
    toward (p_target, v_target). A periodic discrete update, every ``update_period``, starts a
    new segment from the current sample whenever the target changes. While targets stream in
    (consecutive changes less than ``stream_timeout`` apart), the segment aims at the new target
    with the feed-forward velocity (new - previous target) / (time between changes) and lasts at
    least that time, so a policy streaming a line at 10 Hz is tracked at constant velocity
    instead of stop-and-go. When the stream stops, the segment ends at the last target with that
    velocity; the next update then brakes to rest at the last target (a small overshoot,
    bounded because the feed-forward velocity is clipped so that braking stays inside the joint
    limits).

    The output is computed from the state and the time only (no direct feedthrough): Ruckig's
    offline ``calculate`` (a few µs) plus ``at_time``, memoised per segment.

    Only state-to-state calls are made: intermediate waypoints would call Ruckig's cloud API.
    Call :meth:`set_initial_position` on the context before simulating; the default state is
    at rest at 0 clipped into the joint limits.
    """

    def __init__(self, *, q_lower, q_upper, v_max, a_max, j_max, update_period: float = 0.01,
                 target_tolerance: float = 1e-6, stream_timeout: float = 0.5):
        """Declares the ports and the segment state.

        Args:
            q_lower: (n,) lower joint limits; targets below them raise.
            q_upper: (n,) upper joint limits; targets above them raise.
            v_max: (n,) velocity limits, > 0.
            a_max: (n,) acceleration limits, > 0.
            j_max: (n,) jerk limits, > 0.
            update_period: Seconds between target checks.
            target_tolerance: A target change smaller than this (max-norm) is ignored.
            stream_timeout: Target changes closer together than this count as one stream
                and get velocity feed-forward; a change after a longer pause starts from zero
                target velocity.
        """
        super().__init__()
        limits = [np.asarray(x, dtype=float) for x in (q_lower, q_upper, v_max, a_max, j_max)]
        self._q_lower, self._q_upper, self._v_max, self._a_max, self._j_max = limits
        n = self._q_lower.size
        if any(x.shape != (n,) for x in limits) or n == 0:
            raise ValueError(f"limits must all be (n,) arrays: {[x.shape for x in limits]=}")
        if not np.all(self._q_lower < self._q_upper):
            raise ValueError(f"need q_lower < q_upper: {self._q_lower=}, {self._q_upper=}")
        if not all(np.all(x > 0) for x in limits[2:]):
            raise ValueError(f"v_max, a_max, j_max must be > 0: {limits[2:]=}")
        if update_period <= 0 or target_tolerance <= 0 or stream_timeout <= 0:
            raise ValueError(
                f"{update_period=}, {target_tolerance=}, {stream_timeout=} must be > 0")
        self._n = n
        self._update_period = update_period
        self._target_tolerance = target_tolerance
        self._stream_timeout = stream_timeout

        # The memoised trajectory (keyed by the segment's state values) is a pure function of
        # the state, so it is a cache, not hidden state.
        self._rk = _RuckigHandles(n)
        _LIVE_HANDLES.add(self._rk)
        inp = self._rk.inp
        inp.max_velocity = self._v_max.tolist()
        inp.max_acceleration = self._a_max.tolist()
        inp.max_jerk = self._j_max.tolist()
        inp.target_acceleration = [0.0] * n

        # Layout: p0, v0, a0, p_target, v_target (n each), then t0, t_change, min_duration.
        # t_change is the time of the last target change (-inf: none yet).
        q_rest = np.clip(0.0, self._q_lower, self._q_upper)
        self._state_index = self.DeclareDiscreteState(self._rest_state(q_rest, 0.0))
        self._target_port = self.DeclareVectorInputPort("target", n)
        self.DeclareVectorOutputPort(
            "desired_state", 2 * n, weak_method(self._CalcDesiredState),
            prerequisites_of_calc={self.time_ticket(), self.xd_ticket()})
        self.DeclarePeriodicDiscreteUpdateEvent(update_period, 0.0, self._Update)

    def set_initial_position(self, context: Context, q0) -> None:
        """Sets ``context`` at rest at ``q0`` (n,), with ``q0`` as the current target."""
        q0 = self._checked_target(np.asarray(q0, dtype=float))
        context.SetDiscreteState(self._state_index, self._rest_state(q0, context.get_time()))

    def _rest_state(self, q: np.ndarray, t: float) -> np.ndarray:
        z = np.zeros(self._n)
        return np.concatenate([q, z, z, q, z, [t, -np.inf, 0.0]])

    def _checked_target(self, q: np.ndarray) -> np.ndarray:
        rk = self._rk
        key = q.tobytes()
        if key == rk.checked_key and q.shape == (self._n,):
            return rk.checked
        if q.shape != (self._n,):
            raise ValueError(f"target must have shape ({self._n},), got {q.shape}")
        checked = checked_joint_targets(q, self._q_lower, self._q_upper, who="RuckigInterpolator: target",
                                        fix="the policy adapter must clip its targets to the joint "
                                            "limits and send no NaN")
        checked.flags.writeable = False  # shared by every update that repeats this target
        rk.checked_key, rk.checked = key, checked
        return checked

    def _trajectory(self, x: np.ndarray) -> Trajectory:
        """Returns the segment's Ruckig trajectory (memoised)."""
        n = self._n
        key = x.tobytes()  # t0 and t_change change only with the segment: no extra misses
        rk = self._rk
        if key == rk.memo_key:
            return rk.memo_traj
        inp = rk.inp
        inp.current_position = x[:n].tolist()
        inp.current_velocity = x[n:2 * n].tolist()
        inp.current_acceleration = x[2 * n:3 * n].tolist()
        inp.target_position = x[3 * n:4 * n].tolist()
        inp.target_velocity = x[4 * n:5 * n].tolist()
        inp.minimum_duration = float(x[-1]) if x[-1] > 0 else None
        traj = Trajectory(n)
        try:
            result = rk.otg.calculate(inp, traj)
        except RuckigError as e:
            raise RuntimeError(f"RuckigInterpolator: Ruckig rejected the segment: {e}") from e
        if result not in (Result.Working, Result.Finished):
            raise RuntimeError(f"RuckigInterpolator: Ruckig returned {result} for {inp}")
        rk.memo_key, rk.memo_traj = key, traj
        return traj

    def _sample(self, x: np.ndarray, t: float):
        """Returns (p, v, a) of the segment at time t.

        Before t0 it holds the start (Ruckig would extrapolate backwards); past the segment's
        duration Ruckig continues at the target velocity (zero acceleration).
        """
        p, v, a = self._trajectory(x).at_time(max(t - x[-3], 0.0))
        return np.asarray(p), np.asarray(v), np.asarray(a)

    def _CalcDesiredState(self, context: Context, output: BasicVector) -> None:
        # Runs at every plant step: Ruckig's lists go straight into the output, with none of
        # _sample's array conversions (the same floats; ~1/4 of this call's cost).
        x = context.get_discrete_state_vector().value()
        p, v, _ = self._trajectory(x).at_time(max(context.get_time() - x[-3], 0.0))
        output.set_value(p + v)

    def _feed_forward_velocity(self, target: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Clips the feed-forward velocity v to v_max and to what can stop before the limit.

        If the stream ends at this target, the robot coasts at v for up to one update period T
        before the brake segment starts, then brakes over at most v²/2a + v·a/2j (a
        conservative bound on the jerk-limited stopping distance from zero acceleration).
        """
        a = self._a_max
        b = a / (2.0 * self._j_max) + self._update_period
        room = np.maximum(np.where(v > 0, self._q_upper - target, target - self._q_lower), 0.0)
        v_room = a * (np.sqrt(b * b + 2.0 * room / a) - b)
        return np.sign(v) * np.minimum(np.abs(v), np.minimum(self._v_max, v_room))

    def _Update(self, context: Context, discrete_state: DiscreteValues) -> None:
        n, t = self._n, context.get_time()
        x = context.get_discrete_state_vector().value()
        raw = self._target_port.Eval(context)
        idle_key = raw.tobytes() + x.tobytes()
        if idle_key == self._rk.idle_key:
            return
        target = self._checked_target(raw)
        p_target, v_target, t0, t_change = x[3 * n:4 * n], x[4 * n:5 * n], x[-3], x[-2]
        if np.max(np.abs(target - p_target)) > self._target_tolerance:
            gap = t - t_change
            if 0.0 < gap <= self._stream_timeout:
                v_ff = self._feed_forward_velocity(target, (target - p_target) / gap)
                min_duration = gap  # Arrive when the next streamed target is due.
            else:
                v_ff, min_duration = np.zeros(n), 0.0
            p, v, a = self._sample(x, t)
            x_new = np.concatenate([p, v, a, target, v_ff, [t, t, min_duration]])
        elif np.any(v_target != 0) and t - t0 >= self._trajectory(x).duration - 1e-9:
            # The stream stopped: brake to rest at the last target.
            p, v, a = self._sample(x, t)
            x_new = np.concatenate([p, v, a, p_target, np.zeros(n), [t, t_change, 0.0]])
        else:
            if not np.any(v_target != 0):
                self._rk.idle_key = idle_key
            return
        discrete_state.set_value(self._state_index, x_new)

"""Ramp-down: take the drive from where it is to exactly zero, smoothly.

When the supervisor trips (or a run ends or is stopped) the loop stops using
the controller's command and writes :func:`ramp_step` instead, once per sample,
until the drive rests at exactly 0.  The ramp starts from the last drive
written, x[0], and its velocity, estimated from the last two drives
(``v0 = (x[0] - x[-1]) / T``), so the drive never steps.  In per-sample units
``D = v_max T`` [m] and ``A = a_max T^2`` [m], each sample chooses the step
``d[k+1] = x[k+1] - x[k]`` with::

    |d[k+1] - d[k]| <= A                    (acceleration, always)
    |d[k+1]| <= D                           (velocity, once reachable)

It is the discrete time-optimal (bang-bang) profile: accelerate towards zero,
cruise at ``v_max``, brake at ``a_max``, and land exactly.  From a step d > 0
braking as hard as allowed covers ``S(d) = sum_j max(d - j A, 0)`` (j >= 1)
before the drive rests, and any longer distance can be covered too.  With
``e = -x`` the distance still to go, the largest step that can still stop at 0
solves ``d + S(d) = e``; ``F(d) = d + sign(d) S(|d|)`` is continuous, odd and
strictly increasing (slope n + 1 on ``n A < |d| <= (n + 1) A``), so the step is
``F^-1(e)`` in closed form, then clipped to the acceleration box around d[k]
and to ``+-D``.  On the braking curve the next solution is exactly ``d - A``;
once ``|x| <= A`` it is ``-x`` and ``x + (-x)`` lands on 0.0 exactly, after
which the step is 0 for ever.

A start velocity above ``v_max`` is first braked at ``a_max`` (the velocity
bound is applied only where the acceleration box reaches it); a start moving
away from zero brakes, turns and comes back.

Two implementations: :func:`ramp_step` (numba) and :func:`ramp_step_reference`
(plain Python, same arithmetic); :class:`RampDown` wraps them for the loop.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

# state array: position x[k] [m], last step d[k] = x[k] - x[k-1] [m], done flag
R_POS, R_STEP, R_DONE = range(3)
#: length of the ramp's state array
RAMP_STATE_SIZE = 3
# parameter array: velocity bound per sample D = v_max T [m], acceleration bound A = a_max T^2 [m]
P_VSTEP, P_ASTEP = range(2)
#: length of the ramp's parameter array
RAMP_PARAMS_SIZE = 2


def ramp_params(velocity_mps: float, accel_mps2: float, sample_rate_hz: float) -> np.ndarray:
    """The parameter array of :func:`ramp_step` (layout ``P_*``); not real-time.

    Parameters
    ----------
    velocity_mps
        v_max, largest |drive velocity| of the ramp [m/s].
    accel_mps2
        a_max, largest |drive acceleration| of the ramp [m/s^2].
    sample_rate_hz
        Loop rate fs [Hz], T = 1/fs.

    Raises
    ------
    ValueError
        If any argument is not positive and finite.
    """
    for name, value in (("velocity_mps", velocity_mps), ("accel_mps2", accel_mps2),
                        ("sample_rate_hz", sample_rate_hz)):
        if isinstance(value, bool) or not 0.0 < float(value) < math.inf:
            raise ValueError(f"{name} must be > 0 and finite, not {value!r}")
    period = 1.0 / float(sample_rate_hz)
    params = np.zeros(RAMP_PARAMS_SIZE)
    params[P_VSTEP] = float(velocity_mps) * period
    params[P_ASTEP] = float(accel_mps2) * period * period
    return params


# --------------------------------------------------------------------------- kernels
@njit(cache=True, nogil=True)
def landing_step(distance: float, astep: float) -> float:
    """The step d with ``d + sign(d) S(|d|) = distance``: the largest step from
    which braking at ``astep`` per sample still rests exactly ``distance`` away.

    Real-time: no allocation.

    Parameters
    ----------
    distance
        Signed distance to go, e = 0 - x [m].
    astep
        Acceleration bound per sample, A = a_max T^2 [m], > 0.

    Returns
    -------
    float
        Step [m]; ``distance`` itself when ``|distance| < A``.
    """
    e = abs(distance)
    # n: largest integer with A n (n + 1) / 2 <= e (closed form, then corrected for round-off)
    n = np.floor((math.sqrt(1.0 + 8.0 * (e / astep)) - 1.0) * 0.5)
    if n < 0.0:
        n = 0.0
    while n > 0.0 and astep * n * (n + 1.0) * 0.5 > e:
        n -= 1.0
    while astep * (n + 1.0) * (n + 2.0) * 0.5 <= e:
        n += 1.0
    step = e if n == 0.0 else e / (n + 1.0) + astep * n * 0.5
    return step if distance >= 0.0 else -step


@njit(cache=True, nogil=True)
def ramp_step(state: np.ndarray, params: np.ndarray) -> float:
    """Advance the ramp by one sample and return the drive x[k+1] [m].

    Real-time: no allocation, no I/O, no exceptions; updates ``state`` in place.

    Parameters
    ----------
    state
        float64[RAMP_STATE_SIZE] (``R_POS`` x [m], ``R_STEP`` last step [m],
        ``R_DONE`` 1.0 once the drive rests at exactly 0).
    params
        float64[RAMP_PARAMS_SIZE] from :func:`ramp_params`.

    Returns
    -------
    float
        The drive of this sample [m].
    """
    x = state[R_POS]
    d = state[R_STEP]
    vstep = params[P_VSTEP]
    astep = params[P_ASTEP]
    step = landing_step(-x, astep)
    low = d - astep
    high = d + astep
    if step < low:
        step = low
    elif step > high:
        step = high
    cap = vstep if vstep > low else low
    if step > cap:
        step = cap
    floor = -vstep if -vstep < high else high
    if step < floor:
        step = floor
    x = x + step
    state[R_POS] = x
    state[R_STEP] = step
    state[R_DONE] = 1.0 if (x == 0.0 and step == 0.0) else 0.0
    return x


@njit(cache=True, nogil=True)
def ramp_block(state: np.ndarray, params: np.ndarray, out: np.ndarray) -> None:
    """Step :func:`ramp_step` ``out.shape[0]`` times into the preallocated ``out``."""
    for k in range(out.shape[0]):
        out[k] = ramp_step(state, params)


def landing_step_reference(distance: float, astep: float) -> float:
    """Plain-Python reference of :func:`landing_step`."""
    e = abs(distance)
    n = float(math.floor((math.sqrt(1.0 + 8.0 * (e / astep)) - 1.0) * 0.5))
    n = max(n, 0.0)
    while n > 0.0 and astep * n * (n + 1.0) * 0.5 > e:
        n -= 1.0
    while astep * (n + 1.0) * (n + 2.0) * 0.5 <= e:
        n += 1.0
    step = e if n == 0.0 else e / (n + 1.0) + astep * n * 0.5
    return step if distance >= 0.0 else -step


def ramp_step_reference(state: np.ndarray, params: np.ndarray) -> float:
    """Plain-Python reference of :func:`ramp_step` (same arithmetic, same order)."""
    x, d = float(state[R_POS]), float(state[R_STEP])
    vstep, astep = float(params[P_VSTEP]), float(params[P_ASTEP])
    low, high = d - astep, d + astep
    step = min(max(landing_step_reference(-x, astep), low), high)
    step = min(step, max(vstep, low))
    step = max(step, min(-vstep, high))
    x = x + step
    state[R_POS], state[R_STEP] = x, step
    state[R_DONE] = 1.0 if (x == 0.0 and step == 0.0) else 0.0
    return x


def ramp_start(state: np.ndarray, drive_m: float, velocity_mps: float,
               sample_rate_hz: float) -> None:
    """Start a ramp at drive ``drive_m`` [m] moving at ``velocity_mps`` [m/s].

    Real-time: no allocation but Python floats.  A non-finite drive or velocity
    (never written to a table) is taken as 0.
    """
    x = float(drive_m)
    step = float(velocity_mps) / float(sample_rate_hz)
    state[R_POS] = x if math.isfinite(x) else 0.0
    state[R_STEP] = step if math.isfinite(step) else 0.0
    state[R_DONE] = 1.0 if (state[R_POS] == 0.0 and state[R_STEP] == 0.0) else 0.0


# --------------------------------------------------------------------------- analytic reference
def time_optimal_duration(x0_m: float, v0_mps: float, velocity_mps: float,
                          accel_mps2: float) -> float:
    """Continuous-time minimum time from (x0, v0) to rest at 0 [s].

    With ``|a| <= accel_mps2`` and ``|v| <= velocity_mps`` (a start above the
    velocity bound brakes first).  Not real-time; the tests compare the
    discrete ramp's duration with it.
    """
    x, v, vmax, amax = float(x0_m), float(v0_mps), float(velocity_mps), float(accel_mps2)
    stop_at = x + v * abs(v) / (2.0 * amax)  # where hard braking now would rest
    if stop_at == 0.0:
        return abs(v) / amax
    if stop_at > 0.0:  # mirror: the target then lies in the positive direction
        x, v = -x, -v
    distance = -x  # > 0 towards the target (stop_at < 0)
    if v > vmax:  # brake to vmax, cruise, brake to rest
        return (v - vmax) / amax + (-(x + v * v / (2.0 * amax))) / vmax + vmax / amax
    peak2 = amax * distance + 0.5 * v * v  # peak velocity^2 of accelerate-brake
    peak = math.sqrt(peak2)
    if peak <= vmax:
        return (peak - v) / amax + peak / amax
    cruise = distance - (vmax * vmax - v * v) / (2.0 * amax) - vmax * vmax / (2.0 * amax)
    return (vmax - v) / amax + cruise / vmax + vmax / amax


# --------------------------------------------------------------------------- the loop's object
class RampDown:
    """A ramp-down generator for the loop, with its state.

    Parameters
    ----------
    limits
        A :class:`~nsbc_rt.config.safety.SupervisorLimits`: the stop bounds
        ``ramp_velocity_mps`` [m/s] and ``ramp_accel_mps2`` [m/s^2], and the
        abort bounds ``abort_velocity_mps``, ``abort_accel_mps2``; :meth:`select`
        chooses between them.
    sample_rate_hz
        Loop rate fs [Hz].
    kernel
        ``"numba"`` (compiled, default) or ``"python"`` (reference).

    Raises
    ------
    ValueError
        For a bound or rate that is not positive and finite, or an unknown kernel.
    """

    def __init__(self, limits: Any, sample_rate_hz: float, kernel: str = "numba"):
        if kernel not in ("numba", "python"):
            raise ValueError(f"kernel must be 'numba' or 'python', not {kernel!r}")
        self.sample_rate_hz = float(sample_rate_hz)
        self._bounds = {False: (float(limits.ramp_velocity_mps), float(limits.ramp_accel_mps2)),
                        True: (float(limits.abort_velocity_mps), float(limits.abort_accel_mps2))}
        self._params = {abort: ramp_params(v, a, self.sample_rate_hz)
                        for abort, (v, a) in self._bounds.items()}
        self.velocity_mps, self.accel_mps2 = self._bounds[False]
        self.params = self._params[False].copy()
        self.aborting = False
        self.state = np.zeros(RAMP_STATE_SIZE)
        self.state[R_DONE] = 1.0
        self.kernel = kernel
        self._step = ramp_step if kernel == "numba" else ramp_step_reference

    def select(self, abort: bool) -> None:
        """Ramp with the stop bounds (``ramp_*``) or the abort bounds (``abort_*``).

        Takes effect from the next :meth:`step`, also in the middle of a ramp
        (the ramp goes on from its position and step).  Real-time: copies two
        floats into the parameter array.
        """
        self.aborting = bool(abort)
        np.copyto(self.params, self._params[self.aborting])
        self.velocity_mps, self.accel_mps2 = self._bounds[self.aborting]

    def start(self, drive_m: float, velocity_mps: float) -> None:
        """Begin at the last drive written [m] moving at ``velocity_mps`` [m/s].

        Real-time (see :func:`ramp_start`).
        """
        ramp_start(self.state, drive_m, velocity_mps, self.sample_rate_hz)

    def start_from_drives(self, last_m: float, previous_m: float) -> None:
        """Begin from the last two drives written, x[0] and x[-1] [m] (exact step).

        Real-time: no allocation but Python floats.
        """
        self.start(last_m, 0.0)
        step = float(last_m) - float(previous_m)
        if math.isfinite(step) and self.state[R_POS] == float(last_m):
            self.state[R_STEP] = step
            self.state[R_DONE] = 1.0 if (self.state[R_POS] == 0.0 and step == 0.0) else 0.0

    def step(self) -> float:
        """The drive of this sample [m]; 0.0 for ever once :attr:`done`.

        Real-time: no allocation beyond the returned float.
        """
        return self._step(self.state, self.params)

    @property
    def done(self) -> bool:
        """True once the drive rests at exactly 0 (position and step)."""
        return bool(self.state[R_DONE] != 0.0)

    @property
    def drive_m(self) -> float:
        """The last drive the ramp produced (or started from) [m]."""
        return float(self.state[R_POS])

    def duration_s(self, drive_m: float, velocity_mps: float) -> float:
        """Continuous time-optimal duration from (drive, velocity) with this ramp's bounds [s]."""
        return time_optimal_duration(drive_m, velocity_mps, self.velocity_mps, self.accel_mps2)

    def profile(self, drive_m: float, velocity_mps: float, max_samples: int) -> np.ndarray:
        """The whole ramp from (drive, velocity), up to ``max_samples`` samples (offline).

        Starts the ramp (the state is left at its end); returns the drives
        up to and including the first sample at which it is done.
        """
        self.start(drive_m, velocity_mps)
        out = np.zeros(max_samples)
        for k in range(max_samples):
            out[k] = self.step()
            if self.done:
                return out[: k + 1]
        return out

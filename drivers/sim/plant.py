"""Nonlinear plant simulator: table + sliding mass + N-storey superstructure.

Paper eq 8 and 22-24, generalised to N storeys.  The table (m0, c0, k0) is
driven by ``k0 u(t - tau)`` where ``u`` is the zero-order-held drive; the
sliding mass m1 follows the Karnopp stick-slip model (eq 2-5) with the
velocity-dependent kinematic friction of eq 24; storeys 2..N+1 each have a
damper and a linear or trilinear hysteretic spring (eq 23).

State (relative coordinates), see the ``X_*`` constants:
table displacement/velocity y0, v0; sliding displacement x1 = y1 - y0 and its
velocity; the actuator mode's q, q' (``[plant.table]``, zero when off); per
storey the drift delta_i = y_i - y_{i-1}, its velocity, and the hysteretic
variables z_i1, z_i2.

Delay semantics (identical to the controller's discrete model): with
``tau = (d + theta) T``, over ``[kT, kT + theta T)`` the table sees u[k-d-1]
and over ``[kT + theta T, (k+1) T)`` it sees u[k-d].  Each segment is
integrated with its own equal fixed RK4 substeps, so input switches never
fall inside a substep.  Samples are right limits at t = kT.

The per-sample advance exists once, as plain Python on indexable sequences
(:func:`_advance_impl` and its ``register_jitable`` helpers).  Run on a Python
list of floats it is the reference implementation; compiled by numba
(:data:`advance_numba`) it is the fast kernel.  Both see the same parameter,
state and noise sequences.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.extending import register_jitable

from nsbc_rt.config import SystemParams
from nsbc_rt.drivers.sim.layout import (
    NOISE_ROWS,
    P_ACCEL_NOISE,
    P_DELAY_SAMPLES,
    P_DISP_NOISE,
    P_EPS_V,
    P_FRICTION_ENABLED,
    P_GAMMA,
    P_H_EARLY,
    P_H_LATE,
    P_HIST_LEN,
    P_MODE_ENABLED,
    P_MODE_OMEGA,
    P_MU_MAX,
    P_MU_MIN,
    P_N_STATE,
    P_N_STOREYS,
    P_N_SUB_EARLY,
    P_N_SUB_LATE,
    P_NOISE_ROWS,
    P_OFF_HIST,
    P_OFF_NOISE,
    P_OFF_OUT,
    P_OFF_STATE,
    P_OFF_WORK,
    P_RIGHT_LAG,
    P_SLIDING_MASS,
    P_STATIC_FRICTION,
    P_STICK_MASS,
    P_STOREY0,
    P_STROKE,
    P_TABLE_DAMPING,
    P_TABLE_MASS,
    P_TABLE_STIFFNESS,
    P_WEIGHT,
    R_ACTUATOR_FORCE,
    R_DELAYED_DRIVE,
    R_EFFECTIVE_DRIVE,
    R_FRICTION_COEFF,
    R_SLIDING_DISP,
    R_SLIDING_VEL,
    R_SLIPPING,
    R_STOREY0,
    R_STROKE_HITS,
    R_TABLE_ACCEL_TRUE,
    R_TABLE_DISP_TRUE,
    R_TABLE_VEL,
    RS_DRIFT,
    RS_SHEAR,
    RS_Z1,
    RS_Z2,
    SP_DAMPING,
    SP_K_DRIFT,
    SP_K_Z1,
    SP_K_Z2,
    SP_LIMIT1,
    SP_LIMIT2,
    SP_MASS,
    SP_TRILINEAR,
    STOREY_PARAMS,
    STOREY_REPORTS,
    STOREY_STATES,
    X_ACT_DRIVE,
    X_ACT_RATE,
    X_SLIDING_DISP,
    X_SLIDING_VEL,
    X_STOREY0,
    X_TABLE_DISP,
    X_TABLE_VEL,
    XB_IN_CONTACT,
    XB_NOISE_BASE,
    XB_STROKE_HITS,
    XS_DRIFT,
    XS_DRIFT_VEL,
    XS_Z1,
    XS_Z2,
    buffer_size,
    pack_params,
    report_size,
    split_delay,
)
from nsbc_rt.drivers.sim.settings import PlantConfig
from nsbc_rt.drivers.sim.table_effects import bearing_force, mode_damping, table_drive
from nsbc_rt.errors import ConfigError
from nsbc_rt.hardware.driver import (
    MEAS_SAMPLE,
    MEAS_STATUS,
    MEAS_TABLE_ACCEL,
    MEAS_TABLE_DISP,
    MEASUREMENT_SIZE,
    STATUS_STROKE_LIMIT,
)

# --------------------------------------------------------------------------- the dynamics
# The per-sample advance is written once, on a plain indexable sequence: a
# Python list of floats (the reference) or a float64 array (compiled by numba).
# Everything lives in one buffer ``buf`` -- parameters at 0, then the state,
# drive history, scratch, report and noise sections at the offsets P_OFF_* --
# because numba allocates a small descriptor for every array argument of a
# call from Python; one argument keeps that to one malloc/free pair per call.
# The substep loop, Karnopp logic and RK4 live in one function on purpose:
# numba does not inline large array-taking helpers, and each call would cost
# reference-count traffic 80 times per sample.  The small helpers are inlined.


#: masks a count or offset read from the buffer; the result is provably >= 0, which
#: lets LLVM drop numba's negative-index wraparound on every access (~30 % faster)
_COUNT_MASK = 0x7FFFFFFF


@register_jitable
def _count(buf, key):
    """``buf[key]`` as a non-negative int (a count or an offset).  Real-time: pure arithmetic."""
    return int(buf[key]) & _COUNT_MASK


@register_jitable
def _storey_force(buf, x_off, storey):
    """f_i = c_i d(delta_i)/dt + f_ki, f_ki of eq 23 [N], from the states at ``x_off``.

    Real-time: pure arithmetic.
    """
    p = P_STOREY0 + STOREY_PARAMS * storey
    s = x_off + X_STOREY0 + STOREY_STATES * storey
    return (buf[p + SP_DAMPING] * buf[s + XS_DRIFT_VEL]
            + buf[p + SP_K_DRIFT] * buf[s + XS_DRIFT]
            + buf[p + SP_K_Z1] * buf[s + XS_Z1]
            + buf[p + SP_K_Z2] * buf[s + XS_Z2])


@register_jitable
def _hysteretic_rate(drift_vel, z, limit):
    """dz/dt of eq 23: d(delta)/dt while |z| < Delta in the direction of motion.

    Real-time: pure arithmetic.
    """
    if drift_vel > 0.0:
        return drift_vel if z < limit else 0.0
    if drift_vel < 0.0:
        return drift_vel if z > -limit else 0.0
    return 0.0


@register_jitable
def _clip(buf, index, limit):
    """Clip ``buf[index]`` to [-limit, limit].  Real-time: pure arithmetic."""
    if buf[index] > limit:
        buf[index] = limit
    elif buf[index] < -limit:
        buf[index] = -limit


@register_jitable
def _end_stop(buf, st, n_state):
    """Inelastic end stop at +-stroke; returns True if the table is at a stop.

    The table is clamped and its outward velocity zeroed; the sliding mass
    (or, with a locked interface, the first storey mass) keeps its absolute
    velocity.  Impacts are counted once per contact.  ``st``: state offset.
    Real-time: pure arithmetic.
    """
    stroke = buf[P_STROKE]
    table_disp = buf[st + X_TABLE_DISP]
    if -stroke <= table_disp <= stroke:
        buf[st + n_state + XB_IN_CONTACT] = 0.0
        return False
    side = 1.0 if table_disp > 0.0 else -1.0
    buf[st + X_TABLE_DISP] = side * stroke
    table_vel = buf[st + X_TABLE_VEL]
    if table_vel * side > 0.0:
        buf[st + X_TABLE_VEL] = 0.0
        if buf[P_FRICTION_ENABLED] != 0.0:
            buf[st + X_SLIDING_VEL] += table_vel
        elif buf[P_N_STOREYS] != 0.0:
            buf[st + X_STOREY0 + XS_DRIFT_VEL] += table_vel
    if buf[st + n_state + XB_IN_CONTACT] == 0.0:
        buf[st + n_state + XB_IN_CONTACT] = 1.0
        buf[st + n_state + XB_STROKE_HITS] += 1.0
    return True


def _advance_impl(buf, sample, drive):
    """Store u[sample] = ``drive`` [m], integrate to (sample + 1) T, fill the report.

    ``sample = -1`` only fills the report for sample 0 (used at reset).

    Each substep first decides the Karnopp mode (eq 3) and then takes one RK4
    step with the mode held through its stages.  Stick (sliding mass with the
    table, closed form): (m0 + m1) a0 = k0 u - c0 v0 - k0 y0 + f_2,
    F1 = F_ex = m1 a0 - f_2; it holds iff |x1'| < eps_v and |F_ex| < F_s and
    sets x1' = 0.  Slip with direction s: F1 = -s mu(|x1'|) M g (eq 24),
    m0 a0 = k0 u - c0 v0 - k0 y0 - F1 (eq 8), m1 a1 = F1 + f_2; s = sign(x1')
    outside the stick band, -sign(F_ex) at breakaway.  Storeys (eq 22-23):
    a_i = (f_{i+1} - f_i) / m_i.  Table effects (``[plant.table]``): with the
    actuator mode the table responds to q (q'' = omega_a^2 (u - q) - 2
    zeta_a(F) omega_a q') in place of u, and the bearing force
    -F_b tanh(v0/v_b) acts on the table in both modes.  The measurement at (sample + 1) T is the
    right limit: one more mode decision and derivative, no step.  Its sensor noise is
    row ``(sample + 1 - k_n) % NOISE_ROWS`` of the noise section, k_n the noise origin
    (bookkeeping ``XB_NOISE_BASE``): the noise follows the samples since k_n, not the
    absolute sample.

    Real-time: pure arithmetic on the preallocated buffer, no allocation.
    """
    st = _count(buf, P_OFF_STATE)
    hs = _count(buf, P_OFF_HIST)
    wk = _count(buf, P_OFF_WORK)            # stage state
    n_state = _count(buf, P_N_STATE)
    slope = wk + n_state                    # stage slope
    total = slope + n_state                 # weighted sum of slopes
    ot = _count(buf, P_OFF_OUT)
    n_storeys = _count(buf, P_N_STOREYS)
    hist_len = _count(buf, P_HIST_LEN)
    delay = _count(buf, P_DELAY_SAMPLES)
    table_mass = buf[P_TABLE_MASS]
    c0 = buf[P_TABLE_DAMPING]
    k0 = buf[P_TABLE_STIFFNESS]
    sliding_mass = buf[P_SLIDING_MASS]
    stick_mass = buf[P_STICK_MASS]
    weight = buf[P_WEIGHT]
    mu_max = buf[P_MU_MAX]
    mu_min = buf[P_MU_MIN]
    gamma = buf[P_GAMMA]
    eps_v = buf[P_EPS_V]
    static_friction = buf[P_STATIC_FRICTION]
    locked = buf[P_FRICTION_ENABLED] == 0.0
    mode_on = buf[P_MODE_ENABLED] != 0.0
    omega_a = buf[P_MODE_OMEGA]
    actuator_force = 0.0
    n_early = 0
    n_total = 0
    if sample >= 0:
        buf[hs + sample % hist_len] = drive
        n_early = _count(buf, P_N_SUB_EARLY)
        n_total = n_early + _count(buf, P_N_SUB_LATE)
    drive_early = buf[hs + (sample - delay - 1 + hist_len) % hist_len]    # u[k-d-1]
    drive_late = buf[hs + (sample - delay + hist_len) % hist_len]         # u[k-d]
    drive_right = buf[hs + (sample + 1 - _count(buf, P_RIGHT_LAG) + hist_len) % hist_len]
    stroke_seen = False
    slipping = False
    table_accel = 0.0
    interface_force = 0.0
    for substep in range(n_total + 1):
        measuring = substep == n_total
        if measuring:
            u = drive_right
            step_s = 0.0
        elif substep < n_early:
            u = drive_early
            step_s = buf[P_H_EARLY]
        else:
            u = drive_late
            step_s = buf[P_H_LATE]
        # --- Karnopp mode at the start of the substep (eq 3)
        direction = 0.0
        if locked:
            slipping = False
            buf[st + X_SLIDING_VEL] = 0.0
        elif abs(buf[st + X_SLIDING_VEL]) >= eps_v:
            slipping = True
            direction = 1.0 if buf[st + X_SLIDING_VEL] > 0.0 else -1.0
        else:
            base_shear = _storey_force(buf, st, 0) if n_storeys > 0 else 0.0
            stuck_accel = (k0 * table_drive(buf, st, u) - c0 * buf[st + X_TABLE_VEL]
                           - k0 * buf[st + X_TABLE_DISP] + base_shear
                           + bearing_force(buf, buf[st + X_TABLE_VEL])) / stick_mass
            stuck_force = sliding_mass * stuck_accel - base_shear     # F_ex
            if abs(stuck_force) < static_friction:
                slipping = False
                buf[st + X_SLIDING_VEL] = 0.0
            else:
                slipping = True
                direction = -1.0 if stuck_force >= 0.0 else 1.0
        # --- RK4 with the mode held; the measurement evaluates stage 0 only
        for stage in range(4):
            if stage == 0:
                for i in range(n_state):
                    buf[wk + i] = buf[st + i]
            else:
                fraction = step_s if stage == 3 else 0.5 * step_s
                for i in range(n_state):
                    buf[wk + i] = buf[st + i] + fraction * buf[slope + i]
            # derivative at the stage state into the slope section
            table_vel = buf[wk + X_TABLE_VEL]
            sliding_vel = buf[wk + X_SLIDING_VEL]
            drive_force = (k0 * table_drive(buf, wk, u) - c0 * table_vel
                           - k0 * buf[wk + X_TABLE_DISP])
            if mode_on:
                act_rate = buf[wk + X_ACT_RATE]
                buf[slope + X_ACT_DRIVE] = act_rate
                buf[slope + X_ACT_RATE] = omega_a * (omega_a * (u - buf[wk + X_ACT_DRIVE])
                                                     - 2.0 * mode_damping(buf, drive_force)
                                                     * act_rate)
            else:
                buf[slope + X_ACT_DRIVE] = 0.0
                buf[slope + X_ACT_RATE] = 0.0
            actuator_force = drive_force
            drive_force += bearing_force(buf, table_vel)
            shear_below = _storey_force(buf, wk, 0) if n_storeys > 0 else 0.0
            if slipping:
                mu = mu_min + (mu_max - mu_min) * math.exp(-gamma * abs(sliding_vel))  # eq 24
                interface_force = -direction * mu * weight
                table_accel = (drive_force - interface_force) / table_mass
                sliding_mass_accel = (interface_force + shear_below) / sliding_mass
                buf[slope + X_SLIDING_DISP] = sliding_vel
                buf[slope + X_SLIDING_VEL] = sliding_mass_accel - table_accel
            else:
                table_accel = (drive_force + shear_below) / stick_mass
                sliding_mass_accel = table_accel
                interface_force = sliding_mass * table_accel - shear_below
                buf[slope + X_SLIDING_DISP] = 0.0
                buf[slope + X_SLIDING_VEL] = 0.0
            buf[slope + X_TABLE_DISP] = table_vel
            buf[slope + X_TABLE_VEL] = table_accel
            accel_below = sliding_mass_accel
            for storey in range(n_storeys):
                p = P_STOREY0 + STOREY_PARAMS * storey
                s = X_STOREY0 + STOREY_STATES * storey
                shear_above = 0.0
                if storey + 1 < n_storeys:
                    shear_above = _storey_force(buf, wk, storey + 1)
                storey_accel = (shear_above - shear_below) / buf[p + SP_MASS]
                drift_vel = buf[wk + s + XS_DRIFT_VEL]
                buf[slope + s + XS_DRIFT] = drift_vel
                buf[slope + s + XS_DRIFT_VEL] = storey_accel - accel_below
                if buf[p + SP_TRILINEAR] != 0.0:
                    buf[slope + s + XS_Z1] = _hysteretic_rate(drift_vel, buf[wk + s + XS_Z1],
                                                              buf[p + SP_LIMIT1])
                    buf[slope + s + XS_Z2] = _hysteretic_rate(drift_vel, buf[wk + s + XS_Z2],
                                                              buf[p + SP_LIMIT2])
                else:
                    buf[slope + s + XS_Z1] = 0.0
                    buf[slope + s + XS_Z2] = 0.0
                accel_below = storey_accel
                shear_below = shear_above
            if measuring:
                break
            if stage == 0:
                for i in range(n_state):
                    buf[total + i] = buf[slope + i]
            elif stage == 3:
                for i in range(n_state):
                    buf[total + i] += buf[slope + i]
            else:
                for i in range(n_state):
                    buf[total + i] += 2.0 * buf[slope + i]
        if measuring:
            break
        sixth = step_s / 6.0
        for i in range(n_state):
            buf[st + i] += sixth * buf[total + i]
        # the sliding velocity passed through the stick band: stop it (re-evaluated next step)
        if slipping and direction * buf[st + X_SLIDING_VEL] <= 0.0:
            buf[st + X_SLIDING_VEL] = 0.0
        # eq 23: clip the hysteretic variables at their elastic limits
        for storey in range(n_storeys):
            p = P_STOREY0 + STOREY_PARAMS * storey
            if buf[p + SP_TRILINEAR] != 0.0:
                s = st + X_STOREY0 + STOREY_STATES * storey
                _clip(buf, s + XS_Z1, buf[p + SP_LIMIT1])
                _clip(buf, s + XS_Z2, buf[p + SP_LIMIT2])
        if _end_stop(buf, st, n_state):
            stroke_seen = True

    # --- measurement and report at (sample + 1) T
    measured = sample + 1
    table_disp = buf[st + X_TABLE_DISP]
    in_contact = buf[st + n_state + XB_IN_CONTACT] != 0.0
    if in_contact and table_accel * table_disp > 0.0:
        table_accel = 0.0  # held by the end stop
    noise_origin = int(buf[st + n_state + XB_NOISE_BASE])   # k_n
    row = _count(buf, P_OFF_NOISE) + 2 * ((measured - noise_origin) % _count(buf, P_NOISE_ROWS))
    buf[ot + MEAS_TABLE_ACCEL] = table_accel + buf[P_ACCEL_NOISE] * buf[row]
    buf[ot + MEAS_TABLE_DISP] = table_disp + buf[P_DISP_NOISE] * buf[row + 1]
    buf[ot + MEAS_SAMPLE] = float(measured)
    buf[ot + MEAS_STATUS] = float(STATUS_STROKE_LIMIT) if (stroke_seen or in_contact) else 0.0
    buf[ot + R_TABLE_ACCEL_TRUE] = table_accel
    buf[ot + R_TABLE_DISP_TRUE] = table_disp
    buf[ot + R_TABLE_VEL] = buf[st + X_TABLE_VEL]
    buf[ot + R_DELAYED_DRIVE] = drive_right
    buf[ot + R_SLIDING_DISP] = buf[st + X_SLIDING_DISP]
    buf[ot + R_SLIDING_VEL] = buf[st + X_SLIDING_VEL]
    buf[ot + R_FRICTION_COEFF] = interface_force / weight
    buf[ot + R_SLIPPING] = 1.0 if slipping else 0.0
    buf[ot + R_STROKE_HITS] = buf[st + n_state + XB_STROKE_HITS]
    buf[ot + R_ACTUATOR_FORCE] = actuator_force
    buf[ot + R_EFFECTIVE_DRIVE] = table_drive(buf, st, drive_right)
    for storey in range(n_storeys):
        s = st + X_STOREY0 + STOREY_STATES * storey
        r = ot + R_STOREY0 + STOREY_REPORTS * storey
        buf[r + RS_DRIFT] = buf[s + XS_DRIFT]
        buf[r + RS_SHEAR] = _storey_force(buf, st, storey)
        buf[r + RS_Z1] = buf[s + XS_Z1]
        buf[r + RS_Z2] = buf[s + XS_Z2]


#: compiled kernel ``advance_numba(buf, sample, drive)``; IEEE division semantics
#: (no zero checks: every divisor is a positive parameter)
advance_numba = njit(cache=True, error_model="numpy")(_advance_impl)
#: the plain-Python reference with the same signature (run it on a list of floats)
advance_python = _advance_impl


KERNELS = ("numba", "python")


# --------------------------------------------------------------------------- the plant object
class Plant:
    """The simulated table, its specimen and its sensors, advanced one sample at a time.

    Parameters
    ----------
    system
        Linear parameters of table and specimen (masses, c, k, delay tau).
    plant
        Nonlinear extras: friction, springs, stroke, noise, RK4 substep.
    sample_rate_hz
        fs [Hz]; drives are zero-order held over T = 1/fs.
    kernel
        ``"numba"`` (compiled, the default) or ``"python"`` (reference on floats).

    Attributes
    ----------
    measurement
        View of the report's first ``MEASUREMENT_SIZE`` values (layout ``MEAS_*``)
        for the current sample; updated in place.
    report
        Measurement and true states of the current sample (layout ``R_*``).
    sample_index
        k of the current sample (t = kT).

    Notes
    -----
    Sensor noise: white, ``accel_noise_rms_mps2`` [m/s^2] and ``disp_noise_rms_m`` [m]
    rms, from ``numpy.random.default_rng(seed)`` in blocks of ``NOISE_ROWS`` rows of
    (acceleration, displacement).  It is counted from a noise origin k_n: the reading of
    sample k_n + j takes the noise a plant reset at sample 0 gives its sample j (block
    j // NOISE_ROWS, row j % NOISE_ROWS).  k_n is 0 after :meth:`reset`, and
    :meth:`restart_noise` sets it to the current sample (the driver does at each run
    start), so a run's noise does not depend on how many samples the plant idled
    before it.

    Raises
    ------
    ConfigError
        On inconsistent parameters or an unknown kernel.
    """

    def __init__(self, system: SystemParams, plant: PlantConfig, sample_rate_hz: float,
                 kernel: str = "numba") -> None:
        if kernel not in KERNELS:
            raise ConfigError(f"kernel must be one of {', '.join(KERNELS)}, not {kernel!r}")
        if not sample_rate_hz > 0:
            raise ConfigError(f"sample rate must be > 0 Hz, not {sample_rate_hz!r}")
        self.system = system
        self.config = plant
        self.sample_rate_hz = float(sample_rate_hz)
        self.kernel = kernel
        self.n_storeys = len(system.storeys)
        self.delay_samples, self.delay_fraction = split_delay(
            system.delay_s + plant.table.extra_delay_s, sample_rate_hz)
        params = pack_params(system, plant, sample_rate_hz)
        self.n_state = int(params[P_N_STATE])
        self._n_params = params.size
        self._buf = np.zeros(buffer_size(params))
        self._buf[:params.size] = params
        out, noise = int(params[P_OFF_OUT]), int(params[P_OFF_NOISE])
        self._state_slice = slice(int(params[P_OFF_STATE]), int(params[P_OFF_WORK]))
        self._report_slice = slice(out, out + report_size(self.n_storeys))
        self._noise_slice = slice(noise, noise + 2 * NOISE_ROWS)
        self._noise = self._buf[self._noise_slice]
        self._shadow = np.empty_like(self._buf)  # scratch copy for advance_shadow()
        self.report = self._buf[self._report_slice]
        self.measurement = self.report[:MEASUREMENT_SIZE]
        self._python = kernel == "python"
        self._list: list[float] = []
        self.sample_index = 0
        # the generator once reseeded and its first block drawn, for restart_noise()
        rng = np.random.default_rng(plant.seed)
        self._first_noise = rng.standard_normal(2 * NOISE_ROWS)
        self._after_first_noise = rng.bit_generator.state
        self._noise_origin_index = self._state_slice.start + self.n_state + XB_NOISE_BASE
        self._rng = rng
        if not self._python:  # compile (or load from cache) before the first sample
            advance_numba(self._buf.copy(), 0, 0.0)
        self.reset()

    @property
    def params(self) -> np.ndarray:
        """The packed parameters (layout ``P_*``); a copy."""
        return self._buf[:self._n_params].copy()

    @property
    def state(self) -> np.ndarray:
        """Integrated states then bookkeeping (layout ``X_*``, ``XB_*``); a copy."""
        if self._python:
            return np.array(self._list[self._state_slice])
        return self._buf[self._state_slice].copy()

    def reset(self) -> None:
        """Return to rest at sample 0, clear the drive history and reseed the noise.

        The noise origin k_n is sample 0.  Not real-time.
        """
        self._rng = np.random.default_rng(self.config.seed)
        self._buf[self._n_params:] = 0.0      # the noise origin k_n (XB_NOISE_BASE) too
        self.sample_index = 0
        self._noise_origin = 0
        self._prefilled_for = -1  # the sample whose noise refill compiled_budget() did
        self._rng.standard_normal(out=self._noise)
        if self._python:
            self._list = self._buf.tolist()
            advance_python(self._list, -1, 0.0)
            self._copy_report()
        else:
            advance_numba(self._buf, -1, 0.0)

    def restart_noise(self) -> None:
        """Make the current sample k the noise origin: reseed the noise as :meth:`reset` does.

        The readings of samples k + j, j >= 0, then carry the noise that a plant
        reset at sample 0 gives its sample j, whatever k is; the state and the drive
        history are untouched.  The reading of sample k is delivered again (its true
        values plus row 0 of the new noise), so a run that reads it after this call
        starts from the same reading however long the table idled.  Not per sample,
        but quick enough inside the paced loop: the generator's state after its
        first block, saved at construction, is restored (no new generator) and
        that block copied back, about 3 us.
        """
        sample = self.sample_index
        self._rng.bit_generator.state = self._after_first_noise
        np.copyto(self._noise, self._first_noise)
        self._buf[self._noise_origin_index] = float(sample)
        if self._python:
            self._list[self._noise_origin_index] = float(sample)
            self._list[self._noise_slice] = self._noise.tolist()
        self._noise_origin = sample
        self._prefilled_for = -1
        report, buf = self.report, self._buf
        report[MEAS_TABLE_ACCEL] = report[R_TABLE_ACCEL_TRUE] + buf[P_ACCEL_NOISE] * self._noise[0]
        report[MEAS_TABLE_DISP] = report[R_TABLE_DISP_TRUE] + buf[P_DISP_NOISE] * self._noise[1]
        if self._python:
            first = self._report_slice.start
            for field in (MEAS_TABLE_ACCEL, MEAS_TABLE_DISP):
                self._list[first + field] = float(report[field])

    @property
    def noise_origin(self) -> int:
        """k_n [samples]: the sample whose reading took row 0 of the first noise block."""
        return self._noise_origin

    def _copy_report(self) -> None:
        buf, values = self._buf, self._list
        for i in range(self._report_slice.start, self._report_slice.stop):
            buf[i] = values[i]

    def _refill_noise(self) -> None:
        self._rng.standard_normal(out=self._noise)
        if self._python:
            self._list[self._noise_slice] = self._noise.tolist()

    @property
    def buffer(self) -> np.ndarray:
        """The flat float64 buffer :func:`advance_numba` steps (parameters, state, outputs)."""
        return self._buf

    def compiled_budget(self) -> int:
        """Samples :func:`advance_numba` may step from now on its own.

        If the next sample is one that refills the noise block (every
        ``NOISE_ROWS`` from the noise origin :attr:`noise_origin`), the refill is
        done here first, as :meth:`advance` would do it (same values, same order);
        then the budget runs to the next refill.  Not per sample: between compiled
        stretches.
        """
        sample = self.sample_index
        since = sample - self._noise_origin
        if (since + 1) % NOISE_ROWS == 0:
            if self._prefilled_for != sample:
                self._refill_noise()
                self._prefilled_for = sample
            return NOISE_ROWS
        return NOISE_ROWS - 1 - since % NOISE_ROWS

    def advance_shadow(self, drive_m: float) -> None:
        """Advance a scratch copy of the plant by one sample; the plant is untouched.

        Runs the same kernel on the same data as :meth:`advance` would, so its
        code and data are in the caches for the real call (see
        :meth:`nsbc_rt.hardware.driver.Driver.prewarm`).  Real-time: copies the state
        into a preallocated scratch buffer, no allocation.
        """
        if self._python:
            return  # the reference kernel is for tests, not for timing
        shadow = self._shadow
        np.copyto(shadow, self._buf)
        advance_numba(shadow, self.sample_index, float(drive_m))

    def advance(self, drive_m: float) -> None:
        """Hold u[k] = ``drive_m`` [m] over [kT, (k+1)T) and advance to (k+1)T.

        Afterwards :attr:`measurement` and :attr:`report` describe sample k+1.

        Real-time: no allocation visible to Python with the numba kernel (the
        noise block is refilled in place every ``NOISE_ROWS`` samples from the
        noise origin; numba itself mallocs and frees one small array descriptor
        per call); the Python reference creates float objects only.
        """
        sample = self.sample_index
        if (sample + 1 - self._noise_origin) % NOISE_ROWS == 0 \
                and self._prefilled_for != sample:
            self._refill_noise()
        if self._python:
            advance_python(self._list, sample, float(drive_m))
            self._copy_report()
        else:
            advance_numba(self._buf, sample, float(drive_m))
        self.sample_index = sample + 1

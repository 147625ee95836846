"""Memory layout and parameter packing of the plant simulator's kernel buffer.

The kernel of :mod:`nsbc_rt.drivers.sim.plant` works on one flat float64 buffer:
packed parameters (``P_*``, per storey ``SP_*``), then the integrated state
(``X_*``, ``XS_*``), bookkeeping (``XB_*``), the drive history, scratch, the
per-sample report (``R_*``, ``RS_*``; it starts with the driver's measurement)
and a block of sensor noise.  Design time: packing runs once, before the loop.
"""

from __future__ import annotations

import math

import numpy as np

from nsbc_rt.config import SystemParams
from nsbc_rt.drivers.sim.settings import PlantConfig, StoreySpring
from nsbc_rt.errors import ConfigError
from nsbc_rt.hardware.driver import MEASUREMENT_SIZE

# --------------------------------------------------------------------------- parameter layout
P_TABLE_MASS = 0          # m0 [kg]
P_TABLE_DAMPING = 1       # c0 [N s/m]
P_TABLE_STIFFNESS = 2     # k0 [N/m]
P_SLIDING_MASS = 3        # m1 [kg]
P_STICK_MASS = 4          # m0 + m1 [kg]
P_WEIGHT = 5              # M g, M = m1 + sum m_i [N]
P_MU_MAX = 6              # [-]
P_MU_MIN = 7              # [-]
P_GAMMA = 8               # [s/m]
P_EPS_V = 9               # Karnopp stick band [m/s]
P_STATIC_FRICTION = 10    # F_s = mu_max M g [N]
P_FRICTION_ENABLED = 11   # 1.0: Karnopp interface; 0.0: interface locked (always stick)
P_STROKE = 12             # [m]
P_DELAY_SAMPLES = 13      # d [samples]
P_RIGHT_LAG = 14          # sample k sees u[k - lag] just after kT (d + 1 if theta > 0 else d)
P_HIST_LEN = 15           # length of the drive history ring (d + 2)
P_N_SUB_EARLY = 16        # substeps over [kT, kT + theta T)
P_H_EARLY = 17            # their size [s]
P_N_SUB_LATE = 18         # substeps over [kT + theta T, (k+1) T)
P_H_LATE = 19             # their size [s]
P_N_STOREYS = 20          # N
P_N_STATE = 21            # number of integrated states, 6 + 4 N
P_ACCEL_NOISE = 22        # [m/s^2] rms
P_DISP_NOISE = 23         # [m] rms
P_NOISE_ROWS = 24         # rows of (accel, disp) noise in the noise section
P_OFF_STATE = 25          # offsets of the sections of the kernel buffer (see Plant)
P_OFF_HIST = 26
P_OFF_WORK = 27
P_OFF_OUT = 28
P_OFF_NOISE = 29
# table/actuator effects ([plant.table], docs/TABLE_EFFECTS.md); all zero when off
P_MODE_ENABLED = 30       # 1.0: the actuator mode filters the drive; 0.0: the table sees u
P_MODE_OMEGA = 31         # omega_a = 2 pi f_a of the actuator mode [rad/s]
P_MODE_ZETA_SMALL = 32    # zeta_a at small actuator force [-]
P_MODE_ZETA_LARGE = 33    # zeta_a at large actuator force [-]
P_MODE_FORCE_REF = 34     # F_ref of the damping law [N]
P_BEARING_FRICTION = 35   # F_b: Coulomb friction of the table's bearings [N]
P_BEARING_VEL = 36        # v_b: its tanh smoothing velocity [m/s]
P_STOREY0 = 37            # first storey block
SP_MASS = 0               # m_i [kg]
SP_DAMPING = 1            # c_i [N s/m]
SP_K_DRIFT = 2            # r2 k [N/m]   (eq 23; k for a linear spring)
SP_K_Z1 = 3               # (1 - r1) k [N/m]
SP_K_Z2 = 4               # (r1 - r2) k [N/m]
SP_LIMIT1 = 5             # Delta_1 [m]
SP_LIMIT2 = 6             # Delta_2 [m]
SP_TRILINEAR = 7          # 1.0 trilinear, 0.0 linear (z stays 0)
STOREY_PARAMS = 8

# --------------------------------------------------------------------------- state layout
X_TABLE_DISP = 0          # y0 [m]
X_TABLE_VEL = 1           # v0 [m/s]
X_SLIDING_DISP = 2        # x1 = y1 - y0 [m]
X_SLIDING_VEL = 3         # dx1/dt [m/s]
X_ACT_DRIVE = 4           # q: the drive after the actuator mode [m] (0 when the mode is off)
X_ACT_RATE = 5            # dq/dt [m/s]
X_STOREY0 = 6
XS_DRIFT = 0              # delta_i [m]
XS_DRIFT_VEL = 1          # d delta_i / dt [m/s]
XS_Z1 = 2                 # z_i1 [m]
XS_Z2 = 3                 # z_i2 [m]
STOREY_STATES = 4
# after the n_state integrated states: bookkeeping
XB_STROKE_HITS = 0        # number of end-stop impacts [-]
XB_IN_CONTACT = 1         # 1.0 while the table is held at an end stop
XB_NOISE_BASE = 2         # k_n: the sample whose reading took noise row 0 [samples]
BOOK_STATES = 3

# --------------------------------------------------------------------------- report layout
# report[0:MEASUREMENT_SIZE] is the measurement (layout MEAS_* of nsbc_rt.hardware.driver)
R_TABLE_ACCEL_TRUE = MEASUREMENT_SIZE + 0   # [m/s^2]
R_TABLE_DISP_TRUE = MEASUREMENT_SIZE + 1    # [m]
R_TABLE_VEL = MEASUREMENT_SIZE + 2          # [m/s]
R_DELAYED_DRIVE = MEASUREMENT_SIZE + 3      # drive the table sees just after kT [m]
R_SLIDING_DISP = MEASUREMENT_SIZE + 4       # [m]
R_SLIDING_VEL = MEASUREMENT_SIZE + 5        # [m/s]
R_FRICTION_COEFF = MEASUREMENT_SIZE + 6     # F1 / (M g), signed [-]
R_SLIPPING = MEASUREMENT_SIZE + 7           # 1.0 slip, 0.0 stick
R_STROKE_HITS = MEASUREMENT_SIZE + 8        # cumulative end-stop impacts [-]
R_ACTUATOR_FORCE = MEASUREMENT_SIZE + 9    # k0 q - c0 v0 - k0 y0 (q = u without mode) [N]
R_EFFECTIVE_DRIVE = MEASUREMENT_SIZE + 10   # q, the drive the table responds to [m]
R_STOREY0 = MEASUREMENT_SIZE + 11
RS_DRIFT = 0                                # [m]
RS_SHEAR = 1                                # f_i = c_i d(delta_i)/dt + f_ki [N]
RS_Z1 = 2                                   # [m]
RS_Z2 = 3                                   # [m]
STOREY_REPORTS = 4

#: rows of sensor noise generated per block (refilled in place).  The reading of sample
#: k takes row (k - k_n) % NOISE_ROWS, k_n at ``XB_NOISE_BASE`` (0 after a reset, the
#: run's sample 0 after ``Plant.restart_noise``); every NOISE_ROWS samples from k_n a
#: new block is drawn, so the noise follows k - k_n, not k
NOISE_ROWS = 256


def report_size(n_storeys: int) -> int:
    """Length of the per-sample report array for ``n_storeys`` storeys."""
    return R_STOREY0 + STOREY_REPORTS * n_storeys


def split_delay(delay_s: float, sample_rate_hz: float) -> tuple[int, float]:
    """Split the delay tau into whole samples d and a fraction theta.

    ``tau = (d + theta) T`` with integer d >= 0 and 0 <= theta < 1; if
    ``tau fs`` is within 1e-9 of an integer, theta = 0.

    Raises
    ------
    ConfigError
        If tau is not positive (the plant needs tau > 0: a sample's
        right-limit drive must already be written).
    """
    samples = delay_s * sample_rate_hz
    nearest = round(samples)
    if abs(samples - nearest) < 1e-9:
        whole, frac = int(nearest), 0.0
    else:
        whole = math.floor(samples)
        frac = samples - whole
    if whole == 0 and frac == 0.0:
        raise ConfigError(f"the plant delay must be > 0 s, not {delay_s!r}", key="system.delay_s")
    return whole, frac


def _substeps(duration_s: float, substep_s: float) -> tuple[int, float]:
    if duration_s <= 0.0:
        return 0, 0.0
    count = max(1, math.ceil(duration_s / substep_s - 1e-9))
    return count, duration_s / count


def pack_params(system: SystemParams, plant: PlantConfig, sample_rate_hz: float) -> np.ndarray:
    """Pack the physical and numerical parameters into the float64 layout ``P_*``.

    Not real-time.

    Raises
    ------
    ConfigError
        If the plant's springs do not match the system's storeys or the delay
        is not positive.
    """
    storeys = system.storeys
    springs: tuple[StoreySpring, ...] = plant.springs or tuple(StoreySpring() for _ in storeys)
    if len(springs) != len(storeys):
        raise ConfigError(f"plant lists {len(springs)} storey springs for {len(storeys)} "
                          "storeys", key="plant.storey")
    period = 1.0 / sample_rate_hz
    table = plant.table
    # extra actuator delay adds to the table's pure delay tau
    whole, frac = split_delay(system.delay_s + table.extra_delay_s, sample_rate_hz)
    n_early, h_early = _substeps(frac * period, plant.substep_s)
    n_late, h_late = _substeps((1.0 - frac) * period, plant.substep_s)
    friction = plant.friction
    weight = system.specimen_mass_kg * friction.gravity_mps2
    params = np.zeros(P_STOREY0 + STOREY_PARAMS * len(storeys))
    params[P_TABLE_MASS] = system.table_mass_kg
    params[P_TABLE_DAMPING] = system.table_damping_Ns_per_m
    params[P_TABLE_STIFFNESS] = system.table_stiffness_N_per_m
    params[P_SLIDING_MASS] = system.sliding_mass_kg
    params[P_STICK_MASS] = system.table_mass_kg + system.sliding_mass_kg
    params[P_WEIGHT] = weight
    params[P_MU_MAX] = friction.mu_max
    params[P_MU_MIN] = friction.mu_min
    params[P_GAMMA] = friction.gamma_s_per_m
    params[P_EPS_V] = friction.eps_v_mps
    params[P_STATIC_FRICTION] = friction.mu_max * weight
    params[P_FRICTION_ENABLED] = 1.0 if friction.enabled else 0.0
    params[P_STROKE] = plant.stroke_m
    params[P_DELAY_SAMPLES] = whole
    params[P_RIGHT_LAG] = whole + 1 if frac > 0.0 else whole
    params[P_HIST_LEN] = whole + 2
    params[P_N_SUB_EARLY] = n_early
    params[P_H_EARLY] = h_early
    params[P_N_SUB_LATE] = n_late
    params[P_H_LATE] = h_late
    params[P_N_STOREYS] = len(storeys)
    params[P_N_STATE] = X_STOREY0 + STOREY_STATES * len(storeys)
    params[P_ACCEL_NOISE] = plant.accel_noise_rms_mps2
    params[P_DISP_NOISE] = plant.disp_noise_rms_m
    params[P_NOISE_ROWS] = NOISE_ROWS
    if table.mode_enabled:
        params[P_MODE_ENABLED] = 1.0
        params[P_MODE_OMEGA] = 2.0 * math.pi * table.mode_freq_hz
        params[P_MODE_ZETA_SMALL] = table.mode_damping_small
        params[P_MODE_ZETA_LARGE] = table.mode_damping_large
        params[P_MODE_FORCE_REF] = table.mode_force_ref_N
    params[P_BEARING_FRICTION] = table.bearing_friction_N
    params[P_BEARING_VEL] = table.bearing_smoothing_mps
    for index, (storey, spring) in enumerate(zip(storeys, springs, strict=True)):
        base = P_STOREY0 + STOREY_PARAMS * index
        k = storey.stiffness_N_per_m
        params[base + SP_MASS] = storey.mass_kg
        params[base + SP_DAMPING] = storey.damping_Ns_per_m
        if spring.kind == "trilinear":
            r1, r2 = spring.stiffness_ratios
            params[base + SP_K_DRIFT] = r2 * k
            params[base + SP_K_Z1] = (1.0 - r1) * k
            params[base + SP_K_Z2] = (r1 - r2) * k
            params[base + SP_LIMIT1], params[base + SP_LIMIT2] = spring.elastic_limits_m
            params[base + SP_TRILINEAR] = 1.0
        else:
            params[base + SP_K_DRIFT] = k
            params[base + SP_LIMIT1] = params[base + SP_LIMIT2] = math.inf
    # sections of the kernel buffer, after the parameters
    n_state = int(params[P_N_STATE])
    params[P_OFF_STATE] = params.size
    params[P_OFF_HIST] = params[P_OFF_STATE] + n_state + BOOK_STATES
    params[P_OFF_WORK] = params[P_OFF_HIST] + params[P_HIST_LEN]
    params[P_OFF_OUT] = params[P_OFF_WORK] + 3 * n_state
    params[P_OFF_NOISE] = params[P_OFF_OUT] + report_size(len(storeys))
    return params


def buffer_size(params: np.ndarray) -> int:
    """Length of the kernel buffer (parameters + all sections) for packed ``params``."""
    return int(params[P_OFF_NOISE]) + 2 * NOISE_ROWS

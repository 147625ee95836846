"""Design of the discrete NSBC controller (paper eq 11, 13-15) as SOS filters.

Design time only.  The result, :class:`ControllerDesign`, is a set of
second-order-section filters and a few gains that
:class:`nsbc_rt.rt.controller.NsbcController` steps once per sample.

What is built, for a linear model ``G0d = num/den`` (den monic, relative
degree 2) and ``G0a = s^2 G0d``:

* **Feedforward** ``u_r = K_r r = r_acc / G0a`` (eq 15).  ``1/G0a`` has a
  double pole at s = 0, so it is never discretised as such.  Instead
  ``1/G0d = den/num`` is split by polynomial division into
  ``q2 s^2 + q1 s + q0 + R(s)/num(s)`` and applied to the reference prepared
  before the run: ``u_r = q2 r_acc + q1 r_vel + q0 r_disp + (R/num) r_disp``.
  The remainder ``R/num`` is strictly proper and stable (its poles are the
  model's zeros), discretised with Tustin.  Nothing integrates open loop.
* **Nonlinear-signal feedback** ``K_sigma = -F_sigma/G0a`` (eq 15) with
  ``F_sigma`` the analog Butterworth band-pass
  ``butter(order, 2 pi [f1, f2], 'bandpass', analog=True)`` whose numerator is
  ``k s^order``.  The ``s^2`` of ``1/G0a`` is cancelled analytically in
  zero-pole-gain form (two of the filter's zeros at s = 0 against the double
  pole) before the bilinear transform, giving
  ``K_sigma = -k_F s^(order-2) den(s) / (prod(s - p_F) num(s))``.
* **Model acceleration** ``y_bar = G0a e^{-tau_bar s} u``, discretised with a
  zero-order hold (the drive is held between samples) including a fractional
  part of the delay (modified z-transform), so that on a linear plant the
  nonlinear signal ``sigma = y - y_bar`` is at round-off.
* **Optional error feedback** ``K_e = g F_sigma / G0a`` on ``e = r_acc - y``.
* **Open loop** (mode ``"open_loop"``, for identification): the drive is the
  reference displacement, ``u = r_disp`` (q0 = 1, no remainder, K_sigma = 0,
  no K_e); the model acceleration and sigma are still computed, for the log.

Sample timing: the sensor sample k is taken at t = kT as the right limit, the
drive u[k] written right after it and held until (k+1)T; the table sees it
after the pure delay tau.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.signal

from nsbc_rt.config import CONTROLLER_MODES, OPEN_LOOP_MODE, Config
from nsbc_rt.control.models import LinearModel, build_model, check_invertible
from nsbc_rt.errors import ModelError

#: tolerance below which a delay in samples is treated as an integer
DELAY_ROUND_TOL = 1e-9

#: the modes :func:`design_controller` accepts: the run controllers and identification
DESIGN_MODES = (*CONTROLLER_MODES, OPEN_LOOP_MODE)


@dataclass(frozen=True)
class ControllerDesign:
    """A discrete NSBC controller, ready to be stepped.

    Attributes
    ----------
    mode
        ``"ibc"`` (K_sigma = 0), ``"nsbc"`` or ``"open_loop"`` (drive = r_disp).
    model
        The linear model it inverts.
    sample_rate_hz
        Loop rate [Hz].
    q_acc, q_vel, q_disp
        Polynomial part of 1/G0d acting on reference accel/vel/disp [s^2, s, 1].
    feedforward_sos
        Tustin SOS of the remainder R/num acting on reference displacement.
    model_sos
        ZOH SOS of G0a (drive [m] -> table acceleration [m/s^2]).
    model_delay_samples
        Integer delay of the drive before ``model_sos`` [samples] (>= 1).
    sigma_sos
        Tustin SOS of K_sigma (sigma [m/s^2] -> drive [m]); all-zero in IBC.
    error_sos
        Tustin SOS of K_e; ``None`` without error feedback.
    filter_band_hz, filter_order
        F_sigma's band [Hz] and Butterworth order.
    error_feedback_gain
        g of K_e = g F_sigma / G0a.
    """

    mode: str
    model: LinearModel
    sample_rate_hz: float
    q_acc: float
    q_vel: float
    q_disp: float
    feedforward_sos: np.ndarray
    model_sos: np.ndarray
    model_delay_samples: int
    sigma_sos: np.ndarray
    error_sos: np.ndarray | None
    filter_band_hz: tuple[float, float]
    filter_order: int
    error_feedback_gain: float
    notes: dict = field(default_factory=dict)


# --------------------------------------------------------------------------- pieces
def bandpass_analog_zpk(band_hz: tuple[float, float], order: int = 2
                        ) -> tuple[np.ndarray, np.ndarray, float]:
    """Analog Butterworth band-pass F_sigma(s) in zero-pole-gain form.

    Parameters
    ----------
    band_hz
        Pass band (f1, f2) [Hz].
    order
        Order N handed to ``scipy.signal.butter`` (2N poles, N zeros at s = 0).

    Returns
    -------
    zeros, poles, gain
        Zeros [rad/s] (``order`` of them, all at 0), poles [rad/s], gain.
    """
    zeros, poles, gain = scipy.signal.butter(
        order, [2 * math.pi * band_hz[0], 2 * math.pi * band_hz[1]],
        btype="bandpass", analog=True, output="zpk")
    if zeros.size != order or np.any(zeros != 0):  # pragma: no cover - scipy's documented form
        raise ModelError("scipy's analog band-pass no longer has its zeros at s = 0")
    return np.zeros(order), np.asarray(poles, dtype=complex), float(gain)


def split_inverse(model: LinearModel) -> tuple[float, float, float, np.ndarray]:
    """Split ``1/G0d = den/num`` into ``q2 s^2 + q1 s + q0 + R(s)/num(s)``.

    Returns
    -------
    q2, q1, q0, remainder
        The polynomial part and the remainder numerator R (deg R < deg num).
    """
    quotient, remainder = np.polydiv(model.den, model.num)
    if quotient.size != 3:  # pragma: no cover - check_invertible ensures relative degree 2
        raise ModelError(f"model {model.name!r}: 1/G0d must have a quadratic polynomial part")
    q2, q1, q0 = (float(v) for v in quotient)
    return q2, q1, q0, np.atleast_1d(remainder)


def _roots(poly: np.ndarray) -> np.ndarray:
    poly = np.atleast_1d(poly)
    return np.roots(poly) if poly.size > 1 else np.zeros(0, dtype=complex)


def _tustin_sos(zeros: np.ndarray, poles: np.ndarray, gain: float,
                sample_rate_hz: float) -> np.ndarray:
    """Bilinear transform of an analog zpk and conversion to SOS."""
    zd, pd, kd = scipy.signal.bilinear_zpk(zeros, poles, gain, sample_rate_hz)
    return scipy.signal.zpk2sos(zd, pd, kd)


def feedforward_remainder_sos(remainder: np.ndarray, model: LinearModel,
                              sample_rate_hz: float) -> np.ndarray:
    """Tustin SOS of the strictly proper remainder ``R(s)/num(s)`` of 1/G0d."""
    remainder = np.trim_zeros(np.atleast_1d(remainder), "f")
    if remainder.size == 0 or not np.any(remainder):
        return np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
    zeros = _roots(remainder)
    poles = model.zeros
    gain = float(remainder[0] / model.num[0])
    return _tustin_sos(zeros, poles, gain, sample_rate_hz)


def sigma_feedback_zpk(model: LinearModel, band_hz: tuple[float, float], order: int
                       ) -> tuple[np.ndarray, np.ndarray, float]:
    """Analog zpk of ``F_sigma / G0a`` with the s^2 cancelled analytically.

    ``F_sigma = k_F s^order / prod(s - p_F)`` and ``1/G0a = den / (s^2 num)``,
    so ``F_sigma/G0a = k_F s^(order-2) den / (prod(s - p_F) num)``.

    Raises
    ------
    ModelError
        If ``order < 2``: the filter would not cancel the double pole at s = 0.
    """
    if order < 2:
        raise ModelError(f"F_sigma order {order} < 2 cannot cancel the double pole of 1/G0a "
                         "at s = 0")
    _, filter_poles, filter_gain = bandpass_analog_zpk(band_hz, order)
    zeros = np.concatenate([_roots(model.den), np.zeros(order - 2)])
    poles = np.concatenate([filter_poles, model.zeros])
    gain = filter_gain * float(model.den[0] / model.num[0])
    return zeros, poles, gain


def zoh_accel_model(model: LinearModel, sample_rate_hz: float) -> tuple[np.ndarray, int]:
    """ZOH discretisation of ``G0a(s) e^{-tau_bar s}`` as SOS plus an integer delay.

    The delay ``tau_bar = (d + theta) T`` is split into whole samples d and a
    fraction theta.  With the drive held over [kT, (k+1)T), the state over one
    period sees u[k-d-1] for theta*T and then u[k-d] (modified z-transform):
    ``x[k+1] = Phi x[k] + Gamma_1 u[k-d-1] + Gamma_0 u[k-d]``, and the output at
    t = kT (right limit) is ``C x[k] + D u[k-d-1]`` (theta > 0) or
    ``C x[k] + D u[k-d]`` (theta = 0).  The poles are exactly ``exp(p T)``; the
    zeros are eigenvalues computed relative to z = 1 (see the comments), and
    the exact zero at z = 1 that G0a(0) = 0 implies is imposed.  The result
    matches a direct state-space ZOH simulation to ~1e-12 relative (tested).

    Returns
    -------
    sos, delay_samples
        SOS of the rational part and the integer delay (>= 1) before it.

    Raises
    ------
    ModelError
        If the model delay is shorter than allows a causal loop (tau_bar <= 0).
    """
    period = 1.0 / sample_rate_hz
    delay = model.delay_s * sample_rate_hz
    if not delay > 0:
        raise ModelError(f"model {model.name!r}: delay must be > 0 (the drive written at "
                         "sample k cannot reach the sensor read at sample k)")
    whole = round(delay)
    if abs(delay - whole) < DELAY_ROUND_TOL:
        d_int, theta = int(whole), 0.0
    else:
        d_int, theta = int(math.floor(delay)), float(delay - math.floor(delay))

    num_a = np.polymul([1.0, 0.0, 0.0], model.num)
    A, B, C, D = scipy.signal.tf2ss(num_a, model.den)
    n = A.shape[0]

    def psi(t: float) -> np.ndarray:
        # integral_0^t e^{A eta} d eta via the block-matrix exponential
        block = np.zeros((2 * n, 2 * n))
        block[:n, :n] = A * t
        block[:n, n:] = np.eye(n) * t
        return scipy.linalg.expm(block)[:n, n:]

    # With theta > 0 the output at kT sees v[k-1] = u[k-d-1] through D, so
    # H(z) = z^-1 H'(z) with H' = (Phi, Gamma_1 + Phi Gamma_0, C, C Gamma_0 + D);
    # with theta = 0, H = (Phi, Gamma(T), C, D).  H' has a non-zero feedthrough
    # D', so its zeros are eig(Phi - B' C / D') and its gain is D'.
    # Everything is kept relative to z = 1: the model's double zero at s = 0
    # maps to two zeros near z = 1, ill-conditioned if taken from Phi itself;
    # Phi - I = A psi(T) has no cancellation.
    Phi_minus_I = A @ psi(period)
    Phi = Phi_minus_I + np.eye(n)
    if theta == 0.0:
        B_prime = psi(period) @ B
        D_prime = float(D[0, 0])
        extra_delay = 0
    else:
        gamma0 = psi((1.0 - theta) * period) @ B
        gamma1 = scipy.linalg.expm(A * (1.0 - theta) * period) @ (psi(theta * period) @ B)
        B_prime = gamma1 + Phi @ gamma0
        D_prime = float((C @ gamma0)[0, 0] + D[0, 0])
        extra_delay = 1
    if D_prime == 0.0:  # pragma: no cover - G0a is biproper, D' = k0/m_total > 0
        raise ModelError(f"model {model.name!r}: discrete model has no feedthrough")
    zeros = 1.0 + np.linalg.eigvals(Phi_minus_I - B_prime @ C / D_prime)
    # G0a(0) = 0 makes H'(1) = 0 exactly: snap the zero nearest z = 1 onto it
    nearest = int(np.argmin(np.abs(zeros - 1.0)))
    zeros[nearest] = 1.0
    poles = np.exp(model.poles * period)
    sos = scipy.signal.zpk2sos(zeros, poles, D_prime)
    return sos, d_int + extra_delay


def design_controller(model: LinearModel, sample_rate_hz: float, mode: str = "nsbc",
                      filter_band_hz: tuple[float, float] = (0.2, 20.0),
                      filter_order: int = 2, error_feedback_gain: float = 0.0
                      ) -> ControllerDesign:
    """Design the discrete controller of eq 14-15 for ``model``.

    Parameters
    ----------
    model
        Linear model (checked: minimum phase, relative degree 2).
    sample_rate_hz
        Loop rate [Hz].
    mode
        ``"nsbc"``, ``"ibc"`` (K_sigma = 0) or ``"open_loop"`` (drive =
        reference displacement: q0 = 1, no other term; for identification).
    filter_band_hz, filter_order
        F_sigma: Butterworth band-pass band [Hz] and order.
    error_feedback_gain
        g of the optional error feedback K_e = g F_sigma / G0a (0: none).

    Raises
    ------
    ModelError
        If the model cannot be inverted or the filter is impossible at this rate.
    """
    if mode not in DESIGN_MODES:
        raise ModelError(f"controller mode must be one of {', '.join(DESIGN_MODES)}, "
                         f"not {mode!r}")
    check_invertible(model)
    nyquist = sample_rate_hz / 2.0
    if not 0 < filter_band_hz[0] < filter_band_hz[1] < nyquist:
        raise ModelError(f"F_sigma band {filter_band_hz} Hz must satisfy 0 < f1 < f2 < "
                         f"Nyquist ({nyquist} Hz)")
    q2, q1, q0, remainder = split_inverse(model)
    feedforward_sos = feedforward_remainder_sos(remainder, model, sample_rate_hz)
    model_sos, model_delay = zoh_accel_model(model, sample_rate_hz)
    zeros, poles, gain = sigma_feedback_zpk(model, filter_band_hz, filter_order)
    # K_sigma = -F_sigma / G0a
    sigma_sos = _tustin_sos(zeros, poles, -gain, sample_rate_hz)
    sigma_pole_radius = float(np.max(np.abs(scipy.signal.sos2zpk(sigma_sos)[1])))
    if mode in ("ibc", OPEN_LOOP_MODE):
        sigma_sos = sigma_sos.copy()
        sigma_sos[:, :3] = 0.0
    if mode == OPEN_LOOP_MODE:  # u = r_disp: the feedforward is the identity on displacement
        q2, q1, q0 = 0.0, 0.0, 1.0
        feedforward_sos = np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
        error_feedback_gain = 0.0
    error_sos = None
    if error_feedback_gain > 0:
        error_sos = _tustin_sos(zeros, poles, error_feedback_gain * gain, sample_rate_hz)
    return ControllerDesign(
        mode=mode,
        model=model,
        sample_rate_hz=float(sample_rate_hz),
        q_acc=q2,
        q_vel=q1,
        q_disp=q0,
        feedforward_sos=feedforward_sos,
        model_sos=model_sos,
        model_delay_samples=model_delay,
        sigma_sos=sigma_sos,
        error_sos=error_sos,
        filter_band_hz=(float(filter_band_hz[0]), float(filter_band_hz[1])),
        filter_order=int(filter_order),
        error_feedback_gain=float(error_feedback_gain),
        notes={"sigma_max_pole_radius": sigma_pole_radius},
    )


def design_from_config(config: Config, mode: str, model_name: str) -> ControllerDesign:
    """Design the controller ``mode`` for the model ``model_name`` of ``config``.

    Raises
    ------
    ConfigError
        If the config has no such model.
    ModelError
        If the model cannot be inverted or the filter is impossible.
    """
    return design_controller(
        build_model(config.model(model_name)), config.sample_rate_hz, mode,
        filter_band_hz=config.controller.filter_band_hz,
        filter_order=config.controller.filter_order,
        error_feedback_gain=config.controller.error_feedback_gain)

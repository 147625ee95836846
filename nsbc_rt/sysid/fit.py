"""Fits of a measured FRF (design time): physical parameters and a rational G0d.

Both fits compare a model with the H1 estimate as the loop measured it: the
drive held between samples (zero-order hold), the displacement read at
t = kT, and the pure delay tau.  :func:`sampled_frf` gives that response of a
continuous G0d exactly (the modified z-transform, as in
:func:`nsbc_rt.control.design.zoh_accel_model`).

(a) :func:`fit_physical`: c0, k0 and each storey's c_i, k_i (and optionally
    tau) of the stick-state model (eq 20-21, built by
    :func:`~nsbc_rt.control.models.stick_state_g0d`) given the known masses,
    by nonlinear least squares (``scipy.optimize.least_squares``, on the
    logarithms of the parameters) on the complex FRF.
(b) :func:`fit_rational`: ``G0d = N(s)/D(s)`` of chosen orders by
    Sanathanan-Koerner iterations (Sanathanan & Koerner, IEEE TAC 8(1), 1963):
    the linearised error ``N - H D`` is weighted by ``1/|D_prev|`` and solved
    as linear least squares until D stops changing.  The delay and the
    zero-order hold are divided out of the data first (:func:`hold_and_delay`;
    the aliasing this neglects is below 1e-3 relative up to 50 Hz at 1 kHz for
    eq 28, tested).

Weights: residuals are divided by the H1 standard error
``|H| sqrt((1 - gamma^2) / (2 n_d gamma^2))`` (see :mod:`nsbc_rt.sysid.frf`),
so points of low coherence count less.  Each fit reports ``fit_error``, the
rms relative error ``sqrt(mean |H_fit - H|^2 / |H|^2)`` over the fitted band,
and ``weighted_residual``, the same with every point weighted by its
coherence gamma^2; ``fit_error_coherent`` is ``fit_error`` over the points
with gamma^2 >= 0.9 (:func:`coherent_fit_error`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg
import scipy.optimize
import scipy.signal

from nsbc_rt.config import Storey, SystemParams
from nsbc_rt.control.frf import Frf
from nsbc_rt.control.models import stick_state_g0d
from nsbc_rt.errors import NsbcError

#: coherence is clipped to [COHERENCE_FLOOR, 1 - COHERENCE_FLOOR] in the weights
COHERENCE_FLOOR = 1e-9


class FitError(NsbcError, ValueError):
    """A fit cannot be carried out (too few points, impossible orders)."""

    exit_code = 2


# --------------------------------------------------------------------------- models of H1
def sampled_frf(num: np.ndarray, den: np.ndarray, delay_s: float, sample_rate_hz: float,
                freq_hz: np.ndarray) -> np.ndarray:
    """Discrete FRF of ``G(s) e^{-s tau}`` with a held input and a sampled output.

    With ``tau = (d + theta) T`` and the input held over [kT, (k+1)T), the
    state obeys ``x[k+1] = Phi x[k] + Gamma_1 u[k-d-1] + Gamma_0 u[k-d]``
    (modified z-transform), ``y[k] = C x[k]`` (G strictly proper), so
    ``H(z) = C (zI - Phi)^-1 (Gamma_0 z^-d + Gamma_1 z^-d-1)`` at
    ``z = exp(j 2 pi f T)``.

    Parameters
    ----------
    num, den
        G(s), highest power first, strictly proper.
    delay_s
        tau [s], >= 0.
    sample_rate_hz
        1/T [Hz].
    freq_hz
        Frequencies [Hz].
    """
    num = np.atleast_1d(np.asarray(num, dtype=float))
    den = np.atleast_1d(np.asarray(den, dtype=float))
    if len(num) >= len(den):
        raise FitError("sampled_frf needs a strictly proper G(s)")
    period = 1.0 / sample_rate_hz
    A, B, C, _ = scipy.signal.tf2ss(num, den)
    n = A.shape[0]
    delay = delay_s * sample_rate_hz
    d_int = math.floor(delay + 1e-9)
    theta = max(0.0, delay - d_int)

    def psi(t: float) -> np.ndarray:
        block = np.zeros((2 * n, 2 * n))
        block[:n, :n] = A * t
        block[:n, n:] = np.eye(n) * t
        return scipy.linalg.expm(block)[:n, n:]

    phi = scipy.linalg.expm(A * period)
    gamma0 = psi((1.0 - theta) * period) @ B
    gamma1 = scipy.linalg.expm(A * (1.0 - theta) * period) @ (psi(theta * period) @ B)
    z = np.exp(2j * np.pi * np.asarray(freq_hz, dtype=float) * period)
    lhs = z[:, None, None] * np.eye(n)[None] - phi[None]
    rhs = (gamma0[None] * z[:, None, None] ** -d_int
           + gamma1[None] * z[:, None, None] ** (-d_int - 1))
    states = np.linalg.solve(lhs, rhs)
    return (C[None] @ states)[:, 0, 0]


def hold_and_delay(freq_hz: np.ndarray, delay_s: float, sample_rate_hz: float) -> np.ndarray:
    """``e^{-j w tau} (1 - e^{-j w T}) / (j w T)``: the delay and the zero-order hold."""
    w = 2 * np.pi * np.asarray(freq_hz, dtype=float)
    period = 1.0 / sample_rate_hz
    return np.exp(-1j * w * delay_s) * (1 - np.exp(-1j * w * period)) / (1j * w * period)


def _weights(frf: Frf) -> np.ndarray:
    """1 / standard error of each H1 point (module docstring)."""
    gamma2 = np.clip(frf.coherence, COHERENCE_FLOOR, 1.0 - COHERENCE_FLOOR)
    rel = np.sqrt((1.0 - gamma2) / (2.0 * max(frf.segments, 1) * gamma2))
    return 1.0 / (rel * np.abs(frf.response))


def fit_errors(frf: Frf, model_response: np.ndarray) -> tuple[float, float]:
    """``fit_error`` and coherence-weighted ``weighted_residual`` (module docstring)."""
    rel2 = np.abs(model_response - frf.response) ** 2 / np.abs(frf.response) ** 2
    gamma2 = frf.coherence
    weighted = float(np.sqrt(np.sum(gamma2 * rel2) / np.sum(gamma2))) if np.sum(gamma2) > 0 \
        else float("nan")
    return float(np.sqrt(np.mean(rel2))), weighted


def coherent_fit_error(frf: Frf, model_response: np.ndarray, threshold: float = 0.9) -> float:
    """``fit_error`` over the points with coherence gamma^2 >= ``threshold`` only [-]."""
    keep = frf.coherence >= threshold
    if not np.any(keep):
        return float("nan")
    rel2 = np.abs(model_response[keep] - frf.response[keep]) ** 2 \
        / np.abs(frf.response[keep]) ** 2
    return float(np.sqrt(np.mean(rel2)))


# --------------------------------------------------------------------------- (a) physical
@dataclass(frozen=True)
class PhysicalFit:
    """Result of :func:`fit_physical`.

    Attributes
    ----------
    system
        The fitted parameters (masses as given).
    parameters
        ``c0``, ``k0``, ``c2``, ``k2``, ... [N s/m, N/m] and ``delay_s`` [s].
    std_errors
        Standard errors of the same (from the Jacobian; ``delay_s`` only if fitted).
    num, den
        G0d of the fitted system, highest power first, den monic.
    fit_error, weighted_residual
        See the module docstring [-].
    cost
        Final least-squares cost.
    iterations
        Function evaluations of ``least_squares``.
    """

    system: SystemParams
    parameters: dict[str, float]
    std_errors: dict[str, float]
    num: np.ndarray
    den: np.ndarray
    fit_error: float
    weighted_residual: float
    cost: float
    iterations: int
    notes: dict = field(default_factory=dict)


def parameter_names(system: SystemParams) -> list[str]:
    """``["c0", "k0", "c2", "k2", ...]``: the table's and each storey's c, k."""
    names = ["c0", "k0"]
    for i in range(len(system.storeys)):
        names += [f"c{i + 2}", f"k{i + 2}"]
    return names


def system_values(system: SystemParams) -> list[float]:
    """The values of :func:`parameter_names` in ``system``."""
    values = [system.table_damping_Ns_per_m, system.table_stiffness_N_per_m]
    for storey in system.storeys:
        values += [storey.damping_Ns_per_m, storey.stiffness_N_per_m]
    return values


def with_values(system: SystemParams, values: list[float] | np.ndarray,
                delay_s: float | None = None) -> SystemParams:
    """``system`` with the c, k of :func:`parameter_names` replaced by ``values``."""
    storeys = tuple(Storey(s.mass_kg, float(values[2 + 2 * i]), float(values[3 + 2 * i]))
                    for i, s in enumerate(system.storeys))
    return replace(system, table_damping_Ns_per_m=float(values[0]),
                   table_stiffness_N_per_m=float(values[1]), storeys=storeys,
                   delay_s=system.delay_s if delay_s is None else float(delay_s))


def initial_from_rational(system: SystemParams, num: np.ndarray, den: np.ndarray
                          ) -> list[float] | None:
    """c0, k0, c2, k2 read off a 2/4 rational G0d of a one-storey system, or None.

    Eq 21 with one storey: ``G0d = (k0/m01) (s^2 + (c2/m2) s + k2/m2) / D(s)``,
    m01 = m0 + m1, and D's s^3 coefficient is ``(c0 + c2)/m01 + c2/m2``.
    Returns None if the orders differ or a value is not positive.
    """
    if len(system.storeys) != 1 or len(num) != 3 or len(den) != 5:
        return None
    m01 = system.table_mass_kg + system.sliding_mass_kg
    m2 = system.storeys[0].mass_kg
    b2, b1, b0 = (float(v) for v in num)
    if b2 <= 0:
        return None
    k0 = b2 * m01
    c2 = b1 / b2 * m2
    k2 = b0 / b2 * m2
    c0 = (float(den[1]) - c2 / m2) * m01 - c2
    values = [c0, k0, c2, k2]
    return values if all(v > 0 for v in values) else None


def fit_physical(frf: Frf, system: SystemParams, *, initial: list[float] | None = None,
                 fit_delay: bool = False, band_hz: tuple[float, float] | None = None
                 ) -> PhysicalFit:
    """Fit c0, k0, c_i, k_i (and tau) of eq 20-21 to ``frf`` given the masses of ``system``.

    Parameters
    ----------
    frf
        Measured H1 (table displacement over drive).
    system
        Masses (kept), starting values of c, k (unless ``initial``), delay tau
        (kept unless ``fit_delay``).
    initial
        Starting values in :func:`parameter_names` order.
    fit_delay
        Also fit tau [s].
    band_hz
        Fit only these frequencies [Hz].

    Raises
    ------
    FitError
        With fewer points than twice the parameters, or a non-positive start.
    """
    data = frf.band(band_hz) if band_hz else frf
    names = parameter_names(system)
    start = list(initial) if initial is not None else system_values(system)
    if len(start) != len(names) or any(not v > 0 for v in start):
        raise FitError(f"starting values {start} for {names} must all be > 0")
    if fit_delay:
        start = [*start, max(system.delay_s, 1e-5)]
    if data.freq_hz.size * 2 < 2 * len(start):
        raise FitError(f"{data.freq_hz.size} FRF points are too few for {len(start)} parameters")
    weights = _weights(data)
    fs = data.sample_rate_hz

    def model(log_values: np.ndarray) -> np.ndarray:
        values = np.exp(log_values)
        delay = values[-1] if fit_delay else system.delay_s
        num, den = stick_state_g0d(with_values(system, values[: len(names)]))
        return sampled_frf(num, den, delay, fs, data.freq_hz)

    def residuals(log_values: np.ndarray) -> np.ndarray:
        error = (model(log_values) - data.response) * weights
        return np.concatenate([error.real, error.imag])

    result = scipy.optimize.least_squares(residuals, np.log(start), method="trf",
                                          x_scale=1.0, xtol=1e-12, ftol=1e-12, gtol=1e-12,
                                          max_nfev=2000)
    values = np.exp(result.x)
    # covariance of the log-parameters: inv(J^T J) scaled by the residual variance
    dof = max(2 * data.freq_hz.size - result.x.size, 1)
    variance = 2 * result.cost / dof
    try:
        cov = np.linalg.inv(result.jac.T @ result.jac) * variance
        std = values * np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        std = np.full(values.size, np.nan)
    fitted = with_values(system, values[: len(names)], values[-1] if fit_delay else None)
    num, den = stick_state_g0d(fitted)
    fit_error, weighted = fit_errors(data, model(result.x))
    params = {name: float(v) for name, v in zip(names, values, strict=False)}
    params["delay_s"] = float(fitted.delay_s)
    stds = {name: float(v) for name, v in zip(names, std, strict=False)}
    if fit_delay:
        stds["delay_s"] = float(std[-1])
    return PhysicalFit(fitted, params, stds, num, den, fit_error, weighted,
                       float(result.cost), int(result.nfev),
                       notes={"status": int(result.status), "message": result.message,
                              "fit_delay": fit_delay, "points": int(data.freq_hz.size)})


# --------------------------------------------------------------------------- (b) rational
@dataclass(frozen=True)
class RationalFit:
    """Result of :func:`fit_rational`.

    Attributes
    ----------
    num, den
        G0d(s), highest power first, den monic.
    delay_s
        The delay divided out of the data [s].
    fit_error, weighted_residual
        See the module docstring, for the whole sampled model [-].
    iterations
        Sanathanan-Koerner iterations run.
    converged
        Whether the denominator settled within the tolerance.
    """

    num: np.ndarray
    den: np.ndarray
    delay_s: float
    fit_error: float
    weighted_residual: float
    iterations: int
    converged: bool

    def response(self, freq_hz: np.ndarray, sample_rate_hz: float) -> np.ndarray:
        """The fitted model as the loop samples it, at ``freq_hz`` [Hz].

        Exact (:func:`sampled_frf`) for a strictly proper fit, else with the
        hold and delay of :func:`hold_and_delay`.
        """
        if len(self.num) < len(self.den):
            return sampled_frf(self.num, self.den, self.delay_s, sample_rate_hz, freq_hz)
        s = 2j * np.pi * np.asarray(freq_hz, dtype=float)
        return np.polyval(self.num, s) / np.polyval(self.den, s) * hold_and_delay(
            freq_hz, self.delay_s, sample_rate_hz)


def sanathanan_koerner(freq_hz: np.ndarray, response: np.ndarray, weights: np.ndarray,
                       num_order: int, den_order: int, *, max_iterations: int = 50,
                       tolerance: float = 1e-10) -> tuple[np.ndarray, np.ndarray, int, bool]:
    """Rational ``N(s)/D(s)`` (D monic) fitted to ``response`` at ``s = j 2 pi f``.

    Each iteration solves the linear least-squares problem
    ``min sum_i |w_i (N(s_i) - H_i D(s_i)) / D_prev(s_i)|^2`` (first
    iteration: D_prev = 1, Levy's method) in the scaled variable
    ``s / w_max``, with columns normalised, until the relative change of D's
    coefficients is below ``tolerance``.

    Returns
    -------
    num, den, iterations, converged
        Coefficients, highest power first (den monic), in s [rad/s].
    """
    if num_order < 0 or den_order < 1:
        raise FitError(f"orders must be num >= 0 and den >= 1, not {num_order}/{den_order}")
    unknowns = num_order + 1 + den_order
    if 2 * freq_hz.size < unknowns:
        raise FitError(f"{freq_hz.size} FRF points are too few for a "
                       f"{num_order}/{den_order} rational fit")
    w_scale = float(2 * np.pi * np.max(freq_hz))
    s = 1j * 2 * np.pi * np.asarray(freq_hz, dtype=float) / w_scale
    h = np.asarray(response, dtype=complex)
    powers_n = s[:, None] ** np.arange(num_order + 1)[None]   # ascending powers
    powers_d = s[:, None] ** np.arange(den_order)[None]
    lead = s ** den_order
    den_prev = np.ones_like(s)
    a_prev = None
    converged = False
    iterations = 0
    for iteration in range(1, max_iterations + 1):
        iterations = iteration
        scale = weights / np.abs(den_prev)
        # unknowns: b_0..b_m, a_0..a_{n-1}; N - H (D - s^n) = H s^n
        matrix = np.hstack([powers_n, -h[:, None] * powers_d]) * scale[:, None]
        rhs = h * lead * scale
        real = np.vstack([matrix.real, matrix.imag])
        target = np.concatenate([rhs.real, rhs.imag])
        norms = np.linalg.norm(real, axis=0)
        norms[norms == 0] = 1.0
        solution = np.linalg.lstsq(real / norms, target, rcond=None)[0] / norms
        b = solution[: num_order + 1]
        a = np.append(solution[num_order + 1:], 1.0)
        den_prev = np.polyval(a[::-1], s)
        if a_prev is not None and np.max(np.abs(a - a_prev)) <= tolerance * np.max(np.abs(a)):
            converged = True
            break
        a_prev = a
    # back to s [rad/s]: coefficient of s^k scales by w_scale^-k; keep den monic
    num = b[::-1] * w_scale ** -np.arange(num_order, -1, -1, dtype=float) \
        * w_scale ** den_order
    den = a[::-1] * w_scale ** -np.arange(den_order, -1, -1, dtype=float) * w_scale ** den_order
    return num, den, iterations, converged


def fit_rational(frf: Frf, num_order: int = 2, den_order: int = 4, *, delay_s: float,
                 band_hz: tuple[float, float] | None = None, max_iterations: int = 50
                 ) -> RationalFit:
    """Fit a rational G0d of orders ``num_order``/``den_order`` (eq 28: 2/4) to ``frf``.

    The delay ``delay_s`` and the zero-order hold are divided out first
    (:func:`hold_and_delay`); the errors are reported for the exactly sampled
    model (:func:`sampled_frf`) against the data.

    Raises
    ------
    FitError
        For impossible orders or too few points.
    """
    data = frf.band(band_hz) if band_hz else frf
    continuous = data.response / hold_and_delay(data.freq_hz, delay_s, data.sample_rate_hz)
    weights = _weights(data) * np.abs(data.response) / np.abs(continuous)
    num, den, iterations, converged = sanathanan_koerner(
        data.freq_hz, continuous, weights, num_order, den_order,
        max_iterations=max_iterations)
    fit = RationalFit(num, den, float(delay_s), float("nan"), float("nan"), iterations,
                      converged)
    fit_error, weighted = fit_errors(data, fit.response(data.freq_hz, data.sample_rate_hz))
    return replace(fit, fit_error=fit_error, weighted_residual=weighted)

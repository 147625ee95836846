"""Discrete controller design (paper eq 13-15) against analog references and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from nsbc_rt.config import load_config
from nsbc_rt.control.design import (
    bandpass_analog_zpk,
    design_controller,
    sigma_feedback_zpk,
    split_inverse,
    zoh_accel_model,
)
from nsbc_rt.control.models import LinearModel, build_model
from nsbc_rt.errors import ModelError

CONFIG = "configs/paper-sim.toml"


@pytest.fixture(scope="module")
def lm1() -> LinearModel:
    return build_model(load_config(CONFIG).model("LM1"))


def _with_delay(model: LinearModel, delay_s: float) -> LinearModel:
    return LinearModel(model.name, model.num, model.den, delay_s)


def test_split_inverse_is_exact(lm1):
    q2, q1, q0, remainder = split_inverse(lm1)
    for s in (0.5j, 3.0 + 20.0j, 100.0j, -1.0 + 2.0j):
        split = q2 * s * s + q1 * s + q0 + np.polyval(remainder, s) / np.polyval(lm1.num, s)
        assert split == pytest.approx(1.0 / lm1.g0d(s), rel=1e-12)


def test_sigma_feedback_cancels_double_pole_analytically(lm1):
    zeros, poles, gain = sigma_feedback_zpk(lm1, (0.2, 20.0), 2)
    assert np.min(np.abs(poles)) > 1.0  # no pole at (or near) s = 0 is left
    # against the direct product -F_sigma(s) / G0a(s) of scipy's analog filter
    b, a = scipy.signal.butter(2, [2 * math.pi * 0.2, 2 * math.pi * 20.0], "bandpass",
                               analog=True)
    for s in (0.7j, 2 * math.pi * 1.0j, 2 * math.pi * 15.0j, 3.0 + 1.0j):
        f_sigma = np.polyval(b, s) / np.polyval(a, s)
        zpk_value = gain * np.prod(s - zeros) / np.prod(s - poles)
        assert zpk_value == pytest.approx(f_sigma / lm1.g0a(s), rel=1e-10)


def test_bandpass_has_order_zeros_at_origin():
    zeros, poles, gain = bandpass_analog_zpk((0.2, 20.0), 2)
    assert zeros.tolist() == [0.0, 0.0] and poles.size == 4 and gain > 0
    # unit gain at the geometric centre frequency (Butterworth band-pass)
    s = 2j * math.pi * math.sqrt(0.2 * 20.0)
    assert abs(gain * s**2 / np.prod(s - poles)) == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize("fs", [500.0, 1000.0, 10000.0])
def test_discrete_filters_match_analog_in_band(lm1, fs):
    """Tustin K_sigma and feedforward remainder vs their analog forms (0.1-20 Hz)."""
    design = design_controller(lm1, fs, "nsbc")
    freqs = np.array([0.1, 0.5, 1.0, 2.33, 5.0, 10.0, 20.0])
    w = 2 * math.pi * freqs / fs
    _, k_sigma = scipy.signal.sosfreqz(design.sigma_sos, worN=w)
    zeros, poles, gain = sigma_feedback_zpk(lm1, (0.2, 20.0), 2)
    s = 2j * math.pi * freqs
    analog = np.array([-gain * np.prod(x - zeros) / np.prod(x - poles) for x in s])
    # Tustin maps f to (fs/pi) tan(pi f / fs): relative error ~ (pi f/fs)^2 / 3
    tol = 2 * (math.pi * 20.0 / fs) ** 2 + 1e-9
    np.testing.assert_allclose(k_sigma, analog, rtol=max(tol, 3e-3))
    # K_sigma's discrete poles sit inside the unit circle (radius 0.99970 at 1 kHz)
    assert design.notes["sigma_max_pole_radius"] < 1.0
    _, _, _, remainder = split_inverse(lm1)
    _, ff = scipy.signal.sosfreqz(design.feedforward_sos, worN=w)
    ff_analog = np.polyval(remainder, s) / np.polyval(lm1.num, s)
    np.testing.assert_allclose(ff, ff_analog, rtol=max(tol, 3e-3))


def test_sigma_feedback_bounded_on_accelerometer_bias(lm1):
    """A constant sigma (sensor bias) gives a bounded, settling drive: nothing integrates.

    With the s^2 cancelled, K_sigma(0) = -k_F den(0) / (prod(-p_F) num(0)) is
    finite, so the drive settles to K_sigma(0) * bias (a separate 1/G0a block, with
    its double pole at s = 0, would grow without bound instead; README.md, "Numerical
    choices")."""
    design = design_controller(lm1, 1000.0, "nsbc")
    bias = 0.01
    out = scipy.signal.sosfilt(design.sigma_sos, np.full(200_000, bias))  # 200 s
    zeros, poles, gain = sigma_feedback_zpk(lm1, (0.2, 20.0), 2)
    dc_gain = -gain * np.prod(-zeros).real / np.prod(-poles).real
    assert np.all(np.isfinite(out))
    assert out[-1] == pytest.approx(dc_gain * bias, rel=1e-6)
    assert np.max(np.abs(out[-10_000:] - out[-1])) < 1e-9


def _zoh_reference(model: LinearModel, fs: float, u: np.ndarray) -> np.ndarray:
    """Direct state-space simulation of G0a e^{-tau s} with a held input, sampled
    at t = kT (right limit): each period is split at the delayed switch instant."""
    A, B, C, D = scipy.signal.tf2ss(np.polymul([1.0, 0.0, 0.0], model.num), model.den)
    n = A.shape[0]
    period = 1.0 / fs
    delay = model.delay_s * fs
    whole = int(math.floor(delay + 1e-9))
    theta = delay - whole if abs(delay - round(delay)) > 1e-9 else 0.0

    def transition(t):
        block = np.zeros((n + 1, n + 1))
        block[:n, :n], block[:n, n:] = A * t, B * t
        e = scipy.linalg.expm(block)
        return e[:n, :n], e[:n, n:]

    p1, g1 = transition(theta * period)
    p0, g0 = transition((1 - theta) * period)

    def held(j):
        return u[j] if 0 <= j < u.size else 0.0

    x = np.zeros((n, 1))
    y = np.zeros(u.size)
    for k in range(u.size):
        y[k] = (C @ x)[0, 0] + D[0, 0] * (held(k - whole - 1) if theta else held(k - whole))
        if theta:
            x = p1 @ x + g1 * held(k - whole - 1)
        x = p0 @ x + g0 * held(k - whole)
    return y


@pytest.mark.parametrize("fs,delay_s", [(1000.0, 0.004), (1000.0, 0.0043), (500.0, 0.004),
                                        (10000.0, 0.004), (10000.0, 0.00433),
                                        (1000.0, 0.0005)])
def test_zoh_model_matches_state_space_simulation(lm1, fs, delay_s):
    model = _with_delay(lm1, delay_s)
    sos, delay = zoh_accel_model(model, fs)
    rng = np.random.default_rng(7)
    u = scipy.signal.sosfilt(scipy.signal.butter(2, 30.0, fs=fs, output="sos"),
                             rng.standard_normal(2000)) * 0.01
    expected = _zoh_reference(model, fs, u)
    got = scipy.signal.sosfilt(sos, np.concatenate([np.zeros(delay), u[: u.size - delay]]))
    assert delay >= 1
    assert np.max(np.abs(got - expected)) <= 1e-10 * np.max(np.abs(expected))


def test_ibc_has_no_sigma_feedback(lm1):
    design = design_controller(lm1, 1000.0, "ibc")
    assert not np.any(design.sigma_sos[:, :3])


def test_impossible_designs_are_refused(lm1):
    with pytest.raises(ModelError, match="Nyquist"):
        design_controller(lm1, 1000.0, "nsbc", filter_band_hz=(0.2, 600.0))
    with pytest.raises(ModelError, match="cannot cancel"):
        design_controller(lm1, 1000.0, "nsbc", filter_order=1)
    with pytest.raises(ModelError, match="mode"):
        design_controller(lm1, 1000.0, "pid")
    with pytest.raises(ModelError, match="delay"):
        zoh_accel_model(_with_delay(lm1, 0.0), 1000.0)

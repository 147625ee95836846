"""Linear models (paper eq 20-21, 26-28)."""

from __future__ import annotations

import numpy as np
import pytest

from nsbc_rt.config import PhysicalModelSpec, Storey, SystemParams, TransferFunctionModelSpec
from nsbc_rt.control.models import (
    LinearModel,
    bare_table_g0a,
    build_model,
    check_invertible,
    stick_state_g0d,
)
from nsbc_rt.errors import ModelError

# Paper Section 3.1.1 / 4.1 parameters
PAPER = SystemParams(
    table_mass_kg=315.0, table_damping_Ns_per_m=4780.0, table_stiffness_N_per_m=71060.0,
    delay_s=0.004, sliding_mass_kg=225.0,
    storeys=(Storey(200.0, 120.0, 43000.0),),
)
# eq 28 as printed (4 significant digits)
EQ28_NUM = np.array([131.6, 78.96, 2.829e4])
EQ28_DEN = np.array([1.0, 9.665, 431.5, 1980.0, 2.829e4])


def test_paper_parameters_reproduce_eq28():
    num, den = stick_state_g0d(PAPER)
    # eq 28's coefficients follow from c0 = 4.775 kNs/m (to 1e-4), which the paper prints
    # rounded as 4.78: with 4.78 the s^3 and s^1 coefficients differ by ~1e-3 relative,
    # the others agree to eq 28's digits.
    np.testing.assert_allclose(num, EQ28_NUM, rtol=2e-4)
    np.testing.assert_allclose(den, EQ28_DEN, rtol=1.5e-3)
    np.testing.assert_allclose(den[[0, 2, 4]], EQ28_DEN[[0, 2, 4]], rtol=2e-4)


def test_closed_form_single_storey():
    # eq 26 multiplied out by hand: G0d = k0 (m2 s^2 + c2 s + k2) /
    # [((m0+m1) s^2 + (c0+c2) s + k0+k2)(m2 s^2 + c2 s + k2) - (c2 s + k2)^2]
    m01, c0, k0, m2, c2, k2 = 540.0, 4780.0, 71060.0, 200.0, 120.0, 43000.0
    den = np.polysub(np.polymul([m01, c0 + c2, k0 + k2], [m2, c2, k2]),
                     np.polymul([c2, k2], [c2, k2]))
    num = k0 * np.array([m2, c2, k2])
    got_num, got_den = stick_state_g0d(PAPER)
    np.testing.assert_allclose(got_num, num / den[0], rtol=1e-14)
    np.testing.assert_allclose(got_den, den / den[0], rtol=1e-14)


def test_n_storeys_against_mass_spring_chain():
    """Eq 21's recursion for 3 storeys equals a state-space chain model."""
    storeys = (Storey(150.0, 80.0, 30000.0), Storey(120.0, 60.0, 25000.0),
               Storey(100.0, 50.0, 20000.0))
    system = SystemParams(300.0, 4000.0, 70000.0, 0.004, 200.0, storeys)
    num, den = stick_state_g0d(system)
    assert len(num) == 2 * 3 + 1 and len(den) == 2 * 3 + 3
    # dynamic stiffness matrix of the chain [table+sliding mass, storey 2, 3, 4]
    masses = [system.table_mass_kg + system.sliding_mass_kg] + [s.mass_kg for s in storeys]
    c = [system.table_damping_Ns_per_m] + [s.damping_Ns_per_m for s in storeys]
    k = [system.table_stiffness_N_per_m] + [s.stiffness_N_per_m for s in storeys]
    for s in (0.3j, 2.0 + 5.0j, 40.0j, 1.0 + 100.0j):
        n = len(masses)
        links = [c[i] * s + k[i] for i in range(n)]  # links[0]: table to ground
        Z = np.zeros((n, n), dtype=complex)
        for i in range(n):
            Z[i, i] = masses[i] * s * s + links[i] + (links[i + 1] if i + 1 < n else 0.0)
            if i >= 1:
                Z[i, i - 1] = Z[i - 1, i] = -links[i]
        force = np.zeros(n, dtype=complex)
        force[0] = k[0]
        expected = np.linalg.solve(Z, force)[0]
        got = np.polyval(num, s) / np.polyval(den, s)
        assert abs(got - expected) <= 1e-10 * abs(expected)


def test_lm15_scales_table_damping_and_stiffness():
    lm15 = build_model(PhysicalModelSpec("LM1.5", PAPER, 1.5, 1.5, 0.004))
    scaled = SystemParams(315.0, 1.5 * 4780.0, 1.5 * 71060.0, 0.004, 225.0, PAPER.storeys)
    num, den = stick_state_g0d(scaled)
    np.testing.assert_allclose(lm15.num, num, rtol=1e-14)
    np.testing.assert_allclose(lm15.den, den, rtol=1e-14)
    # the high-frequency gain of G0a grows with k0: k0 / (m0 + m1)
    assert lm15.num[0] == pytest.approx(1.5 * 71060.0 / 540.0, rel=1e-12)


def test_g0a_is_s2_g0d_and_bare_table():
    model = build_model(TransferFunctionModelSpec("eq28", tuple(EQ28_NUM), tuple(EQ28_DEN)))
    s = 3.0 + 7.0j
    assert model.g0a(s) == pytest.approx(s * s * model.g0d(s), rel=1e-14)
    num, den = bare_table_g0a(PAPER)
    # eq 27: k0 s^2 / (m0 s^2 + c0 s + k0)
    expected = 71060.0 * s * s / (315.0 * s * s + 4780.0 * s + 71060.0)
    assert np.polyval(num, s) / np.polyval(den, s) == pytest.approx(expected, rel=1e-14)


def test_non_minimum_phase_model_is_refused():
    bad = LinearModel("nmp", np.array([1.0, -2.0, 100.0]), np.array([1.0, 10, 400, 2000, 3e4]),
                      0.004)
    with pytest.raises(ModelError, match="non-minimum phase"):
        check_invertible(bad)
    with pytest.raises(ModelError, match="relative degree 2"):
        check_invertible(LinearModel("p", np.array([1.0, 2.0]), np.array([1.0, 2.0]), 0.004))
    # an error of the project is also a ValueError
    with pytest.raises(ValueError):
        build_model(TransferFunctionModelSpec("nmp", (1.0, -2.0, 100.0),
                                              (1.0, 10.0, 400.0, 2000.0, 3e4)))

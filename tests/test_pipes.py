"""Pipe friction, Eqs. (19)-(20), and local losses, Eq. (21)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hydrapos.physics.pipes import RE_LAMINAR, RE_TURBULENT, altshul, friction_dp, friction_factor, local_dp, reynolds

LPM = 1 / 60000
RHO, NU = 998.0, 1.0e-6


@pytest.mark.parametrize("re, eps", [(1e4, 0.005), (1e5, 0.0025), (5e5, 0.001), (2e6, 0.0)])
def test_fluids_altshul_is_eq_20(re, eps):
    """fluids' Alshul_1952 against Eq. (20) written out here."""
    assert altshul(re, eps) == pytest.approx(0.11 * (eps + 68.0 / re) ** 0.25, rel=1e-12)


def test_altshul_by_hand():
    # Re = 1e5, d = 20 mm, roughness 0.05 mm: 0.11 * (0.0025 + 0.00068)^0.25 = 0.11 * 0.237469 = 0.026122
    assert altshul(1e5, 0.0025) == pytest.approx(0.026122, rel=1e-4)


def test_laminar_branch_is_hagen_poiseuille():
    # d 10 mm, l 5 m, v 0.1 m/s (Re = 1000): dp = 128 mu l Q/(pi d^4) = 159.68 Pa
    d, length = 0.01, 5.0
    q = 0.1 * math.pi / 4 * d**2
    assert reynolds(q, d, NU) == pytest.approx(1000.0)
    assert friction_dp(q, d, length, 0.05e-3, RHO, NU) == pytest.approx(159.68, rel=1e-9)


def test_turbulent_drop_by_hand():
    # DN20, 100 L/min, 10 m: v = 5.30516 m/s, Re = 106103, lambda = 0.11*(0.0025 + 68/106103)^0.25 = 0.026041,
    # dp = rho/2 * lambda * l/d * v^2 = 499 * 0.026041 * 500 * 28.1448 = 182 862 Pa (the velocity form of Eq. 19)
    dp = friction_dp(100 * LPM, 0.02, 10.0, 0.05e-3, RHO, NU)
    assert dp == pytest.approx(182862.0, rel=1e-4)


def test_local_loss_by_hand():
    # xi = 1 at 100 L/min in 20 mm: rho v^2/2 = 499 * 5.30516^2 = 14 044 Pa
    assert local_dp(100 * LPM, 0.02, 1.0, RHO) == pytest.approx(14044.2, rel=1e-4)


def test_friction_factor_is_continuous_through_transition():
    eps = 0.005
    for re in (RE_LAMINAR, RE_TURBULENT):
        below, above = friction_factor(np.array([re * (1 - 1e-9), re * (1 + 1e-9)]), eps)
        assert below == pytest.approx(above, rel=1e-6)


flows = st.floats(min_value=1e-7, max_value=1e-2)


@given(flows, flows, st.floats(min_value=0.005, max_value=0.05), st.floats(min_value=0.1, max_value=100.0))
def test_pipe_drop_rises_with_flow(q1, q2, d, length):
    lo, hi = sorted((q1, q2))
    assert friction_dp(lo, d, length, 5e-5, RHO, NU) <= friction_dp(hi, d, length, 5e-5, RHO, NU)


@given(flows)
def test_pipe_drop_is_odd_in_flow(q):
    a = friction_dp(q, 0.01, 3.0, 5e-5, RHO, NU)
    b = friction_dp(-q, 0.01, 3.0, 5e-5, RHO, NU)
    assert a > 0 and b == pytest.approx(-a)

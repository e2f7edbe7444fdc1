"""Orifice law, Eq. (3), and series restrictions, Eqs. (11), (14), (24), (26)."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from hydrapos.physics.orifice import k_from_geometry, k_from_rated, orifice_dp, orifice_flow, restriction_dp
from hydrapos.physics.series import series_k

LPM = 1 / 60000
MPA = 1e6


def test_rated_point_of_the_directional_valve():
    # Table 1: 250 L/min at 5 MPa. By hand: (250/60000) / sqrt(5e6) = 4.16667e-3 / 2236.068 = 1.86339e-6
    k = k_from_rated(250 * LPM, 5 * MPA)
    assert k == pytest.approx(1.86339e-6, rel=1e-5)
    # the law returns the rated flow at the rated drop, and twice the flow at four times the drop
    assert orifice_flow(5 * MPA, k) == pytest.approx(250 * LPM, rel=1e-12)
    assert orifice_flow(20 * MPA, k) == pytest.approx(500 * LPM, rel=1e-12)


def test_geometry_of_the_cylinder_port():
    # Table 1 port d = 11.2 mm, Cd 0.8, rho 998: A = pi/4 * 0.0112^2 = 9.8520e-5 m2,
    # sqrt(2/998) = 0.0447661, k = 0.8 * 9.8520e-5 * 0.0447661 = 3.52830e-6
    k = k_from_geometry(0.8, math.pi / 4 * 0.0112**2, 998.0)
    assert k == pytest.approx(3.52830e-6, rel=1e-5)


def test_orifice_is_odd_and_inverse():
    k = 2e-6
    dp = np.array([-4e6, -1.0, 0.0, 1.0, 9e6])
    q = orifice_flow(dp, k)
    assert np.all(np.sign(q) == np.sign(dp))
    np.testing.assert_allclose(orifice_dp(q, k), dp, rtol=1e-12, atol=1e-9)


def test_cracking_pressure_adds_to_the_orifice_drop():
    # a check valve cracking at 0.3 MPa, k for 400 L/min at 2 MPa: at 400 L/min it drops 2.3 MPa
    k = k_from_rated(400 * LPM, 2 * MPA)
    assert restriction_dp(400 * LPM, k, 0.3 * MPA) == pytest.approx(2.3 * MPA, rel=1e-12)
    assert restriction_dp(0.0, k, 0.3 * MPA) == 0.0


def test_series_by_hand():
    # two equal restrictions: k/sqrt(2); 1, 2, 2: 1/k^2 = 1 + 1/4 + 1/4 = 1.5, k = 0.816497
    assert series_k(3.0, 3.0) == pytest.approx(3.0 / math.sqrt(2.0))
    assert series_k(1.0, 2.0, 2.0) == pytest.approx(0.816497, rel=1e-6)
    assert series_k(5.0) == pytest.approx(5.0)
    with pytest.raises(ValueError):
        series_k()


positive = st.floats(min_value=1e-8, max_value=1e-4)


@given(st.lists(positive, min_size=1, max_size=6), st.floats(min_value=1e-5, max_value=1e-2))
def test_series_drops_add_up(ks, q):
    """The drops of restrictions in series add up to the drop of their combination."""
    total = sum(orifice_dp(q, k) for k in ks)
    assert orifice_dp(q, series_k(*ks)) == pytest.approx(total, rel=1e-12)


@given(st.lists(positive, min_size=2, max_size=6))
def test_series_is_more_restrictive_than_any_part(ks):
    assert series_k(*ks) <= min(ks) * (1 + 1e-12)

"""Steady flow: Eqs. (15)-(18), (27)-(30), and the implicit solution of a whole circuit."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hydrapos.physics.operating_point import (
    DIRECTIONS,
    force_residual,
    minimum_inlet_pressure,
    path_dp,
    port_k,
    solve,
)
from hydrapos.physics.orifice import orifice_dp
from hydrapos.physics.series import series_k
from hydrapos.physics.steady import extension_flow, retraction_flow, stroke_from_flow, total_flow

MPA = 1e6
LPM = 1 / 60000
# DESIGN.md: D = 180 mm, d = 120 mm
A2 = 0.025447  # pi/4 * 0.18^2
A1 = 0.014137  # pi/4 * (0.18^2 - 0.12^2)
K_VALVE = 1.86339e-6  # 250 L/min at 5 MPa


def test_extension_flow_by_hand():
    # k1x = k2x = k, p_out = 0, F = 0: Q2^2 (A2 + A1^3/A2^2)/k^2 = p_in A2
    # A1^3/A2^2 = 2.8254e-6/6.4755e-4 = 4.3633e-3; bracket = 0.029810; at 10 MPa
    # Q2 = k sqrt(1e7 * 0.025447/0.029810) = 1.86339e-6 * 2921.7 = 5.4443e-3 m3/s = 326.66 L/min
    q = extension_flow(10 * MPA, 0.0, A1, A2, K_VALVE, K_VALVE)
    assert q / LPM == pytest.approx(326.66, rel=2e-4)


def _extension_balance(q2, p_in, p_out, force, k1x, k2x):
    """Force balance Eq. (2), a = 0, with continuity Eq. (4): zero at the steady flow."""
    p2 = p_in - orifice_dp(q2, k2x)
    p1 = p_out + orifice_dp(q2 * A1 / A2, k1x)
    return p2 * A2 - p1 * A1 - force


def _retraction_balance(q2, p_in, p_out, force, k1x1, k2x2):
    """Force balance in retraction with continuity Eq. (22); F helps retraction as in Eq. (27)."""
    p_rod = p_in - orifice_dp(q2, k2x2)
    p_rodless = p_out + orifice_dp(q2 * A2 / A1, k1x1)
    return p_rod * A1 - p_rodless * A2 + force


pressures = st.floats(min_value=1.0, max_value=40.0)
coefficients = st.floats(min_value=3e-7, max_value=1e-5)


@given(pressures, st.floats(min_value=0.0, max_value=3.0), st.floats(min_value=0, max_value=3e4), coefficients, coefficients)
def test_eq15_satisfies_force_balance(p_in, p_out, force, k1, k2):
    q = extension_flow(p_in * MPA, p_out * MPA, A1, A2, k1, k2, force)
    if q > 0:
        assert _extension_balance(q, p_in * MPA, p_out * MPA, force, k1, k2) == pytest.approx(0.0, abs=1e-9 * p_in * MPA * A2)
    else:
        assert p_in * MPA * A2 - p_out * MPA * A1 - force <= 0


@given(pressures, st.floats(min_value=0.0, max_value=3.0), st.floats(min_value=-3e4, max_value=3e4), coefficients, coefficients)
def test_corrected_eq27_satisfies_force_balance(p_in, p_out, force, k1, k2):
    """The retraction bracket A1/k2x2^2 + A2^3/(k1x1^2 A1^2), derived in docs/theory.md."""
    q = retraction_flow(p_in * MPA, p_out * MPA, A1, A2, k1, k2, force)
    if q > 0:
        assert _retraction_balance(q, p_in * MPA, p_out * MPA, force, k1, k2) == pytest.approx(0.0, abs=1e-9 * p_in * MPA * A1)


def test_extension_and_retraction_mirror_each_other():
    # swapping the areas turns one direction into the other: same flow for mirrored inputs
    q_ext = extension_flow(20 * MPA, 1 * MPA, A1, A2, 2e-6, 3e-6, 5e3)
    q_ret = retraction_flow(20 * MPA, 1 * MPA, A2, A1, 2e-6, 3e-6, -5e3)
    assert q_ret == pytest.approx(q_ext, rel=1e-12)


def test_stroke_integration_eq18():
    # a constant 200 L/min into A2 for 5 s: 200/60000 * 5 / 0.025447 = 0.65496 m
    t = np.linspace(0.0, 5.0, 10001)
    x = stroke_from_flow(t, np.full_like(t, 200 * LPM), A2)
    assert x[-1] == pytest.approx(0.65496, rel=1e-4)
    assert x[0] == 0.0


def test_total_flow_eq30():
    assert total_flow([100 * LPM, 50 * LPM, 25 * LPM]) == pytest.approx(175 * LPM)


# ---- the whole circuit, with flow-dependent pipes ----


def _without_pipes_and_cracking(c):
    nopipe = dict(length=0.0, joints=0)
    return dataclasses.replace(
        c,
        pipe_c1=dataclasses.replace(c.pipe_c1, **nopipe),
        pipe_c2=dataclasses.replace(c.pipe_c2, **nopipe),
        check_valve=dataclasses.replace(c.check_valve, cracking_pressure=0.0),
        return_breaker=dataclasses.replace(c.return_breaker, cracking_pressure=0.0),
    )


@pytest.mark.parametrize("p_in", [5.0, 10.0, 20.0, 31.5])
def test_solver_reduces_to_eq15_and_eq27_for_fixed_restrictions(dn20, p_in):
    c = _without_pipes_and_cracking(dn20)
    kp = port_k(c)
    k2x = series_k(c.filter.k, c.valve.k, c.check_valve.k, kp)  # Eq. (11) plus the port
    k1x = series_k(kp, c.valve.k, c.return_breaker.k)  # Eq. (14) plus the port
    f = c.load.coulomb_friction
    ext = solve(c, "extend", p_in * MPA, 1 * MPA)
    assert ext.flow == pytest.approx(extension_flow(p_in * MPA, 1 * MPA, A1, A2, k1x, k2x, f), rel=1e-4)
    k2x2 = series_k(c.filter.k, c.valve.k, kp)  # Eq. (24) plus the port
    k1x1 = series_k(kp, c.check_valve.k, c.valve.k, c.return_breaker.k)  # Eq. (26) plus the port
    ret = solve(c, "retract", p_in * MPA, 1 * MPA)
    assert ret.flow == pytest.approx(retraction_flow(p_in * MPA, 1 * MPA, A1, A2, k1x1, k2x2, -f), rel=1e-4)


def test_preset_reproduces_the_flow_ranges_the_paper_reports(dn10, dn20):
    # section 4.3.1: at the highest pressures DN10 stays below 100 L/min, DN20 exceeds 300 L/min
    assert solve(dn10, "extend", 30 * MPA, 1.5 * MPA).flow / LPM < 100
    assert solve(dn20, "extend", 30 * MPA, 1.5 * MPA).flow / LPM > 300


def test_speed_and_stroke_time_follow_from_flow(dn20):
    op = solve(dn20, "extend", 25 * MPA, 1 * MPA)
    assert op.speed == pytest.approx(op.flow / A2, rel=1e-4)
    assert op.full_stroke_time == pytest.approx(0.9 / op.speed, rel=1e-12)
    assert op.return_flow == pytest.approx(op.flow * A1 / A2, rel=1e-4)


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(sorted(DIRECTIONS)), st.floats(min_value=0.5, max_value=35.0), st.floats(min_value=0.0, max_value=3.0),
       st.floats(min_value=-20.0, max_value=40.0), st.sampled_from(["paper-dn10", "paper-dn20"]))
def test_solution_satisfies_force_balance_and_continuity(how, p_in, p_out, load_kn, preset):
    from hydrapos.params import load_preset

    c = load_preset(preset)
    d = DIRECTIONS[how]
    assert (c.cylinder.area_rodless, c.cylinder.area_rod) == pytest.approx((A2, A1), rel=2e-5)
    a_in, a_out = (c.cylinder.area_rodless, c.cylinder.area_rod)[:: 1 if how == "extend" else -1]
    op = solve(c, how, p_in * MPA, p_out * MPA, load_kn * 1e3)
    if not op.moving:
        assert p_in * MPA <= minimum_inlet_pressure(c, how, p_out * MPA, load_kn * 1e3) * (1 + 1e-12)
        assert op.flow == 0.0
        return
    # continuity: Q2/Q1 = A_in/A_out (Eqs. 4 and 22)
    assert op.flow / op.return_flow == pytest.approx(a_in / a_out, rel=1e-12)
    # the chamber pressures are the path drops recomputed component by component
    q_in, q_out = float(op.flow), float(op.return_flow)
    p_ch_in = p_in * MPA - path_dp(c, d.inlet, q_in)
    p_ch_out = p_out * MPA + path_dp(c, d.outlet, q_out)
    assert op.p_chamber_in == pytest.approx(p_ch_in, rel=1e-12)
    # force balance, Eq. (2) with a = 0, to 1e-9 of the driving force
    sign = 1.0 if how == "extend" else -1.0
    balance = p_ch_in * a_in - p_ch_out * a_out - sign * load_kn * 1e3 - c.load.coulomb_friction
    scale = p_in * MPA * a_in  # the driving force
    assert abs(balance) <= 1e-9 * scale
    assert abs(force_residual(c, how, p_in * MPA, p_out * MPA, op.speed, load_kn * 1e3)) <= 1e-9 * scale


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(sorted(DIRECTIONS)), st.floats(min_value=1e-3, max_value=30.0), st.floats(min_value=0.01, max_value=5.0))
def test_flow_rises_with_inlet_pressure(dn20, how, above_min, dp):
    p_in = minimum_inlet_pressure(dn20, how, 1 * MPA) + above_min * MPA
    lo = solve(dn20, how, p_in, 1 * MPA).flow
    hi = solve(dn20, how, p_in + dp * MPA, 1 * MPA).flow
    assert 0 < lo < hi


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(sorted(DIRECTIONS)), st.floats(min_value=0.0, max_value=0.999))
def test_zero_flow_when_the_pressure_cannot_overcome_the_force(dn20, how, fraction):
    load = 50e3 if how == "extend" else -50e3  # a 50 kN load against the motion
    p_min = minimum_inlet_pressure(dn20, how, 1 * MPA, load)
    op = solve(dn20, how, fraction * p_min, 1 * MPA, load)
    assert op.flow == 0.0 and math.isinf(op.full_stroke_time)
    assert all(v == 0.0 for v in op.drops.values())


def test_minimum_pressure_by_hand(dn20):
    # extension, p_out 1 MPa, no load, Coulomb 7 kN; cracking: check valve 0.3 MPa in, breaker 0.5 MPa out
    # p_min = (1 + 0.5) MPa * A1/A2 + 7000/A2 + 0.3 MPa = 0.83333 + 0.27508 + 0.3 = 1.40842 MPa
    assert minimum_inlet_pressure(dn20, "extend", 1 * MPA) / MPA == pytest.approx(1.40842, rel=1e-4)
    # break-away needs the static 10 kN instead: + 3000/A2 = 0.11789 MPa
    assert minimum_inlet_pressure(dn20, "extend", 1 * MPA, breakaway=True) / MPA == pytest.approx(1.52631, rel=1e-4)


def test_vectorised_over_arrays(dn20):
    p = np.array([[5.0, 10.0], [20.0, 30.0]]) * MPA
    op = solve(dn20, "retract", p, 1 * MPA)
    assert op.flow.shape == (2, 2)
    for i in np.ndindex(p.shape):
        assert op.flow[i] == pytest.approx(solve(dn20, "retract", p[i], 1 * MPA).flow, rel=1e-12)

"""Steady cylinder flow from inlet and return pressure, Eqs. (15)–(18) and (27)–(30).

Notation as in the paper: A2 is the rod-less (piston) area, A1 the annulus; Q2 is the
flow into the chamber on the high-pressure side. Assumptions: the motion is steady
(a = 0 in Eq. 2), every restriction is a fixed orifice (Eq. 3) so that each side of the
cylinder has one combined coefficient (Eqs. 11, 14, 24, 26), and the fluid is
incompressible in steady motion, so the chamber flows are in the area ratio (Eqs. 4, 22).

The sign convention for ``force``: it is the paper's F in each equation, the net force
that the pressures must overcome in extension (Eq. 15: friction plus an external load
pushing the rod in) and the net force that helps retraction in Eq. (27) (an external load
pushing the rod in, minus friction). :func:`~hydrapos.physics.operating_point.solve`
builds it from a :class:`~hydrapos.params.Load`.
"""

from __future__ import annotations

import numpy as np


def k_extension(area_rod, area_rodless, k1x, k2x):
    """Combined coefficient of extension, Eq. (17) [m³/(s·√N)].

    .. math:: k_s = \\left[\\frac{A_1^3}{(k_1^x)^2 A_2^2} + \\frac{A_2}{(k_2^x)^2}\\right]^{-1/2}

    Parameters
    ----------
    area_rod : array_like
        A1, annulus area [m²].
    area_rodless : array_like
        A2, piston area [m²].
    k1x : array_like
        Combined coefficient of the return side, rod chamber → main return, Eq. (14)
        [m³/(s·√Pa)].
    k2x : array_like
        Combined coefficient of the supply side, main inlet → rod-less chamber, Eq. (11)
        [m³/(s·√Pa)].
    """
    return 1.0 / np.sqrt(area_rod**3 / (np.square(k1x) * area_rodless**2) + area_rodless / np.square(k2x))


def f_extension(p_in, p_out, area_rod, area_rodless, force):
    """Pressure function of extension, Eq. (16): f_s = √(p_in·A2 − p_out·A1 − F) [√N].

    Returns 0 where the pressures cannot overcome F (the cylinder does not move).
    """
    return np.sqrt(np.maximum(np.asarray(p_in) * area_rodless - np.asarray(p_out) * area_rod - force, 0.0))


def extension_flow(p_in, p_out, area_rod, area_rodless, k1x, k2x, force=0.0):
    """Steady flow into the rod-less chamber in extension, Eq. (15): Q2 = k_s·f_s [m³/s].

    Parameters
    ----------
    p_in, p_out : array_like
        Main inlet and return pressure [Pa].
    area_rod, area_rodless : array_like
        A1 and A2 [m²].
    k1x, k2x : array_like
        Combined coefficients, Eqs. (14) and (11) [m³/(s·√Pa)].
    force : array_like
        F, the force the pressures must overcome [N].

    Notes
    -----
    Valid for steady motion (no acceleration) with fixed restrictions; 0 where
    p_in·A2 − p_out·A1 ≤ F.
    """
    return k_extension(area_rod, area_rodless, k1x, k2x) * f_extension(p_in, p_out, area_rod, area_rodless, force)


def k_retraction(area_rod, area_rodless, k1x1, k2x2):
    """Combined coefficient of retraction, Eq. (29) with the misprint corrected [m³/(s·√N)].

    .. math:: k_h = \\left[\\frac{A_1}{(k_2^{x_2})^2} + \\frac{A_2^3}{(k_1^{x_1})^2 A_1^2}\\right]^{-1/2}

    The paper prints A₃³ in the second term; the force balance gives A₂³
    (derivation in ``docs/theory.md``).

    Parameters
    ----------
    area_rod, area_rodless : array_like
        A1 and A2 [m²].
    k1x1 : array_like
        Return side, rod-less chamber → main return, Eq. (26) [m³/(s·√Pa)].
    k2x2 : array_like
        Supply side, main inlet → rod chamber, Eq. (24) [m³/(s·√Pa)].
    """
    return 1.0 / np.sqrt(area_rod / np.square(k2x2) + area_rodless**3 / (np.square(k1x1) * area_rod**2))


def f_retraction(p_in, p_out, area_rod, area_rodless, force):
    """Pressure function of retraction, Eq. (28): f_h = √(p_in·A1 − p_out·A2 + F) [√N].

    Returns 0 where the pressures and F cannot move the piston in.
    """
    return np.sqrt(np.maximum(np.asarray(p_in) * area_rod - np.asarray(p_out) * area_rodless + force, 0.0))


def retraction_flow(p_in, p_out, area_rod, area_rodless, k1x1, k2x2, force=0.0):
    """Steady flow into the rod chamber in retraction, Eq. (27) corrected: Q2 = k_h·f_h [m³/s].

    Parameters
    ----------
    p_in, p_out : array_like
        Main inlet and return pressure [Pa].
    area_rod, area_rodless : array_like
        A1 and A2 [m²].
    k1x1, k2x2 : array_like
        Combined coefficients, Eqs. (26) and (24) [m³/(s·√Pa)].
    force : array_like
        F as in Eq. (27): the net force that helps retraction [N] (negative for friction).
    """
    return k_retraction(area_rod, area_rodless, k1x1, k2x2) * f_retraction(p_in, p_out, area_rod, area_rodless, force)


def stroke_from_flow(t, q, area):
    """Displacement by integrating flow over area, Eq. (18): L = ∫ Q/A dt [m].

    Trapezoidal integration of the samples ``q`` [m³/s] at times ``t`` [s] (1-D,
    strictly increasing) over the chamber area ``area`` [m²]; returns the cumulative
    displacement at every sample, starting at 0.
    """
    t = np.asarray(t, dtype=float)
    q = np.asarray(q, dtype=float)
    steps = 0.5 * (q[1:] + q[:-1]) * np.diff(t)
    return np.concatenate([[0.0], np.cumsum(steps)]) / area


def total_flow(unit_flows, axis=0):
    """Flow of several units from one supply, Eq. (30): Q_Z = Σ Q2^i [m³/s]."""
    return np.sum(np.asarray(unit_flows, dtype=float), axis=axis)

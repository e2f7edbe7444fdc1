"""The orifice law, Eq. (3): Q = C_V·A·√(2Δp/ρ) = k·√Δp.

Assumption (the paper's, section 2): the valves, the check valve and the ports have a
fixed opening while they are open, so each behaves as a fixed turbulent orifice whose
k does not depend on flow.
"""

from __future__ import annotations

import numpy as np


def orifice_flow(dp, k):
    """Flow through a fixed orifice, Eq. (3), signed with the pressure drop.

    Parameters
    ----------
    dp : array_like
        Pressure drop across the orifice [Pa]; negative drives reverse flow.
    k : array_like
        Flow coefficient [m³/(s·√Pa)], k > 0.

    Returns
    -------
    ndarray
        Flow Q = k·sign(Δp)·√|Δp| [m³/s].
    """
    dp = np.asarray(dp, dtype=float)
    return k * np.sign(dp) * np.sqrt(np.abs(dp))


def orifice_dp(q, k):
    """Pressure drop of a fixed orifice, the inverse of Eq. (3): Δp = Q·|Q|/k² [Pa].

    Parameters
    ----------
    q : array_like
        Flow [m³/s], signed.
    k : array_like
        Flow coefficient [m³/(s·√Pa)].
    """
    q = np.asarray(q, dtype=float)
    return q * np.abs(q) / np.square(k)


def restriction_dp(q, k, cracking_pressure=0.0):
    """Drop across a restriction with a cracking pressure (check valve, circuit breaker).

    Assumption: once open, a spring-loaded valve holds its cracking pressure and adds
    the orifice drop of Eq. (3) on top: Δp = p_crack + Q²/k² for Q > 0. At Q = 0 the
    valve is closed and the drop reported is 0 (any value up to p_crack is possible).

    Parameters
    ----------
    q : array_like
        Forward flow [m³/s], Q ≥ 0.
    k : array_like
        Flow coefficient of the open valve [m³/(s·√Pa)].
    cracking_pressure : array_like
        Pressure at which it opens [Pa].
    """
    q = np.asarray(q, dtype=float)
    return np.where(q > 0.0, cracking_pressure, 0.0) + orifice_dp(q, k)


def k_from_rated(rated_flow, rated_dp):
    """Flow coefficient from a rated point, Eq. (3): k = Q_r/√Δp_r [m³/(s·√Pa)].

    The directional valve's "250 L/min at 5 MPa" (Table 1) gives
    k = (250/60000 m³/s)/√(5·10⁶ Pa) = 1.863·10⁻⁶ m³/(s·√Pa).
    """
    return np.asarray(rated_flow, dtype=float) / np.sqrt(rated_dp)


def k_from_geometry(cd, area, density):
    """Flow coefficient from geometry, Eq. (3): k = C_V·A·√(2/ρ) [m³/(s·√Pa)].

    Parameters
    ----------
    cd : array_like
        Discharge (flow) coefficient C_V [-]; ~0.6–0.7 for a sharp-edged orifice.
    area : array_like
        Open area A [m²].
    density : array_like
        Fluid density ρ [kg/m³].
    """
    return cd * np.asarray(area, dtype=float) * np.sqrt(2.0 / np.asarray(density, dtype=float))

"""Pipe losses: Darcy friction, Eq. (19), with Altshul's λ, Eq. (20), and local losses,
Eq. (21).

Assumptions, each named where it acts:

- fully developed, incompressible flow in a straight round pipe of constant diameter;
- Altshul's correlation (via ``fluids.friction.Alshul_1952``) above Re = 4000, the
  Hagen–Poiseuille λ = 64/Re below Re = 2300, and λ interpolated linearly in Re in
  between. The paper checks turbulent flow only; the laminar branch matters near zero
  flow, and the interpolation keeps Δp(Q) continuous so that the steady equation
  always has a solution (the transition region is uncertain in any case);
- a joint's loss coefficient ξ does not depend on Re.
"""

from __future__ import annotations

import numpy as np
from fluids.vectorized import Alshul_1952

RE_LAMINAR = 2300.0  #: below this Re the flow is laminar
RE_TURBULENT = 4000.0  #: above this Re Altshul's correlation applies


def reynolds(q, diameter, kinematic_viscosity):
    """Reynolds number of pipe flow, Re = v·d/ν = 4|Q|/(π·d·ν) [-].

    Parameters
    ----------
    q : array_like
        Flow [m³/s].
    diameter : array_like
        Inner diameter [m].
    kinematic_viscosity : array_like
        ν [m²/s].
    """
    return 4.0 * np.abs(np.asarray(q, dtype=float)) / (np.pi * diameter * kinematic_viscosity)


def altshul(re, relative_roughness):
    """Altshul's friction factor, Eq. (20): λ = 0.11·(Δ/d + 68/Re)^0.25 [-].

    Computed by ``fluids.friction.Alshul_1952``. Valid for turbulent flow,
    Re > ~4000, and any relative roughness Δ/d.
    """
    return np.asarray(Alshul_1952(re, relative_roughness), dtype=float)


def friction_factor(re, relative_roughness):
    """Darcy friction factor λ for any Re > 0 [-].

    .. math:: λ = 64/Re \\; (Re < 2300), \\quad
              λ = 0.11 (Δ/d + 68/Re)^{0.25} \\; (Re > 4000)

    with linear interpolation in Re between the two (see module notes).

    Parameters
    ----------
    re : array_like
        Reynolds number, > 0.
    relative_roughness : array_like
        Δ/d [-].
    """
    re = np.asarray(re, dtype=float)
    eps = np.broadcast_to(np.asarray(relative_roughness, dtype=float), re.shape)
    re_safe = np.maximum(re, 1e-300)
    laminar = 64.0 / re_safe
    lam_end = 64.0 / RE_LAMINAR
    turb_start = altshul(np.full(re.shape, RE_TURBULENT), eps)
    w = np.clip((re - RE_LAMINAR) / (RE_TURBULENT - RE_LAMINAR), 0.0, 1.0)
    transition = lam_end + w * (turb_start - lam_end)
    turbulent = altshul(np.maximum(re, RE_TURBULENT), eps)
    return np.where(re < RE_LAMINAR, laminar, np.where(re > RE_TURBULENT, turbulent, transition))


def friction_dp(q, diameter, length, roughness, density, kinematic_viscosity):
    """Friction loss of a pipe, Eq. (19): p_f = 8ρλlQ²/(π²d⁵), signed with Q [Pa].

    Parameters
    ----------
    q : array_like
        Flow [m³/s].
    diameter, length, roughness : array_like
        Inner diameter d [m], length l [m], absolute roughness Δ [m].
    density : array_like
        ρ [kg/m³].
    kinematic_viscosity : array_like
        ν [m²/s], for Re.
    """
    q = np.asarray(q, dtype=float)
    re = reynolds(q, diameter, kinematic_viscosity)
    lam = friction_factor(re, roughness / diameter)
    return np.where(q == 0.0, 0.0, 8.0 * density * lam * length * q * np.abs(q) / (np.pi**2 * diameter**5))


def local_dp(q, diameter, xi, density):
    """Local (joint) loss, Eq. (21): p_ξ = 8ρξQ²/(π²d_ξ⁴), signed with Q [Pa].

    Parameters
    ----------
    q : array_like
        Flow [m³/s].
    diameter : array_like
        Inner diameter of the joint d_ξ [m].
    xi : array_like
        Local loss coefficient ξ [-].
    density : array_like
        ρ [kg/m³].
    """
    q = np.asarray(q, dtype=float)
    return 8.0 * density * xi * q * np.abs(q) / (np.pi**2 * diameter**4)


def pipe_dp(q, pipe, fluid):
    """Total drop of a :class:`~hydrapos.params.Pipe`: friction (19) plus its joints (21) [Pa]."""
    return friction_dp(q, pipe.diameter, pipe.length, pipe.roughness, fluid.density, fluid.kinematic_viscosity) + (
        pipe.joints * local_dp(q, pipe.joint_diameter, pipe.joint_xi, fluid.density)
    )

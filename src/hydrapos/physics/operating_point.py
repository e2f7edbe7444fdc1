"""The steady operating point of a whole circuit, with flow-dependent pipe losses.

Eq. (15) and Eq. (27) hold with constant coefficients. With real pipes, λ depends on
Re and so on the flow (Eqs. 19–20), and check valves add a cracking pressure; the
steady motion then solves the force balance, Eq. (2) with a = 0,

    (p_in − Σ Δp_i(Q_in))·A_in − (p_out + Σ Δp_j(Q_out))·A_out − F_resist = 0,

with Q_in = A_in·v and Q_out = A_out·v (continuity, Eqs. 4 and 22), for the piston speed
v. The left side falls monotonically with v, so a bracketing root finder
(``scipy.optimize.elementwise.find_root``) solves it elementwise over arrays of
operating points. Each component's drop at the solution are the paper's Eqs. (5)–(8).

Paths through Fig. 1 (components named as in :class:`~hydrapos.params.Circuit`):

- extend: main inlet → filter → valve P→C2 → pipe C2 → check valve → rod-less port →
  rod-less chamber; rod chamber → rod port → pipe C1 → valve C1→T → return breaker →
  main return;
- retract: main inlet → filter → valve P→C1 → pipe C1 → rod port → rod chamber;
  rod-less chamber → rod-less port → check valve (held open by the C1 pilot) → pipe C2
  → valve C2→T → return breaker → main return.

Assumptions: the C1 pilot holds the check valve fully open in retraction, so its
cracking pressure does not act and its open coefficient is that of free flow; both
sections of the directional valve have the same coefficient in P→C and C→T; friction in
steady motion is the Coulomb level (static friction acts only at break-away).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize.elementwise import find_root

from hydrapos.errors import OperatingPointError
from hydrapos.params.circuit import Circuit
from hydrapos.physics.orifice import k_from_geometry, orifice_dp, restriction_dp
from hydrapos.physics.pipes import pipe_dp


def port_k(circuit: Circuit) -> float:
    """Flow coefficient of a cylinder port (Table 1: d_r = d_c), Eq. (3) [m³/(s·√Pa)]."""
    cyl = circuit.cylinder
    return float(k_from_geometry(cyl.port_cd, math.pi / 4.0 * cyl.port_diameter**2, circuit.fluid.density))


#: component name -> its pressure drop [Pa] at a forward flow q [m³/s]
COMPONENTS: dict[str, Callable[[Circuit, np.ndarray], np.ndarray]] = {
    "filter": lambda c, q: restriction_dp(q, c.filter.k, c.filter.cracking_pressure),
    "valve_p_c2": lambda c, q: orifice_dp(q, c.valve.k),
    "valve_p_c1": lambda c, q: orifice_dp(q, c.valve.k),
    "valve_c1_t": lambda c, q: orifice_dp(q, c.valve.k),
    "valve_c2_t": lambda c, q: orifice_dp(q, c.valve.k),
    "pipe_c2": lambda c, q: pipe_dp(q, c.pipe_c2, c.fluid),
    "pipe_c1": lambda c, q: pipe_dp(q, c.pipe_c1, c.fluid),
    "check_valve": lambda c, q: restriction_dp(q, c.check_valve.k, c.check_valve.cracking_pressure),
    "check_valve_piloted": lambda c, q: orifice_dp(q, c.check_valve.k),
    "port_rodless": lambda c, q: orifice_dp(q, port_k(c)),
    "port_rod": lambda c, q: orifice_dp(q, port_k(c)),
    "return_breaker": lambda c, q: restriction_dp(q, c.return_breaker.k, c.return_breaker.cracking_pressure),
}

#: component name -> its cracking pressure [Pa] (the drop it holds at vanishing flow)
CRACKING: dict[str, Callable[[Circuit], float]] = {
    "filter": lambda c: c.filter.cracking_pressure,
    "check_valve": lambda c: c.check_valve.cracking_pressure,
    "return_breaker": lambda c: c.return_breaker.cracking_pressure,
}


@dataclass(frozen=True)
class Direction:
    """One direction of motion: its two flow paths, and which chamber takes flow."""

    inlet: tuple[str, ...]
    outlet: tuple[str, ...]
    extending: bool

    def areas(self, circuit: Circuit) -> tuple[float, float]:
        """(A_in, A_out): the area of the chamber that fills and of the one that empties."""
        a2, a1 = circuit.cylinder.area_rodless, circuit.cylinder.area_rod
        return (a2, a1) if self.extending else (a1, a2)

    def resisting_force(self, circuit: Circuit, external_force, friction: float) -> np.ndarray:
        """Force against the motion [N]: friction, plus the external force when extending,
        minus it when retracting (``external_force`` > 0 pushes the rod in)."""
        sign = 1.0 if self.extending else -1.0
        return sign * np.asarray(external_force, dtype=float) + friction


DIRECTIONS: dict[str, Direction] = {
    "extend": Direction(
        inlet=("filter", "valve_p_c2", "pipe_c2", "check_valve", "port_rodless"),
        outlet=("port_rod", "pipe_c1", "valve_c1_t", "return_breaker"),
        extending=True,
    ),
    "retract": Direction(
        inlet=("filter", "valve_p_c1", "pipe_c1", "port_rod"),
        outlet=("port_rodless", "check_valve_piloted", "pipe_c2", "valve_c2_t", "return_breaker"),
        extending=False,
    ),
}


def direction(name: str) -> Direction:
    """The :class:`Direction` called ``name`` ('extend' or 'retract')."""
    try:
        return DIRECTIONS[name]
    except KeyError:
        raise OperatingPointError(f"unknown direction {name!r} (known: {', '.join(DIRECTIONS)})") from None


def path_dp(circuit: Circuit, names: tuple[str, ...], q) -> np.ndarray:
    """Sum of the drops of the named components in series at flow ``q`` [Pa]."""
    return sum(COMPONENTS[n](circuit, q) for n in names)


@dataclass(frozen=True)
class OperatingPoint:
    """A steady operating point (arrays broadcast over the inputs). SI units.

    ``flow`` is Q2, the flow into the chamber on the high-pressure side; ``return_flow``
    the flow out of the other chamber; ``drops`` each component's pressure drop in path
    order, inlet path first.
    """

    direction: str
    p_in: np.ndarray
    p_out: np.ndarray
    external_force: np.ndarray
    speed: np.ndarray
    flow: np.ndarray
    return_flow: np.ndarray
    p_chamber_in: np.ndarray
    p_chamber_out: np.ndarray
    full_stroke_time: np.ndarray
    drops: dict[str, np.ndarray]

    @property
    def moving(self) -> np.ndarray:
        """True where the pressures move the piston."""
        return self.speed > 0.0


def minimum_inlet_pressure(circuit: Circuit, how: str, p_out, external_force=None, *, breakaway=False):
    """The inlet pressure below which the piston does not move [Pa].

    At vanishing flow only the cracking pressures remain in the paths, so the force
    balance gives p_min = (p_out + Σp_crack,out)·A_out/A_in + F_resist/A_in + Σp_crack,in.
    With ``breakaway`` the static friction (to start from rest) replaces the Coulomb level.
    """
    d = direction(how)
    a_in, a_out = d.areas(circuit)
    load = circuit.load
    f_ext = load.external_force if external_force is None else external_force
    friction = load.static_friction if breakaway else load.coulomb_friction
    crack_in = sum(CRACKING.get(n, lambda c: 0.0)(circuit) for n in d.inlet)
    crack_out = sum(CRACKING.get(n, lambda c: 0.0)(circuit) for n in d.outlet)
    f_res = d.resisting_force(circuit, f_ext, friction)
    return (np.asarray(p_out, dtype=float) + crack_out) * a_out / a_in + f_res / a_in + crack_in


def force_residual(circuit: Circuit, how: str, p_in, p_out, speed, external_force=None) -> np.ndarray:
    """Left side of the steady force balance at piston speed ``speed`` [N] (0 at the solution)."""
    d = direction(how)
    a_in, a_out = d.areas(circuit)
    f_ext = circuit.load.external_force if external_force is None else external_force
    v = np.asarray(speed, dtype=float)
    p_ch_in = p_in - path_dp(circuit, d.inlet, a_in * v)
    p_ch_out = p_out + path_dp(circuit, d.outlet, a_out * v)
    return p_ch_in * a_in - p_ch_out * a_out - d.resisting_force(circuit, f_ext, circuit.load.coulomb_friction)


def solve(circuit: Circuit, how: str, p_in, p_out, external_force=None) -> OperatingPoint:
    """Steady motion of the circuit at main inlet and return pressures (vectorised).

    Parameters
    ----------
    circuit : Circuit
        The parameters.
    how : {'extend', 'retract'}
        Direction of motion.
    p_in, p_out : array_like
        Main inlet and return pressure [Pa], broadcast together.
    external_force : array_like, optional
        External force on the rod [N], + pushes it in; default the circuit's load.

    Returns
    -------
    OperatingPoint
        Zero speed and flow (and an infinite stroke time) where the pressures cannot
        overcome friction and load; see :func:`minimum_inlet_pressure`.
    """
    d = direction(how)
    a_in, a_out = d.areas(circuit)
    f_ext = circuit.load.external_force if external_force is None else external_force
    p_in, p_out, f_ext = (np.asarray(x, dtype=float) for x in np.broadcast_arrays(p_in, p_out, f_ext))
    for name, arr in (("p_in", p_in), ("p_out", p_out), ("external_force", f_ext)):
        if not np.all(np.isfinite(arr)):
            raise OperatingPointError(f"{name} must be finite")

    def g(v, pi, po, fe):
        return force_residual(circuit, how, pi, po, v, fe)

    speed = np.zeros(p_in.shape)
    moving = p_in > minimum_inlet_pressure(circuit, how, p_out, f_ext)
    if np.any(moving):
        args = (p_in[moving], p_out[moving], f_ext[moving])
        hi = np.ones(args[0].shape)
        for _ in range(64):  # widen the bracket until the residual turns negative
            short = g(hi, *args) >= 0.0
            if not np.any(short):
                break
            hi = np.where(short, 2.0 * hi, hi)
        res = find_root(g, (np.zeros_like(hi), hi), args=args)
        if not np.all(res.success):
            raise OperatingPointError("steady solution did not converge")
        speed[moving] = res.x

    q_in, q_out = a_in * speed, a_out * speed
    drops = {n: np.asarray(COMPONENTS[n](circuit, q_in), dtype=float) for n in d.inlet}
    drops.update({n: np.asarray(COMPONENTS[n](circuit, q_out), dtype=float) for n in d.outlet})
    with np.errstate(divide="ignore"):
        t_full = np.where(speed > 0.0, circuit.cylinder.stroke / np.where(speed > 0, speed, 1.0), np.inf)
    return OperatingPoint(
        direction=how,
        p_in=p_in,
        p_out=p_out,
        external_force=f_ext,
        speed=speed,
        flow=q_in,
        return_flow=q_out,
        p_chamber_in=p_in - sum(drops[n] for n in d.inlet),
        p_chamber_out=p_out + sum(drops[n] for n in d.outlet),
        full_stroke_time=t_full,
        drops=drops,
    )

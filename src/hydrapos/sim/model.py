"""From a :class:`~hydrapos.params.Circuit` to the kernel's packed parameter vector.

Numerical settings that are not physics (sample rate, sub-steps, regularisations) live
in :class:`SolverSettings`, each with the reason for its default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hydrapos.errors import HydraposError
from hydrapos.params import Circuit, Pipe
from hydrapos.physics.operating_point import port_k
from hydrapos.sim import layout as L


class SimulationError(HydraposError, RuntimeError):
    """The simulation went unstable: names the circuit, the state and the time."""


@dataclass(frozen=True)
class SolverSettings:
    """Numerics of the plant; none of these is physics of the circuit.

    - ``sample_rate`` 2000 Hz: the bench's acquisition rate (section 3.2); one row per sample.
    - ``substeps`` 1: backward-Euler steps per sample (0.5 ms each); 2 halves the step.
    - ``orifice_transition`` 5 kPa: below this drop an orifice's flow turns linear in Δp, so
      its conductance stays finite at zero drop; it changes a flow by < 0.02 % at 0.2 MPa.
    - ``friction_velocity`` 0.1 mm/s: the friction force's tanh regularisation; below it a
      force under static friction creeps at most at this speed.
    - ``stop_stiffness`` 1e10 N/m: the end stops as a stiff one-sided spring (0.08 mm
      penetration at 31.5 MPa on the piston); ``stop_damping_ratio`` 0: no damper, backward
      Euler's own damping takes the bounce (a damper that engages within one step's travel
      made Newton cycle at contact).
    - ``min_gas_fraction`` 1e-6: dissolved gas that keeps absolute pressure above zero, as
      vapour would, even with no entrained air.
    - ``inertance`` True: fluid inertia ρl/A in the four pipes (water hammer, the ringing
      after a valve switches); False makes the pipes purely resistive.
    """

    sample_rate: float = 2000.0
    substeps: int = 1
    orifice_transition: float = 5.0e3
    friction_velocity: float = 1.0e-4
    stop_stiffness: float = 1.0e10
    stop_damping_ratio: float = 0.0
    min_gas_fraction: float = 1.0e-6
    inertance: bool = True

    @property
    def sample_dt(self) -> float:
        return 1.0 / self.sample_rate


def _pipe_block(pipe: Pipe, circuit: Circuit, inertance: bool) -> list[float]:
    rho, nu = circuit.fluid.density, circuit.fluid.kinematic_viscosity
    d, length = pipe.diameter, pipe.length
    area = math.pi / 4.0 * d**2
    cf = 8.0 * rho * length / (math.pi**2 * d**5)  # Eq. (19) without λ
    cl = pipe.joints * 8.0 * rho * pipe.joint_xi / (math.pi**2 * pipe.joint_diameter**4)  # Eq. (21)
    ref = 4.0 / (math.pi * d * nu)  # Re per unit flow
    inert = rho * length / area if inertance else 0.0
    return [cf, cl, ref, pipe.roughness / d, inert, pipe.volume, pipe.wall_modulus]


def pack(circuit: Circuit, settings: SolverSettings, *, supply_pressure: float | None = None,
         pump_flow: float | None = None, pump_ramp_time: float = 0.0) -> np.ndarray:
    """The packed parameter vector of one circuit (SI).

    ``supply_pressure`` is the relief valve setting (how the bench sets its system
    pressure, section 3.3); default the pump's. ``pump_flow`` overrides the nominal flow;
    with ``pump_ramp_time`` > 0 the pump flow rises linearly from 0 over that time.
    """
    c = circuit
    cyl, cv, pump, load = c.cylinder, c.check_valve, c.pump, c.load
    p_set = pump.relief_pressure if supply_pressure is None else supply_pressure
    if p_set <= pump.relief_override:
        raise SimulationError(f"supply pressure {p_set / 1e6:g} MPa must exceed the relief override "
                              f"{pump.relief_override / 1e6:g} MPa")
    mass = max(load.mass, 1.0)
    values = {
        "E_LIQ": c.fluid.bulk_modulus, "AIR": c.fluid.air_fraction, "P_ATM": 101325.0,
        "A2": cyl.area_rodless, "A1": cyl.area_rod, "STROKE": cyl.stroke,
        "V0A": cyl.dead_volume_rodless, "V0B": cyl.dead_volume_rod, "K_PORT": port_k(c),
        "K_FILTER": c.filter.k, "K_VALVE": c.valve.k, "T_DEAD": c.valve.dead_time,
        "T_OPEN": c.valve.opening_time, "T_CLOSE": c.valve.closing_time, "V_GAL": c.valve.gallery_volume,
        "K_CV": cv.k, "P_CRACK_CV": cv.cracking_pressure, "A_PILOT": math.pi / 4 * cv.pilot_piston_diameter**2,
        "A_SEAT": math.pi / 4 * cv.seat_diameter**2, "PILOT_SPAN": cv.pilot_span, "V_CV": cv.volume,
        "K_RB": c.return_breaker.k, "P_CRACK_RB": c.return_breaker.cracking_pressure,
        "Q_PUMP": pump.nominal_flow if pump_flow is None else pump_flow, "RAMP_T": pump_ramp_time,
        "P_SET": p_set, "OVERRIDE": pump.relief_override, "V_PUMP": pump.volume,
        "MASS": mass, "F_STATIC": load.static_friction, "F_COULOMB": load.coulomb_friction,
        "V_STRIBECK": load.stribeck_velocity,
        "DP_TR": settings.orifice_transition, "V_REG": settings.friction_velocity,
        "K_STOP": settings.stop_stiffness,
        "C_STOP": 2.0 * settings.stop_damping_ratio * math.sqrt(settings.stop_stiffness * mass),
        "AIR_MIN": settings.min_gas_fraction,
    }
    vec = np.empty(L.N_PARAM)
    for name, value in values.items():
        vec[L.P_INDEX[name]] = value
    for i, pipe in enumerate((c.supply_line, c.pipe_c2, c.pipe_c1, c.return_line)):
        vec[L.PIPE_BASE + i * L.PIPE_STRIDE: L.PIPE_BASE + (i + 1) * L.PIPE_STRIDE] = _pipe_block(pipe, c, settings.inertance)
    return vec


def initial_state(circuit: Circuit, x0: float, supply_pressure: float) -> np.ndarray:
    """At rest: the supply precharged to ``supply_pressure`` (0 for a cold start), the rest
    at tank pressure."""
    y = np.zeros(L.N_STATE)
    y[L.S_P0] = y[L.S_PIN] = supply_pressure
    y[L.S_X] = x0
    return y

"""The filling chamber's fluid, from the circuit's parameters: what the estimator needs to model
its compression at a move's start and its expansion into the run-on.

A move's inflow first compresses the fluid already in the filling chamber from its rest
pressure to the moving one, so the piston starts short by the chamber's length times the
fluid's relative volume change (the entrained air's, compressed isothermally, and the liquid's,
p/E); after the valve closes part of that expands into the run-on. On the simulated DN20 preset
a move's error at the valve-off grows with the chamber's length by 5.6-7.2 mm per metre
extending and 8.0-13.8 retracting (10-31.5 MPa, measured against start positions 50-550 and
350-850 mm, docs/estimation-log.md): the delays, identified on moves that start at the stops, do
not see it. The moving pressure is the inlet chamber's share of p_in in the circuit's steady
solution (``physics/operating_point.py``); the rest pressure is 0 gauge for the rod chamber
(open to the return) and the load's for the rod-less chamber (locked by the check valve).
Assumed, named: the shares are those at 20 MPa and no load (the solution's shares change by
less than 0.02 over 5-31.5 MPa); the chamber's dead volume and the hoses' are the same for
every move and stay in the delays; half the compressed volume expands into the run-on
(``EstimatorSettings.compression_release``, measured on the presets: 0.50 retracting, 0.56
extending).
"""

from __future__ import annotations

from hydrapos.params import Circuit


def shares(circuit: Circuit, p_in: float = 20e6) -> tuple[float, float]:
    """The filling chamber's pressure per inlet pressure in a steady move (extend, retract)."""
    from hydrapos.physics.operating_point import solve

    return tuple(float(solve(circuit, d, p_in, 0.05e6).p_chamber_in) / p_in for d in ("extend", "retract"))


def compression_settings(circuit: Circuit) -> dict[str, float]:
    """The estimator's settings for the chamber's compression (``EstimatorSettings.compression_*``)."""
    ext, ret = shares(circuit)
    return {"compression_air": circuit.fluid.air_fraction, "compression_modulus": circuit.fluid.bulk_modulus,
            "compression_share_extend": ext, "compression_share_retract": ret}

"""Steady operating points as engineering-unit records and text tables."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hydrapos.params import Circuit
from hydrapos.physics.operating_point import OperatingPoint
from hydrapos.units import from_si

#: human names of the components, in the order of Fig. 1
COMPONENT_LABELS = {
    "filter": "filter",
    "valve_p_c2": "valve P->C2",
    "valve_p_c1": "valve P->C1",
    "pipe_c2": "pipe C2",
    "pipe_c1": "pipe C1",
    "check_valve": "check valve",
    "check_valve_piloted": "check valve (piloted open)",
    "port_rodless": "rod-less port",
    "port_rod": "rod port",
    "valve_c1_t": "valve C1->T",
    "valve_c2_t": "valve C2->T",
    "return_breaker": "return breaker",
}


def point_records(circuit: Circuit, op: OperatingPoint) -> list[dict[str, Any]]:
    """One record per operating point, in engineering units (the ``--json`` output)."""
    records = []
    for i in np.ndindex(op.speed.shape):
        moving = bool(op.speed[i] > 0)
        t_full = float(op.full_stroke_time[i])
        flow_lpm = float(from_si(op.flow[i], "lpm"))
        records.append(
            {
                "circuit": circuit.name,
                "direction": op.direction,
                "p_in_mpa": float(from_si(op.p_in[i], "mpa")),
                "p_out_mpa": float(from_si(op.p_out[i], "mpa")),
                "load_kn": float(from_si(op.external_force[i], "kn")),
                "moving": moving,
                "flow_lpm": flow_lpm,
                "return_flow_lpm": float(from_si(op.return_flow[i], "lpm")),
                "speed_mm_s": float(from_si(op.speed[i], "mm")),
                "full_stroke_s": t_full if math.isfinite(t_full) else None,
                "p_chamber_in_mpa": float(from_si(op.p_chamber_in[i], "mpa")),
                "p_chamber_out_mpa": float(from_si(op.p_chamber_out[i], "mpa")),
                "pressure_drops_mpa": {n: float(from_si(v[i], "mpa")) for n, v in op.drops.items()},
                "exceeds_pump_flow": bool(op.flow[i] > circuit.pump.nominal_flow),
            }
        )
    return records


def format_point(rec: dict[str, Any]) -> str:
    """A single operating point as a readable block."""
    chambers = ("rod-less", "rod") if rec["direction"] == "extend" else ("rod", "rod-less")
    lines = [
        f"{rec['circuit']}  {rec['direction']}  p_in {rec['p_in_mpa']:.2f} MPa  "
        f"p_out {rec['p_out_mpa']:.2f} MPa  load {rec['load_kn']:.1f} kN",
        f"  flow            {rec['flow_lpm']:8.1f} L/min   (return {rec['return_flow_lpm']:.1f} L/min)",
        f"  piston speed    {rec['speed_mm_s']:8.1f} mm/s",
        f"  full stroke     {rec['full_stroke_s']:8.2f} s",
        f"  {chambers[0] + ' chamber':15s} {rec['p_chamber_in_mpa']:8.2f} MPa",
        f"  {chambers[1] + ' chamber':15s} {rec['p_chamber_out_mpa']:8.2f} MPa",
        "  pressure drops (MPa):",
    ]
    lines += [f"    {COMPONENT_LABELS[n]:27s} {dp:7.3f}" for n, dp in rec["pressure_drops_mpa"].items()]
    if rec["exceeds_pump_flow"]:
        lines.append("  note: this flow exceeds the pump's nominal flow; the pump cannot hold this p_in")
    return "\n".join(lines)


def format_sweep(records: list[dict[str, Any]]) -> str:
    """A sweep as one table; the three largest drops of each row are named."""
    head = (
        f"{'direction':9s} {'p_in':>6s} {'p_out':>6s} {'flow':>7s} {'speed':>7s} {'stroke':>7s}  largest drops\n"
        f"{'':9s} {'MPa':>6s} {'MPa':>6s} {'L/min':>7s} {'mm/s':>7s} {'s':>7s}  (MPa)"
    )
    rows = [head]
    for r in records:
        if not r["moving"]:
            rows.append(
                f"{r['direction']:9s} {r['p_in_mpa']:6.2f} {r['p_out_mpa']:6.2f} {'-':>7s} {'-':>7s} {'-':>7s}"
                "  does not move the load"
            )
            continue
        top = sorted(r["pressure_drops_mpa"].items(), key=lambda kv: -kv[1])[:3]
        drops = ", ".join(f"{COMPONENT_LABELS[n]} {dp:.2f}" for n, dp in top)
        mark = " *" if r["exceeds_pump_flow"] else ""
        rows.append(
            f"{r['direction']:9s} {r['p_in_mpa']:6.2f} {r['p_out_mpa']:6.2f} {r['flow_lpm']:7.1f} "
            f"{r['speed_mm_s']:7.1f} {r['full_stroke_s']:7.2f}  {drops}{mark}"
        )
    if any(r["exceeds_pump_flow"] for r in records):
        rows.append("* flow above the pump's nominal flow: the pump cannot hold that p_in")
    return "\n".join(rows)

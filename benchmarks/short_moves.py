"""Moves shorter than what a valve-off still lets the piston travel: pulses, read and controlled.

    python benchmarks/short_moves.py [--preset paper-dn20 ...] [--json FILE]

A valve-off ends the flow a stop delay later (DN20 extending: 113 ms, 20-27 mm at 20-31.5 MPa),
so a move shorter than that is a pulse: the command ends before, or soon after, the flow has
started. Two figures per circuit, each calibrated as ``hydrapos compare`` calibrates it:

- the estimator's reading of pulses of 10-300 ms from mid-stroke (450 mm) after a 1 s rest,
  both ways, at 5, 10, 20 and 31.5 MPa, against the simulator's true travel (the calibration with
  a displacement sensor's delays);
- closed-loop moves of 5, 10 and 20 mm both ways from 450 mm at 5, 10, 20 and 31.5 MPa, under 0
  and 20 kN (+ pushes the rod in; a load no calibration saw), 1 s at rest before each: the final
  error's worst and 95th percentile per strategy and load.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from pathlib import Path

import numpy as np

from hydrapos.control.compare import _controller, calibrate_for, settled_plant
from hydrapos.control.loop import run_moves
from hydrapos.estimation import StrokeEstimator
from hydrapos.params import load_preset
from hydrapos.sim.plant import Plant, Step

X0 = 0.45  # m: every pulse and move starts here, mid-stroke
PULSES_S = (0.01, 0.02, 0.04, 0.06, 0.08, 0.1, 0.15, 0.3)
PULSE_MPA = (5.0, 10.0, 20.0, 31.5)
MOVES_MM = (-20.0, -10.0, -5.0, 5.0, 10.0, 20.0)
MOVE_MPA = (5.0, 10.0, 20.0, 31.5)
LOADS_KN = (0.0, 20.0)
STRATEGIES = ("time-based", "pressure-based", "pressure + load observer", "self-calibrated + load observer", "sensor-feedback")


def pulses(circuit, calibration) -> list[dict]:
    """Each pulse's true travel and the estimate's [mm]."""
    rows = []
    for mpa, direction, length in itertools.product(PULSE_MPA, (1, -1), PULSES_S):
        df = Plant(circuit, supply_pressure=mpa * 1e6, x0=X0, seed=4).run(
            [Step(0, 1.0), Step(direction, length), Step(0, 1.5)])[0].to_dataframe()
        est = StrokeEstimator.from_calibration(calibration, circuit.cylinder.stroke, pipe=circuit.pipe_label)
        est.place(df["true_x_mm"].iloc[0] * 1e-3)
        out = est.update(df["time_s"].to_numpy(), df["valve_cmd"].to_numpy(), df["p_in_mpa"].to_numpy() * 1e6,
                         df["p_out_mpa"].to_numpy() * 1e6)
        start = df["true_x_mm"].iloc[0]
        rows.append({"supply_mpa": mpa, "direction": direction, "pulse_ms": length * 1e3,
                     "true_mm": float(df["true_x_mm"].iloc[-1] - start), "estimated_mm": float(out["x"][-1] * 1e3 - start)})
    return rows


def moves(circuit, tuning, strategy: str) -> list[dict]:
    """Every short move of the grid on one plant, one controller: its final error [mm]."""
    conds = list(itertools.product(MOVE_MPA, LOADS_KN, MOVES_MM))
    supply, load, distance = (np.array(c, dtype=float) for c in zip(*conds))
    plant = settled_plant(circuit, supply * 1e6, np.full(len(conds), X0), load * 1e3, 3)
    start = plant.step(np.zeros(len(conds), np.int8)).true["x"].copy()
    ctl = _controller(strategy, circuit, tuning, circuit.pipe_label, len(conds))
    results = run_moves(plant, ctl, start + distance * 1e-3, settle=1.0, rest=1.0, external_force=load * 1e3,
                        max_time=20.0)
    return [{"supply_mpa": s, "load_kn": f, "distance_mm": d, "status": r.status, "error_mm": r.error * 1e3}
            for (s, f, d), r in zip(conds, results)]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", nargs="+", default=["paper-dn20", "paper-dn10"])
    ap.add_argument("--json", type=Path, help="also write the figures as one JSON object")
    args = ap.parse_args(argv)
    figures = {}
    for name in args.preset:
        t0 = time.perf_counter()
        circuit = load_preset(name)
        tuning = calibrate_for(circuit, circuit.pipe_label)
        read = pulses(circuit, tuning.calibration)
        worst = max(read, key=lambda r: abs(r["estimated_mm"] - r["true_mm"]))
        print(f"{name}: pulses of {PULSES_S[0] * 1e3:g}-{PULSES_S[-1] * 1e3:g} ms at "
              f"{'/'.join(f'{p:g}' for p in PULSE_MPA)} MPa, both ways: the estimate's travel within "
              f"{abs(worst['estimated_mm'] - worst['true_mm']):.1f} mm of the piston's (worst: {worst['pulse_ms']:g} ms "
              f"{'extending' if worst['direction'] > 0 else 'retracting'} at {worst['supply_mpa']:g} MPa, "
              f"{worst['estimated_mm']:+.1f} against {worst['true_mm']:+.1f})")
        figures[name] = {"pulses": read, "moves": {}}
        for strategy in STRATEGIES:
            rows = moves(circuit, tuning, strategy)
            figures[name]["moves"][strategy] = rows
            for load in LOADS_KN:
                err = np.array([abs(r["error_mm"]) for r in rows if r["load_kn"] == load])
                bad = sum(r["status"] != "done" for r in rows if r["load_kn"] == load)
                print(f"  {strategy:<32} {load:4g} kN: {len(err)} moves of 5-20 mm, final error p95 "
                      f"{np.percentile(err, 95):5.1f} mm, worst {err.max():5.1f} mm"
                      f"{f', {bad} not done' if bad else ''}")
        print(f"  ({time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()

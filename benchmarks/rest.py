"""How long a cylinder rests before a move, against how well the load observer controls it.

    python benchmarks/rest.py [--preset paper-dn10] [--rest 1 10] [--json FILE]

The load observer compares each move's supply drop with the supply pressure at rest before it
(the hold level). On DN10 a 20 kN load moves the drop by 4-6 kPa, and after the 1 s rest of
``hydrapos compare`` the hold level is itself ~2.2 kPa uncertain (0.1 MPa sensor noise); the
estimator's long hold mean (``hold_memory``, 30 s) reads it to ~0.7 kPa after a 10 s rest on a
steady supply. This runs the controller with the load observer on one plant of 80 conditions
(the full grid's five moves and four loads, 0-30 kN, at 5, 10, 15 and 25 MPa; valve 80 ms,
seed 1), calibrated as ``hydrapos compare`` calibrates it, once per rest, and prints per band
the final error's 95th percentile and worst, and the rms error of the load it found. The
simulated supply is steady: a face's cycling pumps would restart the long mean (it follows a
moving supply from its 0.5 s mean) and give back part of the gain.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from hydrapos.control.compare import (BANDS, FULL_LOADS_KN, FULL_MOVES_MM, _controller, calibrate_for,
                                      settled_plant, with_valve_response)
from hydrapos.control.loop import run_moves
from hydrapos.estimation import kernel as EK
from hydrapos.params import load_preset

PRESSURES_MPA = (5.0, 10.0, 15.0, 25.0)


def run(rest: float, tuning, circuit) -> dict:
    conds = [(p, x0, t, load) for p in PRESSURES_MPA for x0, t in FULL_MOVES_MM for load in FULL_LOADS_KN]
    supply, x0, target, load = (np.array(c, dtype=float) for c in zip(*conds))
    plant = settled_plant(circuit, supply * 1e6, x0 * 1e-3, load * 1e3, 1)
    ctl = _controller("pressure + load observer", circuit, tuning, circuit.pipe_label, len(conds))
    results = run_moves(plant, ctl, target * 1e-3, external_force=load * 1e3, rest=rest)
    error = np.array([abs(r.error) for r in results]) * 1e3
    load_error = ctl.estimator.state[:, EK.LOAD] / 1e3 - load
    out = {}
    for band, (lo, hi), _ in BANDS:
        sel = (supply >= lo) & (supply < hi)
        out[band.removesuffix(" MPa")] = {
            "moves": int(sel.sum()), "p95_error_mm": float(np.percentile(error[sel], 95)),
            "max_error_mm": float(error[sel].max()), "load_rms_error_kn": float(np.sqrt(np.mean(load_error[sel] ** 2)))}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", default="paper-dn10")
    ap.add_argument("--rest", type=float, nargs="+", default=[1.0, 10.0], help="rests before the move [s]")
    ap.add_argument("--json", type=Path, help="also write the figures as one JSON object")
    args = ap.parse_args(argv)
    circuit = with_valve_response(load_preset(args.preset), 0.08)
    tuning = calibrate_for(circuit, circuit.pipe_label)
    figures = {}
    for rest in args.rest:
        t0 = time.perf_counter()
        figures[f"{rest:g}"] = res = run(rest, tuning, circuit)
        for band, f in res.items():
            print(f"{args.preset}, rest {rest:g} s, {band} MPa ({f['moves']} moves): p95 {f['p95_error_mm']:.1f} mm, "
                  f"worst {f['max_error_mm']:.1f} mm, load found to {f['load_rms_error_kn']:.1f} kN rms")
        print(f"  ({time.perf_counter() - t0:.0f} s)")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()

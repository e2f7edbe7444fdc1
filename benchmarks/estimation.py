"""Speed and accuracy of the stroke estimator, measured on this machine.

    python benchmarks/estimation.py [--json FILE]

Prints:

- batch throughput: samples per second on one core, one long log of 1500 cylinders;
- streaming: 1500 cylinders at 2 kHz fed in 10 ms chunks, the share of one core it takes;
- accuracy on simulator runs it was not calibrated on (other seeds, pressures between and
  beyond the calibration's, partial strokes, holds and reversals): the stroke error's worst
  case and 95th percentile over every sample, for operating points with the valve delays
  identified from two sensor logs (10 and 28 MPa) and without them, for self-calibration
  alone, each with and without the load observer, and for the paper's plain model (Eq. 15/27
  through the origin, F = 0, k from the structure of Eqs. 11, 14, 24, 26).

Targets (issue 4): >= 5e7 samples/s in batch; streaming 1500 cylinders at 2 kHz in <= 5 % of
one core; stroke error <= 9 mm at 10-31.5 MPa and <= 18 mm at 5-10 MPa after
self-calibration alone. The runs are those of ``hydrapos.experiments.accuracy`` (the demo's),
without load and under a 20 kN load no calibration saw.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from hydrapos.calibration.delays import identify_delays
from hydrapos.calibration.points import calibrate_points
from hydrapos.calibration.strokes import points_from_logs, self_calibrate
from hydrapos.control.compare import TRAINING
from hydrapos.estimation import StrokeEstimator
from hydrapos.experiments import accuracy
from hydrapos.experiments.paper import bench_sweep_runs
from hydrapos.params import load_preset
from hydrapos.sim.plant import Plant


def calibrate(circuit):
    """Operating points from sensor logs at 5, 12, 20, 31 MPa, delays from two sensor logs at
    10 and 28 MPa (the identification schedule the demo and `compare` use: two partial moves and
    two full strokes); and self-calibration from the same bench logs without the sensor."""
    runs = bench_sweep_runs(presets=("paper-dn20",), pressures_mpa=(5.0, 12.0, 20.0, 31.0))
    pts = points_from_logs([r.as_log() for _, _, _, r in runs], circuit, "DN20")
    cal = calibrate_points(pts, circuit).calibration
    logs = [Plant(circuit, supply_pressure=p, seed=seed).run(TRAINING)[0].as_log(f"train-{p / 1e6:g}")
            for p, seed in ((10e6, 9), (28e6, 8))]
    tuned, _ = identify_delays(logs, cal, circuit.cylinder.stroke, "DN20")
    selfcal = self_calibrate([r.as_log(displacement=False) for _, _, _, r in runs], circuit, "DN20")[0]
    return cal, tuned, selfcal


def measure_accuracy(circuit, cal, tuned, selfcal):
    cals = {"points + identified delays": tuned, "points, default delays": cal, "self-calibration alone": selfcal}
    makers = accuracy.estimators(circuit, cals, "DN20")
    out = {}
    for loads, label in (((0.0,), "no load"), ((20e3,), "unknown 20 kN load")):
        rows = accuracy.stroke_errors(accuracy.evaluation_runs(circuit, loads=loads), makers)
        print(f"-- {label}")
        print(accuracy.format_errors(rows))
        out[label] = rows
    return out


def speed(cal):
    n, m = 1500, 20000  # 1500 cylinders x 10 s at 2 kHz = 3e7 samples
    rng = np.random.default_rng(0)
    t = np.arange(1, m + 1) * 5e-4
    cmd = np.zeros((m, n))
    cmd[2000:12000] = 1
    cmd[14000:19000] = -1
    p_in = 20e6 + 1e5 * rng.standard_normal((m, n))
    p_out = 0.1e6 + 1e5 * rng.standard_normal((m, n))
    est = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=n)
    est.update(t[:10], cmd[:10], p_in[:10], p_out[:10])  # compile
    walls = []
    for _ in range(3):
        est = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=n)
        t0 = time.perf_counter()
        est.update(t, cmd, p_in, p_out)
        walls.append(time.perf_counter() - t0)
    batch_rate = n * m / statistics.median(walls)
    est = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=n)
    chunk = 20  # 10 ms at 2 kHz
    t0 = time.perf_counter()
    for k in range(0, m, chunk):
        est.update(t[k:k + chunk], cmd[k:k + chunk], p_in[k:k + chunk], p_out[k:k + chunk])
    wall = time.perf_counter() - t0
    share = wall / (m * 5e-4)
    print(f"batch: {batch_rate:.3g} samples/s on one core ({n} cylinders x {m} samples, median of 3)")
    print(f"streaming {n} cylinders at 2 kHz in 10 ms chunks: {100 * share:.1f} % of one core")
    return batch_rate, share


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="also write the figures as one JSON object")
    args = ap.parse_args(argv)
    circuit = load_preset("paper-dn20")
    cal, tuned, selfcal = calibrate(circuit)
    d = {k: round(v * 1e3, 2) if not k.startswith("delay_slope") else round(v * 1e9, 2)
         for k, v in tuned.delays.items() if k != "delay_pressure"}
    print(f"calibrated on operating points at 5, 12, 20, 31 MPa; valve delays from two sensor logs at 10 and "
          f"28 MPa: {d} (ms; slopes ms/MPa)")
    batch_rate, share = speed(cal)
    print("stroke error at every sample of runs not used for calibration (DN20, other seeds and pressures):")
    acc = measure_accuracy(circuit, cal, tuned, selfcal)
    figures = {"batch_samples_per_s": batch_rate, "streaming_1500_core_share": share, "accuracy": acc,
               "delays_ms": d}
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()

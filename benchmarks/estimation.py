"""Speed and accuracy of the stroke estimator, measured on this machine.

    python benchmarks/estimation.py [--json FILE]

Prints:

- batch throughput: samples per second on one core, one long log of 1500 cylinders;
- streaming: 1500 cylinders at 2 kHz fed in 10 ms chunks, the share of one core it takes;
- accuracy on simulator runs it was not calibrated on (other seeds, pressures between and
  beyond the calibration's, partial strokes, holds and reversals): the stroke error's worst
  case and 95th percentile over every sample, with the valve delays identified from two
  sensor logs (10 and 28 MPa), without them, and for the paper's plain model (Eq. 15/27 through the origin,
  F = 0, k from the structure of Eqs. 11, 14, 24, 26: filter, valve, check valve, breaker).

Targets (issue 4): >= 5e7 samples/s in batch; streaming 1500 cylinders at 2 kHz in <= 5 % of
one core; stroke error <= 9 mm at 10-31.5 MPa and <= 18 mm at 5-10 MPa after
self-calibration alone (self-calibration is not built yet: here the calibration is from
operating points and one sensor log).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np

from hydrapos.calibration.delays import identify_delays
from hydrapos.calibration.model import FlowModel
from hydrapos.calibration.points import calibrate_points
from hydrapos.calibration.strokes import points_from_logs
from hydrapos.estimation import StrokeEstimator
from hydrapos.experiments.paper import bench_sweep_runs
from hydrapos.params import load_preset
from hydrapos.physics.series import series_k
from hydrapos.physics.steady import k_extension, k_retraction
from hydrapos.sim.plant import Plant, Step

MOVES = [Step(0, 1.0), Step(1, 0.8), Step(0, 0.7), Step(1, 1.1), Step(0, 0.5), Step(-1, 0.9), Step(0, 0.5),
         Step(1, 12.0, True), Step(1, 0.3), Step(0, 0.5), Step(-1, 1.2), Step(1, 0.6), Step(0, 0.4),
         Step(-1, 30.0, True), Step(-1, 0.3)]


def plain_models(circuit):
    """The paper's Eqs. (15) and (27) with F = 0 and k from the structure."""
    c = circuit
    a2, a1 = c.cylinder.area_rodless, c.cylinder.area_rod
    k2x = series_k(c.filter.k, c.valve.k, c.check_valve.k)  # Eq. (11)
    k1x = series_k(c.valve.k, c.return_breaker.k)  # Eq. (14)
    k2x2 = series_k(c.filter.k, c.valve.k)  # Eq. (24)
    k1x1 = series_k(c.return_breaker.k, c.check_valve.k, c.valve.k)  # Eq. (26)
    ext = FlowModel("plain", "extend", "orifice", a2, a1, float(k_extension(a1, a2, k1x, k2x)), 0.0)
    ret = FlowModel("plain", "retract", "orifice", a1, a2, float(k_retraction(a1, a2, k1x1, k2x2)), 0.0)
    return ext, ret


def calibrate(circuit):
    runs = bench_sweep_runs(presets=("paper-dn20",), pressures_mpa=(5.0, 12.0, 20.0, 31.0))
    pts = points_from_logs([r.as_log() for _, _, _, r in runs], circuit, "DN20")
    cal = calibrate_points(pts, circuit).calibration
    logs = [Plant(circuit, supply_pressure=p, seed=seed).run(MOVES)[0].as_log(f"train-{p / 1e6:g}")
            for p, seed in ((10e6, 9), (28e6, 8))]
    tuned, _ = identify_delays(logs, cal, circuit.cylinder.stroke, "DN20")
    return cal, tuned


def accuracy(circuit, cal, tuned):
    out = {}
    stroke = circuit.cylinder.stroke
    ext_p, ret_p = plain_models(circuit)
    variants = {
        "calibrated + identified delays": lambda: StrokeEstimator.from_calibration(tuned, stroke, pipe="DN20"),
        "calibrated, default delays": lambda: StrokeEstimator.from_calibration(cal, stroke, pipe="DN20"),
        "paper's plain model": lambda: StrokeEstimator(ext_p, ret_p, stroke),
    }
    bands = {"5-10 MPa": (5.5e6, 7.5e6, 9.5e6), "10-31.5 MPa": (11e6, 16e6, 22e6, 27e6, 31.5e6)}
    for band, pressures in bands.items():
        runs = [Plant(circuit, supply_pressure=p, seed=100 + i).run(MOVES)[0] for i, p in enumerate(pressures)]
        for name, make in variants.items():
            errors = []
            for r in runs:
                o = make().update(r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
                errors.append(np.abs(o["x"] - r.true["x"]))
            e = np.concatenate(errors) * 1e3
            out[f"{band} {name}"] = {"max_mm": float(e.max()), "p95_mm": float(np.percentile(e, 95))}
            print(f"  {band:11s} {name:32s} worst {e.max():7.1f} mm   95th percentile {np.percentile(e, 95):7.1f} mm")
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
    cal, tuned = calibrate(circuit)
    d = {k: round(v * 1e3, 2) if not k.startswith("delay_slope") else round(v * 1e9, 2)
         for k, v in tuned.delays.items() if k != "delay_pressure"}
    print(f"calibrated on operating points at 5, 12, 20, 31 MPa; valve delays from two sensor logs at 10 and "
          f"28 MPa: {d} (ms; slopes ms/MPa)")
    batch_rate, share = speed(cal)
    print("stroke error at every sample of runs not used for calibration (DN20, other seeds and pressures):")
    acc = accuracy(circuit, cal, tuned)
    figures = {"batch_samples_per_s": batch_rate, "streaming_1500_core_share": share, "accuracy": acc,
               "delays_ms": d}
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()

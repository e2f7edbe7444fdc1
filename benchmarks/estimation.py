"""Speed and accuracy of the stroke estimator, measured on this machine.

    python benchmarks/estimation.py [--json FILE] [--speed-only | --accuracy-only]

Prints:

- speed, on a synthetic face (noise, no supply drop) and on a simulated one (windows of simulated
  runs): batch samples per second on one core through ``update`` ((M, N) in; also in 1 s blocks
  into one reused set of outputs, as a log written out block by block is taken), through
  ``update_by_cylinder`` ((N, M) in) and for the compiled loop alone, beside the machine's memory
  floor for the same traffic measured in the same run, and streaming 1500 cylinders at 2 kHz in
  10 ms chunks (with and without the load observer; every cylinder's moves as they are, and one
  cylinder in ten moving) and one sample per call (a closed loop's way) as the share of one
  core, and the stroke learner beside it (``StrokeLearner``, 10 ms
  chunks: the face's moves as they are, one cylinder in ten moving, none);
- accuracy on simulator runs it was not calibrated on (other seeds, pressures between and
  beyond the calibration's, partial strokes, holds and reversals; no load, an unknown 20 kN
  load, and a load that changes between 0 and 20 kN during the run): the stroke error's worst
  case and 95th percentile over every sample, for operating points with the valve delays
  identified from three sensor logs (10 and 28 MPa, 18 MPa under 15 kN: the stop delays
  follow the estimated load) and without them, for self-calibration alone and for
  self-calibrated k and F with the sensor logs' delays, each with and without the load
  observer, and for the paper's plain model (Eq. 15/27 through the origin, F = 0, k from the
  structure of Eqs. 11, 14, 24, 26).

Targets (issue 4): >= 5e7 samples/s in batch; streaming 1500 cylinders at 2 kHz in <= 5 % of
one core; stroke error <= 9 mm at 10-31.5 MPa and <= 18 mm at 5-10 MPa after
self-calibration alone. The runs are those of ``hydrapos.experiments.accuracy`` (the demo's),
without load, under a 20 kN load no calibration saw, and with a load that changes from 0 to
20 kN or back at the full extension or at the last full retraction.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from numba import njit

from hydrapos.calibration.delays import identify_delays
from hydrapos.calibration.learning import StrokeLearner
from hydrapos.calibration.points import calibrate_points
from hydrapos.calibration.strokes import points_from_logs, self_calibrate
from hydrapos.control.compare import delay_logs, self_calibration_logs
from hydrapos.estimation import EstimatorSettings, StrokeEstimator
from hydrapos.estimation import kernel as EK
from hydrapos.experiments import accuracy
from hydrapos.experiments.paper import bench_sweep_runs
from hydrapos.params import load_preset
from hydrapos.sim.plant import Plant


def calibrate(circuit):
    """Operating points from sensor logs at 5, 12, 20, 31 MPa, delays from three sensor logs of
    the working cycle (two partial moves and two full strokes): at 10 and 28 MPa without a load
    and at 18 MPa under 15 kN (``compare.delay_logs``, as in the demo); and self-calibration
    from the same bench logs without the sensor and the working cycle twice at 10 and 28 MPa
    without it (closures between stops), alone and with the delays of the sensor logs kept (a
    face where a few cylinders have a sensor: only k and F from this cylinder's closures)."""
    runs = bench_sweep_runs(presets=("paper-dn20",), pressures_mpa=(5.0, 12.0, 20.0, 31.0))
    pts = points_from_logs([r.as_log() for _, _, _, r in runs], circuit, "DN20")
    cal = calibrate_points(pts, circuit).calibration
    logs, loads = delay_logs(circuit)
    tuned, _ = identify_delays(logs, cal, circuit.cylinder.stroke, "DN20", loads=loads)
    field = [r.as_log(displacement=False) for _, _, _, r in runs] + self_calibration_logs(circuit)
    selfcal = self_calibrate(field, circuit, "DN20")[0]
    sister = self_calibrate(field, circuit, "DN20", delays=tuned.delays)[0]
    return cal, tuned, selfcal, sister


def measure_accuracy(circuit, cal, tuned, selfcal, sister):
    cals = {"points + identified delays": tuned, "points, default delays": cal, "self-calibration alone": selfcal,
            "self-calibrated, sensor delays": sister}
    makers = accuracy.estimators(circuit, cals, "DN20")
    out = {}
    sets = {"no load": lambda: accuracy.evaluation_runs(circuit, loads=(0.0,)),
            "unknown 20 kN load": lambda: accuracy.evaluation_runs(circuit, loads=(20e3,))}
    for before, after in ((0.0, 20e3), (20e3, 0.0)):
        for at, where in ((7, "the full extension"), (13, "the last full retraction")):
            sets[f"load {before / 1e3:g} -> {after / 1e3:g} kN from {where} on"] = (
                lambda before=before, after=after, at=at: accuracy.load_change_runs(circuit, before, after, at))
    for label, runs in sets.items():
        rows = accuracy.stroke_errors(runs(), makers)
        print(f"-- {label}")
        print(accuracy.format_errors(rows))
        out[label] = rows
    return out


def synthetic_face(n, m):
    """Noise around 20 MPa / 0.1 MPa with a move of each direction and no supply drop: the
    stop detector's branches see noise (a worst case for the processor's branch prediction)."""
    rng = np.random.default_rng(0)
    cmd = np.zeros((m, n))
    cmd[2000:12000] = 1
    cmd[14000:19000] = -1
    return cmd, 20e6 + 1e5 * rng.standard_normal((m, n)), 0.1e6 + 1e5 * rng.standard_normal((m, n))


def simulated_face(circuit, n, m):
    """Each cylinder a 10 s window (its own offset) of simulated runs of the evaluation's
    moves at 8-31 MPa, with Table 2's sensor noise: what a face's logs look like."""
    runs = [Plant(circuit, supply_pressure=p, seed=60 + i).run(accuracy.MOVES)[0]
            for i, p in enumerate((8e6, 14e6, 20e6, 26e6, 31e6))]
    cmd, p_in, p_out = (np.empty((m, n)) for _ in range(3))
    for j in range(n):
        r = runs[j % len(runs)]
        k = (j * 997) % (len(r.time) - m)
        cmd[:, j], p_in[:, j], p_out[:, j] = (r.valve_cmd[k:k + m], r.measured["p_in"][k:k + m],
                                             r.measured["p_out"][k:k + m])
    return cmd, p_in, p_out


@njit(cache=True)
def _memory_floor(cmd, p_in, p_out, x, sigma, flow, load, flags):
    """What any estimator must do per sample at least: read 3 arrays, write 5 (the machine's
    memory floor for the kernel's traffic; these machines are shared, so it is measured in the
    same run and the loop is quoted against it)."""
    n, m = cmd.shape
    for j in range(n):
        for i in range(m):
            v = cmd[j, i] + p_in[j, i] + p_out[j, i]
            x[j, i] = v
            sigma[j, i] = v
            flow[j, i] = v
            load[j, i] = v
            flags[j, i] = 1


BLOCK = 2000  # samples of a block when a log is taken block by block (1 s at 2 kHz)


def speed(cal, circuit, selfcal):
    """Per input: batch through ``update`` ((M, N) time-major in, read in place stretch by stretch;
    fresh outputs included, and in blocks of ``BLOCK`` samples into one set of outputs), batch through ``update_by_cylinder`` ((N, M) in, as a log grouped
    by cylinder comes: fresh outputs included), the compiled loop alone (outputs already in
    memory) beside the memory floor of its traffic, and streaming through ``update`` in 10 ms
    chunks (with and without the load observer; every cylinder moving as the face has it, and one
    in ten) and one sample per call (as a controller calls it every 0.5 ms). Medians of 3 (streaming: of 10 s in chunks, of 2 s sample by sample)."""
    n, m = 1500, 20000  # 1500 cylinders x 10 s at 2 kHz = 3e7 samples
    t = np.arange(1, m + 1) * 5e-4
    figures = {}

    def streaming(t, cmd, p_in, p_out, chunk, settings=None):
        """The share of one core that ``update`` takes in chunks of ``chunk`` samples at 2 kHz
        (the median of 3 passes over ``t``, each with a fresh estimator, its loop already compiled)."""
        StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=n, settings=settings).update(
            t[:1], cmd[:1], p_in[:1], p_out[:1])  # compiled (the observer's loop) before the clock
        shares = []
        for _ in range(3):
            est = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=n, settings=settings)
            t0 = time.perf_counter()
            for k in range(0, len(t), chunk):
                est.update(t[k:k + chunk], cmd[k:k + chunk], p_in[k:k + chunk], p_out[k:k + chunk])
            shares.append((time.perf_counter() - t0) / (len(t) * 5e-4))
        return statistics.median(shares)

    def median_rate(call):
        walls = []
        for _ in range(3):
            est = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=n)
            t0 = time.perf_counter()
            call(est)
            walls.append(time.perf_counter() - t0)
        return n * m / statistics.median(walls)

    def learning(cmd, p_in, p_out):
        """The share of one core that ``StrokeLearner.update`` takes beside the estimator, in 10 ms
        chunks at 2 kHz over the face's 10 s (a fresh learner): each chunk through the estimator
        first, untimed (its share is the streaming figure), then through the learner, timed, as a
        face's loop takes them (the chunk read once from memory, by the estimator)."""
        names = [f"{j:04d}" for j in range(n)]
        # with the self-calibration's models (a learner reads strokes against its full-stroke reference)
        StrokeLearner(selfcal, "DN20", names, 0.9, 2000.0).update(t[:1], cmd[:1], p_in[:1], p_out[:1])  # compiled first
        learner = StrokeLearner(selfcal, "DN20", names, 0.9, 2000.0)
        est = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=n)
        out = est.outputs(20)
        taken = 0.0
        for k in range(0, m, 20):
            chunk = (t[k:k + 20], cmd[k:k + 20], p_in[k:k + 20], p_out[k:k + 20])
            est.update(*chunk, out=out)
            t0 = time.perf_counter()
            learner.update(*chunk)
            taken += time.perf_counter() - t0
        return taken / (m * 5e-4)

    for label, make in (("synthetic", lambda: synthetic_face(n, m)), ("simulated", lambda: simulated_face(circuit, n, m))):
        cmd, p_in, p_out = make()
        StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=n).update(t[:10], cmd[:10], p_in[:10], p_out[:10])
        batch = median_rate(lambda est: est.update(t, cmd, p_in, p_out))
        block = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=n).outputs(BLOCK)

        def blocks(est):  # a log taken 1 s at a time into one set of outputs, as one written out block by block
            for k in range(0, m, BLOCK):
                est.update(t[k:k + BLOCK], cmd[k:k + BLOCK], p_in[k:k + BLOCK], p_out[k:k + BLOCK], out=block)

        in_blocks = median_rate(blocks)
        block = None
        rows = [np.ascontiguousarray(a.T) for a in (cmd, p_in, p_out)]
        by_cylinder = median_rate(lambda est: est.update_by_cylinder(t, *rows))
        outs = [np.zeros((n, m)) for _ in range(4)] + [np.zeros((n, m), np.uint8)]
        loop = median_rate(lambda est: EK.run(t, *rows, est.prm, est.state, *outs))
        _memory_floor(*(np.ascontiguousarray(a[:1, :10]) for a in rows + outs))  # compile (C layout, as timed)
        floor = median_rate(lambda est: _memory_floor(*rows, *outs))
        rows = outs = None  # free their 1.7 GB before the next face
        share = streaming(t, cmd, p_in, p_out, 20)  # 10 ms chunks at 2 kHz
        per_sample = streaming(t[:4000], cmd, p_in, p_out, 1)  # a closed loop's way, for 2 s of the face
        observed = streaming(t, cmd, p_in, p_out, 20, EstimatorSettings(observe_load=True))
        # one in ten of the cylinders moving (the others at rest, as a face's supports advance a few
        # at a time): the estimator without and with the load observer, and the learner beside it
        # (every cylinder's moves as they are, one in ten moving, none)
        tenth = np.where(np.arange(n) % 10 == 0, cmd, 0.0)
        share_tenth = streaming(t, tenth, p_in, p_out, 20)
        observed_tenth = streaming(t, tenth, p_in, p_out, 20, EstimatorSettings(observe_load=True))
        learn = [learning(c, p_in, p_out) for c in (cmd, tenth, np.zeros_like(cmd))]
        print(f"{label} face ({n} cylinders x {m} samples, one core, median of 3): batch through update "
              f"{batch:.3g} samples/s (in 1 s blocks into reused outputs {in_blocks:.3g}), through update_by_cylinder {by_cylinder:.3g} samples/s, compiled loop alone "
              f"{loop:.3g} samples/s (the memory floor, 3 arrays read and 5 written, {floor:.3g}); streaming at 2 kHz "
              f"in 10 ms chunks {100 * share:.1f} % of one core ({100 * observed:.1f} % with the load observer; one in ten "
              f"cylinders moving {100 * share_tenth:.1f} / {100 * observed_tenth:.1f} %), one "
              f"sample per call (a closed loop) {100 * per_sample:.1f} %; the stroke learner beside it in 10 ms chunks "
              f"{100 * learn[0]:.1f} % (one in ten cylinders moving {100 * learn[1]:.1f} %, none {100 * learn[2]:.1f} %)")
        figures[label] = {"batch_samples_per_s": batch, "batch_blocks_samples_per_s": in_blocks,
                          "batch_by_cylinder_samples_per_s": by_cylinder,
                          "loop_samples_per_s": loop, "memory_floor_samples_per_s": floor,
                          "streaming_core_share": share, "streaming_observer_core_share": observed,
                          "streaming_one_in_ten_moving_core_share": share_tenth,
                          "streaming_observer_one_in_ten_moving_core_share": observed_tenth,
                          "streaming_per_sample_core_share": per_sample,
                          "learner_core_share": dict(zip(("as_is", "one_in_ten_moving", "none_moving"), learn))}
    return figures


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="also write the figures as one JSON object")
    only = ap.add_mutually_exclusive_group()
    only.add_argument("--speed-only", action="store_true", help="measure the speed only, not the accuracy")
    only.add_argument("--accuracy-only", action="store_true", help="measure the accuracy only, not the speed")
    args = ap.parse_args(argv)
    circuit = load_preset("paper-dn20")
    cal, tuned, selfcal, sister = calibrate(circuit)

    def scale(key):  # s/Pa -> ms/MPa, s/N -> ms/kN, s -> ms
        return 1e9 if key.startswith("delay_slope") else 1e6 if key.startswith("delay_load") else 1e3

    d = {k: round(v * scale(k), 2) for k, v in tuned.delays.items() if k.startswith("delay_") and k != "delay_pressure"}
    print(f"calibrated on operating points at 5, 12, 20, 31 MPa; valve delays from three sensor logs (10 and 28 "
          f"MPa, 18 MPa under 15 kN): {d} (ms; slopes ms/MPa, load_off ms/kN)")
    figures = {"delays_ms": d}
    if not args.accuracy_only:
        figures["speed"] = speed(cal, circuit, selfcal)
    if not args.speed_only:
        print("stroke error at every sample of runs not used for calibration (DN20, other seeds and pressures):")
        figures["accuracy"] = measure_accuracy(circuit, cal, tuned, selfcal, sister)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()

"""The paper's whole pipeline, end to end, on the built-in presets (``hydrapos demo``).

1. Simulate the bench sweep (section 3.3): full strokes at 5-30 MPa, DN10 and DN20, 2 kHz
   logs with Table 2's sensors.
2. Calibrate from it, per pipe layout: from operating points (the displacement sensor, Eq. 31)
   and by self-calibration from the same logs with the displacement channel removed.
3. The Table-8-style flow error table (Eq. 32) with the leave-one-out error beside it.
4. Stroke-estimation accuracy on runs the calibration never saw (other seeds and pressures,
   partial strokes, holds, reversals, an unknown 20 kN load), against the paper's plain model;
   the delays from sensor logs of the working cycle at 10 and 28 MPa and at 18 MPa under 15 kN
   (``compare.delay_logs``); self-calibration alone adds the working cycle at 10 and 28 MPa
   without a sensor (its partial moves close on the stops), and again keeping the sensor logs'
   delays (a face's cylinder beside one with a sensor: only k and F are its own).
5. The control comparison (the quick grid, or the full one).
6. Moves to a stop on the main circuit (``control.to_stop``: both full strokes at the grid's six
   pressures under 0 and 20 kN), time-based control at its two margins against the pressure-based
   controller with the load observer: whether the piston gets there, how long the valve stays on
   against the stop, how long the move takes.
7. A face whose valves aged apart (``experiments.face.face_study``, on the second core during the
   control comparison and the moves to a stop): calibrated per cylinder without a sensor, then
   learnt at work after more service.
8. A self-contained HTML report and a summary for the terminal.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from hydrapos.calibration.delays import identify_delays
from hydrapos.calibration.points import calibrate_points, format_table, write_report
from hydrapos.calibration.strokes import points_from_logs, self_calibrate
from hydrapos.calibration.supply import describe_supply
from hydrapos.control import to_stop
from hydrapos.control.compare import PRESSURES_MPA, calibrate_for, compare, delay_logs, self_calibration_logs
from hydrapos.experiments import accuracy
from hydrapos.experiments.face import DEMO_CYLINDERS, SEED, face_study, plot_face_study
from hydrapos.experiments.paper import bench_sweep_runs
from hydrapos.params import load_preset
from hydrapos.report.html import Report

PRESETS = ("paper-dn20", "paper-dn10")
STOP_MOVES = ((0.0, None), (None, 0.0))  # the moves to a stop: both full strokes
STOP_STRATEGIES = ("time-based", "pressure + load observer")  # (`compare --to-stop` runs every strategy)
LOAD = 20e3  # N: the unknown load of half the evaluation runs


def _compile_estimator():
    """Compile the estimator's loops (both variants, both layouts) into numba's cache, and the
    functions of its kernel that others call directly: which loop a call needs, the pre-read of
    ``update``'s readings, the chamber's
    compression (the closures' fill; float64 arguments, as there) and the controllers' release
    (else both of the control comparison's workers compile it at once)."""
    import numpy as np

    from hydrapos.estimation import kernel

    kernel._kernel(False)
    kernel._kernel(True)
    kernel._observes(np.zeros((1, kernel.N_PARAM)))
    kernel.pre_read(*(np.zeros((2, 1)) for _ in range(3)))
    kernel._compression(1.0, 0.5, 1.0, 20e6, 0.0, 0.005, 2e9, 0.16, 0.87, 1.0)
    kernel.release_at(np.zeros((1, kernel.N_PARAM)), np.zeros((1, kernel.N_STATE)), np.ones(1), np.ones(1))


@contextlib.contextmanager
def _second_core():
    """A second process for the demo's work that does not wait on this one's. First it compiles
    the estimator's loops while this one simulates the bench sweep (whose simulator compiles on
    this core), and the calibration waits for that and then loads them from numba's cache
    (waiting, the two processes never compile one function at the same moment: numba numbers a
    function's cache files from the index it read, and two processes adding different signatures
    at once could pair an entry with the other's code). On a first run (an empty cache) release
    18's demo took 141 s by its own timing from a clean clone against 197 s without it; with a
    warm cache it only loads them, in seconds. Then it calibrates the second circuit while this
    process calibrates the first, and the quick grid's controllers (``compare.calibrate_for``)
    while this one measures the estimation's accuracy, and the face (``face_study``) while this one
    compares the controllers: the same computations as on one core, so
    the same figures (to the byte), in 87 s against 131 with numba's cache warm and 124 against
    158 from an empty one (one run each, 2026-12-22). On an error here its queued work is
    dropped (what it is running finishes first)."""
    pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"))
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        pool.shutdown()


def _calibrate_circuit(circuit, logs, field):
    """A circuit's flow models from its bench logs' operating points (the displacement sensor),
    and its self-calibration from the same logs without the sensor (``field``)."""
    pipe = circuit.pipe_label
    return calibrate_points(points_from_logs(logs, circuit, pipe), circuit), self_calibrate(field, circuit, pipe)[0]


def run_demo(out: Path, full: bool = False, progress=print, conditions=None, sweep_mpa=None,
             face_cylinders: int = DEMO_CYLINDERS, stop_pressures=PRESSURES_MPA) -> dict:
    """Run the pipeline into folder ``out``; returns the summary (also ``out/summary.json``).
    ``conditions``, ``sweep_mpa`` and ``stop_pressures`` shrink the control grid, the bench sweep
    and the moves to a stop, ``face_cylinders`` the face (0: none) (tests)."""
    stages = 7 if face_cylinders else 6
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    timings = {}
    report = Report("hydrapos demo: pressure-based stroke estimation and position control")
    circuits = {name: load_preset(name) for name in PRESETS}
    main = circuits[PRESETS[0]]
    report.paragraph(f"Circuits: {'; '.join(c.description for c in circuits.values())}. Everything below is "
                     "simulated by hydrapos (the paper's bench data are withheld); every figure is recomputed by "
                     "`hydrapos demo`.", "note")

    with _second_core() as helper:
        compiling = helper.submit(_compile_estimator)
        # 1. the bench sweep
        progress(f"1/{stages} simulating the bench sweep (full strokes at 5-30 MPa, DN10 and DN20) ...")
        t = time.perf_counter()
        sweep = bench_sweep_runs(presets=PRESETS, pressures_mpa=sweep_mpa)
        timings["bench sweep"] = time.perf_counter() - t

        # 2-3. calibration and the flow error table
        progress(f"2/{stages} calibrating from operating points and by self-calibration ...")
        t = time.perf_counter()
        compiling.result()
        logs = {name: tuple([r.as_log(f"{name}-{p:g}MPa", displacement=sensor) for n, p, _, r in sweep if n == name]
                            for sensor in (True, False)) for name in circuits}  # with the sensor, without
        # the other circuits on the second core, then the quick grid's controllers' calibration there
        beside = {name: helper.submit(_calibrate_circuit, c, *logs[name])
                  for name, c in circuits.items() if c is not main}
        tuning = None if full else helper.submit(calibrate_for, main, main.pipe_label)
        fits, selfcal = {}, {}
        report.heading("1. Calibration from the bench sweep (the paper's Table 8, with leave-one-out)")
        for name, c in circuits.items():
            pipe = c.pipe_label
            fit, selfcal[pipe] = beside[name].result() if name in beside else _calibrate_circuit(c, *logs[name])
            fits[pipe] = fit
            png = write_report(fit, out / f"calibration-{pipe}")[1]
            report.paragraph(f"{pipe}: flow model per direction fitted to the steady strokes (Eq. 31); the form "
                             "(orifice or free exponent) chosen by leave-one-out.")
            report.preformatted(format_table(fit))
            report.figure(png, f"{pipe}: measured against fitted flow, and the relative error per point (Eq. 32)")
            sc = selfcal[pipe]
            lines = [f"{m.direction}: k = {m.k:.4g}, F = {m.force / 1e3:.2f} kN; flow at 20 MPa "
                     f"{float(m.flow(20e6, 0.05e6)) * 60000:.1f} L/min against "
                     f"{float(fit.calibration.model(pipe, m.direction).flow(20e6, 0.05e6)) * 60000:.1f} L/min "
                     "from the operating points" for m in sc.models.values()]
            if sc.supply is not None:
                lines.append(describe_supply(sc.supply))
            report.paragraph(f"{pipe} self-calibration from the same logs without the displacement sensor "
                             f"(full strokes stop to stop, refitted on the closures between stops): "
                             + "; ".join(lines) + ".")
        point_rows = [dict(r) for f in fits.values() for r in f.rows]
        timings["calibration"] = time.perf_counter() - t

        # 4. stroke-estimation accuracy on the main circuit
        progress(f"3/{stages} stroke-estimation accuracy on runs the calibration never saw ...")
        t = time.perf_counter()
        pipe = main.pipe_label
        train, loads = delay_logs(main)
        tuned = identify_delays(train, fits[pipe].calibration, main.cylinder.stroke, pipe, loads=loads)[0]
        # the bench logs without the sensor and the working cycle: closures with partial moves
        field = logs[main.name][1] + self_calibration_logs(main)
        alone = self_calibrate(field, main, pipe)[0]
        # a face's cylinder without a sensor beside one with: k and F from its own closures, the
        # valve's delays from the sensor cylinder (the same valve and hoses)
        sister = self_calibrate(field, main, pipe, delays=tuned.delays)[0]
        cals = {"operating points + identified delays": tuned, "self-calibration alone": alone,
                "self-calibrated, sensor delays": sister}
        runs = accuracy.evaluation_runs(main, loads=(0.0, LOAD))
        makers = accuracy.estimators(main, cals, pipe)
        acc_rows = accuracy.stroke_errors(runs, makers)
        # the figure: of the upper band's runs under the load, the one the observer misses most
        band, observed = "10-31.5 MPa", "operating points + identified delays + load observer"
        run = accuracy.worst_run([r for r in runs[band] if r.true["f_ext"].max() > 0.0], makers[observed])
        shown = ("paper's plain model", "operating points + identified delays", observed, "self-calibration alone + load observer")
        trace_png = accuracy.plot_run(
            run, {k: makers[k] for k in shown}, out / "estimation-run.png", accuracy.BANDS[band][1],
            f"{pipe}, {run.metadata['supply_pressure_mpa']:g} MPa, an unknown {LOAD / 1e3:g} kN load: of the {band} runs "
            "the one the load observer misses most")
        timings["estimation accuracy"] = time.perf_counter() - t
        report.heading(f"2. Stroke estimation ({pipe}): error at every sample of runs the calibration never saw")
        report.paragraph(f"{sum(len(v) for v in runs.values())} runs at pressures between and beyond the calibration's, "
                         f"other seeds, partial strokes with holds and reversals, half of them under a {LOAD / 1e3:g} kN "
                         "load the calibration never saw. Targets: 9 mm (1 % of the stroke) at 10-31.5 MPa, 18 mm at "
                         "5-10 MPa.")
        report.table(acc_rows, {"band": "band", "estimator": "estimator", "runs": "runs", "max_mm": "worst [mm]",
                                "p95_mm": "95th pct [mm]", "target_mm": "target [mm]"}, 1,
                     mark=lambda r: "met" if r["max_mm"] <= r["target_mm"] else "miss")
        report.figure(trace_png, "one run, every sample: the estimates against the true stroke, their errors against the "
                                 "target, and the load the observer reads (the valve's commands move, hold and reverse it)")
        tunings = {} if tuning is None else {(main.name, 0.0): tuning.result()}
        # the face, on the second core while this one compares the controllers
        face = helper.submit(face_study, face_cylinders, SEED) if face_cylinders else None

        # 5. control comparison
        progress(f"4/{stages} control comparison ({'full' if full else 'quick'} grid) on the simulator ...")
        t = time.perf_counter()
        control_dir = out / "control"
        summary = compare(circuits if full else {main.name: main}, control_dir, quick=not full, conditions=conditions,
                          tunings=tunings)
        band_rows = json.loads((control_dir / "bands.json").read_text())
        timings["control comparison"] = time.perf_counter() - t
        report.heading("3. Position control: final error per strategy, in closed loop on the simulator")
        report.paragraph("Each strategy drives the same moves (both directions, targets from other starts) at 5-31.5 "
                         "MPa, with and without a load none of them was calibrated for; time-based control's speeds "
                         "are measured at 20 MPa without load (the pressure-scaled one scales them by the orifice law "
                         "with the supply it reads at rest). The self-calibrated controller's calibration saw no "
                         "displacement sensor at all (closures between stops). Targets for the pressure-based "
                         "controller: 95th percentile 9 mm at 10-31.5 MPa, 18 mm at 5-10 MPa.")
        report.table(band_rows, {"strategy": "strategy", "band": "band", "n_runs": "runs",
                                 "p95_error_mm": "95th pct [mm]", "max_error_mm": "worst [mm]",
                                 "target_p95_mm": "target [mm]"}, 1,
                     mark=lambda r: "met" if r["p95_error_mm"] <= r["target_p95_mm"] else "miss")
        for png, caption in (("error_vs_pressure.png", "95th-percentile final error against supply pressure"),
                             ("error_distribution.png", "every run's final error, per strategy"),
                             ("trajectory.png", "one move, every strategy, with the valve-off points")):
            if (control_dir / png).exists():
                report.figure(control_dir / png, caption)
        report.table(summary, {"strategy": "strategy", "supply_mpa": "supply [MPa]", "n_runs": "runs",
                               "mean_error_mm": "mean [mm]", "p95_error_mm": "95th pct [mm]",
                               "max_error_mm": "worst [mm]", "mean_time_s": "mean time [s]"}, 1)

        # 6. moves to a stop, the face still on the second core
        progress(f"5/{stages} moves to a stop on the simulator ...")
        t = time.perf_counter()
        stop_table = to_stop.compare_to_stop({main.name: main}, out / "to-stop", strategies=STOP_STRATEGIES,
                                             moves=STOP_MOVES, pressures=stop_pressures, workers=1,
                                             tunings={main.name: tunings[(main.name, 0.0)]} if tunings else None)
        stop_rows = to_stop.overall(stop_table)
        timings["moves to a stop"] = time.perf_counter() - t
        report.heading(f"4. Moves to a stop ({pipe}): does the piston get there, and how long is the valve on against it")
        report.paragraph(f"Both full strokes ({', '.join(to_stop.describe_moves(STOP_MOVES))}) at "
                         f"{', '.join(f'{p:g}' for p in stop_pressures)} MPa under 0 and 20 kN. Time-based control "
                         "holds the valve on for its time at the 20 MPa speed and a margin more (25 %, and 150 %, "
                         "which gets there at 5 MPa without a load); the pressure-based controller until its "
                         "estimator detects the stop from the pressures. Arrived: within 1 mm of the stop.")
        report.table(stop_table, {"strategy": "strategy", "supply_mpa": "supply [MPa]", "n_moves": "moves",
                                  "n_arrived": "arrived", "max_off_stop_mm": "rest off the stop, worst [mm]",
                                  "mean_on_at_stop_s": "on at the stop, mean [s]",
                                  "max_on_at_stop_s": "on at the stop, worst [s]", "mean_time_s": "move, mean [s]"}, 2)
        report.figure(out / "to-stop" / "to_stop.png", "where each move to a stop came to rest, and how long the "
                      "valve stayed on against the stop")

        face_rows = []
        if face is not None:
            progress(f"6/{stages} a face of {face_cylinders} cylinders whose valves aged apart (on the second core) ...")
            t = time.perf_counter()
            study = face.result()
            timings["face (waited for)"] = time.perf_counter() - t
            face_rows = study["rows"]
            report.heading(f"5. A face of {face_cylinders} DN20 cylinders whose valves aged apart, with no sensor")
            draws = study["draws"]
            report.paragraph(
                f"Each cylinder the DN20 circuit with its valve's k x {min(draws['valve_k']):.2f}-{max(draws['valve_k']):.2f}, "
                f"its response x {min(draws['response']):.2f}-{max(draws['response']):.2f} and its friction x "
                f"{min(draws['friction']):.2f}-{max(draws['friction']):.2f} (hydrapos experiment aged-face). Self-calibrated "
                "from two logs of the face (12 and 24 MPa, full strokes, no displacement sensor): the face's one "
                "calibration, and each cylinder's own k and valve delays (calibrate logs --self --per-cylinder); estimated "
                "on runs none of it saw (9, 18, 30 MPa, partial moves). Then every valve aged further (k x "
                f"{min(study['further_k']):.2f}-{max(study['further_k']):.2f}) and the face worked a day at 18 MPa: "
                f"each cylinder's k learnt from its {study['strokes_learnt']} full strokes (StrokeLearner, estimate "
                "--learn), against yesterday's calibration per cylinder, on the same runs of the aged face. Per "
                "calibration, each cylinder's worst stroke error: median, 95th percentile and worst over the cylinders.")
            report.table(face_rows, {"calibration": "calibration", "band": "band", "median_mm": "median [mm]",
                                     "p95_mm": "95th pct [mm]", "max_mm": "worst [mm]", "target_mm": "target [mm]"}, 1,
                         mark=lambda r: "met" if r["p95_mm"] <= r["target_mm"] else "miss")
            report.figure(plot_face_study(study, out / "face.png"), "each cylinder's worst error on the unseen runs, "
                          "per calibration")

    # 8. the report
    progress(f"{stages}/{stages} writing the report ...")
    timings["total"] = time.perf_counter() - t_start
    report.heading("Run")
    report.paragraph("Wall time per stage [s]: " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()), "note")
    result = {"points": point_rows, "estimation": acc_rows, "control_bands": band_rows, "control": summary,
              "to_stop": stop_rows, "face": face_rows, "timings_s": timings}
    (out / "summary.json").write_text(json.dumps(result, indent=2))
    result["report"] = str(report.write(out / "index.html"))
    return result


def format_summary(result: dict) -> str:
    """The terminal summary: flow fit, stroke estimation and control, each against its target."""
    lines = ["flow model from operating points (Eq. 32, |error| per point):"]
    for pipe in dict.fromkeys(r["pipe"] for r in result["points"]):
        for label, lo, hi, paper in (("below 10 MPa", 0.0, 10.0, "13 %, 20 % at single points"),
                                     ("10 MPa and above", 10.0, 40.0, "5 %")):
            sel = [r for r in result["points"] if r["pipe"] == pipe and lo <= r["p_in_mpa"] < hi]
            if sel:
                lines.append(f"  {pipe} p_in {label:16s}: {len(sel):2d} points, worst {max(r['error_pct'] for r in sel):.2f} %, "
                             f"leave-one-out worst {max(r['loo_error_pct'] for r in sel):.2f} %  (paper: {paper})")
    lines.append("")
    lines.append("stroke estimation, every sample of unseen runs (half under an unknown 20 kN load):")
    lines.append(accuracy.format_errors(result["estimation"]))
    lines.append("")
    lines.append("position control, final error (closed loop):")
    lines.append(f"  {'strategy':41s} {'band':12s} {'runs':>4s} {'p95':>8s} {'worst':>8s} {'target':>7s}")
    for b in result["control_bands"]:
        ok = "met" if b["p95_error_mm"] <= b["target_p95_mm"] else "NOT met"
        lines.append(f"  {b['strategy']:41s} {b['band']:12s} {b['n_runs']:4d} {b['p95_error_mm']:8.1f} "
                     f"{b['max_error_mm']:8.1f} {b['target_p95_mm']:7.0f}  {ok}")
    if result.get("to_stop"):
        lines.append("")
        lines.append("moves to a stop (both full strokes, six pressures, 0 and 20 kN; arrived: within 1 mm):")
        lines.append(to_stop.format_overall(result["to_stop"], "  "))
    if result.get("face"):
        lines.append("")
        lines.append("a face whose valves aged apart, no sensor: each cylinder's worst stroke error on unseen runs:")
        lines.append(f"  {'calibration':46s} {'band':12s} {'median':>7s} {'p95':>7s} {'worst':>7s} {'target':>7s}")
        for r in result["face"]:
            ok = "met" if r["p95_mm"] <= r["target_mm"] else "NOT met"
            lines.append(f"  {r['calibration']:46s} {r['band']:12s} {r['median_mm']:7.1f} {r['p95_mm']:7.1f} "
                         f"{r['max_mm']:7.1f} {r['target_mm']:7.0f}  {ok}")
    t = result["timings_s"]
    lines.append("")
    lines.append(f"total {t['total']:.0f} s (" + ", ".join(f"{k} {v:.0f} s" for k, v in t.items() if k != "total") + ")")
    return "\n".join(lines)


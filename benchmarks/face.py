"""Self-calibration of a face per cylinder, measured on simulator data.

    python benchmarks/face.py [--json FILE] [--cylinders N] [--seed S] [--no-control] [--by-move]

A face of N cylinders (default 24) whose valves have aged apart, as ``hydrapos experiment
aged-face`` makes it (``hydrapos.experiments.face``: each valve's port coefficient times a
log-normal draw, sigma 10 %, each cylinder's friction times 0.7-1.3, each cylinder its own
circuit and supply). Calibrated without a displacement sensor from two logs of the face (12 and
24 MPa, each cylinder extending, retracting and extending to its stops), the way ``hydrapos
calibrate logs --self`` and ``--self --per-cylinder`` do; then estimated on three runs none of it
saw (9, 18, 30 MPa, other seeds, partial moves between full ones). Prints:

- with ``--by-move``, each move of the unseen runs taken apart: the mean over the cylinders of
  how much the error changed over the move's first 0.4 s, from there to its valve-off, and over
  the 0.6 s after (each cylinder with its own k and valve delays);
- each cylinder's k found against the face's, beside the truth: the steady model's flow of that
  cylinder's circuit over the preset's (Eqs. 1-14), both over their face means;
- over the cylinders, the median, 95th percentile and worst of each cylinder's worst stroke error
  at 5-10 MPa (the 9 MPa run) and 10-31.5 MPa (18 and 30), for the face's one k and F, for
  each cylinder's own k with the face's valve delays, and with its own valve's;
- in closed loop (``--no-control`` leaves it out), every cylinder of the face moved once
  extending (200 -> 700 mm) and once retracting (700 -> 250 mm) at 9, 18 and 30 MPa after a 1 s
  rest: the final position error's median, 95th percentile and worst over those moves per band,
  for time-based control (today's practice: the design's speed at 20 MPa for every cylinder),
  pressure-based control with the face's one k, and pressure-based with each cylinder's own;
- after more service (every valve's k times a further log-normal draw, sigma 5 %): each valve's
  change as learnt from a day of work at 18 MPa (``StrokeLearner``) against the truth, and the
  unseen runs' errors with yesterday's calibration per cylinder and with the learnt one; in
  closed loop, the day of work driven by a learning pressure-based controller (each cylinder to
  its stops and back), then the closed loop's moves above with yesterday's calibration and with
  what the controller learnt.

Targets (issue 4, the estimator after self-calibration alone; issue 5, pressure-based control's
p95): <= 9 mm at 10-31.5 MPa and <= 18 mm at 5-10 MPa.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from hydrapos.calibration.strokes import per_cylinder_calibration, self_calibrate
from hydrapos.control.compare import REFERENCE_MPA
from hydrapos.control.controllers import PressureBased, TimeBased
from hydrapos.control.loop import run_moves
from hydrapos.experiments.face import (CYLINDERS, SEED, UNSEEN_RUNS, WORK, aged_face, aged_further, band_quantiles,
                                      calibration_logs, flow_ratios, learn_at_work, move_labels, unseen_errors,
                                      unseen_moves, unseen_runs)
from hydrapos.experiments.face import names as cylinder_names
from hydrapos.physics.operating_point import solve
from hydrapos.sim.plant import Plant, Step

MOVES = ((0.2, 0.7), (0.7, 0.25))  # m: (start, target) of the closed loop's extension and retraction
CONTROL_MPA = (9.0, 18.0, 30.0)


def band(p_mpa: float) -> str:
    return "5-10 MPa" if p_mpa < 10.0 else "10-31.5 MPa"


def quantiles(values) -> list[float]:
    v = np.asarray(values)
    return [float(np.median(v)), float(np.percentile(v, 95)), float(v.max())]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="also write the figures as one JSON object")
    ap.add_argument("--cylinders", type=int, default=CYLINDERS, help=f"cylinders of the face (default {CYLINDERS})")
    ap.add_argument("--seed", type=int, default=SEED, help=f"seed of the face's draws (default {SEED})")
    ap.add_argument("--no-control", action="store_true", help="leave the closed loop out")
    ap.add_argument("--by-move", action="store_true",
                    help="also split each unseen run's error by move (start / mid-move / after the off)")
    args = ap.parse_args(argv)
    base, circuits, draws = aged_face(args.cylinders, args.seed)
    names = cylinder_names(args.cylinders)
    t0 = time.perf_counter()
    logs = calibration_logs(circuits)
    t_sim = time.perf_counter() - t0
    cal, strokes = self_calibrate(logs, base, "DN20", per_cylinder=True)
    t_cal = time.perf_counter() - t0 - t_sim
    ranges = ", ".join(f"{k} x {v.min():.2f}-{v.max():.2f}" for k, v in draws.items())
    print(f"{args.cylinders} cylinders ({ranges}; seed {args.seed}); calibration logs simulated in {t_sim:.1f} s, "
          f"self-calibrated per cylinder in {t_cal:.1f} s ({len(strokes)} full strokes)")
    face = replace(cal, cylinders={}, cylinder_valves={})
    # each cylinder's own k with the face's delays, its factor refitted on its closures with them (as
    # a face whose delays come from a sensor cylinder is calibrated)
    calibrations = {"face": face, "own k": per_cylinder_calibration(face, strokes, logs, "DN20", None, base.cylinder.stroke),
                    "own k and valve": cal}

    figures = {"cylinders": args.cylinders, "seed": args.seed, "factors": {}}
    for d in ("extend", "retract"):
        truth = flow_ratios(base, circuits, d)
        found = np.array([cal.cylinders[(c, "DN20", d)].factor for c in names])
        miss = found / found.mean() / (truth / truth.mean()) - 1.0
        print(f"  {d:8s} k against the face's: truth {truth.min() / truth.mean():.3f}-{truth.max() / truth.mean():.3f}, "
              f"found within {100 * np.sqrt(np.mean(miss ** 2)):.2f} % rms, {100 * np.max(np.abs(miss)):.2f} % worst")
        figures["factors"][d] = {"rms_miss_pct": 100 * float(np.sqrt(np.mean(miss ** 2))),
                                 "max_miss_pct": 100 * float(np.max(np.abs(miss)))}
    response = np.array([c.valve.dead_time + c.valve.opening_time for c in circuits])
    dips = np.array([cal.cylinder_valves[c]["opening_dip"] if c in cal.cylinder_valves else np.nan for c in names])
    fit = np.polyfit(response, dips, 1)
    print(f"  valves' response {1e3 * response.min():.0f}-{1e3 * response.max():.0f} ms: their opening dips "
          f"{1e3 * np.nanmin(dips):.1f}-{1e3 * np.nanmax(dips):.1f} ms, a line in the response within "
          f"{1e3 * np.nanmax(np.abs(np.polyval(fit, response) - dips)):.1f} ms")

    runs = list(unseen_runs(circuits)) if args.by_move else None  # simulated once for both
    worst = unseen_errors(circuits, calibrations, base.cylinder.stroke, runs)
    print("  each cylinder's worst stroke error on the unseen runs (mm), over the cylinders: median / p95 / worst")
    figures["errors_mm"] = print_bands(worst, 16)
    if args.by_move:
        figures["by_move_mm"] = print_by_move(unseen_moves(circuits, cal, base.cylinder.stroke, runs))
        runs = None
    figures["in_service"] = in_service(base, circuits, names, cal, args.seed, control=not args.no_control)
    per = worst["own k and valve"].max(axis=0)
    j = int(np.argmax(per))
    print(f"  the worst cylinder with its own k and valve: {names[j]} ("
          + ", ".join(f"{k} x {v[j]:.2f}" for k, v in draws.items())
          + f"), {per[j]:.1f} mm; its worst with the face's {worst['face'][:, j].max():.1f} mm")
    figures["per_cylinder"] = {**{f"{k}_factor": v.tolist() for k, v in draws.items()},
                               **{f"worst_mm_{label.replace(' ', '_')}": w.max(axis=0).tolist() for label, w in worst.items()}}
    if not args.no_control:
        figures["control_mm"] = closed_loop(base, circuits, names, calibrations)
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))


def print_bands(worst, width: int) -> dict:
    """Print each calibration's median / p95 / worst per band (``band_quantiles``) and return them."""
    found = band_quantiles(worst)
    for label, per_band in found.items():
        print(f"    {label:{width}s} " + ";  ".join(f"{b} {q['median']:.1f} / {q['p95']:.1f} / {q['max']:.1f}"
                                                  for b, q in per_band.items()))
    return found


def print_by_move(split) -> dict:
    """Print the mean over the cylinders of each move's error change (``unseen_moves``: start, the
    first 0.4 s / mid-move / 0.6 s after the off) per unseen run, and return it."""
    mean = split.mean(axis=1)  # (runs, moves, 3)
    print("  each move's error change (mm, own k and valve, mean over the cylinders): start (its first 0.4 s) / "
          "mid-move / 0.6 s after the off")
    print(f"    {'move':20s}" + "".join(f"{p / 1e6:>19g} MPa" for p, _ in UNSEEN_RUNS))
    for m, label in enumerate(move_labels()):
        print(f"    {label:20s}" + "".join(f"{' / '.join(f'{v:+.1f}' for v in mean[i, m]):>23s}"
                                          for i in range(len(UNSEEN_RUNS))))
    return {f"{p / 1e6:g} MPa": {label: dict(zip(("start", "mid", "off"), mean[i, m].tolist()))
                                 for m, label in enumerate(move_labels())} for i, (p, _) in enumerate(UNSEEN_RUNS)}


def in_service(base, circuits, names, cal, seed, control=True) -> dict:
    """The face after more service (every valve's k times a further log-normal draw, σ 5 %):
    yesterday's calibration per cylinder against the k each cylinder learns from its full strokes
    in a day of work (``experiments.face.learn_at_work``), on the unseen runs; with ``control``, also
    in closed loop: the day of work driven by a learning controller, then the closed loop's moves
    with yesterday's calibration and with what it learnt."""
    aged, factors = aged_further(circuits, seed + 1)
    t0 = time.perf_counter()
    learner = learn_at_work(cal, aged, base.cylinder.stroke)
    learnt = learner.calibration_learnt()
    out = {"further_k_factor": factors.tolist(), "factors": {}}
    print(f"  after more service (valves' k x {factors.min():.3f}-{factors.max():.3f}), a day of work at "
          f"{WORK[0] / 1e6:g} MPa ({sum(learner.count[d].sum() for d in learner.count)} full strokes learnt):")
    for d in ("extend", "retract"):
        truth = flow_ratios(base, aged, d, (WORK[0],)) / flow_ratios(base, circuits, d, (WORK[0],))
        change = np.array([learnt.cylinders[(c, "DN20", d)].factor / cal.cylinders[(c, "DN20", d)].factor for c in names])
        miss = change / truth - 1.0
        print(f"    {d:8s} k learnt against yesterday's: the change found within {100 * np.sqrt(np.mean(miss ** 2)):.2f} % rms, "
              f"{100 * np.max(np.abs(miss)):.2f} % worst of the truth's")
        out["factors"][d] = {"rms_miss_pct": 100 * float(np.sqrt(np.mean(miss ** 2))),
                             "max_miss_pct": 100 * float(np.max(np.abs(miss)))}
    out["errors_mm"] = print_bands(unseen_errors(aged, {"yesterday's": cal, "learnt in service": learnt},
                                                 base.cylinder.stroke), 18)
    print(f"    ({time.perf_counter() - t0:.0f} s)")
    if control:
        learnt, strokes = learn_in_closed_loop(base, aged, names, cal)
        print(f"  after more service in closed loop: the day of work driven by a learning pressure-based controller "
              f"from yesterday's calibration (each cylinder to the extended stop and back, {strokes} full strokes):")
        out["control_mm"] = closed_loop(base, aged, names, {"yesterday's": cal, "learnt at work": learnt})
    return out


def learn_in_closed_loop(base, circuits, names, cal):
    """A day of work in closed loop at ``WORK``'s supply: every cylinder driven to the extended stop and
    back to the retracted one (a target at a stop: on until the stop is detected) by a pressure-based
    controller from ``cal`` that learns each cylinder's k as it goes; the calibration it learnt and
    its strokes."""
    stroke, n = base.cylinder.stroke, len(circuits)
    ctl = PressureBased(cal, stroke, pipe="DN20", cylinders=names, learn=True)
    plant = Plant(circuits, supply_pressure=WORK[0], seed=WORK[1])
    plant.run([Step(0, 0.5)])
    for target in (stroke, 0.0):
        run_moves(plant, ctl, np.full(n, target), rest=1.0, max_time=40.0)
    return ctl.learner.calibration_learnt(), int(sum(c.sum() for c in ctl.learner.count.values()))


def closed_loop(base, circuits, names, calibrations) -> dict:
    """Every cylinder's final error [mm] in closed loop per strategy, as median / p95 / worst per band."""
    stroke, n = base.cylinder.stroke, len(circuits)
    speeds = [abs(float(solve(base, d, REFERENCE_MPA * 1e6, 0.05e6).speed)) for d in ("extend", "retract")]
    strategies = {"time-based": lambda: TimeBased(stroke, *speeds, n=n)}
    for label, calibration in calibrations.items():
        strategies[f"pressure, {label}"] = (lambda c=calibration: PressureBased(c, stroke, pipe="DN20", cylinders=names))
    errors = {label: {"5-10 MPa": [], "10-31.5 MPa": []} for label in strategies}
    t0 = time.perf_counter()
    for i, p in enumerate(CONTROL_MPA):
        for x0, target in MOVES:
            for label, make in strategies.items():
                plant = Plant(circuits, supply_pressure=p * 1e6, x0=x0, seed=30 + i)
                plant.run([Step(0, 0.5)])  # settled before the controller watches
                for r in run_moves(plant, make(), np.full(n, target), rest=1.0):
                    errors[label][band(p)].append(1e3 * abs(r.error))
    print(f"  closed loop, final error (mm) over {n} cylinders x 2 moves per pressure, median / p95 / worst "
          f"({time.perf_counter() - t0:.0f} s):")
    out = {}
    for label, per_band in errors.items():
        out[label] = {b: dict(zip(("median", "p95", "max"), quantiles(v))) for b, v in per_band.items()}
        print(f"    {label:26s} " + ";  ".join(f"{b} " + " / ".join(f"{q:.1f}" for q in quantiles(v))
                                              for b, v in per_band.items()))
    return out


if __name__ == "__main__":
    main()

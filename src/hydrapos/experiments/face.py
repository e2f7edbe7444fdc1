"""A face whose valves aged apart: logs to calibrate per cylinder from, and runs it never saw.

Each cylinder is the paper-dn20 preset with its valve's port coefficient (both sections, P->C
and C->T) times a factor drawn log-normal (σ 10 %), its valve's response (dead time, opening and
closing times together) times one drawn log-normal (σ 30 %: the default face's 24 draws take
the preset's 50 ms to open to 33-129 ms), and its friction (static and Coulomb) times one drawn uniform in 0.7-1.3 (seals worn
apart: what the per-cylinder k assumes does not age).
Assumed: each cylinder is a circuit of its own with its own supply at the set pressure (a face's
shared main line, its drop along the face and the neighbours' moves are not simulated).

``hydrapos experiment aged-face --out DIR`` writes the face's logs as a face's logger would (one
file per supply pressure, the cylinders' rows interleaved with a ``cylinder`` column, no
displacement sensor, the simulator's truth as ``true_*`` columns), the day of work of the face
after more service (``service-18MPa``: every valve's k times a further draw, σ 5 %, to learn from
with ``estimate --learn``), and ``valves.csv``: each cylinder's draws and the truth to judge a
calibration by, the steady model's flow of its circuit over the preset's (Eqs. 1-14), its valve's
response (dead time + opening time), and the service's further k and the change of its flow at
18 MPa.
``benchmarks/face.py`` measures what the calibration per cylinder makes of them.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from hydrapos.calibration.learning import StrokeLearner
from hydrapos.calibration.model import Calibration
from hydrapos.estimation import StrokeEstimator
from hydrapos.io.tables import Log
from hydrapos.params import Circuit, load_preset
from hydrapos.physics.operating_point import solve
from hydrapos.sim.plant import Plant, Step
from hydrapos.sim.result import SimResult

#: the logs the face calibrates from: each cylinder extends, retracts and extends to its stops
CALIBRATE = [Step(0, 1.0), Step(1, 20.0, True), Step(1, 0.4), Step(0, 1.0), Step(-1, 30.0, True), Step(-1, 0.4),
             Step(0, 1.0), Step(1, 20.0, True), Step(1, 0.4), Step(0, 0.5)]
#: the runs it never sees: full moves with partial ones between
UNSEEN = [Step(0, 1.0), Step(1, 20.0, True), Step(0, 1.0), Step(-1, 3.0), Step(0, 1.0), Step(-1, 30.0, True),
          Step(0, 1.0), Step(1, 3.0), Step(0, 1.0), Step(-1, 2.0), Step(0, 1.0)]
CAL_RUNS = ((12e6, 1), (24e6, 2))  # (supply pressure [Pa], seed)
UNSEEN_RUNS = ((9e6, 11), (18e6, 12), (30e6, 13))
CYLINDERS = 24
SEED = 2026


def aged_face(n: int = CYLINDERS, seed: int = SEED) -> tuple[Circuit, list[Circuit], dict[str, np.ndarray]]:
    """The preset, the face's n circuits, and their draws: ``valve_k`` (log-normal, σ 0.1),
    ``response`` (log-normal, σ 0.3) and ``friction`` (uniform 0.7-1.3) factors."""
    base = load_preset("paper-dn20")
    rng = np.random.default_rng(seed)
    draws = {"valve_k": np.exp(rng.normal(0.0, 0.1, n)), "friction": rng.uniform(0.7, 1.3, n),
             "response": np.exp(rng.normal(0.0, 0.3, n))}
    v = base.valve
    circuits = [replace(base, valve=replace(v, k=v.k * kf, dead_time=v.dead_time * rf, opening_time=v.opening_time * rf,
                                            closing_time=v.closing_time * rf),
                        load=replace(base.load, static_friction=base.load.static_friction * ff,
                                     coulomb_friction=base.load.coulomb_friction * ff))
                for kf, ff, rf in zip(draws["valve_k"], draws["friction"], draws["response"])]
    return base, circuits, draws


def aged_further(circuits: list[Circuit], seed: int, sigma: float = 0.05) -> tuple[list[Circuit], np.ndarray]:
    """The face after more service: each valve's port coefficient times a further log-normal draw
    (``sigma``; its response and the friction as they were), and the draws."""
    factors = np.exp(np.random.default_rng(seed).normal(0.0, sigma, len(circuits)))
    return [replace(c, valve=replace(c.valve, k=c.valve.k * f)) for c, f in zip(circuits, factors)], factors


def calibration_logs(circuits: list[Circuit]) -> list[Log]:
    """The face's logs to calibrate from (``CAL_RUNS``, ``CALIBRATE``), one per cylinder and run,
    each named by its cylinder, without a displacement channel."""
    return [replace(r.as_log(f"face-{p / 1e6:.0f}MPa", displacement=False), cylinder=c)
            for p, seed in CAL_RUNS for c, r in zip(names(len(circuits)), Plant(circuits, supply_pressure=p, seed=seed).run(CALIBRATE))]


def unseen_runs(circuits: list[Circuit]):
    """The runs none of the calibration saw (``UNSEEN_RUNS``), simulated one after another: per run
    the face's results, one per cylinder."""
    for p, seed in UNSEEN_RUNS:
        yield Plant(circuits, supply_pressure=p, seed=seed).run(UNSEEN)


def _unseen_errors(circuits: list[Circuit], calibrations: dict[str, Calibration], stroke: float, runs=None):
    """The runs none of the calibration saw (``UNSEEN_RUNS``; ``runs``: their results, simulated
    already, else simulated here one at a time), each cylinder estimated with its own from each
    calibration: (run index, cylinder index, label, the log, the error trace [mm])."""
    cylinders = names(len(circuits))
    for i, results in enumerate(unseen_runs(circuits) if runs is None else runs):
        for j, (c, r) in enumerate(zip(cylinders, results)):
            log = r.as_log("unseen", displacement=False)
            for label, calibration in calibrations.items():
                est = StrokeEstimator.from_calibration(calibration, stroke, pipe="DN20", cylinders=[c])
                x = est.update(log.time, log.valve_cmd, log.channels["p_in"], log.channels["p_out"])["x"]
                yield i, j, label, log, 1e3 * (x - r.true["x"])


def unseen_errors(circuits: list[Circuit], calibrations: dict[str, Calibration], stroke: float,
                  runs=None) -> dict[str, np.ndarray]:
    """Each cylinder's worst stroke error [mm] on the runs it never saw (``UNSEEN_RUNS``, or their
    results ``runs`` of :func:`unseen_runs`), as (runs, cylinders), per calibration (each cylinder
    estimated with its own from it)."""
    worst = {label: np.zeros((len(UNSEEN_RUNS), len(circuits))) for label in calibrations}
    for i, j, label, _, err in _unseen_errors(circuits, calibrations, stroke, runs):
        worst[label][i, j] = np.max(np.abs(err))
    return worst


def move_split(err: np.ndarray, time: np.ndarray, cmd: np.ndarray, start: float = 0.4,
               after: float = 0.6) -> np.ndarray:
    """Per move (a run of one nonzero command) of a run's error trace ``err`` (estimate - piston):
    how much the error changed over its first ``start`` s (the start), from there to its last
    sample on (mid-move), and over ``after`` s past it (the run-on and any stop's re-zeroing),
    each from the sample before; rows (start, mid, off), in the units of ``err``. The three add
    up to the move's whole change, ``after`` s past its end."""
    edges = np.flatnonzero(np.diff(cmd) != 0) + 1
    bounds = np.r_[0, edges, len(cmd)]
    rows = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        if cmd[a] == 0:
            continue
        before = err[max(a - 1, 0)]
        s = min(int(np.searchsorted(time, time[a] + start)), b - 1)
        end = min(int(np.searchsorted(time, time[b - 1] + after)), len(err) - 1)
        rows.append((err[s] - before, err[b - 1] - err[s], err[end] - err[b - 1]))
    return np.array(rows).reshape(-1, 3)


def unseen_moves(circuits: list[Circuit], calibration: Calibration, stroke: float, runs=None) -> np.ndarray:
    """Each cylinder's error [mm] on the runs it never saw (``UNSEEN_RUNS``, or their results
    ``runs``) split by move (:func:`move_split`), each cylinder estimated with its own from
    ``calibration``: (runs, cylinders, moves, 3)."""
    split = [move_split(err, log.time, log.valve_cmd)
             for *_, log, err in _unseen_errors(circuits, {"": calibration}, stroke, runs)]
    return np.array(split).reshape(len(UNSEEN_RUNS), len(circuits), *split[0].shape)


def move_labels(schedule=UNSEEN) -> list[str]:
    """The moves of a schedule, as :func:`move_split` rows them (steps of one command in a row
    are one move): "extend to the stop", "retract 3 s", ..."""
    labels, last = [], 0
    for step in schedule:
        if step.command != 0 and step.command != last:
            way = "extend" if step.command > 0 else "retract"
            labels.append(f"{way} to the stop" if step.until_stop else f"{way} {step.duration:g} s")
        last = step.command
    return labels


#: the day of work a face learns from after more service: (supply pressure [Pa], seed)
WORK = (18e6, 21)


def learn_at_work(calibration: Calibration, circuits: list[Circuit], stroke: float) -> StrokeLearner:
    """A day of work (``WORK``: the calibration's schedule, each cylinder to its stops and back)
    through a learner started from ``calibration``."""
    cylinders = names(len(circuits))
    learner = StrokeLearner(calibration, "DN20", cylinders, stroke, 2000.0, at_stop=-1)
    for c, r in zip(cylinders, Plant(circuits, supply_pressure=WORK[0], seed=WORK[1]).run(CALIBRATE)):
        learner.update(r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"], cylinders=[c])
    return learner


def names(n: int) -> list[str]:
    """The cylinders' names along the face: 001, 002, ..."""
    return [f"{i + 1:03d}" for i in range(n)]


def flow_ratios(base: Circuit, circuits: list[Circuit], direction: str, pressures=tuple(p for p, _ in CAL_RUNS)) -> np.ndarray:
    """Each circuit's steady flow over the preset's at the given supply pressures (mean), the
    return at 0.05 MPa: what a cylinder's k against the preset's is."""
    return np.array([np.mean([solve(c, direction, p, 0.05e6).flow / solve(base, direction, p, 0.05e6).flow
                              for p in pressures]) for c in circuits])


def run_face(circuits: list[Circuit], supply_pressure: float, seed: int, schedule) -> list[SimResult]:
    """Every cylinder of the face through ``schedule`` at one supply pressure, each named."""
    runs = Plant(circuits, supply_pressure=supply_pressure, seed=seed).run(schedule, metadata={"experiment": "aged-face"})
    for name, r in zip(names(len(circuits)), runs):
        r.metadata["cylinder"] = name
    return runs


def write_face_log(runs: list[SimResult], path: Path) -> Path:
    """One face's log: every cylinder's rows, interleaved in time as a logger writes them, with
    the ``cylinder`` column; no displacement channel (a face's cylinders have none)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    frame = pd.concat([r.to_dataframe().drop(columns="x_mm") for r in runs])
    frame = frame.sort_values("time_s", kind="stable")
    table = pa.Table.from_pandas(frame, preserve_index=False)
    meta = {"experiment": "aged-face", "sample_rate_hz": runs[0].metadata["sample_rate_hz"],
            "supply_pressure_mpa": float(runs[0].metadata["supply_pressure_mpa"])}
    pq.write_table(table.replace_schema_metadata({**(table.schema.metadata or {}), b"hydrapos": json.dumps(meta).encode()}),
                   path)
    return path


def aged_face_experiment(out: Path) -> list[Path]:
    """The experiment: the face's logs and its valves' truth (module docstring)."""
    import pandas as pd

    base, circuits, draws = aged_face()
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    paths = []
    for kind, runs, schedule in (("face", CAL_RUNS, CALIBRATE), ("unseen", UNSEEN_RUNS, UNSEEN)):
        for p, seed in runs:
            paths.append(write_face_log(run_face(circuits, p, seed, schedule), logs / f"{kind}-{p / 1e6:g}MPa.parquet"))
    # after more service: the day of work of the face aged further, to learn from (estimate --learn)
    aged, further = aged_further(circuits, SEED + 1)
    paths.append(write_face_log(run_face(aged, *WORK, CALIBRATE), logs / f"service-{WORK[0] / 1e6:g}MPa.parquet"))
    served = [(WORK[0],)]
    table = pd.DataFrame({"cylinder": names(len(circuits)), "valve_k_factor": draws["valve_k"],
                          "valve_response_ms": [1e3 * (c.valve.dead_time + c.valve.opening_time) for c in circuits],
                          "friction_factor": draws["friction"], "flow_ratio_extend": flow_ratios(base, circuits, "extend"),
                          "flow_ratio_retract": flow_ratios(base, circuits, "retract"),
                          "service_valve_k_factor": further,
                          "service_flow_change_extend": flow_ratios(base, aged, "extend", *served)
                          / flow_ratios(base, circuits, "extend", *served),
                          "service_flow_change_retract": flow_ratios(base, aged, "retract", *served)
                          / flow_ratios(base, circuits, "retract", *served)})
    csv = out / "valves.csv"
    table.to_csv(csv, index=False, float_format="%.5f")
    return [csv] + paths


#: the demo's face: fewer cylinders than the benchmark's, the same draws' law
DEMO_CYLINDERS = 12
BANDS = {"5-10 MPa": [i for i, (p, _) in enumerate(UNSEEN_RUNS) if p < 10e6],
         "10-31.5 MPa": [i for i, (p, _) in enumerate(UNSEEN_RUNS) if p >= 10e6]}  # rows of unseen_errors


def band_quantiles(errors: dict[str, np.ndarray]) -> dict[str, dict[str, dict[str, float]]]:
    """Per calibration and band (``BANDS``), the median, 95th percentile and worst over the
    cylinders of each cylinder's worst error in the band's runs (``unseen_errors``' arrays)."""
    out = {}
    for label, w in errors.items():
        for band, runs in BANDS.items():
            per = w[runs].max(axis=0)
            out.setdefault(label, {})[band] = {"median": float(np.median(per)), "p95": float(np.percentile(per, 95)),
                                               "max": float(per.max())}
    return out


def face_study(n: int = DEMO_CYLINDERS, seed: int = SEED) -> dict:
    """The face end to end (what ``hydrapos demo`` shows of it): n cylinders aged apart,
    self-calibrated from ``CAL_RUNS`` without a sensor (the face's one calibration, and per
    cylinder), estimated on ``UNSEEN_RUNS``; then aged further (every valve's k × σ 5 %) and
    learnt from a day of work (``learn_at_work``), estimated on the same runs of the aged face
    with yesterday's calibration and the learnt one. Returns the draws, each calibration's rows
    (band, median / p95 / worst of each cylinder's worst error [mm]) and each cylinder's worst error."""
    from hydrapos.calibration.strokes import self_calibrate

    base, circuits, draws = aged_face(n, seed)
    stroke = base.cylinder.stroke
    cal = self_calibrate(calibration_logs(circuits), base, "DN20", per_cylinder=True)[0]
    errors = unseen_errors(circuits, {"the face's one calibration": replace(cal, cylinders={}, cylinder_valves={}),
                                      "per cylinder (k and valve)": cal}, stroke)
    aged, further = aged_further(circuits, seed + 1)
    learner = learn_at_work(cal, aged, stroke)
    errors.update(unseen_errors(aged, {"after more service, yesterday's per cylinder": cal,
                                       "after more service, learnt at work": learner.calibration_learnt()}, stroke))
    rows = [{"calibration": label, "band": band, **{f"{k}_mm": v for k, v in q.items()},
             "target_mm": 18.0 if band == "5-10 MPa" else 9.0}
            for label, per_band in band_quantiles(errors).items() for band, q in per_band.items()]
    return {"cylinders": n, "seed": seed, "draws": {k: v.tolist() for k, v in draws.items()},
            "further_k": further.tolist(), "strokes_learnt": int(sum(c.sum() for c in learner.count.values())),
            "rows": rows, "per_cylinder_mm": {k: w.max(axis=0).tolist() for k, w in errors.items()}}


def plot_face_study(study: dict, path: Path) -> Path:
    """Each cylinder's worst stroke error on the unseen runs, per calibration, against its valve's k."""
    from hydrapos.report.figures import pyplot, save

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 4.2))
    x = np.arange(study["cylinders"]) + 1
    for (label, worst), marker in zip(study["per_cylinder_mm"].items(), "oxs^"):
        ax.plot(x, worst, marker, label=label, ms=6, mfc="none" if marker in "os^" else None)
    ax.axhline(9.0, color="0.4", lw=0.8, ls="--", label="the 10-31.5 MPa target (9 mm)")
    ax.set_xlabel("cylinder along the face")
    ax.set_ylabel("worst stroke error on unseen runs [mm]")
    ax.set_yscale("log")
    from matplotlib.ticker import FixedLocator, NullFormatter, ScalarFormatter

    ax.yaxis.set_major_locator(FixedLocator([2, 5, 10, 20, 50, 100, 200]))
    ax.yaxis.set_major_formatter(ScalarFormatter())
    ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xticks(x)
    ax.set_xticklabels([f"{i}\n{k:.2f}" for i, k in zip(x, study["draws"]["valve_k"])], fontsize=7)
    ax.set_title(f"{study['cylinders']} cylinders, valves aged apart (second row of ticks: the valve's k factor)",
                 fontsize=9)
    ax.legend(fontsize=7)
    return save(fig, path)

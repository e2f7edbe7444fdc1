"""Stroke-estimation accuracy on simulator runs a calibration never saw.

The evaluation runs differ from the calibration's in seed, supply pressure (between and
beyond the calibration's) and schedule: partial strokes, holds and reversals, ending with two
full strokes (the stops re-zero). Every sample of every run is scored against the true stroke.
Used by ``hydrapos demo`` and ``benchmarks/estimation.py``.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from hydrapos.calibration.model import Calibration, FlowModel
from hydrapos.estimation import EstimatorSettings, StrokeEstimator
from hydrapos.params import Circuit
from hydrapos.physics.series import series_k
from hydrapos.physics.steady import k_extension, k_retraction
from hydrapos.sim.plant import Plant, Step
from hydrapos.sim.result import SimResult

MOVES = [Step(0, 1.0), Step(1, 0.8), Step(0, 0.7), Step(1, 1.1), Step(0, 0.5), Step(-1, 0.9), Step(0, 0.5),
         Step(1, 12.0, True), Step(1, 0.3), Step(0, 0.5), Step(-1, 1.2), Step(1, 0.6), Step(0, 0.4),
         Step(-1, 30.0, True), Step(-1, 0.3)]
#: the target bands of issue 4: evaluation pressures [Pa] and the stroke error target [m]
BANDS = {"5-10 MPa": ((5.5e6, 7.5e6, 9.5e6), 18e-3), "10-31.5 MPa": ((11e6, 16e6, 22e6, 27e6, 31.5e6), 9e-3)}


def plain_models(circuit: Circuit) -> tuple[FlowModel, FlowModel]:
    """The paper's Eqs. (15) and (27) with F = 0 and k from the structure of Eqs. (11), (14),
    (24), (26): filter, valve, check valve, breaker (no hoses)."""
    c = circuit
    a2, a1 = c.cylinder.area_rodless, c.cylinder.area_rod
    k2x = series_k(c.filter.k, c.valve.k, c.check_valve.k)  # Eq. (11)
    k1x = series_k(c.valve.k, c.return_breaker.k)  # Eq. (14)
    k2x2 = series_k(c.filter.k, c.valve.k)  # Eq. (24)
    k1x1 = series_k(c.return_breaker.k, c.check_valve.k, c.valve.k)  # Eq. (26)
    ext = FlowModel("plain", "extend", "orifice", a2, a1, float(k_extension(a1, a2, k1x, k2x)), 0.0)
    ret = FlowModel("plain", "retract", "orifice", a1, a2, float(k_retraction(a1, a2, k1x1, k2x2)), 0.0)
    return ext, ret


def _by_band(runs_at) -> dict[str, list]:
    """Per band, the runs ``runs_at(i, p)`` gives for each of its pressures ``p`` (index ``i``)."""
    return {band: [r for i, p in enumerate(pressures) for r in runs_at(i, p)]
            for band, (pressures, _) in BANDS.items()}


def _run(circuit: Circuit, p: float, seed: int, loads) -> SimResult:
    """One run of :data:`MOVES` at supply pressure ``p`` [Pa], move k under ``loads[k]`` [N]."""
    return Plant(circuit, supply_pressure=p, seed=seed).run([replace(s, external_force=f)
                                                             for s, f in zip(MOVES, loads)])[0]


def evaluation_runs(circuit: Circuit, loads=(0.0,), seed: int = 100) -> dict[str, list]:
    """Per band, the evaluation runs (one per pressure and load; loads [N] unknown to the
    calibration, + pushes the rod in)."""
    return _by_band(lambda i, p: [_run(circuit, p, seed + 10 * i + j, [load] * len(MOVES))
                                  for j, load in enumerate(loads)])


def load_change_runs(circuit: Circuit, before: float, after: float, at: int, seed: int = 900) -> dict[str, list]:
    """Per band, one run per pressure whose load [N] changes from ``before`` to ``after`` at move
    ``at`` of :data:`MOVES` (7: the full extension, with partial moves after it; 13: the last
    full retraction, which must learn the new load within itself): what the load observer's
    carrying of a load from move to move costs when the load does change."""
    loads = [before if k < at else after for k in range(len(MOVES))]
    return _by_band(lambda i, p: [_run(circuit, p, seed + 10 * i + at, loads)])


def estimators(circuit: Circuit, calibrations: dict[str, Calibration], pipe: str) -> dict:
    """Named makers of estimators: each calibration as given (with its delays, without the load
    observer), the same with the load observer where the calibration has a supply relation,
    and the paper's plain model."""
    stroke = circuit.cylinder.stroke
    made = {}
    for name, cal in calibrations.items():
        made[name] = lambda cal=cal: StrokeEstimator.from_calibration(cal, stroke, pipe=pipe)
        if cal.supply is not None:
            made[f"{name} + load observer"] = lambda cal=cal: StrokeEstimator.from_calibration(
                cal, stroke, pipe=pipe, settings=EstimatorSettings(observe_load=True))
    ext, ret = plain_models(circuit)
    made["paper's plain model"] = lambda: StrokeEstimator(ext, ret, stroke)
    return made


def _estimate(make, run: SimResult) -> dict:
    """A fresh estimator from ``make()`` over the whole of ``run``'s readings."""
    return make().update(run.time, run.valve_cmd, run.measured["p_in"], run.measured["p_out"])


def stroke_errors(runs_by_band: dict[str, list], makers: dict) -> list[dict]:
    """Worst and 95th-percentile stroke error over every sample, per band and estimator."""
    rows = []
    for band, runs in runs_by_band.items():
        for name, make in makers.items():
            e = np.concatenate([np.abs(_estimate(make, r)["x"] - r.true["x"]) for r in runs])
            rows.append({"band": band, "estimator": name, "runs": len(runs), "max_mm": float(e.max() * 1e3),
                         "p95_mm": float(np.percentile(e, 95) * 1e3), "target_mm": BANDS[band][1] * 1e3})
    return rows


def format_errors(rows: list[dict]) -> str:
    lines = [f"{'band':12s} {'estimator':54s} {'runs':>4s} {'worst':>8s} {'p95':>8s} {'target':>7s}",
             f"{'':12s} {'':54s} {'':>4s} {'mm':>8s} {'mm':>8s} {'mm':>7s}"]
    for r in rows:
        lines.append(f"{r['band']:12s} {r['estimator']:54s} {r['runs']:4d} {r['max_mm']:8.1f} {r['p95_mm']:8.1f} "
                     f"{r['target_mm']:7.0f}")
    return "\n".join(lines)


def worst_run(runs: list, make) -> SimResult:
    """The run of ``runs`` whose estimate by ``make()`` strays furthest from the true stroke."""
    return max(runs, key=lambda r: float(np.max(np.abs(_estimate(make, r)["x"] - r.true["x"]))))


def plot_run(run: SimResult, makers: dict, path, target: float, title: str = ""):
    """One run as the estimators saw it: the true stroke and each estimate (top), each error with
    the first observer's ±sigma and the band's target (middle; the paper's plain model, hundreds
    of mm off, only on top), the true load and each load observer's (bottom). PNG to ``path``."""
    from hydrapos.report.figures import pyplot, save

    t = run.time
    outs = {name: _estimate(make, run) for name, make in makers.items()}
    plt = pyplot()
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True, gridspec_kw={"height_ratios": [2, 2, 1]})
    ax[0].plot(t, run.true["x"] * 1e3, color="k", lw=1.6, label="true stroke")
    shaded = False
    for (name, out), colour in zip(outs.items(), colours):
        ax[0].plot(t, out["x"] * 1e3, lw=0.9, color=colour, label=name)
        if name.startswith("paper"):
            continue
        err = (out["x"] - run.true["x"]) * 1e3
        ax[1].plot(t, err, lw=0.9, color=colour, label=f"{name} (worst {np.max(np.abs(err)):.1f} mm)")
        if "observer" in name:
            if not shaded:  # the first observer's own uncertainty, about its estimate's error
                ax[1].fill_between(t, err - out["sigma"] * 1e3, err + out["sigma"] * 1e3, color=colour, alpha=0.15,
                                   lw=0, label=f"{name}: ± its sigma")
                shaded = True
            ax[2].plot(t, out["load"] / 1e3, lw=0.9, color=colour, label=name)
    for sign in (-1, 1):
        ax[1].axhline(sign * target * 1e3, color="r", ls="--", lw=0.8, label="target" if sign > 0 else None)
    ax[2].plot(t, run.true["f_ext"] / 1e3, color="k", lw=1.4, label="true load")
    ax[0].set_ylabel("stroke [mm]")
    ax[1].set_ylabel("estimate − true [mm]")
    ax[2].set_ylabel("load [kN]\n(+ pushes the rod in)")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7, loc="best")
    fig.suptitle(title, fontsize=10)
    return save(fig, path)

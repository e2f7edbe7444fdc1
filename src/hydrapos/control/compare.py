"""Every strategy over a grid of conditions, on the simulator: how far each misses its target.

The conditions vary what a face varies — supply pressure, load, where the move starts and
ends, its direction — and none of them is the time-based controller's calibration (20 MPa,
no load) except by chance. The pressure-based controller is calibrated once, on simulated
bench operating points and one sensor log (``calibration.points``, ``calibration.delays``).

``--quick`` (what the tests and the demo run) is a reduced grid on the preset's pipe layout;
the full grid adds loads, targets and seeds. Runs are spread over the machine's cores.
"""

from __future__ import annotations

import itertools
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hydrapos.calibration.delays import identify_delays
from hydrapos.calibration.model import Calibration
from hydrapos.calibration.points import calibrate_points
from hydrapos.calibration.strokes import points_from_logs
from hydrapos.control.controllers import PressureBased, SensorFeedback, TimeBased
from hydrapos.control.loop import run_move
from hydrapos.params import Circuit
from hydrapos.physics.operating_point import solve
from hydrapos.sim.plant import Plant, Step

REFERENCE_MPA = 20.0  # where the time-based controller's speeds are measured


@dataclass(frozen=True)
class Condition:
    supply_mpa: float
    x0_mm: float
    target_mm: float
    load_kn: float
    seed: int


def grid(quick: bool) -> list[Condition]:
    """The conditions: supply 5-31.5 MPa, targets 100-800 mm from other starts, both directions,
    loads 0-30 kN (+ pushes the rod in), several seeds in the full grid."""
    pressures = (5.0, 10.0, 15.0, 20.0, 25.0, 31.5)
    moves = [(0.0, 400.0), (800.0, 300.0)] if quick else [(0.0, 100.0), (0.0, 400.0), (100.0, 800.0),
                                                          (800.0, 300.0), (600.0, 150.0)]
    loads = (0.0, 20.0) if quick else (0.0, 10.0, 20.0, 30.0)
    seeds = (1,) if quick else (1, 2, 3)
    return [Condition(p, x0, t, load, s) for p, (x0, t), load, s in itertools.product(pressures, moves, loads, seeds)]


def calibrate_for(circuit: Circuit, pipe: str) -> Calibration:
    """The pressure-based controller's calibration: bench operating points at four pressures,
    then the valve's delays from one sensor log at 18 MPa."""
    from hydrapos.experiments.paper import SWEEP_SCHEDULE

    runs = [Plant(circuit, supply_pressure=p * 1e6, seed=40 + i).run(SWEEP_SCHEDULE)[0]
            for i, p in enumerate((5.0, 12.0, 20.0, 31.0))]
    cal = calibrate_points(points_from_logs([r.as_log() for r in runs], circuit, pipe), circuit).calibration
    train = Plant(circuit, supply_pressure=18e6, seed=9).run(
        [Step(0, 1.0), Step(1, 1.5), Step(0, 1.0), Step(1, 12.0, True), Step(1, 0.5), Step(0, 1.0),
         Step(-1, 1.0), Step(0, 0.5), Step(-1, 30.0, True), Step(-1, 0.5), Step(0, 0.5)])[0]
    return identify_delays([train.as_log()], cal, circuit.cylinder.stroke, pipe)[0]


def _strategies(circuit: Circuit, cal: Calibration, pipe: str):
    stroke = circuit.cylinder.stroke
    ref = REFERENCE_MPA * 1e6
    v_e = float(solve(circuit, "extend", ref, 0.05e6).speed)
    v_r = float(solve(circuit, "retract", ref, 0.05e6).speed)
    run_on = cal.delays.get("delay_off", 0.04)
    return {
        "time-based": lambda: TimeBased(stroke, v_e, v_r),
        "pressure-based": lambda: PressureBased(cal, stroke, pipe=pipe),
        "sensor-feedback": lambda: SensorFeedback(stroke, run_on_time=run_on),
    }


def run_condition(args) -> list[dict]:
    """Every strategy on one condition (a worker's unit of work)."""
    circuit, cal, pipe, cond = args
    rows = []
    for name, make in _strategies(circuit, cal, pipe).items():
        plant = Plant(circuit, supply_pressure=cond.supply_mpa * 1e6, x0=cond.x0_mm * 1e-3, seed=cond.seed)
        plant.run([Step(0, 0.5, external_force=cond.load_kn * 1e3)])  # at rest under its load
        r = run_move(plant, make(), cond.target_mm * 1e-3, external_force=cond.load_kn * 1e3)
        rows.append({"strategy": name, **asdict(cond), "pipe": pipe, "final_mm": r.final * 1e3,
                     "error_mm": r.error * 1e3, "abs_error_mm": abs(r.error) * 1e3,
                     "error_pct_stroke": 100 * abs(r.error) / circuit.cylinder.stroke, "time_s": r.time_to_target,
                     "overshoot_mm": r.overshoot * 1e3, "switchings": r.switchings, "status": r.status,
                     "fault": r.fault})
    return rows


def summarise(rows: list[dict]) -> list[dict]:
    """Per strategy and supply pressure: the documented summary keys."""
    out = []
    keys = sorted({(r["strategy"], r["supply_mpa"]) for r in rows})
    for strategy, supply in keys:
        sub = [r for r in rows if r["strategy"] == strategy and r["supply_mpa"] == supply]
        e = np.array([r["abs_error_mm"] for r in sub])
        out.append({"strategy": strategy, "supply_mpa": supply, "n_runs": len(sub),
                    "mean_error_mm": float(e.mean()), "p95_error_mm": float(np.percentile(e, 95)),
                    "max_error_mm": float(e.max()), "mean_time_s": float(np.mean([r["time_s"] for r in sub]))})
    return out


def compare(circuit: Circuit, pipe: str, out: Path, quick: bool = True, workers: int | None = None,
            conditions: list[Condition] | None = None) -> list[dict]:
    """Run the grid; write ``runs.csv``, ``summary.json`` and ``error_vs_pressure.png`` into
    ``out``; return the summary."""
    import pandas as pd
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cal = calibrate_for(circuit, pipe)
    conditions = grid(quick) if conditions is None else conditions
    jobs = [(circuit, cal, pipe, c) for c in conditions]
    workers = workers or min(2, os.cpu_count() or 1)
    rows: list[dict] = []
    if workers > 1 and len(jobs) > 1:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for part in tqdm(pool.map(run_condition, jobs), total=len(jobs), desc="compare", unit="condition",
                             disable=None, leave=False):
                rows += part
    else:
        for job in tqdm(jobs, desc="compare", unit="condition", disable=None, leave=False):
            rows += run_condition(job)
    pd.DataFrame(rows).to_csv(out / "runs.csv", index=False, float_format="%.4f")
    summary = summarise(rows)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _figure(summary, out / "error_vs_pressure.png", circuit.cylinder.stroke)
    return summary


def _figure(summary: list[dict], path: Path, stroke: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 5))
    for strategy in dict.fromkeys(s["strategy"] for s in summary):
        sub = [s for s in summary if s["strategy"] == strategy]
        ax.plot([s["supply_mpa"] for s in sub], [s["p95_error_mm"] for s in sub], "o-", label=f"{strategy}, 95th pct")
    ax.axhline(0.01 * stroke * 1e3, color="k", ls="--", lw=0.8, label="1 % of stroke")
    ax.set_yscale("log")
    ax.set_xlabel("supply pressure [MPa]")
    ax.set_ylabel("final position error [mm]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"position error by strategy (time-based calibrated at {REFERENCE_MPA:g} MPa)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

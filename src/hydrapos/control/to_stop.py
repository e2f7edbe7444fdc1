"""Moves to a stop: whether the piston gets there, and how long each strategy holds the valve
on against the stop.

Most of a face's moves end at a stop: a ram advancing the support or pulling the conveyor over,
a leg lowered or set, a side shield drawn in. Driven by time, the valve is on for the move's time
at the reference speed and a margin more (``controllers.STOP_MARGIN``): below the reference
pressure, or under a load against the move, the piston runs slower and may come to rest short of
the stop; above it, the valve stays on against the stop for what the move did not need, and the
support's cycle is that much longer (the "low system efficiency" of time control the paper
names). A margin that reaches the stop at the lowest supply (:data:`MARGINS`' second, nearly) is
that much longer on against it everywhere else. The pressure-based controllers hold the valve on
until their estimator sees the stop in the pressures (the supply line's drop vanishing), sensor
feedback until its sensor reads the stop.

This runs, on each circuit (its own valve, seed 1), full and partial moves to both stops
(:data:`MOVES_MM`, the stroke's end given as ``None``) at the grid's six supply pressures under
0 and 20 kN (unknown to the controllers), each after ``rest`` seconds at rest, every strategy
calibrated as ``compare`` calibrates it. Per move: how far from the stop the piston came to
rest, the time from the command to the arrival (within ``compare.ARRIVED`` of the stop), how
long the valve stayed on after it, and the move's time from its command to the valve off.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from hydrapos.control.compare import (ARRIVED, PRESSURES_MPA, STRATEGIES, Condition, Group, Tuning, _spread,
                                      calibrate_for, run_group)
from hydrapos.control.controllers import STOP_MARGIN
from hydrapos.params import Circuit
from hydrapos.report.figures import pyplot, save

MOVES_MM = ((0.0, None), (None, 0.0), (300.0, None), (600.0, 0.0))  # (start, stop); None: the stroke's end
LOADS_KN = (0.0, 20.0)
# time-based control's margins on a move to a stop: the default, and one that reaches the stop at
# 5 MPa on DN20 without a load when the speed was measured at 20 MPa (the full retraction takes 2.3
# times as long there; an extension under 20 kN more)
MARGINS = (STOP_MARGIN, 1.5)
MAX_TIME = 120.0  # s: DN10's full retraction at 5 MPa takes about 58 s


def conditions(circuit: str, stroke_mm: float, moves=MOVES_MM, pressures=PRESSURES_MPA,
               loads_kn=LOADS_KN) -> list[Condition]:
    """The moves to a stop of one circuit (``None`` in ``moves``: ``stroke_mm``), every pressure and load."""
    def at(v):
        return stroke_mm if v is None else v

    return [Condition(p, at(x0), at(stop), load, 1, circuit)
            for p, (x0, stop), load in itertools.product(pressures, moves, loads_kn)]


def describe_moves(moves=MOVES_MM) -> list[str]:
    """The moves in words: "the retracted stop -> the extended stop", "300 mm -> the extended stop", ..."""
    def where(v):
        return "the extended stop" if v is None else "the retracted stop" if v == 0.0 else f"{v:g} mm"

    return [f"{where(x0)} -> {where(stop)}" for x0, stop in moves]


def table(rows: list[dict]) -> list[dict]:
    """Per circuit, strategy and supply pressure: the moves, how many arrived at their stop
    (within ``compare.ARRIVED``), the worst distance of a move's rest from its stop [mm] (an
    arrived piston springs back by up to ~2 mm after the valve-off), the time on against the
    stop over the moves that arrived (mean, worst; None where none did) [s] and the move's mean
    time, command to valve off [s]."""
    out = []
    for circuit in dict.fromkeys(r["circuit"] for r in rows):
        for strategy in dict.fromkeys(r["strategy"] for r in rows):
            for supply in sorted({r["supply_mpa"] for r in rows}):
                sub = [r for r in rows if r["circuit"] == circuit and r["strategy"] == strategy
                       and r["supply_mpa"] == supply]
                if not sub:
                    continue
                arrived = np.isfinite([r["arrival_s"] for r in sub])
                on = np.array([r["on_at_stop_s"] for r in sub])[arrived]
                out.append({"circuit": circuit, "strategy": strategy, "supply_mpa": supply, "n_moves": len(sub),
                            "n_arrived": int(arrived.sum()),
                            "max_off_stop_mm": float(max(r["abs_error_mm"] for r in sub)),
                            "mean_on_at_stop_s": float(on.mean()) if on.size else None,
                            "max_on_at_stop_s": float(on.max()) if on.size else None,
                            "mean_time_s": float(np.mean([r["time_s"] for r in sub])),
                            "faults": int(sum(r["status"] != "done" for r in sub))})
    return out


def overall(figures: list[dict]) -> list[dict]:
    """:func:`table`'s rows taken together per circuit and strategy: the moves, how many arrived,
    the worst rest off the stop [mm], the time on against the stop over the moves that arrived
    (mean, worst; None where none did) [s], at each of the supply pressures ``supply_mpa`` the
    move's mean time [s] (``mean_time_s``), and the moves that ended in a fault."""
    out = []
    for key in dict.fromkeys((r["circuit"], r["strategy"]) for r in figures):
        sub = [r for r in figures if (r["circuit"], r["strategy"]) == key]
        arrived = sum(r["n_arrived"] for r in sub)
        out.append({"circuit": key[0], "strategy": key[1], "n_moves": sum(r["n_moves"] for r in sub),
                    "n_arrived": arrived, "max_off_stop_mm": max(r["max_off_stop_mm"] for r in sub),
                    "mean_on_at_stop_s": sum(r["mean_on_at_stop_s"] * r["n_arrived"] for r in sub if r["n_arrived"])
                    / arrived if arrived else None,
                    "max_on_at_stop_s": max((r["max_on_at_stop_s"] for r in sub if r["n_arrived"]), default=None),
                    "supply_mpa": [r["supply_mpa"] for r in sub], "mean_time_s": [r["mean_time_s"] for r in sub],
                    "faults": sum(r["faults"] for r in sub)})
    return out


def format_table(figures: list[dict]) -> str:
    lines = [f"{'circuit':11s} {'strategy':42s} {'supply':>6s} {'arrived':>8s} {'rest off':>9s} "
             f"{'on at the stop':>15s} {'move':>6s}",
             f"{'':11s} {'':42s} {'MPa':>6s} {'':>8s} {'worst mm':>9s} {'mean / worst s':>15s} {'s':>6s}"]
    for r in figures:
        on = f"{r['mean_on_at_stop_s']:.2f} / {r['max_on_at_stop_s']:.2f}" if r["n_arrived"] else "-"
        lines.append(f"{r['circuit']:11s} {r['strategy']:42s} {r['supply_mpa']:6.1f} "
                     f"{r['n_arrived']:>3d} of {r['n_moves']:<2d} {r['max_off_stop_mm']:9.1f} {on:>15s} "
                     f"{r['mean_time_s']:6.2f}" + (f"  ({r['faults']} faults)" if r["faults"] else ""))
    return "\n".join(lines)


def format_overall(rows: list[dict], indent: str = "") -> str:
    """:func:`overall`'s rows as a table: per circuit and strategy, the moves that arrived, the
    worst rest off the stop, the time on against it and the move's mean time per pressure."""
    pressures = " / ".join(f"{p:g}" for p in rows[0]["supply_mpa"]) if rows else ""
    lines = [f"{indent}{'circuit':11s} {'strategy':42s} {'arrived':>9s} {'rest off':>9s} {'on at the stop':>15s}  move [s]",
             f"{indent}{'':11s} {'':42s} {'':>9s} {'worst mm':>9s} {'mean / worst s':>15s}  {pressures} MPa"]
    for r in rows:
        on = f"{r['mean_on_at_stop_s']:.2f} / {r['max_on_at_stop_s']:.2f}" if r["n_arrived"] else "-"
        lines.append(f"{indent}{r['circuit']:11s} {r['strategy']:42s} {r['n_arrived']:>3d} of {r['n_moves']:<3d} "
                     f"{r['max_off_stop_mm']:9.1f} {on:>15s}  " + " / ".join(f"{t:.1f}" for t in r["mean_time_s"]))
    return "\n".join(lines)


def _label(strategy: str, margin: float) -> str:
    return f"{strategy}, margin {100 * margin:g} %" if strategy.startswith("time-based") else strategy


def compare_to_stop(circuits: dict[str, Circuit], out: Path, strategies=STRATEGIES, rest: float = 1.0,
                    moves=MOVES_MM, pressures=PRESSURES_MPA, loads_kn=LOADS_KN, margins=MARGINS,
                    workers: int | None = None, tunings: dict[str, Tuning] | None = None) -> list[dict]:
    """Every strategy's moves to a stop on every circuit (name -> circuit), time-based control
    once per margin of ``margins``; write ``to_stop.csv`` (every move), ``to_stop.json`` (the
    table, taken together per strategy too, the moves and the rest) and ``to_stop.png`` into
    ``out``; return the table
    (:func:`table`). ``tunings``: circuit name -> ``compare.calibrate_for`` of it, where a caller
    has them (the demo's); the others are calibrated here."""
    import pandas as pd

    if not moves:
        raise ValueError("give at least one move to a stop")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = workers or min(2, os.cpu_count() or 1)
    runs = [(s, m) for s in strategies for m in (margins if s.startswith("time-based") else (STOP_MARGIN,))]
    with ProcessPoolExecutor(max_workers=workers) if workers > 1 else contextlib.nullcontext() as pool:
        tunings = {k: v for k, v in (tunings or {}).items() if k in circuits}
        todo = [k for k in circuits if k not in tunings]
        tunings.update(zip(todo, _spread(pool, calibrate_for, [(circuits[k], circuits[k].pipe_label) for k in todo],
                                         desc="calibrate", unit="circuit")))
        jobs = [(Group(s, c, conditions(name, c.cylinder.stroke * 1e3, moves, pressures, loads_kn), tunings[name],
                       rest=rest, max_time=MAX_TIME, stop_margin=m),) for name, c in circuits.items() for s, m in runs]
        parts = _spread(pool, run_group, jobs, desc="to the stop", unit="group")
    rows = [{**r, "strategy": _label(r["strategy"], job.stop_margin)} for (job,), (part, _) in zip(jobs, parts)
            for r in part]
    pd.DataFrame(rows).to_csv(out / "to_stop.csv", index=False, float_format="%.4f")
    figures = table(rows)
    (out / "to_stop.json").write_text(json.dumps({"moves_mm": [list(m) for m in moves], "rest_s": rest,
                                                  "arrived_within_mm": ARRIVED * 1e3, "table": figures,
                                                  "overall": overall(figures)}, indent=2))
    _figure(figures, out / "to_stop.png")
    return figures


def _figure(figures: list[dict], path: Path) -> None:
    """Per circuit, against the supply pressure: the worst distance of a move's rest from its
    stop, and the mean time the valve stayed on against it, per strategy."""
    plt = pyplot()
    names = list(dict.fromkeys(r["circuit"] for r in figures))
    fig, axes = plt.subplots(len(names), 2, figsize=(12, 4 * len(names)), squeeze=False)
    for (short, on), name in zip(axes, names):
        for strategy in dict.fromkeys(r["strategy"] for r in figures):
            sub = [r for r in figures if r["circuit"] == name and r["strategy"] == strategy]
            p = [r["supply_mpa"] for r in sub]
            short.plot(p, [max(r["max_off_stop_mm"], 0.1) for r in sub], "o-", ms=4, label=strategy)
            on.plot(p, [np.nan if r["n_arrived"] == 0 else r["mean_on_at_stop_s"] for r in sub], "o-", ms=4,
                    label=strategy)
        short.set_yscale("log")
        short.set_ylabel("worst rest off the stop [mm]")
        on.set_ylabel("valve on against the stop, mean [s]")
        short.set_title(f"{name}: where the piston came to rest")
        on.set_title(f"{name}: the valve held on after the arrival")
        for ax in (short, on):
            ax.set_xlabel("supply pressure [MPa]")
            ax.grid(alpha=0.3, which="both")
        short.legend(fontsize=7)
    save(fig, path)

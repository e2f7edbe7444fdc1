"""Moves in sequence on one controller, as a face runs them, against the grid's single moves.

``compare`` gives every move a fresh controller told where the piston starts: each move is
judged alone. On a face the controller runs on: after the first move nobody tells it where the
piston is, so an estimate's error carries into the next move until a stop re-zeros it, and what
the estimator learnt (the load, the hold level, the supply relation's error per direction)
carries too. This runs a chain of moves from the retracted stop (by default 400, 100, 800, 300,
600, 150 mm: both directions, 150-700 mm, never touching a stop) at the grid's six supply
pressures under 0 and 20 kN (unknown to the controllers), once in sequence on one controller
(``loop.run_sequence``) and once as the grid runs it (each move a fresh controller told the true
start), the same plant carrying on between moves in both, ``rest`` seconds at rest before each
move. Every strategy calibrated as ``compare`` calibrates it (the circuit's own valve, seed 1).
The time-based controller has no estimate to carry, only its belief that each move got where
it was sent.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from hydrapos.control.compare import (BANDS, PRESSURES_MPA, STRATEGIES, _controller, _spread, calibrate_for,
                                      settled_plant)
from hydrapos.control.loop import run_moves, run_sequence
from hydrapos.params import Circuit
from hydrapos.report.figures import pyplot, save

CHAIN_MM = (400.0, 100.0, 800.0, 300.0, 600.0, 150.0)
LOADS_KN = (0.0, 20.0)


def run_chain(args) -> list[dict]:
    """One strategy on one circuit, every (pressure, load) in one plant, in sequence or as
    single moves (a worker's unit of work): one row per move and condition."""
    strategy, circuit, tuning, chain, pressures, loads_kn, rest, in_sequence = args
    conds = list(itertools.product(pressures, loads_kn))
    loads = np.array([f * 1e3 for _, f in conds])
    plant = settled_plant(circuit, [p * 1e6 for p, _ in conds], np.zeros(len(conds)), loads, 1)  # at the stop
    targets = np.array(chain)[:, None] * 1e-3 * np.ones(len(conds))

    def fresh():
        return _controller(strategy, circuit, tuning, circuit.pipe_label, len(conds))

    if in_sequence:
        moves = run_sequence(plant, fresh(), targets, rest=rest, external_force=loads)
    else:
        moves = [run_moves(plant, fresh(), row, external_force=loads, rest=rest) for row in targets]
    return [{"strategy": strategy, "circuit": circuit.name, "sequence": in_sequence, "move": k + 1,
             "supply_mpa": p, "load_kn": f, "x0_mm": r.x0 * 1e3, "target_mm": r.target * 1e3,
             "final_mm": r.final * 1e3, "error_mm": r.error * 1e3, "status": r.status, "fault": r.fault}
            for k, results in enumerate(moves) for (p, f), r in zip(conds, results)]


def table(rows: list[dict]) -> list[dict]:
    """Per circuit, strategy and band of the targets: the |final error|'s 95th percentile and
    worst, single moves and in sequence, and the sequence's worst by move [mm]."""
    out = []
    for circuit in dict.fromkeys(r["circuit"] for r in rows):
        for strategy in dict.fromkeys(r["strategy"] for r in rows):
            for band, (lo, hi), target in BANDS:
                sub = [r for r in rows if r["circuit"] == circuit and r["strategy"] == strategy
                       and lo <= r["supply_mpa"] < hi]
                if not sub:
                    continue
                single = np.abs([r["error_mm"] for r in sub if not r["sequence"]])
                seq = np.abs([r["error_mm"] for r in sub if r["sequence"]])
                by_move = [float(np.max(np.abs([r["error_mm"] for r in sub if r["sequence"] and r["move"] == k])))
                           for k in sorted({r["move"] for r in sub})]
                out.append({"circuit": circuit, "strategy": strategy, "band": band, "n_moves": int(seq.size),
                            "single_p95_mm": float(np.percentile(single, 95)), "single_max_mm": float(single.max()),
                            "sequence_p95_mm": float(np.percentile(seq, 95)), "sequence_max_mm": float(seq.max()),
                            "sequence_max_by_move_mm": by_move, "target_p95_mm": target})
    return out


def format_table(figures: list[dict]) -> str:
    lines = [f"{'circuit':11s} {'strategy':42s} {'band':12s} {'single p95':>10s} {'worst':>7s} "
             f"{'sequence p95':>12s} {'worst':>7s}  target   sequence worst by move [mm]"]
    for r in figures:
        lines.append(f"{r['circuit']:11s} {r['strategy']:42s} {r['band']:12s} {r['single_p95_mm']:10.1f} "
                     f"{r['single_max_mm']:7.1f} {r['sequence_p95_mm']:12.1f} {r['sequence_max_mm']:7.1f}"
                     f"  {r['target_p95_mm']:6.0f}   " + " ".join(f"{v:5.1f}" for v in r["sequence_max_by_move_mm"]))
    return "\n".join(lines)


def compare_sequence(circuits: dict[str, Circuit], out: Path, strategies=STRATEGIES, rest: float = 1.0,
                     chain=CHAIN_MM, pressures=PRESSURES_MPA, loads_kn=LOADS_KN,
                     workers: int | None = None) -> list[dict]:
    """Run the chain on every circuit (name -> circuit) and strategy, in sequence and as single
    moves; write ``sequence.csv`` (every move), ``sequence.json`` (the table, the chain and the
    rest) and ``sequence.png`` into ``out``; return the table (:func:`table`)."""
    import pandas as pd

    if not chain:
        raise ValueError("the chain needs at least one move")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    workers = workers or min(2, os.cpu_count() or 1)
    with ProcessPoolExecutor(max_workers=workers) if workers > 1 else contextlib.nullcontext() as pool:
        tunings = dict(zip(circuits, _spread(pool, calibrate_for, [(c, c.pipe_label) for c in circuits.values()],
                                             desc="calibrate", unit="circuit")))
        jobs = [((s, c, tunings[name], tuple(chain), tuple(pressures), tuple(loads_kn), rest, seq),)
                for name, c in circuits.items() for s in strategies for seq in (False, True)]
        parts = _spread(pool, run_chain, jobs, desc="sequence", unit="group")
    rows = [r for part in parts for r in part]
    pd.DataFrame(rows).to_csv(out / "sequence.csv", index=False, float_format="%.4f")
    figures = table(rows)
    (out / "sequence.json").write_text(json.dumps({"chain_mm": list(chain), "rest_s": rest, "table": figures},
                                                  indent=2))
    _figure(rows, out / "sequence.png")
    return figures


def _figure(rows: list[dict], path: Path) -> None:
    """Per circuit, the worst |final error| at each move of the chain, per strategy: in
    sequence (solid) and as single moves (dashed)."""
    plt = pyplot()
    names = list(dict.fromkeys(r["circuit"] for r in rows))
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names) + 3, 4.2), squeeze=False, sharey=True)
    colours = dict(zip(STRATEGIES, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for ax, name in zip(axes[0], names):
        for strategy in dict.fromkeys(r["strategy"] for r in rows):
            for seq, style in ((True, "-"), (False, "--")):
                sub = [r for r in rows if r["circuit"] == name and r["strategy"] == strategy and r["sequence"] == seq]
                moves = sorted({r["move"] for r in sub})
                worst = [max(abs(r["error_mm"]) for r in sub if r["move"] == k) for k in moves]
                ax.plot(moves, worst, style, marker="o", ms=3, color=colours.get(strategy),
                        label=strategy if seq else None)
        ax.set_yscale("log")
        ax.set_xlabel("move of the chain")
        ax.set_title(name)
        ax.grid(alpha=0.3, which="both")
    axes[0][0].set_ylabel("worst |final error| over the conditions [mm]")
    axes[0][-1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7, title_fontsize=7,
                       title="solid: in sequence on one controller\ndashed: each move alone")
    save(fig, path)

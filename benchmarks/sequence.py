"""Moves in sequence on one controller, as a face runs them, against the grid's single moves.

    python benchmarks/sequence.py [--preset paper-dn20 paper-dn10] [--rest 1] [--json FILE]

``hydrapos compare`` gives every move a fresh controller told where the piston starts: each
move is judged alone. On a face the controller runs on: after the first move nobody tells it
where the piston is, so an estimate's error carries into the next move until a stop re-zeros
it, and what the estimator learnt (the load, the hold level, the supply relation's error per
direction) carries too. This runs a chain of six moves from the retracted stop (400, 100, 800,
300, 600, 150 mm: both directions, 150-700 mm, never touching a stop) at the grid's six supply
pressures under 0 and 20 kN (unknown to the controllers), once as a sequence on one controller
(``control.run_sequence``) and once as the grid runs it (each move a fresh controller, told the
true start), the same plant carrying on between moves in both, ``--rest`` seconds at rest
before each move (the grid's 1 s by default). Every strategy of ``hydrapos compare``,
calibrated as it calibrates them (default valve, seed 1). Prints per strategy and band the
final error's 95th percentile and worst over the moves, both ways, and the sequence's worst
by move; the time-based controller has no estimate to carry, only its belief that each move
got where it was sent.
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from hydrapos.control.compare import STRATEGIES, _controller, _progress, calibrate_for
from hydrapos.control.loop import run_moves, run_sequence
from hydrapos.params import load_preset
from hydrapos.sim.plant import Plant, Step

CHAIN_MM = (400.0, 100.0, 800.0, 300.0, 600.0, 150.0)
PRESSURES_MPA = (5.0, 10.0, 15.0, 20.0, 25.0, 31.5)
LOADS_KN = (0.0, 20.0)
BANDS = (("5-10 MPa", 5.0, 10.0, 18.0), ("10-31.5 MPa", 10.0, np.inf, 9.0))  # 10 MPa in the upper, as compare


def run(args) -> list[dict]:
    """One strategy on one circuit, all conditions in one plant: the rows of every move."""
    strategy, circuit, tuning, rest, sequence = args
    conds = list(itertools.product(PRESSURES_MPA, LOADS_KN))
    supply = np.array([p * 1e6 for p, _ in conds])
    loads = np.array([f * 1e3 for _, f in conds])
    plant = Plant(circuit, n=len(conds), supply_pressure=supply, x0=np.zeros(len(conds)), seed=1)
    plant.run([[Step(0, 0.5, external_force=f)] for f in loads])  # settled at the stop under its load
    targets = np.array(CHAIN_MM)[:, None] * 1e-3 * np.ones(len(conds))

    def fresh():
        return _controller(strategy, circuit, tuning, circuit.pipe_label, len(conds))

    if sequence:
        moves = run_sequence(plant, fresh(), targets, rest=rest, external_force=loads)
    else:
        moves = [run_moves(plant, fresh(), row, external_force=loads, rest=rest) for row in targets]
    return [{"strategy": strategy, "circuit": circuit.name, "sequence": sequence, "move": k, "supply_mpa": p,
             "load_kn": f, "error_mm": r.error * 1e3, "status": r.status}
            for k, results in enumerate(moves) for (p, f), r in zip(conds, results)]


def table(rows: list[dict]) -> tuple[str, list[dict]]:
    """Per circuit, strategy and band: p95 and worst, single moves and in sequence, and the
    sequence's worst by move."""
    out, lines = [], []
    head = (f"{'circuit':11s} {'strategy':42s} {'band':12s} {'single p95':>10s} {'worst':>7s} {'sequence p95':>12s} "
            f"{'worst':>7s}  target   sequence worst by move [mm]")
    lines.append(head)
    for circuit in dict.fromkeys(r["circuit"] for r in rows):
        for strategy in dict.fromkeys(r["strategy"] for r in rows):
            for band, lo, hi, target in BANDS:
                sub = [r for r in rows if r["circuit"] == circuit and r["strategy"] == strategy
                       and lo <= r["supply_mpa"] < hi]
                single = np.abs([r["error_mm"] for r in sub if not r["sequence"]])
                seq = np.abs([r["error_mm"] for r in sub if r["sequence"]])
                by_move = [float(np.max(np.abs([r["error_mm"] for r in sub if r["sequence"] and r["move"] == k])))
                           for k in range(len(CHAIN_MM))]
                row = {"circuit": circuit, "strategy": strategy, "band": band, "target_p95_mm": target,
                       "single_p95_mm": float(np.percentile(single, 95)), "single_max_mm": float(single.max()),
                       "sequence_p95_mm": float(np.percentile(seq, 95)), "sequence_max_mm": float(seq.max()),
                       "sequence_max_by_move_mm": by_move, "n_moves": int(seq.size)}
                out.append(row)
                lines.append(f"{circuit:11s} {strategy:42s} {band:12s} {row['single_p95_mm']:10.1f} "
                             f"{row['single_max_mm']:7.1f} {row['sequence_p95_mm']:12.1f} {row['sequence_max_mm']:7.1f}"
                             f"  {target:6.0f}   " + " ".join(f"{v:5.1f}" for v in by_move))
    return "\n".join(lines), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--preset", nargs="+", default=["paper-dn20", "paper-dn10"], help="the circuits (presets)")
    ap.add_argument("--rest", type=float, default=1.0, help="seconds at rest before each move (default 1, the grid's)")
    ap.add_argument("--strategy", action="append", choices=STRATEGIES, help="only these (repeatable; default all)")
    ap.add_argument("--json", type=Path, help="also write the table and every move's error as JSON")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    circuits = [load_preset(name) for name in args.preset]
    tunings = {c.name: calibrate_for(c, c.pipe_label) for c in _progress(circuits, desc="calibrate", unit="circuit")}
    jobs = [(s, c, tunings[c.name], args.rest, seq) for c in circuits for s in (args.strategy or STRATEGIES)
            for seq in (False, True)]
    with ProcessPoolExecutor(max_workers=2) as pool:
        rows = [r for part in _progress(pool.map(run, jobs), total=len(jobs), desc="sequence", unit="group")
                for r in part]
    text, figures = table(rows)
    print(f"{len(CHAIN_MM)} moves in a chain from the retracted stop ({', '.join(f'{v:g}' for v in CHAIN_MM)} mm), "
          f"{len(PRESSURES_MPA)} pressures x loads {', '.join(f'{v:g}' for v in LOADS_KN)} kN, {args.rest:g} s rest "
          "before each move; |final error| [mm]")
    print(text)
    faults = [r for r in rows if r["status"] != "done"]
    print(f"moves not done: {len(faults)}; {time.perf_counter() - t0:.0f} s")
    if args.json:
        args.json.write_text(json.dumps({"rest_s": args.rest, "table": figures, "moves": rows}, indent=2))


if __name__ == "__main__":
    main()

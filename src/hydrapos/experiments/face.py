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
displacement sensor, the simulator's truth as ``true_*`` columns), and ``valves.csv``: each
cylinder's draws and the truth to judge a calibration by, the steady model's flow of its circuit
over the preset's (Eqs. 1-14) and its valve's response (dead time + opening time).
``benchmarks/face.py`` measures what the calibration per cylinder makes of them.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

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
    table = pd.DataFrame({"cylinder": names(len(circuits)), "valve_k_factor": draws["valve_k"],
                          "valve_response_ms": [1e3 * (c.valve.dead_time + c.valve.opening_time) for c in circuits],
                          "friction_factor": draws["friction"], "flow_ratio_extend": flow_ratios(base, circuits, "extend"),
                          "flow_ratio_retract": flow_ratios(base, circuits, "retract")})
    csv = out / "valves.csv"
    table.to_csv(csv, index=False, float_format="%.5f")
    return [csv] + paths

"""The paper's simulation studies and its bench test method, on the hydrapos plant.

Each experiment writes its data (Parquet, CSV) and figures (PNG) into one folder and
returns the paths it wrote. They are registered in :data:`EXPERIMENTS` by name.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from hydrapos.experiments.face import aged_face_experiment
from hydrapos.params import Circuit, load_preset
from hydrapos.physics.operating_point import solve
from hydrapos.report.figures import pyplot, save
from hydrapos.sim.plant import Plant, Step
from hydrapos.sim.result import SimResult
from hydrapos.units import LPM, MPA, from_si


def _finish(fig, axes, title: str, path: Path, legend_size: int = 8) -> Path:
    """Grid and legend on every axis, the title, and the figure saved as PNG and closed."""
    for a in np.ravel(axes):
        a.grid(alpha=0.3)
        a.legend(fontsize=legend_size)
    fig.suptitle(title)
    return save(fig, path)


def _progress(iterable, desc: str, total: int | None = None):
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, total=total, unit="run", disable=None, leave=False)


def _with_pipes(c: Circuit, diameter: float, name: str) -> Circuit:
    pipes = {p: dataclasses.replace(getattr(c, p), diameter=diameter, joint_diameter=diameter) for p in ("pipe_c1", "pipe_c2")}
    return dataclasses.replace(c, name=name, **pipes)


# ---------------------------------------------------------------- paper-fig6

FIG6_SCHEDULE = [Step(0, 2.0), Step(1, 10.0, True), Step(0, 3.0), Step(-1, 10.0, True), Step(0, 2.0)]


def fig6_cycle(seed: int = 6) -> SimResult:
    """The 31.5 MPa, 400 L/min, no-load cycle of Fig. 6 (DN20 preset): hold 2 s, extend to
    the stop, hold 3 s, retract to the stop, hold 2 s."""
    plant = Plant(load_preset("paper-dn20"), supply_pressure=31.5 * MPA, seed=seed)
    return plant.run(FIG6_SCHEDULE, metadata={"experiment": "paper-fig6"})[0]


def paper_fig6(out: Path) -> list[Path]:
    r = fig6_cycle()
    data = r.to_parquet(out / "fig6.parquet")
    plt = pyplot()
    fig, ax = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    t = r.time
    ax[0].plot(t, r.measured["x"] * 1e3, color="0.6", lw=0.5, label="laser sensor")
    ax[0].plot(t, r.true["x"] * 1e3, lw=1.3, label="simulated")
    ax[0].set_ylabel("(a) displacement [mm]")
    q_out = r.true["q_return_valve"] * 60000
    ax[1].plot(t, q_out, lw=1.0, label="valve outlet flow (T port)")
    ax[1].plot(t, r.measured["flow"] * 60000, lw=1.0, label="return flowmeter, 1 s mean")
    # point B of Fig. 6b: the spike as the valve returns to the middle after full extension
    hold = np.flatnonzero((r.valve_cmd[:-1] == 1) & (r.valve_cmd[1:] == 0))
    if hold.size:
        i0 = hold[0]
        win = slice(i0, i0 + 2000)
        ib = i0 + int(np.argmax(q_out[win]))
        ax[1].annotate("B: C2 line vents to T", (t[ib], q_out[ib]), xytext=(t[ib] + 1.0, q_out[ib] + 60),
                       arrowprops={"arrowstyle": "->"}, fontsize=8)
    ax[1].set_ylabel("(b) flow [L/min]")
    for key, label in (("p_in", "P (inlet)"), ("p_c1", "C1"), ("p_c2", "C2"), ("p_rod", "rod chamber"),
                       ("p_rodless", "rod-less chamber")):
        ax[2].plot(t, r.true[key] / 1e6, lw=0.9, label=label)
    ax[2].set_ylabel("(c) pressure [MPa]")
    ax[2].set_xlabel("time [s]")
    png = _finish(fig, ax, "paper-fig6: 31.5 MPa, 400 L/min, no load (DN20 preset)", out / "fig6.png", 7)
    return [data, png]


# ---------------------------------------------------------------- paper-fig7 and -fig8

#: component drops from node pressures while extending: label -> (upstream, downstream)
DROPS_EXTEND = {
    "directional valve P->C2 (with filter)": ("p_in", "p_c2"),
    "inlet pipeline (pipe C2)": ("p_c2", "p_cv"),
    "check valve and rod-less port": ("p_cv", "p_rodless"),
    "rod port": ("p_rod", "p_c1b"),
    "outlet pipeline (pipe C1)": ("p_c1b", "p_c1"),
    "directional valve C1->T": ("p_c1", "p_t"),
    "return circuit breaker": ("p_t", "p_out"),
}
RAMP_FLOW = 500.0 * LPM
RAMP_TIME = 25.0
RAMP_STROKE = 5.0  # m: long enough that the 25 s ramp never reaches the stop


def ramp_runs(circuits: list[Circuit]) -> list[SimResult]:
    """Extension while the pump flow ramps 0 -> 500 L/min over 25 s (Figs. 7-8).

    The cylinder's stroke is lengthened to 5 m so that the ramp never reaches a stop, and
    the relief stays at 31.5 MPa: beyond the flow the circuit accepts at that pressure the
    relief takes the surplus, as on the bench.
    """
    long = [dataclasses.replace(c, cylinder=dataclasses.replace(c.cylinder, stroke=RAMP_STROKE)) for c in circuits]
    plant = Plant(long, supply_pressure=31.5 * MPA, pump_flow=RAMP_FLOW, pump_ramp_time=RAMP_TIME, seed=7)
    return plant.run([Step(1, RAMP_TIME)], metadata={"experiment": "flow ramp"})


SMOOTH_S = 0.2  # s: the figures show running means, as a slow sensor would


def _drop_table(r: SimResult):
    """Flows and component drops at every sample (true signals, not smoothed)."""
    import pandas as pd

    cols = {"time_s": r.time, "supply_flow_lpm": r.true["q_pump"] * 60000,
            "cylinder_flow_lpm": r.true["q_check"] * 60000}
    for label, (a, b) in DROPS_EXTEND.items():
        cols[f"dp {label} [MPa]"] = (r.true[a] - r.true[b]) / 1e6
    return pd.DataFrame(cols)


def _smooth(values, rate: float = 2000.0):
    """Running mean over SMOOTH_S: at low flow the piston stick-slips (Stribeck friction
    against the hoses' compliance) and the figures show the mean relation."""
    from hydrapos.sim.sensors import moving_average

    return moving_average(np.asarray(values, dtype=float), int(SMOOTH_S * rate))


def paper_fig7(out: Path) -> list[Path]:
    circuits = [load_preset("paper-dn10"), load_preset("paper-dn20")]
    results = ramp_runs(circuits)
    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(12, 5), sharey=False)
    paths = []
    for a, c, r in zip(ax, circuits, results):
        table = _drop_table(r)
        path = out / f"fig7-{c.name}.parquet"
        table.to_parquet(path, index=False)
        paths.append(path)
        q = _smooth(table["cylinder_flow_lpm"])
        for label in DROPS_EXTEND:
            a.plot(q, np.sqrt(np.maximum(_smooth(table[f"dp {label} [MPa]"]), 0.0)), lw=1.0, label=label)
        a.set_title(c.name)
        a.set_xlabel(f"flow into the cylinder [L/min], {SMOOTH_S:g} s means")
        a.set_ylabel("sqrt(pressure drop) [sqrt(MPa)]")
    png = _finish(fig, ax, "paper-fig7: supply flow ramped 0 -> 500 L/min in 25 s, extending", out / "fig7.png", 7)
    return paths + [png]


FIG8_DIAMETERS_MM = (10, 16, 20, 25, 32, 40)


def paper_fig8(out: Path) -> list[Path]:
    base = load_preset("paper-dn20")
    circuits = [_with_pipes(base, d * 1e-3, f"DN{d}") for d in FIG8_DIAMETERS_MM]
    results = ramp_runs(circuits)
    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(12, 5))
    import pandas as pd

    frames = []
    for c, r in zip(circuits, results):
        t = _drop_table(r)
        t.insert(0, "pipe", c.name)
        frames.append(t)
        q = _smooth(t["cylinder_flow_lpm"])
        ax[0].plot(q, np.sqrt(np.maximum(_smooth(t["dp inlet pipeline (pipe C2) [MPa]"]), 0)), label=c.name)
        ax[1].plot(q * base.cylinder.area_rod / base.cylinder.area_rodless,
                   np.sqrt(np.maximum(_smooth(t["dp outlet pipeline (pipe C1) [MPa]"]), 0)), label=c.name)
    ax[0].set_xlabel(f"flow into the cylinder [L/min], {SMOOTH_S:g} s means")
    ax[0].set_ylabel("sqrt(inlet pipeline drop) [sqrt(MPa)]")
    ax[1].set_xlabel("flow out of the cylinder [L/min]")
    ax[1].set_ylabel("sqrt(outlet pipeline drop) [sqrt(MPa)]")
    data = out / "fig8.parquet"
    pd.concat(frames).to_parquet(data, index=False)
    png = _finish(fig, ax, "paper-fig8: connecting pipelines DN10 to DN40, supply flow ramped 0 -> 500 L/min",
                  out / "fig8.png")
    return [data, png]


# ---------------------------------------------------------------- bench-sweep

SWEEP_PRESSURES_MPA = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0)
#: the test method of section 3.3, with the valve held 0.5 s past each stop as an operator
#: would: extend, retract and extend again, stop to stop (what self-calibration needs)
SWEEP_SCHEDULE = [Step(0, 1.0), Step(1, 120.0, True), Step(1, 0.5), Step(0, 1.0), Step(-1, 150.0, True),
                  Step(-1, 0.5), Step(0, 1.0), Step(1, 120.0, True), Step(1, 0.5), Step(0, 1.0)]


def steady_points(r: SimResult, circuit: Circuit, pipe: str) -> list[dict]:
    """Average each steady stroke of a run into an operating point (DATA.md §2), by the
    method of :func:`hydrapos.calibration.strokes.points_from_logs` (Eq. 31 on the
    displacement sensor)."""
    from hydrapos.calibration.strokes import points_from_logs

    pts = points_from_logs([r.as_log(pipe)], circuit, pipe)
    return [{"pipe": pipe, "direction": str(pts.direction[i]), "p_in_mpa": float(from_si(pts.p_in[i], "mpa")),
             "p_out_mpa": float(from_si(pts.p_out[i], "mpa")), "flow_lpm": float(from_si(pts.flow[i], "lpm")),
             "load_kn": float(from_si(r.true["f_ext"][0], "kn"))} for i in range(len(pts))]


#: component drops the bench's sensors show (DATA.md §3 name -> upstream, downstream per direction)
BENCH_DROPS = {
    "extend": {"valve_in": ("p_in", "p_c2"), "line_in": ("p_c2", "p_rodless"), "line_out": ("p_rod", "p_c1"),
               "valve_out": ("p_c1", "p_out")},
    "retract": {"valve_in": ("p_in", "p_c1"), "line_in": ("p_c1", "p_rod"), "line_out": ("p_rodless", "p_c2"),
                "valve_out": ("p_c2", "p_out")},
}


def steady_drops(r: SimResult, circuit: Circuit, pipe: str, window=(0.2, 0.8)) -> list[dict]:
    """Component drops averaged over each steady stroke (DATA.md §3), from the measured
    pressures at P, C1, C2, both chambers and the return, and the flow by Eq. (31)."""
    rows = []
    stroke, x = circuit.cylinder.stroke, r.measured["x"]
    for cmd, direction in ((1, "extend"), (-1, "retract")):
        sel = (r.valve_cmd == cmd) & (x > window[0] * stroke) & (x < window[1] * stroke)
        if sel.sum() < 400:
            continue
        area = circuit.cylinder.area_rodless if cmd > 0 else circuit.cylinder.area_rod
        row = {"pipe": pipe, "direction": direction, "p_sys_mpa": float(from_si(r.measured["p_in"][sel].mean(), "mpa")),
               "flow_lpm": float(from_si(abs(np.polyfit(r.time[sel], x[sel], 1)[0]) * area, "lpm"))}
        for name, (a, b) in BENCH_DROPS[direction].items():
            row[f"dp_{name}_mpa"] = float(from_si(max((r.measured[a][sel] - r.measured[b][sel]).mean(), 0.0), "mpa"))
        rows.append(row)
    return rows


def bench_sweep_runs(seed: int = 33, presets=("paper-dn10", "paper-dn20"),
                     pressures_mpa=None) -> list[tuple[str, float, Circuit, SimResult]]:
    """Full-stroke extend and retract at 5 ... 30 MPa, DN10 and DN20 (section 3.3)."""
    pressures_mpa = SWEEP_PRESSURES_MPA if pressures_mpa is None else pressures_mpa
    jobs = [(name, p) for name in presets for p in pressures_mpa]
    runs = []
    for i, (name, p) in enumerate(_progress(jobs, "bench-sweep")):
        c = load_preset(name)
        plant = Plant(c, supply_pressure=p * MPA, seed=seed + i)
        r = plant.run(SWEEP_SCHEDULE, metadata={"experiment": "bench-sweep"})[0]
        r.metadata["cylinder"] = f"{name}-{p:g}MPa"
        runs.append((name, p, c, r))
    return runs


def bench_sweep(out: Path) -> list[Path]:
    import pandas as pd

    runs = bench_sweep_runs()
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    points, drops, paths = [], [], []
    for name, p, c, r in runs:
        paths.append(r.to_parquet(logs / f"{name}-{p:g}MPa.parquet"))
        points += steady_points(r, c, c.pipe_label)
        drops += steady_drops(r, c, c.pipe_label)
    table = pd.DataFrame(points)
    csv = out / "operating_points.csv"
    table.to_csv(csv, index=False, float_format="%.4f")
    drops_csv = out / "component_drops.csv"
    pd.DataFrame(drops).to_csv(drops_csv, index=False, float_format="%.4f")
    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(12, 5))
    for a, direction in zip(ax, ("extend", "retract")):
        for name in ("paper-dn10", "paper-dn20"):
            pipe = name.split("-")[-1].upper()
            sub = table[(table["pipe"] == pipe) & (table["direction"] == direction)]
            a.plot(sub.p_in_mpa, sub.flow_lpm, "o", label=f"{pipe} simulated bench")
            c = load_preset(name)
            p_in = np.linspace(sub.p_in_mpa.min(), sub.p_in_mpa.max(), 50) * MPA
            p_out = np.interp(p_in, sub.p_in_mpa * MPA, sub.p_out_mpa * MPA)
            a.plot(p_in / MPA, solve(c, direction, p_in, p_out).flow / LPM, "-", lw=1, label=f"{pipe} steady model")
        a.set_title(direction)
        a.set_xlabel("p_in [MPa]")
        a.set_ylabel("flow [L/min]")
    png = _finish(fig, ax, "bench-sweep: steady operating points from full strokes (Eq. 31)", out / "bench-sweep.png")
    return [csv, drops_csv, png] + paths


EXPERIMENTS: dict[str, tuple[Callable[[Path], list[Path]], str]] = {
    "paper-fig6": (paper_fig6, "31.5 MPa, 400 L/min no-load cycle: displacement, valve outlet flow, pressures"),
    "paper-fig7": (paper_fig7, "supply flow ramp 0-500 L/min in 25 s, DN10 and DN20: sqrt(component drop) vs flow"),
    "paper-fig8": (paper_fig8, "the same ramp for connecting pipelines DN10 to DN40"),
    "bench-sweep": (bench_sweep, "full strokes at 5-30 MPa, DN10 and DN20: 2 kHz logs and operating points"),
    "aged-face": (aged_face_experiment, "24 DN20 cylinders whose valves aged apart: face logs to calibrate per "
                                        "cylinder from, unseen runs, the valves' truth"),
}


def run_experiment(name: str, out: str | Path) -> list[Path]:
    """Run the experiment called ``name`` into folder ``out`` (created); the paths written."""
    from hydrapos.errors import HydraposError

    if name not in EXPERIMENTS:
        raise HydraposError(f"unknown experiment {name!r} (known: {', '.join(EXPERIMENTS)})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    return EXPERIMENTS[name][0](out)

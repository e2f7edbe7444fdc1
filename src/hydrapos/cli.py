"""The hydrapos command line: a thin layer over the package.

Every error the user can cause prints one line, ``hydrapos: error: ...``, and exits
non-zero without a traceback.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import click
import numpy as np

from hydrapos.errors import HydraposError, OperatingPointError
from hydrapos.params import Circuit, load_circuit, load_preset, preset_names, preset_path
from hydrapos.physics.operating_point import DIRECTIONS, minimum_inlet_pressure, solve
from hydrapos.report.steady import format_point, format_sweep, point_records
from hydrapos.units import from_si, to_si

DEFAULT_PRESET = "paper-dn20"


class FiniteFloat(click.FloatRange):
    """A number, optionally within a range, that must be finite: click's own floats take nan
    and inf, which pass every comparison a range makes or fail far from the option."""

    name = "float"

    def convert(self, value, param, ctx):
        rv = super().convert(value, param, ctx)
        if not np.isfinite(rv):
            self.fail(f"{value!r} is not a finite number.", param, ctx)
        return rv

    def _describe_range(self) -> str:
        return super()._describe_range() if self.min is not None or self.max is not None else ""


FINITE = FiniteFloat()


def circuit_options(f):
    """``--preset NAME`` or ``--params FILE.toml``, wherever a circuit is needed."""
    f = click.option(
        "--params",
        "params_file",
        type=click.Path(dir_okay=False, path_type=Path),
        help="Circuit parameter file (TOML), instead of a preset.",
    )(f)
    return click.option("--preset", help=f"Built-in parameter set (default {DEFAULT_PRESET}; see `hydrapos presets`).")(f)


def pick_circuit(preset: str | None, params_file: Path | None) -> Circuit:
    if preset and params_file:
        raise click.UsageError("give --preset or --params, not both")
    if params_file:
        return load_circuit(params_file)
    return load_preset(preset or DEFAULT_PRESET)


def warn_other_circuit(logs, circuit: Circuit) -> None:
    """A warning (one line) for each circuit other than ``circuit`` that the logs' metadata say
    they were simulated on (a simulator's log names its circuit; a field log names none)."""
    import warnings

    seen = {}
    for lg in logs:
        named = lg.metadata.get("circuit")
        if isinstance(named, str) and circuit.name and named != circuit.name:
            seen.setdefault(named, lg.name)
    for named, first in seen.items():
        warnings.warn(f"{first}: simulated on circuit {named!r} (its metadata), read here with {circuit.name!r} "
                      f"(--preset or --params chooses the circuit)")


#: the most points a --sweep takes (10 000 over 5-31.5 MPa: 2.6 kPa apart, finer than the sensors
#: read; 2 s to solve and print); 10^8 ran the machine out of memory
MAX_SWEEP = 10_000


def parse_sweep(text: str) -> np.ndarray:
    """``START:STOP:COUNT`` in MPa -> COUNT evenly spaced pressures [Pa] (COUNT at most MAX_SWEEP)."""
    parts = text.split(":")
    try:
        start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
        if len(parts) != 3:
            raise ValueError
    except (ValueError, IndexError):
        raise click.BadParameter(f"{text!r} is not START:STOP:COUNT (e.g. 5:31.5:6)", param_hint="--sweep") from None
    if not 1 <= count <= MAX_SWEEP or not 0 < start <= stop < np.inf:
        raise click.BadParameter(f"{text!r} needs 0 < START <= STOP, both finite, and 1 <= COUNT <= {MAX_SWEEP}",
                                 param_hint="--sweep")
    return to_si(np.linspace(start, stop, count), "mpa")


def _new_file(ctx, param, value):
    """An output file whose folder must exist: checked before any work, not after it."""
    if value is not None and not value.parent.is_dir():
        raise click.BadParameter(f"{value}: its folder {value.parent} does not exist", param=param)
    return value


def _new_figure(ctx, param, value):
    """A figure to write: its folder must exist and its name end in a format matplotlib draws
    (.png, .svg, .pdf, ...), both checked before any work."""
    value = _new_file(ctx, param, value)
    if value is not None:
        from matplotlib.backend_bases import FigureCanvasBase

        formats = FigureCanvasBase.get_supported_filetypes()
        if value.suffix.lower().lstrip(".") not in formats:
            raise click.BadParameter(f"{value}: a figure must end in one of "
                                     f"{', '.join('.' + f for f in sorted(formats))}", param=param)
    return value


def _new_folder(ctx, param, value):
    """An output folder that exists or can be made (its nearest existing parent a folder one may
    write in): checked before any work, so that a long run does not fail at its end."""
    if value is not None:
        base = next(p for p in (value, *value.parents) if p.exists())
        if not base.is_dir() or not os.access(base, os.W_OK | os.X_OK):
            why = "is not a folder" if not base.is_dir() else "may not be written"
            raise click.BadParameter(f"{value}: cannot be made here ({base} {why})", param=param)
    return value


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="hydrapos")
def cli():
    """Estimate and control the stroke of valve-controlled hydraulic cylinders from
    inlet and return pressure. Units at this interface: MPa, L/min, mm, kN, s."""


@cli.command()
def presets():
    """List the built-in parameter sets."""
    for name in preset_names():
        c = load_preset(name)
        click.echo(f"{name:12s} {c.description}")


@cli.group()
def params():
    """Show or check circuit parameter files."""


@params.command("show")
@click.argument("preset")
def params_show(preset):
    """Print the TOML of a built-in PRESET, with the source of every value."""
    if preset not in preset_names() and (preset.endswith(".toml") or Path(preset).exists()):
        raise click.UsageError(f"{preset!r} is not a built-in preset ({', '.join(preset_names())}); "
                               f"a parameter file is checked with `hydrapos params check {preset}`")
    click.echo(preset_path(preset).read_text(encoding="utf-8"), nl=False)


@params.command("check")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
def params_check(file):
    """Validate a parameter FILE; print its areas and flow coefficients."""
    c = load_circuit(file)
    cyl = c.cylinder
    click.echo(f"{file}: valid ({c.name or 'unnamed'})")
    click.echo(f"  A2 (rod-less) {cyl.area_rodless * 1e4:.2f} cm2, A1 (annulus) {cyl.area_rod * 1e4:.2f} cm2")
    for name in ("filter", "valve", "check_valve", "return_breaker"):
        k = getattr(c, name).k
        click.echo(f"  k {name:15s} {from_si(k, 'lpm_sqrtmpa'):8.2f} (L/min)/sqrt(MPa)")


@cli.command()
@circuit_options
@click.option("--direction", type=click.Choice(sorted(DIRECTIONS)), help="Direction of motion (default: extend; both for --sweep).")
@click.option("--p-in", "p_in", type=FINITE, help="Main inlet pressure [MPa].")
@click.option("--p-out", "p_out", type=FINITE, default=0.0, show_default=True, help="Main return pressure [MPa].")
@click.option("--load-kn", type=FINITE, default=None, help="External force on the rod [kN], + pushes it in (default: the circuit's).")
@click.option("--sweep", help="Inlet pressures START:STOP:COUNT [MPa] instead of --p-in.")
@click.option("--json", "as_json", is_flag=True, help="Print JSON instead of a table.")
def steady(preset, params_file, direction, p_in, p_out, load_kn, sweep, as_json):
    """Steady flow, piston speed, full-stroke time and each component's pressure drop
    at given inlet and return pressures (the paper's Eqs. 5-30)."""
    circuit = pick_circuit(preset, params_file)
    if (p_in is None) == (sweep is None):
        raise click.UsageError("give --p-in or --sweep (one of them)")
    f_ext = circuit.load.external_force if load_kn is None else to_si(load_kn, "kn")
    if sweep is None:
        records = steady_point(circuit, direction or "extend", to_si(p_in, "mpa"), to_si(p_out, "mpa"), f_ext)
        rec = records[0]
        click.echo(json.dumps(rec, indent=2) if as_json else format_point(rec))
        return
    records = sweep_records(circuit, parse_sweep(sweep), to_si(p_out, "mpa"), f_ext, direction)
    click.echo(json.dumps(records, indent=2) if as_json else format_sweep_block(circuit, records))


def sweep_records(circuit: Circuit, pressures, p_out: float, f_ext: float, how: str | None = None) -> list[dict]:
    """Operating points over inlet pressures, one direction or both (extend first)."""
    records = []
    for d in [how] if how else sorted(DIRECTIONS):
        records += point_records(circuit, solve(circuit, d, pressures, p_out, f_ext))
    return records


def format_sweep_block(circuit: Circuit, records: list[dict]) -> str:
    r = records[0]
    head = f"{circuit.name}: steady operating points, p_out {r['p_out_mpa']:g} MPa, load {r['load_kn']:g} kN"
    return f"{head}\n{format_sweep(records)}"


def steady_point(circuit: Circuit, how: str, p_in: float, p_out: float, f_ext: float) -> list[dict]:
    """One operating point, or a clear error when it cannot exist."""
    if not p_in > p_out:
        raise OperatingPointError(
            f"--p-in {from_si(p_in, 'mpa'):g} MPa must be above --p-out {from_si(p_out, 'mpa'):g} MPa"
        )
    op = solve(circuit, how, p_in, p_out, f_ext)
    if not op.moving.all():
        p_min = float(minimum_inlet_pressure(circuit, how, p_out, f_ext))
        raise OperatingPointError(
            f"p_in {from_si(p_in, 'mpa'):g} MPa cannot move the piston ({how}, p_out "
            f"{from_si(p_out, 'mpa'):g} MPa, load {from_si(f_ext, 'kn'):g} kN): it needs p_in above "
            f"{from_si(p_min, 'mpa'):.3f} MPa"
        )
    return point_records(circuit, op)


@cli.command()
@click.option("--full", is_flag=True, help="The full control grid (DN10 and DN20, valves 30-150 ms, loads 0-30 kN, "
              "two seeds: 5.5 minutes for the load observer's strategy on 2 cores) instead of the quick one.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), callback=_new_folder,
              default=Path("hydrapos-report"),
              show_default=True, help="Folder for the report (index.html), its data and figures.")
def demo(full, out_dir):
    """The main job: the paper's pipeline end to end on the built-in presets. Simulate the
    bench sweep, calibrate from it (operating points and self-calibration), the flow error
    table, stroke-estimation accuracy, the control comparison; write a self-contained HTML
    report and print the summary. Under 3 minutes on 2 cores without --full."""
    from hydrapos.experiments.demo import format_summary, run_demo

    result = run_demo(out_dir, full=full, progress=lambda m: click.echo(m, err=True))
    click.echo(format_summary(result))
    click.echo(f"report: {result['report']}")


@cli.command()
@click.argument("scenario", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), callback=_new_file, required=True,
              help="Log to write: .parquet (metadata inside) or .csv (metadata in a .json beside it).")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), callback=_new_figure,
              help="Also draw the run into this figure (.png, .svg, .pdf, ...).")
@click.option("--no-truth", is_flag=True, help="Write only the sensor channels, not the true_* columns.")
def simulate(scenario, output, plot, no_truth):
    """Simulate one SCENARIO file (TOML) into a 2 kHz log (shared/DATA.md section 1)."""
    from hydrapos.sim.scenario import load_scenario

    if output.suffix not in (".parquet", ".csv"):
        raise click.BadParameter(f"{output}: the log must end in .parquet or .csv", param_hint="-o")
    sc = load_scenario(scenario)
    result = sc.simulate()
    (result.to_parquet if output.suffix == ".parquet" else result.to_csv)(output, truth=not no_truth)
    if plot:
        result.plot(plot, title=f"{sc.name} ({sc.circuit.name})")
    x = result.true["x"]
    solver = result.metadata["solver"]
    click.echo(f"{scenario}: {len(result)} samples, {result.time[-1]:.3f} s simulated -> {output}")
    click.echo(f"  position {x[0] * 1e3:.1f} -> {x[-1] * 1e3:.1f} mm, "
               f"{solver['newton_iterations'] / max(solver['steps'], 1):.2f} Newton iterations per step")


@cli.command()
@click.argument("name", required=False)
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), callback=_new_folder,
              help="Folder for data and figures.")
@click.option("--list", "list_only", is_flag=True, help="List the experiments.")
def experiment(name, out_dir, list_only):
    """Run one of the paper's studies (NAME) into a folder: Parquet data and PNG figures; or
    `aged-face`, a face whose valves aged apart, to calibrate per cylinder."""
    from hydrapos.experiments import EXPERIMENTS, run_experiment

    if list_only or name is None:
        for key, (_, text) in EXPERIMENTS.items():
            click.echo(f"{key:12s} {text}")
        return
    if out_dir is None:
        raise click.UsageError("give --out DIR for the experiment's files")
    paths = run_experiment(name, out_dir)
    click.echo(f"{name}: wrote {len(paths)} files to {out_dir}")
    for path in paths[:8]:
        click.echo(f"  {path}")
    if len(paths) > 8:
        click.echo(f"  ... and {len(paths) - 8} more")


@cli.group()
def calibrate():
    """Fit the flow model to measurements."""


@calibrate.command("points")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), callback=_new_file,
              help="Write the calibration (TOML).")
@circuit_options
@click.option("--report", "report_dir", type=click.Path(file_okay=False, path_type=Path), callback=_new_folder,
              help="Write the table (CSV) and a figure into this folder.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object per input row instead of the table.")
def calibrate_points_cmd(file, output, preset, params_file, report_dir, as_json):
    """Fit each pipe layout and direction of an operating-point table (shared/DATA.md section 2);
    the cylinder's areas come from the preset or parameter file."""
    from hydrapos.calibration.points import calibrate_points, format_table, write_report
    from hydrapos.io import read_points

    fit = calibrate_points(read_points(file), pick_circuit(preset, params_file))
    if output:
        fit.calibration.save(output)
    if report_dir:
        write_report(fit, report_dir)
    if as_json:
        keys = ("pipe", "direction", "p_in_mpa", "p_out_mpa", "flow_lpm", "fitted_lpm", "error_pct", "loo_error_pct")
        click.echo(json.dumps([{k: r[k] for k in keys} for r in fit.rows], indent=2))
    else:
        click.echo(format_table(fit))
        if output:
            click.echo(f"calibration written to {output}")


@calibrate.command("drops")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--json", "as_json", is_flag=True, help="Print the fits as JSON.")
def calibrate_drops(file, as_json):
    """Each component's flow coefficient from its pressure drop against flow (shared/DATA.md
    section 3, the paper's Figs. 9-10), and their series combination (Eqs. 11, 14)."""
    from hydrapos.calibration.drops import fit_drops, format_drops, read_drops

    rows = fit_drops(read_drops(file))
    click.echo(json.dumps(rows, indent=2) if as_json else format_drops(rows))


@calibrate.command("logs")
@click.argument("logs", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), callback=_new_file,
              help="Write the calibration (TOML).")
@click.option("--pipe", required=True, help="The pipe layout the logs were taken on (e.g. DN20).")
@click.option("--self", "self_cal", is_flag=True,
              help="Self-calibrate from full strokes (stop to stop) and the closures between stops, without a "
                   "displacement sensor; the valve's delays from the circuit, its valve matched to the logs' "
                   "opening dips (unless --delays-from).")
@click.option("--delays-from", "delays_from", type=click.Path(dir_okay=False, path_type=Path),
              help="With --self: keep the valve delays of this calibration (TOML; identified on a cylinder with "
                   "a displacement sensor and the same valve and hoses) and refit only k and F.")
@click.option("--per-cylinder", "per_cylinder", is_flag=True,
              help="With --self, on a face's logs (a cylinder column): also each cylinder's own k from its own "
                   "full strokes (F the face's) and, unless --delays-from, its valve's delays from its own "
                   "opening dips, for valves that age apart; the estimator takes them by name.")
@click.option("--report", "report_dir", type=click.Path(file_okay=False, path_type=Path), callback=_new_folder,
              help="With --per-cylinder: write each cylinder's k against the face's as CSV and a figure here.")
@circuit_options
@click.option("--json", "as_json", is_flag=True, help="Print the per-point table as JSON (without --self); with "
              "--per-cylinder, one object per cylinder and direction instead of the fits' lines.")
def calibrate_logs(logs, output, pipe, self_cal, delays_from, per_cylinder, report_dir, preset, params_file, as_json):
    """Calibrate from bench or field LOGS: with a displacement sensor, from the steady part
    of each stroke (Eq. 31); with --self, from full strokes, whose volume is known.

    A log of a face (a `cylinder` column) gives every one of its cylinders: one calibration
    for the face's cylinders of this pipe layout, fitted on all their strokes, and with
    --per-cylinder each cylinder's k against it and its valve's delays."""
    from hydrapos.calibration.points import calibrate_points, format_table
    from hydrapos.calibration.strokes import need_cylinders, points_from_logs, self_calibrate, with_stroke_reference
    from hydrapos.io import read_logs

    circuit = pick_circuit(preset, params_file)
    if delays_from and not self_cal:
        raise click.UsageError("--delays-from goes with --self")
    if per_cylinder and not self_cal:
        raise click.UsageError("--per-cylinder goes with --self")
    if report_dir and not per_cylinder:
        raise click.UsageError("--report goes with --self --per-cylinder")
    if as_json and self_cal and not per_cylinder:
        raise click.UsageError("--json with --self goes with --per-cylinder (the per-cylinder table)")
    echo = (lambda text: None) if as_json else click.echo  # JSON alone on standard output
    data = [lg for p in logs for lg in read_logs(p)]
    warn_other_circuit(data, circuit)
    if per_cylinder:
        need_cylinders([lg.name for lg in data if lg.cylinder is None])
    if self_cal:
        from hydrapos.calibration.closure import describe_closures, fit_closures
        from hydrapos.calibration.model import Calibration, CalibrationError

        delays = None
        if delays_from:
            delays = Calibration.load(delays_from).delays
            if not delays:
                raise CalibrationError(f"{delays_from}: no valve delays in it (hydrapos calibrate delays makes them)")
        cal, strokes = self_calibrate(data, circuit, pipe, closures=False, delays=delays)
        for st in strokes:
            echo(f"  full {st.direction:8s} stroke in {st.log}: {len(st.dt) / data[0].sample_rate:.2f} s of flow")
        for m in cal.models.values():
            sig = f" +/- {m.force_sigma / 1e3:.2f}" if m.force_sigma else " (assumed)"
            echo(f"{m.pipe} {m.direction:8s} from {m.n_points} full strokes: k = {m.k:.4g} m3/s/sqrt(N), "
                 f"F = {m.force / 1e3:.2f}{sig} kN")
        source = " full strokes:"  # what the supply relation was fitted on
        matched = None  # the circuit with its valve matched to the logs' opening dips
        if delays is None:  # the circuit's, its valve matched to the logs (the closures cannot pin them)
            from hydrapos.calibration.valve import with_circuit_delays

            cal, said, matched = with_circuit_delays(cal, data, circuit, pipe)
            echo(said)
        try:
            cal, closure_fit = fit_closures(data, cal, circuit.cylinder.stroke, pipe, keep_delays=True)
            echo(describe_closures(closure_fit, pipe))
            source = " moves (their steady parts):"
        except CalibrationError as e:
            echo(f"no refit on closures ({e}): the full strokes' fit stands")
        cal = with_stroke_reference(cal, strokes, circuit.cylinder.stroke)  # with the final F (what a learner reads against)
        refs = [f"{m.direction} lag {m.stroke_lag * 1e3:.0f} ms, k_s {m.stroke_k / m.k:.4f} x k"
                for m in cal.models.values() if np.isfinite(m.stroke_lag)]
        echo("full strokes' reference (what `estimate --learn` reads strokes against): " + "; ".join(refs) if refs else
             "no full strokes' reference (no cylinder stroked at two pressures 10 % apart in 1/T): `estimate --learn` "
             "reads strokes against the face's median cylinder")
        if cal.supply is not None:
            from hydrapos.calibration.supply import describe_supply

            echo(describe_supply(cal.supply).replace(" moves:", source))
        if per_cylinder:  # each cylinder's k, and its valve's delays where they are the circuit's
            from hydrapos.calibration.strokes import (STAND_OUT, describe_factors, factor_rows, per_cylinder_calibration,
                                                     standing_out, write_factor_report)

            cal = per_cylinder_calibration(cal, strokes, data, pipe, matched, circuit.cylinder.stroke)
            rows = factor_rows(cal.cylinders, [lg.cylinder for lg in data], cal.cylinder_valves if matched else None)
            echo(describe_factors(rows))
            odd = standing_out(rows)
            if odd:
                echo(f"standing out from the face (beyond {STAND_OUT:g} robust standard deviations): {'; '.join(odd)}")
            if report_dir:
                written = write_factor_report(rows, report_dir)
                echo(f"per-cylinder table and figure written to {', '.join(map(str, written))}")
            if as_json:  # JSON has no NaN: null where a cylinder has no factor or no scatter to judge it by
                click.echo(json.dumps([{k: None if isinstance(v, float) and not np.isfinite(v) else v
                                        for k, v in r.items()} for r in rows], indent=2))
    else:
        fit = calibrate_points(points_from_logs(data, circuit, pipe), circuit)
        cal = fit.calibration
        if as_json:
            click.echo(json.dumps(fit.rows, indent=2))
        else:
            click.echo(format_table(fit))
    if output:
        cal.save(output)
        if not as_json:
            click.echo(f"calibration written to {output}")


@calibrate.command("delays")
@click.argument("logs", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--calibration", "cal_file", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="The calibration whose flow models the estimator uses (TOML).")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), callback=_new_file, required=True,
              help="Write the calibration with the identified delays (may be the same file).")
@click.option("--pipe", help="Which pipe layout of the calibration (when it holds several).")
@click.option("--load-kn", "loads_kn", type=FINITE, multiple=True,
              help="Each log's load [kN], + pushing the rod in (a bench's applied load), once per log in "
                   "order (a face's log: for every cylinder in it); default 0. Logs at loads 5 kN apart make the "
                   "stop delays lines in the load.")
@circuit_options
def calibrate_delays(logs, cal_file, output, pipe, loads_kn, preset, params_file):
    """Identify the valve's response (the delays from a command to the flow starting and
    ending) from LOGS that have a displacement sensor (x_mm)."""
    from hydrapos.calibration.delays import identify_delays
    from hydrapos.calibration.model import Calibration
    from hydrapos.io import read_logs

    if loads_kn and len(loads_kn) != len(logs):
        raise click.UsageError(f"--load-kn given {len(loads_kn)} time(s) for {len(logs)} log(s): give it once per log")
    circuit = pick_circuit(preset, params_file)
    files = [read_logs(p) for p in logs]  # a face's file: each of its cylinders, under the file's load
    data = [lg for f in files for lg in f]
    warn_other_circuit(data, circuit)
    loads = [v * 1e3 for v, f in zip(loads_kn, files) for _ in f] if loads_kn else None
    cal, rms = identify_delays(data, Calibration.load(cal_file), circuit.cylinder.stroke, pipe, loads=loads)
    cal.save(output)
    d = {k: v * 1e3 for k, v in cal.delays.items()}
    at = f" at {cal.delays['delay_pressure'] / 1e6:.1f} MPa" if "delay_pressure" in cal.delays else ""
    click.echo(f"valve delays from {len(data)} log(s){at}: extend on {d['delay_on']:.0f} / off {d['delay_off']:.0f} ms, "
               f"retract on {d['delay_on_retract']:.0f} / off {d['delay_off_retract']:.0f} ms; "
               f"RMS stroke error over the moves {rms * 1e3:.2f} mm -> {output}")
    starts = [f"{text} {d[k]:.0f} ms" for k, text in (
        ("delay_on_undrained", "extending with the rod-less chamber not drained (from the retracted stop, "
                               "after an extension; 'extend on' is after a retraction)"),
        ("delay_on_retract_stop", "retracting from the extended stop")) if k in d]
    if starts:
        click.echo(f"  start delays of their own: {'; '.join(starts)}")
    if "delay_pressure" in cal.delays:
        slopes = ", ".join(f"{k[12:]} {v * 1e9:+.2f}" for k, v in cal.delays.items() if k.startswith("delay_slope_"))
        click.echo(f"  change with supply pressure (ms/MPa): {slopes}")
    if "delay_load_off" in cal.delays:
        click.echo(f"  stop delays' change with the load (ms/kN): extend {cal.delays['delay_load_off'] * 1e6:+.2f}, "
                   f"retract {cal.delays['delay_load_off_retract'] * 1e6:+.2f}")


@cli.command()
@click.argument("log", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--calibration", "cal_file", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="Calibration file (TOML) from `hydrapos calibrate`.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), callback=_new_file, required=True,
              help="Estimate to write: .parquet or .csv.")
@click.option("--pipe", help="Which pipe layout of the calibration (when it holds several).")
@circuit_options
@click.option("--cylinder", help="Only this cylinder, when the log holds several (default: every one).")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path), callback=_new_figure,
              help="Draw estimate against sensor into this figure (.png, .svg, .pdf, ...); "
              "for several cylinders, every cylinder's estimated stroke over time.")
@click.option("--observe-load", is_flag=True, help="Estimate an unknown load as the moves go (needs the calibration's "
              "supply relation, from `calibrate logs`).")
@click.option("--learn", "learn_file", type=click.Path(dir_okay=False, path_type=Path), callback=_new_file,
              help="Learn each cylinder's k from its full strokes as the log goes, estimate with it from each stroke "
              "on, and write the calibration with the learnt k per cylinder (TOML) here; a log of one cylinder (no "
              "`cylinder` column): its k against the calibration's full strokes' reference, as the pipe layout's.")
def estimate(log, cal_file, output, pipe, preset, params_file, cylinder, plot, observe_load, learn_file):
    """Estimate the stroke of a LOG (shared/DATA.md section 1) from its inlet and return
    pressure: stroke, flow, uncertainty, estimated load and fault flags per sample.

    A log of several cylinders (a `cylinder` column) is estimated for every cylinder, the
    cylinders sampled on one time axis together (one estimator for the face), and written
    row for row in the log's order with its `cylinder` column."""
    import pandas as pd

    from hydrapos.calibration.model import Calibration
    from hydrapos.estimation import FLAGS, EstimatorSettings, StrokeEstimator
    from hydrapos.io import read_log, read_logs

    if output.suffix not in (".parquet", ".csv"):
        raise click.BadParameter(f"{output}: the estimate must end in .parquet or .csv", param_hint="-o")
    logs = [read_log(log, cylinder=cylinder)] if cylinder is not None else read_logs(log)
    circuit = pick_circuit(preset, params_file)
    warn_other_circuit(logs, circuit)
    cal = Calibration.load(cal_file)
    if observe_load and cal.supply is None:
        raise click.UsageError(f"{cal_file}: --observe-load needs a supply relation ([supply]), which this "
                               "calibration has not got; calibrate from logs (`hydrapos calibrate logs`)")
    settings = EstimatorSettings(observe_load=observe_load)
    learner, one = None, logs[0].cylinder is None  # (a log of one cylinder: --learn reads its k against the reference)
    if learn_file is not None:
        from hydrapos.calibration.learning import StrokeLearner

        if one and not all(np.isfinite(cal.model(pipe, d).stroke_k) for d in ("extend", "retract")):
            raise click.UsageError(f"{log}: no `cylinder` column, so one cylinder, whose k --learn reads against the "
                                   f"calibration's full strokes' reference; {cal_file} has none (self-calibrate from "
                                   "full strokes at two pressures or more: `calibrate logs --self`)")
        # each piston where the log's first estimate puts it: at the retracted stop (the estimator starts at 0)
        learner = StrokeLearner(cal, pipe, [Path(log).stem] if one else [lg.cylinder for lg in logs],
                                circuit.cylinder.stroke, logs[0].sample_rate, at_stop=-1)
    estimates = _estimate_logs(logs, lambda names: StrokeEstimator.from_calibration(
        cal, circuit.cylinder.stroke, pipe=pipe, cylinders=names, settings=settings), learner)
    frames = []
    for lg, o in zip(logs, estimates):
        df = pd.DataFrame({"time_s": lg.time, "valve_cmd": lg.valve_cmd, "x_est_mm": o["x"] * 1e3,
                           "sigma_mm": o["sigma"] * 1e3, "flow_est_lpm": o["flow"] * 60000,
                           "load_est_kn": o["load"] / 1e3, "flags": o["flags"]}, index=lg.rows)
        for name, bit in FLAGS.items():
            df[f"flag_{name}"] = (o["flags"] & bit) > 0
        if "x" in lg.channels:
            df["x_sensor_mm"] = lg.channels["x"] * 1e3
        if lg.cylinder is not None:
            df.insert(0, "cylinder", lg.cylinder)
        frames.append(df)
    # row for row in the log's order (a face's logger interleaves its cylinders)
    table = pd.concat(frames).sort_index(kind="stable").reset_index(drop=True) if len(frames) > 1 else frames[0]
    if output.suffix == ".parquet":
        table.to_parquet(output, index=False)
    else:
        table.to_csv(output, index=False, float_format="%.6g")
    if len(logs) > 1:
        click.echo(f"{log}: {len(logs)} cylinders, {len(table)} samples -> {output}")
    for lg, df in zip(logs, frames):
        lead = f"  {lg.cylinder}: {len(df)} samples" if len(logs) > 1 else f"{log}: {len(df)} samples -> {output}"
        own = [f"{d} k x{cal.cylinders[key].factor:.3f}" for d in ("extend", "retract")
               if (key := (lg.cylinder, cal.model(pipe, d).pipe, d)) in cal.cylinders]
        if lg.cylinder in cal.cylinder_valves:
            own.append(f"valve delays at its {1e3 * cal.cylinder_valves[lg.cylinder]['opening_dip']:.1f} ms dip")
        own = f" (its own {', '.join(own)})" if own else " (the face's k)" if cal.cylinders else ""
        click.echo(f"{lead}; final stroke {df['x_est_mm'].iloc[-1]:.1f} +/- {df['sigma_mm'].iloc[-1]:.1f} mm, "
                   f"{int(df['flag_stop_detected'].sum())} stops detected, {int(df['flag_bad_sample'].sum())} bad samples{own}")
        stalls = df["time_s"][df["flag_stalled"]]
        if len(stalls):  # a blocked ram (or an estimate behind its piston further than a load explains)
            click.echo(f"  {'  ' if len(logs) > 1 else ''}the flow stopped far from any stop (stalled: {len(stalls)} "
                       f"samples flagged from {stalls.iloc[0]:.2f} to {stalls.iloc[-1]:.2f} s): the estimate held "
                       f"there (after 0.2 s or more at rest; else it ran on), not taken to the stop: a blocked ram, "
                       f"or a load far beyond the calibration's")
        if "x_sensor_mm" in df:
            err = np.abs(df["x_est_mm"] - df["x_sensor_mm"])
            click.echo(f"  {'  ' if len(logs) > 1 else ''}against the displacement sensor: max {np.nanmax(err):.1f} mm, "
                       f"95th percentile {np.nanpercentile(err, 95):.1f} mm")
    if learner is not None:
        learnt = learner.calibration_of_one() if one else learner.calibration_learnt()
        learnt.save(learn_file)
        counts = {d: int(learner.count[d].sum()) for d in learner.count}
        reference = ("the full strokes' reference in the calibration" if all(
            np.isfinite(m.stroke_k) for m in learner.models.values()) else "the face's median (the calibration has no "
            "full strokes' reference: self-calibrate from full strokes at two pressures or more for one)")
        click.echo(f"learnt from {counts['extend']} extending and {counts['retract']} retracting full strokes, "
                   f"against {reference} -> {learn_file}")
        changes = []  # each learnt k against the calibration's (its own, or the face's: the learner's prior)
        factors = learner.factors()
        for j, c in enumerate(learner.names):
            own = []
            for d in ("extend", "retract"):
                if learner.count[d][j]:
                    now = factors[(c, learner.pipe, d)]
                    change = now.factor / learner.prior[d][j]
                    own.append(f"{d} k x{now.factor:.3f} ({now.n_strokes} strokes; "
                               f"{100 * (change - 1):+.1f} % on the calibration's)")
                    changes.append({"cylinder": c, "direction": d, "k_factor": change})
            click.echo(f"  {c}: " + (", ".join(own) if own else "no full stroke: the calibration's k"))
        from hydrapos.calibration.strokes import STAND_OUT, standing_out

        odd = standing_out(changes)
        if odd:
            click.echo(f"changed apart from the face since the calibration (beyond {STAND_OUT:g} robust standard "
                       f"deviations of the face's changes; the valves to look at first): " + "; ".join(odd))
    if plot:
        if len(frames) > 1:
            _plot_face(logs, frames, plot, str(log))
        else:
            _plot_estimate(frames[0].reset_index(drop=True), plot, str(log))


LEARN_BLOCK = 1.0  # s of every log between the learner's k going into the estimators (``estimate --learn``)


def _estimate_logs(logs, make, learner=None) -> list[dict[str, np.ndarray]]:
    """Each log's estimate (:meth:`StrokeEstimator.update`'s arrays). Logs on one time axis (a
    face's logger samples every cylinder at once) run together through one estimator of their N
    cylinders, ``make(names)``; a log on a time axis of its own, alone. With ``learner`` (a
    :class:`StrokeLearner` of the logs' cylinders) every log goes ``LEARN_BLOCK`` at a time, in
    time order across them, through the learner too, and each block's estimate is made with the
    k learnt from the full strokes before it."""
    groups: list[list[int]] = []
    for i, lg in enumerate(logs):
        group = next((g for g in groups if np.array_equal(logs[g[0]].time, lg.time)), None)
        if group is None:
            groups.append([i])
        else:
            group.append(i)
    data = []
    for group in groups:
        def stack(get):
            return np.column_stack([get(logs[i]) for i in group])

        data.append((logs[group[0]].time, stack(lambda lg: lg.valve_cmd), stack(lambda lg: lg.channels["p_in"]),
                     stack(lambda lg: lg.channels["p_out"])))
    names = [[logs[i].cylinder for i in group] for group in groups]
    ests = [make(n) for n in names]
    if learner is not None:  # (a log of one cylinder: the learner's one)
        names = [[learner.names[0] if c is None else c for c in n] for n in names]
    if learner is None:
        outs = [est.update(*d) for est, d in zip(ests, data)]
    else:
        first = min(d[0][0] for d in data)
        ends = first + LEARN_BLOCK * np.arange(1, int((max(d[0][-1] for d in data) - first) // LEARN_BLOCK) + 2)
        cuts = [np.r_[0, np.searchsorted(d[0], ends, side="right")] for d in data]
        parts = [[] for _ in data]
        for block in range(len(ends)):
            learnt = False
            for g, d in enumerate(data):
                a, b = cuts[g][block], cuts[g][block + 1]
                if b > a:
                    parts[g].append(ests[g].update(*(v[a:b] for v in d)))
                    # under the load the estimate has (its observer's, with --observe-load)
                    learnt |= bool(learner.update(*(v[a:b] for v in d), cylinders=names[g], load=parts[g][-1]["load"]))
            if learnt:
                ks = dict(zip(learner.names, zip(*learner.k())))  # each cylinder's (extend, retract), once
                for est, n in zip(ests, names):
                    est.set_k(*np.array([ks[c] for c in n]).T)
        outs = [{key: np.concatenate([p[key] for p in ps]) for key in ps[0]} for ps in parts]
    estimates: list = [None] * len(logs)
    for group, o in zip(groups, outs):
        for col, i in enumerate(group):
            estimates[i] = {key: v[:, col] for key, v in o.items()}
    return estimates


def _plot_face(logs, frames, path, title):
    """Several cylinders' estimated strokes: an image of stroke against time and cylinder where
    they share one time axis, else one line per cylinder."""
    from hydrapos.report.figures import pyplot, save

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(10, 1.5 + 0.25 * min(len(logs), 40)))
    names = [lg.cylinder for lg in logs]
    if all(np.array_equal(lg.time, logs[0].time) for lg in logs):
        t = logs[0].time
        image = ax.imshow(np.vstack([df["x_est_mm"].to_numpy() for df in frames]), aspect="auto", interpolation="nearest",
                          extent=(t[0], t[-1], len(logs) - 0.5, -0.5), cmap="viridis")
        fig.colorbar(image, ax=ax, label="estimated stroke [mm]")
        step = max(1, len(logs) // 40)
        ax.set_yticks(range(0, len(logs), step), names[::step], fontsize=7)
        ax.set_ylabel("cylinder")
    else:
        for lg, df in zip(logs, frames):
            ax.plot(lg.time, df["x_est_mm"], lw=0.8, label=lg.cylinder)
        ax.set_ylabel("estimated stroke [mm]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=max(1, len(logs) // 10))
    ax.set_xlabel("time [s]")
    ax.set_title(title)
    save(fig, path)


def _plot_estimate(df, path, title):
    from hydrapos.report.figures import pyplot, save

    fig, ax = pyplot().subplots(2, 1, figsize=(9, 6), sharex=True)
    t = df["time_s"]
    if "x_sensor_mm" in df:
        ax[0].plot(t, df["x_sensor_mm"], color="0.6", lw=0.6, label="displacement sensor")
    ax[0].plot(t, df["x_est_mm"], lw=1.2, label="estimate from pressure")
    ax[0].fill_between(t, df["x_est_mm"] - 2 * df["sigma_mm"], df["x_est_mm"] + 2 * df["sigma_mm"], alpha=0.25,
                       label="+/- 2 sigma")
    stops = df["flag_stop_detected"]
    ax[0].plot(t[stops], df["x_est_mm"][stops], "kv", label="stop detected")
    ax[0].set_ylabel("stroke [mm]")
    if "x_sensor_mm" in df:
        ax[1].plot(t, df["x_est_mm"] - df["x_sensor_mm"], lw=0.8, label="estimate - sensor")
    ax[1].plot(t, 2 * df["sigma_mm"], "k--", lw=0.8, label="2 sigma")
    ax[1].plot(t, -2 * df["sigma_mm"], "k--", lw=0.8)
    ax[1].set_ylabel("error [mm]")
    ax[1].set_xlabel("time [s]")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle(title)
    save(fig, path)


def _known_strategies(ctx, param, value):
    """The --strategy names, checked against the comparison's (imported only when given)."""
    if not value:
        return ()
    from hydrapos.control.compare import STRATEGIES

    unknown = [v for v in value if v not in STRATEGIES]
    if unknown:
        raise click.BadParameter(f"unknown strategy {unknown[0]!r} (known: {'; '.join(STRATEGIES)})")
    return tuple(dict.fromkeys(value))


@cli.command("compare")
@circuit_options
@click.option("--quick", is_flag=True, help="The reduced grid: one circuit, 24 conditions (about a minute on 2 cores).")
@click.option("--sequence", is_flag=True,
              help="Instead of the grid: a chain of six moves from the retracted stop at six pressures under 0 and "
                   "20 kN, on one controller in sequence (as a face runs them) and as single moves "
                   "(sequence.csv, sequence.json, sequence.png; both presets about 18 minutes on 2 cores).")
@click.option("--to-stop", is_flag=True,
              help="Instead of the grid: full and partial moves to both stops at six pressures under 0 and 20 kN: "
                   "whether each strategy gets there and how long it holds the valve on against the stop "
                   "(time-based at margins of 25 and 150 %; to_stop.csv, to_stop.json, to_stop.png; DN20 about "
                   "a minute on 2 cores, both presets about 5).")
@click.option("--rest", type=FiniteFloat(min=0.0, min_open=True), default=1.0,
              help="Seconds at rest before each move, the controllers watching (their estimators learn the "
                   "supply's level there), in the grid, with --sequence and with --to-stop (default 1).")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), callback=_new_folder, required=True,
              help="Folder for runs.csv, summary.json, bands.json and the figures (with --sequence or --to-stop, "
                   "their files).")
@click.option("--strategy", "strategies", multiple=True, metavar="NAME", callback=_known_strategies,
              help="Run only this strategy, named as in the summary (repeat for several); default all seven.")
def compare_cmd(preset, params_file, quick, sequence, to_stop, rest, out_dir, strategies):
    """Run time-based (plain and scaled with the supply pressure), pressure-based (with and
    without the load observer, self-calibrated) and sensor-feedback control over a grid of supply pressures, loads, moves, pipe layouts and valve response
    times on the simulator; print the error per strategy and pressure. The full grid (without
    --quick) runs DN10 and DN20 unless a circuit is given; so do --sequence and --to-stop."""
    from hydrapos.control.compare import STRATEGIES, compare

    if sum((quick, sequence, to_stop)) > 1:
        raise click.UsageError("give one of --quick, --sequence and --to-stop")
    if quick or preset or params_file:
        circuit = pick_circuit(preset, params_file)
        circuits = {circuit.name: circuit}
    else:
        circuits = {name: load_preset(name) for name in ("paper-dn20", "paper-dn10")}
    if sequence:
        from hydrapos.control.sequence import CHAIN_MM, compare_sequence, format_table

        figures = compare_sequence(circuits, out_dir, strategies=strategies or STRATEGIES, rest=rest)
        click.echo(f"moves {' -> '.join(f'{v:g}' for v in CHAIN_MM)} mm from the retracted stop, {rest:g} s at "
                   "rest before each; |final error| [mm]")
        click.echo(format_table(figures))
    elif to_stop:
        from hydrapos.control import to_stop as T

        figures = T.compare_to_stop(circuits, out_dir, strategies=strategies or STRATEGIES, rest=rest)
        click.echo(f"moves to a stop ({', '.join(T.describe_moves())}) under {' and '.join(f'{v:g}' for v in T.LOADS_KN)} "
                   f"kN, {rest:g} s at rest before each; arrived: within {T.ARRIVED * 1e3:g} mm of the stop")
        click.echo(T.format_table(figures))
        click.echo("taken together:")
        click.echo(T.format_overall(T.overall(figures)))
    else:
        click.echo(format_summary(compare(circuits, out_dir, quick=quick, strategies=strategies or STRATEGIES,
                                          rest=rest)))
    click.echo(f"written to {out_dir}")


def format_summary(summary: list[dict]) -> str:
    lines = [f"{'strategy':41s} {'supply':>7s} {'runs':>5s} {'mean':>8s} {'p95':>8s} {'max':>8s} {'time':>6s}",
             f"{'':41s} {'MPa':>7s} {'':>5s} {'mm':>8s} {'mm':>8s} {'mm':>8s} {'s':>6s}"]
    for s in summary:
        lines.append(f"{s['strategy']:41s} {s['supply_mpa']:7.1f} {s['n_runs']:5d} {s['mean_error_mm']:8.1f} "
                     f"{s['p95_error_mm']:8.1f} {s['max_error_mm']:8.1f} {s['mean_time_s']:6.2f}")
    return "\n".join(lines)


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    click.echo(f"hydrapos: warning: {message}", err=True)


def main(argv: list[str] | None = None) -> int:
    """Entry point: run the CLI, turning every user error into one line and an exit code."""
    import warnings

    warnings.showwarning = _one_line_warning
    try:
        cli.main(args=argv, prog_name="hydrapos", standalone_mode=False)
    except click.exceptions.Exit as e:
        return e.exit_code
    except click.exceptions.NoArgsIsHelpError as e:
        click.echo(e.format_message())
        return 0
    except click.ClickException as e:
        click.echo(f"hydrapos: error: {e.format_message()}", err=True)
        return e.exit_code
    except click.exceptions.Abort:
        click.echo("hydrapos: aborted", err=True)
        return 130
    except HydraposError as e:
        click.echo(f"hydrapos: error: {e}", err=True)
        return 1
    except MemoryError as e:  # (a scenario of 1e9 s, say: numpy says how much it asked for)
        click.echo(f"hydrapos: error: not enough memory for this run{': ' + str(e) if str(e) else ''}", err=True)
        return 1
    except OSError as e:  # a file that could not be read or written after all (no permission, disk full)
        click.echo(f"hydrapos: error: {f'{e.filename}: ' if e.filename else ''}{e.strerror or e}", err=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

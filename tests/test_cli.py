"""The command line: documented outputs, and one clear line for every user error."""

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from hydrapos.cli import main
from hydrapos.params import preset_path

A2 = 0.025447  # m2, pi/4 * 0.18^2


def run(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_steady_json_has_the_documented_keys(capsys):
    code, out, err = run(capsys, "steady", "--preset", "paper-dn20", "--direction", "extend",
                         "--p-in", "30.6", "--p-out", "1.67", "--json")
    assert code == 0, err
    rec = json.loads(out)
    assert {"flow_lpm", "speed_mm_s", "full_stroke_s", "pressure_drops_mpa"} <= set(rec)
    # unit conversions at the edge: speed = Q/A2, full stroke = 900 mm / speed
    assert rec["speed_mm_s"] == pytest.approx(rec["flow_lpm"] / 60000 / A2 * 1000, rel=1e-4)
    assert rec["full_stroke_s"] == pytest.approx(900 / rec["speed_mm_s"], rel=1e-9)
    assert set(rec["pressure_drops_mpa"]) == {"filter", "valve_p_c2", "pipe_c2", "check_valve", "port_rodless",
                                             "port_rod", "pipe_c1", "valve_c1_t", "return_breaker"}
    # the inlet drops take p_in down to the rod-less chamber pressure
    inlet = ("filter", "valve_p_c2", "pipe_c2", "check_valve", "port_rodless")
    assert 30.6 - sum(rec["pressure_drops_mpa"][n] for n in inlet) == pytest.approx(rec["p_chamber_in_mpa"], rel=1e-9)


def test_steady_table_and_load(capsys):
    code, out, _ = run(capsys, "steady", "--direction", "retract", "--p-in", "20", "--p-out", "1", "--load-kn", "5")
    assert code == 0
    assert "paper-dn20  retract" in out and "load 5.0 kN" in out and "check valve (piloted open)" in out


def test_sweep_covers_both_directions(capsys):
    code, out, _ = run(capsys, "steady", "--preset", "paper-dn20", "--sweep", "5:31.5:6")
    assert code == 0
    rows = [line for line in out.splitlines() if line.startswith(("extend", "retract"))]
    assert len(rows) == 12
    assert rows[0].split()[1] == "5.00" and rows[5].split()[1] == "31.50"


def test_sweep_json_is_a_list(capsys):
    code, out, _ = run(capsys, "steady", "--sweep", "10:20:3", "--direction", "extend", "--json")
    assert code == 0
    assert [r["p_in_mpa"] for r in json.loads(out)] == pytest.approx([10, 15, 20])


def test_params_file_wherever_preset(capsys, tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(preset_path("paper-dn10").read_text())
    code, out, _ = run(capsys, "steady", "--params", str(path), "--p-in", "20", "--json")
    assert code == 0 and json.loads(out)["circuit"] == "paper-dn10"
    code, out, _ = run(capsys, "params", "check", str(path))
    assert code == 0 and "valid" in out


def test_presets_and_params_show(capsys):
    code, out, _ = run(capsys, "presets")
    assert code == 0 and "paper-dn10" in out and "paper-dn20" in out
    code, out, _ = run(capsys, "params", "show", "paper-dn10")
    assert code == 0 and tomllib.loads(out)["pipe_c1"]["diameter_mm"] == 10.0


def test_demo_runs_the_pipeline_into_a_self_contained_report(tmp_path):
    """The demo's quick path on a reduced grid: two bench pressures, two control conditions."""
    from hydrapos.control.compare import Condition
    from hydrapos.experiments.demo import format_summary, run_demo

    conds = [Condition(12.0, 0.0, 400.0, 0.0, 1), Condition(28.0, 800.0, 300.0, 20.0, 1)]
    result = run_demo(tmp_path / "report", progress=lambda m: None, conditions=conds, sweep_mpa=(8.0, 16.0, 25.0),
                      face_cylinders=3, stop_pressures=(28.0,))
    page = (tmp_path / "report" / "index.html").read_text()
    assert page.count("data:image/png;base64,") >= 6  # figures embedded (the estimation run's among them) ...
    assert (tmp_path / "report" / "estimation-run.png").stat().st_size > 10_000
    assert "http://" not in page and "https://" not in page and "<script" not in page  # ... nothing fetched
    estimators = {r["estimator"] for r in result["estimation"]}
    assert estimators >= {"self-calibration alone", "self-calibrated, sensor delays", "paper's plain model"}
    assert {b["strategy"] for b in result["control_bands"]} == {"time-based", "time-based, pressure-scaled",
                                                                "pressure-based",
                                                                "pressure + load observer", "self-calibrated + load observer",
                                                                "self-calibrated, sensor delays + observer",
                                                                "sensor-feedback"}
    text = format_summary(result)
    assert "stroke estimation" in text and "position control" in text
    # the face: each calibration's rows per band, its table and figure in the report, its lines in the summary
    assert [(r["calibration"], r["band"]) for r in result["face"]] == [
        (c, b) for c in ("the face's one calibration", "per cylinder (k and valve)",
                         "after more service, yesterday's per cylinder", "after more service, learnt at work")
        for b in ("5-10 MPa", "10-31.5 MPa")]
    assert "A face of 3 DN20 cylinders" in page and (tmp_path / "report" / "face.png").stat().st_size > 10_000
    assert "a face whose valves aged apart" in text and "learnt at work" in text
    # the moves to a stop at 28 MPa: time-based (speeds at 20 MPa, a full stroke in 4.7 s extending and 6.4 s
    # retracting by the steady model) is on for 1.25 x those, 5.9 and 8.0 s, where the strokes take about 4.0 and
    # 5.3 s at 28 MPa: on against the stop for about 1.9 and 2.7 s; the pressure-based one goes off soon after
    stop = {r["strategy"]: r for r in result["to_stop"]}
    assert set(stop) == {"time-based, margin 25 %", "time-based, margin 150 %", "pressure + load observer"}
    assert all(r["n_moves"] == 4 and r["n_arrived"] == 4 for r in stop.values())
    assert stop["time-based, margin 25 %"]["mean_on_at_stop_s"] > 1.0 > 0.2 > stop["pressure + load observer"]["mean_on_at_stop_s"]
    assert "Moves to a stop" in page and "moves to a stop" in text
    on_disk = json.loads((tmp_path / "report" / "summary.json").read_text())
    assert on_disk["control"] == result["control"]


def test_demo_command_help(capsys):
    code, out, _ = run(capsys, "demo", "--help")
    assert code == 0 and "--full" in out and "hydrapos-report" in out


ERRORS = [
    (["steady", "--p-in", "1", "--p-out", "1.67"], "must be above --p-out 1.67 MPa"),
    (["steady", "--p-in", "2", "--p-out", "1.67", "--load-kn", "100"], "cannot move the piston (extend"),
    (["steady", "--preset", "nope", "--p-in", "10"], "unknown preset 'nope'"),
    (["params", "show", "nope"], "unknown preset 'nope'"),
    (["params", "show", "my-circuit.toml"], "a parameter file is checked with `hydrapos params check my-circuit.toml`"),
    (["steady", "--preset", "paper-dn20", "--params", "x.toml", "--p-in", "10"], "not both"),
    (["steady"], "give --p-in or --sweep"),
    (["compare", "--quick", "--out", "unused", "--strategy", "pressure-based", "--strategy", "by-guess"],
     "unknown strategy 'by-guess' (known: time-based; time-based, pressure-scaled; pressure-based"),
    (["compare", "--quick", "--out", "unused", "--rest", "-1"], "--rest"),
    (["compare", "--sequence", "--out", "unused", "--rest", "0"], "--rest"),
    (["compare", "--to-stop", "--sequence", "--out", "unused"], "give one of --quick, --sequence and --to-stop"),
    (["steady", "--sweep", "5:31.5"], "START:STOP:COUNT"),
    (["steady", "--sweep", "30:5:3"], "START <= STOP"),
    (["steady", "--p-in", "abc"], "'abc' is not a valid float"),
    # nan and inf are floats to click; each was a message about something else, or a run begun
    (["steady", "--p-in", "nan"], "'--p-in': 'nan' is not a finite number"),
    (["steady", "--p-in", "20", "--load-kn", "inf"], "'--load-kn': 'inf' is not a finite number"),
    (["steady", "--sweep", "5:inf:3"], "both finite"),
    (["steady", "--sweep", "5:31.5:100000000"], "1 <= COUNT <= 10000"),  # (it ran the machine out of memory)
    (["compare", "--quick", "--out", "unused", "--rest", "inf"], "'--rest': 'inf' is not a finite number"),
    (["steady", "--direction", "sideways", "--p-in", "10"], "sideways"),
    (["steady", "--params", "/nonexistent/c.toml", "--p-in", "10"], "/nonexistent/c.toml: cannot read"),
    (["frobnicate"], "No such command"),
    # an output's folder is checked before the work, not after it
    (["calibrate", "points", "points.csv", "-o", "/nonexistent/cal.toml"],
     "/nonexistent/cal.toml: its folder /nonexistent does not exist"),
    (["estimate", "log.parquet", "--calibration", "cal.toml", "-o", "e.parquet", "--plot", "/nonexistent/e.png"],
     "--plot': /nonexistent/e.png: its folder /nonexistent does not exist"),
    # a figure's format is checked before the work (it was matplotlib's traceback after the estimate)
    (["estimate", "log.parquet", "--calibration", "cal.toml", "-o", "e.parquet", "--plot", "e.txt"],
     "--plot': e.txt: a figure must end in one of .avif, .eps"),
    (["simulate", "scenario.toml", "-o", "run.parquet", "--plot", "run"], "--plot': run: a figure must end in one of"),
]


@pytest.mark.parametrize("args, text", ERRORS)
def test_errors_are_one_line_and_non_zero(capsys, args, text):
    code, out, err = run(capsys, *args)
    assert code != 0
    assert err.count("\n") == 1 and err.startswith("hydrapos: error: ") and text in err, err


def test_an_output_folder_that_cannot_be_made_and_a_failed_write(capsys, tmp_path, monkeypatch):
    """A folder under a file cannot be made: said before any work. A write that fails after all
    (no permission, a full disk: here a read made to fail) is one line naming the file."""
    blocker = tmp_path / "report.html"
    blocker.write_text("")
    code, _, err = run(capsys, "experiment", "paper-fig6", "--out", str(blocker / "fig6"))
    assert code == 2 and err.count("\n") == 1
    assert f"{blocker / 'fig6'}: cannot be made here ({blocker} is not a folder)" in err, err
    assert not (blocker.parent / "fig6").exists()

    def denied(self, *a, **kw):  # as open() raises it: the path as given (a Path here), not a str
        raise PermissionError(13, "Permission denied", self)

    monkeypatch.setattr("pathlib.Path.read_text", denied)
    code, _, err = run(capsys, "params", "show", "paper-dn20")
    assert code == 1 and err == f"hydrapos: error: {preset_path('paper-dn20')}: Permission denied\n", err


def test_bad_parameter_file_from_a_real_process(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(preset_path("paper-dn20").read_text().replace("rod_mm = 120.0", "rod_mm = 200.0"))
    proc = subprocess.run([sys.executable, "-m", "hydrapos", "steady", "--params", str(path), "--p-in", "10"],
                          capture_output=True, text=True)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip() == f"hydrapos: error: {path}: circuit.cylinder.rod_mm: rod diameter 200 mm must be < bore 180 mm"


def test_a_log_simulated_on_another_circuit_is_said_once_per_circuit(dn20, dn10):
    """A simulator's log names its circuit in its metadata; read with another (a DN10 bench's logs
    calibrated as the default DN20 ran without a word) it is a warning naming the first such log,
    once per circuit; a field log (no circuit named) and the same circuit say nothing."""
    import warnings
    from dataclasses import replace

    from hydrapos.cli import warn_other_circuit
    from hydrapos.io.tables import Log

    def log(name, circuit=None):
        meta = {} if circuit is None else {"circuit": circuit}
        return Log(Path(name), np.zeros(2), np.zeros(2), {}, metadata=meta)

    logs = [log("a.parquet", "paper-dn10"), log("b.parquet", "paper-dn10"), log("c.parquet"),
            log("d.parquet", "paper-dn20")]
    with pytest.warns(UserWarning) as said:
        warn_other_circuit(logs, dn20)
    assert [str(w.message) for w in said] == [
        "a.parquet: simulated on circuit 'paper-dn10' (its metadata), read here with 'paper-dn20' "
        "(--preset or --params chooses the circuit)"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warn_other_circuit(logs[2:], dn20)
        warn_other_circuit(logs[:2], dn10)
        warn_other_circuit(logs, replace(dn20, name=""))  # a parameter file without a name

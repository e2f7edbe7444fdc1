"""Scenario files, the simulate and experiment commands, and their errors."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from hydrapos.cli import main
from hydrapos.sim.result import read_metadata
from hydrapos.sim.scenario import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
GOOD = """
preset = "paper-dn20"
supply_pressure_mpa = 25.0
seed = 4
[[step]]
action = "hold"
duration_s = 0.2
[[step]]
action = "extend"
duration_s = 0.5
load_kn = 5.0
"""


def write(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def run(capsys, *args):
    code = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return code, out, err


def test_simulate_writes_a_log_in_the_bench_format(capsys, tmp_path):
    scenario = write(tmp_path, GOOD)
    out = tmp_path / "run.parquet"
    code, text, err = run(capsys, "simulate", scenario, "-o", out, "--plot", tmp_path / "run.png")
    assert code == 0, err
    df = pd.read_parquet(out)
    # shared/DATA.md section 1: required columns, 2 kHz, strictly increasing time
    for col in ("time_s", "valve_cmd", "p_in_mpa", "p_out_mpa", "p_c1_mpa", "p_c2_mpa", "p_rod_mpa",
                "p_rodless_mpa", "flow_lpm", "x_mm"):
        assert col in df.columns
    assert len(df) == 1400
    assert np.allclose(np.diff(df.time_s), 0.0005)
    assert set(df.valve_cmd) == {0, 1}
    assert df.true_f_ext_kn.iloc[-1] == pytest.approx(5.0)
    assert not df.isna().any().any()
    meta = read_metadata(out)
    assert meta["sample_rate_hz"] == 2000 and meta["seed"] == 4 and meta["circuit"] == "paper-dn20"
    assert (tmp_path / "run.png").stat().st_size > 10000


def test_simulate_csv_with_metadata_beside_it(capsys, tmp_path):
    scenario = write(tmp_path, GOOD)
    out = tmp_path / "run.csv"
    code, _, err = run(capsys, "simulate", scenario, "-o", out, "--no-truth")
    assert code == 0, err
    df = pd.read_csv(out)
    assert not any(c.startswith("true_") for c in df.columns)
    assert json.loads((tmp_path / "run.csv.json").read_text())["supply_pressure_mpa"] == pytest.approx(25.0)


def test_the_example_scenario_loads():
    sc = load_scenario(ROOT / "examples" / "extend-hold-retract.toml")
    assert sc.steps[1].until_stop and sc.sensors.displacement == "magnetostrictive"


BAD = [
    (GOOD.replace('action = "extend"', 'action = "jump"'), "step[2].action: unknown action 'jump'"),
    (GOOD.replace("duration_s = 0.5", "duration_s = -1"), "step[2].duration_s: must be > 0"),
    (GOOD.replace('preset = "paper-dn20"', 'preset = "paper-dn99"'), "preset: unknown preset 'paper-dn99'"),
    (GOOD.replace("supply_pressure_mpa = 25.0", 'supply_pressure_mpa = "25"'), "supply_pressure_mpa: expected a number"),
    (GOOD.replace("seed = 4", "sed = 4"), "unknown key 'sed'"),
    (GOOD.replace('preset = "paper-dn20"', ""), "give exactly one of 'preset' or 'params'"),
    (GOOD.replace("duration_s = 0.2", ""), "step[1]: missing field 'duration_s'"),
    ('preset = "paper-dn20"\n', "needs at least one [[step]]"),
    (GOOD.replace('action = "hold"', 'action = "hold"\nuntil = "stop"'), "a hold step has no stop"),
    (GOOD + "[sensors]\ndisplacement = \"radar\"\n", "sensors.displacement: unknown sensor 'radar'"),
    (GOOD.replace("seed = 4", "x0_mm = 1000"), "x0_mm: 1000 mm is beyond the stroke"),
    # 4 × 31.5 MPa × π/4·(0.18 m)² = 3206 kN pushing; × π/4·(0.18² − 0.12²) m² = 1781 kN pulling
    (GOOD.replace("seed = 4", "load_kn = 1e9"), "load_kn: 1e+09 kN is beyond the 3206 kN"),
    (GOOD.replace("load_kn = 5.0", "load_kn = -1800"), "step[2].load_kn: -1800 kN is beyond the 1781 kN"),
    (GOOD.replace("load_kn = 5.0", "load_kn = nan"), "step[2].load_kn: expected a finite number, got nan"),
    (GOOD.replace("duration_s = 0.5", "duration_s = inf"), "step[2].duration_s: expected a finite number"),
    # the sensors read 0-40 MPa (sim.sensors): at 200 MPa every p_in reading clipped, and the run went on
    (GOOD.replace("supply_pressure_mpa = 25.0", "supply_pressure_mpa = 200"),
     "supply_pressure_mpa: 200 MPa is beyond the pressure sensors' 40 MPa range"),
]


@pytest.mark.parametrize("text, message", BAD)
def test_bad_scenarios_name_file_and_field(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as err:
        load_scenario(path)
    assert str(path) in str(err.value) and message in str(err.value), str(err.value)


def test_a_circuit_whose_relief_the_sensors_cannot_read_is_named_as_the_supply_it_gives(tmp_path):
    """Without supply_pressure_mpa the supply is the circuit's relief pressure: a parameter file's
    50 MPa is beyond the sensors' 40 MPa, and the error says where the 50 came from."""
    from hydrapos.params import preset_path

    params = preset_path("paper-dn20").read_text().replace("relief_pressure_mpa = 31.5", "relief_pressure_mpa = 50.0")
    (tmp_path / "c.toml").write_text(params)
    text = GOOD.replace('preset = "paper-dn20"', 'params = "c.toml"').replace("supply_pressure_mpa = 25.0\n", "")
    with pytest.raises(ScenarioError, match=r"supply_pressure_mpa \(not given: the circuit's relief pressure\): 50 MPa "
                                            r"is beyond the pressure sensors' 40 MPa range"):
        load_scenario(write(tmp_path, text))


def test_bad_scenario_from_a_real_process(tmp_path):
    path = write(tmp_path, GOOD.replace('action = "extend"', 'action = "jump"'))
    proc = subprocess.run([sys.executable, "-m", "hydrapos", "simulate", str(path), "-o", str(tmp_path / "r.parquet")],
                          capture_output=True, text=True)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1 and "step[2].action" in proc.stderr


def test_a_run_too_long_for_memory_is_one_line(capsys, tmp_path):
    """1e9 s at 2 kHz: 2e12 samples of 29 channels, 4.6e14 bytes (422 TiB) numpy refuses at once."""
    code, out, err = run(capsys, "simulate", write(tmp_path, GOOD.replace("duration_s = 0.5", "duration_s = 1e9")),
                         "-o", tmp_path / "r.parquet")
    assert code == 1 and out == "" and err.count("\n") == 1
    assert err.startswith("hydrapos: error: not enough memory for this run: Unable to allocate 422. TiB"), err


def test_simulate_refuses_an_unknown_log_format(capsys, tmp_path):
    code, _, err = run(capsys, "simulate", write(tmp_path, GOOD), "-o", tmp_path / "run.xlsx")
    assert code != 0 and "must end in .parquet or .csv" in err


def test_experiment_list_and_errors(capsys, tmp_path):
    code, out, _ = run(capsys, "experiment", "--list")
    assert code == 0 and all(n in out for n in ("paper-fig6", "paper-fig7", "paper-fig8", "bench-sweep"))
    code, _, err = run(capsys, "experiment", "nope", "--out", tmp_path)
    assert code != 0 and "unknown experiment 'nope'" in err
    code, _, err = run(capsys, "experiment", "paper-fig6")
    assert code != 0 and "--out" in err


def test_paper_fig6_experiment(capsys, tmp_path):
    code, out, err = run(capsys, "experiment", "paper-fig6", "--out", tmp_path)
    assert code == 0, err
    df = pd.read_parquet(tmp_path / "fig6.parquet")
    assert df.true_x_mm.max() == pytest.approx(900.0, abs=0.2)  # reaches the stop
    assert (tmp_path / "fig6.png").stat().st_size > 20000


def test_paper_fig7_relation_is_linear_in_sqrt_dp(tmp_path):
    """Section 4.2.1: flow is linear in the square root of the valve's and the check
    valve's drop (fixed orifices, Eq. 3); the valve's slope is its Table 1 coefficient."""
    from hydrapos.experiments import run_experiment

    run_experiment("paper-fig7", tmp_path)
    t = pd.read_parquet(tmp_path / "fig7-paper-dn20.parquet")
    steady = t[(t.cylinder_flow_lpm > 100) & (t.time_s > 5)]
    q = steady.cylinder_flow_lpm
    root = np.sqrt(steady["dp directional valve P->C2 (with filter) [MPa]"])
    slope, intercept = np.polyfit(root, q, 1)
    # valve 250 L/min per sqrt(5 MPa) = 111.8 in series with the filter 400/sqrt(0.5) = 565.7:
    # 1/k^2 = 1/111.8^2 + 1/565.7^2, k = 109.7 (L/min)/sqrt(MPa)
    assert slope == pytest.approx(109.7, rel=0.02)
    assert abs(intercept) < 5.0
    assert (tmp_path / "fig7.png").exists()


def test_bench_sweep_writes_operating_points(tmp_path, monkeypatch):
    """Run on a reduced set of pressures to keep the suite short."""
    import hydrapos.experiments.paper as paper
    from hydrapos.physics.operating_point import solve
    from hydrapos.params import load_preset

    monkeypatch.setattr(paper, "SWEEP_PRESSURES_MPA", (10.0, 30.0))
    paths = paper.run_experiment("bench-sweep", tmp_path)
    table = pd.read_csv(tmp_path / "operating_points.csv")
    assert list(table.columns) == ["pipe", "direction", "p_in_mpa", "p_out_mpa", "flow_lpm", "load_kn"]
    assert len(table) == 12 and set(table["pipe"]) == {"DN10", "DN20"}  # 2 pressures x 2 pipes x 3 strokes
    # flows from the displacement sensor (Eq. 31) agree with the steady model within 2 %
    for row in table.itertuples():
        c = load_preset(f"paper-{row.pipe.lower()}")
        model = float(solve(c, row.direction, row.p_in_mpa * 1e6, row.p_out_mpa * 1e6).flow) * 60000
        assert row.flow_lpm == pytest.approx(model, rel=0.02), row
    assert len([p for p in paths if p.suffix == ".parquet"]) == 4

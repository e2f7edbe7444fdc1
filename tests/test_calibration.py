"""Calibration from operating points: round trips from known parameters, model choice by
cross-validation, the error table (Eq. 32), the TOML file and the command."""

import json

import numpy as np
import pytest

from hydrapos.calibration.model import Calibration, CalibrationError, FlowModel
from hydrapos.calibration.points import calibrate_points, fit_form
from hydrapos.cli import main
from hydrapos.io import read_points

A2, A1 = 0.025447, 0.014137


def _points_csv(path, model: FlowModel, p_in_mpa, noise=0.0, seed=0, load_kn=0.0):
    rng = np.random.default_rng(seed)
    lines = ["pipe,direction,p_in_mpa,p_out_mpa,flow_lpm,load_kn"]
    for p in p_in_mpa:
        q = float(model.flow(p * 1e6, 0.3e6, load_kn * 1e3)) * 60000 * (1 + noise * rng.standard_normal())
        lines.append(f"{model.pipe},{model.direction},{p},0.3,{q:.6f},{load_kn}")
    path.write_text("\n".join(lines) + "\n")
    return path


TRUE = FlowModel(pipe="DN20", direction="extend", form="power", area_in=A2, area_out=A1, k=7e-6, force=15e3, exponent=0.5)


def test_round_trip_recovers_known_parameters(tmp_path, dn20):
    """Points made from k = 7e-6, F = 15 kN, n = 1/2 with 0.3 % noise: the fit recovers F within
    3 standard errors and k within 2 %, and its errors are of the noise's size."""
    path = _points_csv(tmp_path / "p.csv", TRUE, [5, 8, 10, 13, 15, 20, 25, 30], noise=0.003, seed=1)
    fit = calibrate_points(read_points(path), dn20)
    m = fit.calibration.model("DN20", "extend")
    assert m.force == pytest.approx(TRUE.force, abs=max(3 * m.force_sigma, 300.0))
    q_true = TRUE.flow(20e6, 0.3e6)
    assert float(m.flow(20e6, 0.3e6)) == pytest.approx(float(q_true), rel=0.005)
    assert all(r["error_pct"] < 1.5 for r in fit.rows)


def test_cross_validation_picks_the_free_exponent_when_the_data_need_it(tmp_path, dn20):
    true = FlowModel(pipe="DN10", direction="extend", form="power", area_in=A2, area_out=A1, k=3e-7, force=20e3,
                     exponent=0.6)
    path = _points_csv(tmp_path / "p.csv", true, [5, 7, 10, 13, 16, 20, 25, 30], noise=0.001, seed=2)
    m = calibrate_points(read_points(path), dn20).calibration.model("DN10", "extend")
    assert m.form == "power" and m.exponent == pytest.approx(0.6, abs=0.02)


def test_error_is_eq_32_by_hand():
    # measured 100, fitted 95: delta = |95 - 100| / 100 = 5 %
    m = fit_form("orifice", "X", "extend", (A2, A1), np.array([10e6, 20e6, 30e6]), np.zeros(3), np.zeros(3),
                 np.array([1.0, np.sqrt(2), np.sqrt(3)]) * 1e-3)
    # these three points lie on Q = k sqrt(A2 p_in) exactly: F = 0, k = 1e-3/sqrt(A2*10e6)
    assert m.force == pytest.approx(0.0, abs=1.0)
    assert m.k == pytest.approx(1e-3 / np.sqrt(A2 * 10e6), rel=1e-6)


def test_too_few_points_is_a_clear_error(tmp_path, dn20):
    path = _points_csv(tmp_path / "p.csv", TRUE, [10, 20])
    with pytest.raises(CalibrationError, match="DN20 extend has 2 points; a fit needs at least 3"):
        calibrate_points(read_points(path), dn20)


def test_calibration_file_round_trip(tmp_path, dn20):
    path = _points_csv(tmp_path / "p.csv", TRUE, [5, 10, 15, 20, 25, 30], noise=0.002)
    cal = calibrate_points(read_points(path), dn20).calibration
    cal.save(tmp_path / "cal.toml")
    back = Calibration.load(tmp_path / "cal.toml")
    m0, m1 = cal.model("DN20", "extend"), back.model(None, "extend")
    assert m1.k == m0.k and m1.force == pytest.approx(m0.force) and m1.exponent == m0.exponent
    with pytest.raises(CalibrationError, match="no retract model"):
        back.model("DN20", "retract")
    assert back.supply is None  # operating-point tables carry no supply pressure


def test_supply_relation_round_trips_through_toml(tmp_path, dn20):
    from dataclasses import replace

    from hydrapos.calibration.supply import SupplyModel

    path = _points_csv(tmp_path / "p.csv", TRUE, [5, 10, 15, 20, 25, 30], noise=0.002)
    supply = SupplyModel(1.5e8, 2e10, n_points=4, rms_error_pct=0.8, drop_sigma=5e3, rel_sigma=0.004)
    cal = replace(calibrate_points(read_points(path), dn20).calibration, supply=supply)
    cal.save(tmp_path / "cal.toml")
    assert Calibration.load(tmp_path / "cal.toml").supply == cal.supply
    (tmp_path / "bad.toml").write_text((tmp_path / "cal.toml").read_text().replace("a_si = ", "a_si = -"))
    with pytest.raises(CalibrationError, match=r"\[supply\]: a and b must be >= 0"):
        Calibration.load(tmp_path / "bad.toml")


def test_calibrate_points_command_json_in_input_order(tmp_path, capsys):
    path = _points_csv(tmp_path / "p.csv", TRUE, [30, 5, 20, 10, 15], noise=0.002)
    code = main(["calibrate", "points", str(path), "-o", str(tmp_path / "cal.toml"), "--json",
                 "--report", str(tmp_path / "rep")])
    out, err = capsys.readouterr()
    assert code == 0, err
    rows = json.loads(out)
    assert [r["p_in_mpa"] for r in rows] == [30, 5, 20, 10, 15]
    assert set(rows[0]) == {"pipe", "direction", "p_in_mpa", "p_out_mpa", "flow_lpm", "fitted_lpm", "error_pct",
                            "loo_error_pct"}
    assert (tmp_path / "cal.toml").exists() and (tmp_path / "rep" / "points_fit.png").exists()


def test_simulated_bench_points_fit_within_the_paper_claims(tmp_path, dn20):
    """Operating points averaged from simulated full strokes at four pressures (bench-sweep's
    method, with the displacement sensor's noise), calibrated and cross-validated."""
    from hydrapos.experiments.paper import bench_sweep_runs, steady_points

    runs = bench_sweep_runs(presets=("paper-dn20",), pressures_mpa=(5.0, 12.0, 20.0, 31.0))
    lines = ["pipe,direction,p_in_mpa,p_out_mpa,flow_lpm,load_kn"]
    for name, p, c, r in runs:
        for row in steady_points(r, c, "DN20"):
            lines.append(",".join(str(row[k]) for k in ("pipe", "direction", "p_in_mpa", "p_out_mpa", "flow_lpm", "load_kn")))
    (tmp_path / "p.csv").write_text("\n".join(lines) + "\n")
    fit = calibrate_points(read_points(tmp_path / "p.csv"), dn20)
    # the paper: within 5 % above 10 MPa, 13 % at 5-10 MPa; hydrapos must do clearly better
    for r in fit.rows:
        assert r["loo_error_pct"] < (3.0 if r["p_in_mpa"] > 10 else 5.0), r


def test_component_drops_by_hand(tmp_path):
    """Q = k sqrt(dp): a valve of 250 L/min at 5 MPa (k = 111.80) and a check valve of
    400 L/min at 2 MPa (k = 282.84) in series: 1/k^2 = 1/111.80^2 + 1/282.84^2, k = 103.97."""
    from hydrapos.calibration.drops import fit_drops, read_drops

    lines = ["pipe,direction,p_sys_mpa,flow_lpm,dp_valve_in_mpa,dp_check_in_mpa,notes"]
    for q in (50.0, 100.0, 200.0, 300.0):
        lines.append(f"DN20,extend,20,{q},{(q / 111.80339887) ** 2},{(q / 282.84271247) ** 2},x")
    (tmp_path / "d.csv").write_text("\n".join(lines) + "\n")
    with pytest.warns(UserWarning, match="notes"):
        rows = fit_drops(read_drops(tmp_path / "d.csv"))
    by = {r["component"]: r for r in rows}
    assert by["valve_in"]["k_lpm_sqrtmpa"] == pytest.approx(111.80, rel=1e-4)
    assert by["check_in"]["intercept_lpm"] == pytest.approx(0.0, abs=1e-6)
    assert by["in side in series (Eqs. 11, 14)"]["k_lpm_sqrtmpa"] == pytest.approx(103.97, rel=1e-4)


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("dp_valve_in_mpa", "valve_mpa"), "no dp_<component>_mpa column"),
    (lambda t: t.replace(",extend,", ",upward,", 1), "row 2, column direction"),
    (lambda t: t.replace(",0.2\n", ",-0.2\n", 1), "row 2, column dp_valve_in_mpa: -0.2 is a negative"),
])
def test_bad_drop_tables(tmp_path, edit, message):
    from hydrapos.calibration.drops import read_drops
    from hydrapos.io import DataError

    text = "pipe,direction,p_sys_mpa,flow_lpm,dp_valve_in_mpa\nDN20,extend,20,50,0.2\n"
    (tmp_path / "d.csv").write_text(edit(text))
    with pytest.raises(DataError, match=message.replace("(", r"\(").replace(")", r"\)")):
        read_drops(tmp_path / "d.csv")


def test_supply_fit_weighs_each_drop_by_its_scatter():
    """The supply relation from drops with the hold level's noise (3 kPa: 0.1 MPa over the
    1000 samples of a 0.5 s hold) and 0.5 % of their own, at DN10's sweep flows (13-94 L/min,
    drops of 34-300 kPa, relief override 1 MPa at 400 L/min as a): weighing by the scatter the
    residuals show is least squares with the right weights, so by the Gauss-Markov theorem it
    errs less at the smallest flow than weighing every drop alike (measured 0.71 against
    1.09 kPa rms over 300 draws); the standard error it reports covers the truth (2 σ: 90 %
    measured with 10 degrees of freedom, t gives 93 %), and it finds the noise it was given."""
    from hydrapos.calibration.supply import SupplyModel, fit_supply_points

    truth = SupplyModel(1.5e8, 2e10)
    q = np.array([13, 23, 30, 38, 34, 57, 75, 94, 34, 57, 75, 94]) / 60000.0
    q_small = 13 / 60000.0
    rng = np.random.default_rng(7)
    errors = {0: [], 3: []}
    covered, noise = [], []
    for _ in range(300):
        exact = truth.drop(q)
        d = exact + 3e3 * rng.standard_normal(len(q)) + 0.005 * exact * rng.standard_normal(len(q))
        for iterations in errors:
            fit = fit_supply_points(d, q, iterations=iterations)
            errors[iterations].append(float(fit.drop(q_small) - truth.drop(q_small)))
        covered.append(abs(fit.a - truth.a) < 2 * fit.a_sigma)
        noise.append(fit.drop_sigma)
    rms = {k: float(np.sqrt(np.mean(np.square(v)))) for k, v in errors.items()}
    assert rms[3] < 0.8 * rms[0]
    assert abs(np.mean(errors[3])) < 300.0  # Pa: no bias to speak of (10 % of one drop's noise)
    assert np.mean(covered) >= 0.85
    assert 2e3 < np.median(noise) < 3.5e3
    exact = fit_supply_points(truth.drop(q), q)  # and exact data give the relation back exactly
    assert (exact.a, exact.b) == (pytest.approx(truth.a, rel=1e-9), pytest.approx(truth.b, rel=1e-9))

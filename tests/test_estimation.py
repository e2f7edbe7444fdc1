"""The stroke estimator against the simulator's true stroke, faults, streaming, errors."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hydrapos.calibration.model import CalibrationError, FlowModel
from hydrapos.calibration.points import calibrate_points
from hydrapos.errors import HydraposError
from hydrapos.estimation import FLAGS, StrokeEstimator
from hydrapos.calibration.strokes import points_from_logs
from hydrapos.experiments.paper import bench_sweep_runs
from hydrapos.sim.plant import Plant, Step


@pytest.fixture(scope="module")
def calibration(dn20):
    """Calibrated on full strokes at four pressures (seeds 33...), evaluated below on
    other seeds, other pressures and partial strokes."""
    runs = bench_sweep_runs(presets=("paper-dn20",), pressures_mpa=(5.0, 12.0, 20.0, 31.0))
    return calibrate_points(points_from_logs([r.as_log() for *_, r in runs], dn20, "DN20"), dn20).calibration


SCHEDULE = [Step(0, 1.0), Step(1, 1.5), Step(0, 1.0), Step(1, 12.0, True), Step(1, 0.5), Step(0, 1.0),
            Step(-1, 1.0), Step(0, 0.5), Step(-1, 30.0, True), Step(-1, 0.5), Step(0, 0.5)]


@pytest.mark.parametrize("supply_mpa, bound_mm", [(8.0, 12.0), (17.0, 18.0), (27.0, 24.0)])
def test_stroke_follows_the_true_stroke_and_stops_re_zero_it(dn20, calibration, supply_mpa, bound_mm):
    """Partial and full strokes at pressures the calibration did not see, other seeds.

    Measured errors: 5-10 mm at 5-8 MPa, 15-21 mm at 20-31.5 MPa, almost all from the valve's
    start and stop transients (the steady flow model is within 0.2 %); the bounds hold that
    level so that a regression shows. Issue 4's targets (9 mm above 10 MPa) are not met yet."""
    r = Plant(dn20, supply_pressure=supply_mpa * 1e6, seed=77).run(SCHEDULE)[0]
    est = StrokeEstimator.from_calibration(calibration, dn20.cylinder.stroke, pipe="DN20")
    o = est.update(r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
    err = np.abs(o["x"] - r.true["x"])
    assert err.max() < bound_mm * 1e-3
    detected = np.flatnonzero(o["flags"] & FLAGS["stop_detected"])
    assert len(detected) == 2  # both full strokes end on a detected stop ...
    assert abs(r.true["x"][detected[0]] - 0.9) < 1e-3 and abs(r.true["x"][detected[1]]) < 1e-3
    assert o["sigma"][detected[0]] == pytest.approx(1e-3)  # ... which re-zeros the uncertainty


def test_streaming_in_chunks_equals_one_batch(dn20, calibration):
    r = Plant(dn20, supply_pressure=15e6, seed=3).run(SCHEDULE[:6])[0]
    args = (r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
    whole = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20").update(*args)
    est = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20")
    # 2100 and 100 samples: a long chunk is run in stretches of TIME_CHUNK (1024), a short one whole
    cuts = np.cumsum([0] + [2100, 100] * (len(r.time) // 2200 + 1))
    parts = [est.update(*(a[k:k1] for a in args)) for k, k1 in zip(cuts[:-1], cuts[1:]) if k < len(r.time)]
    for key in ("x", "sigma", "flow", "flags"):
        np.testing.assert_array_equal(np.concatenate([p[key] for p in parts]), whole[key])


def test_many_cylinders_at_once(dn20, calibration):
    runs = Plant(dn20, n=3, supply_pressure=[10e6, 20e6, 30e6], seed=4).run(SCHEDULE[:4])
    m = min(len(r) for r in runs)
    stack = lambda key: np.stack([r.measured[key][:m] for r in runs], axis=1)
    cmd = np.stack([r.valve_cmd[:m] for r in runs], axis=1)
    est = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20", n=3)
    o = est.update(runs[0].time[:m], cmd, stack("p_in"), stack("p_out"))
    assert o["x"].shape == (m, 3)
    for j, r in enumerate(runs):
        single = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20").update(
            r.time[:m], r.valve_cmd[:m], r.measured["p_in"][:m], r.measured["p_out"][:m])
        np.testing.assert_array_equal(o["x"][:, j], single["x"])


def test_one_row_per_cylinder_gives_the_same_estimate(dn20, calibration):
    """``update_by_cylinder`` takes (N, M) arrays (a log grouped by cylinder) and gives what
    ``update`` gives for the same samples as (M, N), transposed; a wrong shape is a clear error."""
    runs = Plant(dn20, n=2, supply_pressure=[12e6, 25e6], seed=5).run(SCHEDULE[:4])
    m = min(len(r) for r in runs)
    rows = [np.stack([r.valve_cmd[:m] for r in runs])] + [np.stack([r.measured[k][:m] for r in runs])
                                                         for k in ("p_in", "p_out")]
    by_time = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20", n=2).update(
        runs[0].time[:m], *(a.T for a in rows))
    est = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20", n=2)
    by_cylinder = est.update_by_cylinder(runs[0].time[:m], *rows)
    for key in ("x", "sigma", "flow", "load", "flags"):
        assert by_cylinder[key].shape == (2, m)
        np.testing.assert_array_equal(by_cylinder[key], by_time[key].T)
    with pytest.raises(HydraposError, match=r"p_in: expected shape \(10, 2\) \(samples, cylinders\), got \(2, 10\)"):
        est.update(runs[0].time[m:m + 10], rows[0][:, :10].T, rows[1][:, :10], rows[2][:, :10].T)
    with pytest.raises(HydraposError, match=r"p_in: expected shape \(2, 10\)"):
        est.update_by_cylinder(runs[0].time[m:m + 10], rows[0][:, :10], rows[1][:, :9], rows[2][:, :10])


def _model(direction):
    a2, a1 = 0.025447, 0.014137
    areas = (a2, a1) if direction == "extend" else (a1, a2)
    return FlowModel("X", direction, "orifice", *areas, k=5e-6, force=10e3)


def test_flow_integrates_to_stroke_by_hand():
    """Eq. (18): constant pressures -> constant flow Q = k sqrt(A2 p_in - F); over 1 s the
    stroke is Q/A2. k = 5e-6, A2 = 0.025447, p_in 20 MPa, F 10 kN: Q = 5e-6 * sqrt(508940 - 10000)
    = 3.5318e-3 m3/s, 0.13879 m/s."""
    from hydrapos.estimation.estimator import EstimatorSettings

    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, settings=EstimatorSettings(delay_on=0.0))
    t = np.arange(1, 2001) * 0.0005
    o = est.update(t, np.ones(2000), np.full(2000, 20e6), np.zeros(2000))
    assert o["flow"][5] == pytest.approx(3.5318e-3, rel=1e-4)
    assert o["x"][-1] == pytest.approx(0.13879 * (t[-1] - t[0]), rel=1e-3)
    assert o["sigma"][-1] == pytest.approx(0.01 * o["x"][-1], rel=1e-6)  # sigma_rel x stroke travelled


def test_faults_are_flagged_held_and_grow_the_uncertainty():
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9)
    n = 4000
    t = np.arange(1, n + 1) * 0.0005
    p_in = np.full(n, 20e6)
    p_in[2000:2100] = np.nan  # a 50 ms dropout
    p_in[3000] = 55e6  # out of the sensor's range
    o = est.update(t, np.ones(n), p_in, np.zeros(n))
    bad = o["flags"] & FLAGS["bad_sample"] > 0
    assert np.array_equal(np.flatnonzero(bad), np.r_[np.arange(2000, 2100), 3000])
    assert len(o["x"]) == n and np.all(np.isfinite(o["x"]))  # nothing dropped, nothing NaN
    assert o["flow"][2050] == o["flow"][1999]  # the last good flow is held
    growth = np.diff(o["sigma"])
    assert growth[2050] > 50 * growth[1500]  # 100 % instead of 1 %


def test_time_must_increase():
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9)
    est.update([0.0, 0.0005], [0, 0], [20e6, 20e6], [0, 0])
    with pytest.raises(HydraposError, match=r"sample 3 \(counting from 0\): time 0.0005 s does not follow 0.001 s"):
        est.update([0.001, 0.0005], [0, 0], [20e6, 20e6], [0, 0])


def test_a_late_time_error_in_a_long_chunk_changes_nothing():
    """``update`` runs a long chunk in stretches of ``TIME_CHUNK`` samples; time is checked
    whole first, so a bad time far into the chunk leaves the estimator as it was."""
    from hydrapos.estimation import kernel as EK

    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, n=2)
    m = 3 * EK.TIME_CHUNK + 5
    t = np.arange(m) * 0.0005
    t[2000] = t[1999]  # in the second stretch
    before = est.state.copy()
    with pytest.raises(HydraposError, match=r"sample 2000 \(counting from 0\): time 0.9995 s does not follow"):
        est.update(t, np.ones((m, 2)), np.full((m, 2), 20e6), np.zeros((m, 2)))
    np.testing.assert_array_equal(est.state, before)
    assert est.samples_seen == 0


@settings(max_examples=30, deadline=None)
@given(m=st.integers(1, 2500), n=st.one_of(st.integers(1, 20), st.just(160)), dtype=st.sampled_from([float, np.int64]),
       order=st.sampled_from("CF"), read_only=st.booleans())
def test_time_major_readings_give_what_the_same_rows_by_cylinder_give(m, n, dtype, order, read_only):
    """``update`` reads time-major readings in place, stretch by stretch (through their transpose);
    ``update_by_cylinder`` reads contiguous rows whole. The same readings give the same estimate,
    whatever the length against the stretch, the number of cylinders (160: rows 1.3 kB apart,
    which ``update`` reads in memory order first, ``kernel.pre_read``), the number type, the
    memory order the readings come in and whether they may be written (a log's channels may not:
    the loop's signatures take read-only readings)."""
    rng = np.random.default_rng(m * 31 + n)
    t = np.arange(1, m + 1) * 5e-4
    cmd = np.where(np.arange(m) % 1500 < 700, 1, np.where(np.arange(m) % 1500 < 800, 0, -1))[:, None] * np.ones((1, n))
    p_in = 20e6 - 2e6 * (cmd != 0) + 1e5 * rng.standard_normal((m, n))
    p_out = 0.5e6 * (cmd != 0) + 1e5 * rng.standard_normal((m, n))
    time_major = [np.asarray(a.astype(dtype) if dtype is np.int64 else a, order=order) for a in (cmd, p_in, p_out)]
    rows = [np.ascontiguousarray(a.T) for a in time_major]
    for array in [t, *time_major, *rows] if read_only else []:
        array.flags.writeable = False
    a = StrokeEstimator(_model("extend"), _model("retract"), 0.9, n=n).update(t, *time_major)
    b = StrokeEstimator(_model("extend"), _model("retract"), 0.9, n=n).update_by_cylinder(t, *rows)
    for key in ("x", "sigma", "flow", "flags"):
        np.testing.assert_array_equal(a[key], b[key].T)


def test_a_log_in_blocks_into_reused_outputs_gives_the_whole_log_s_estimate():
    """``out``: a log taken block by block into the same arrays (as ``outputs`` makes them)
    gives, block for block, what one call over the whole log gives (the state carries over;
    the arrays are only written), for (M, N), (M,) and (N, M) readings."""
    rng = np.random.default_rng(5)
    m, n, block = 3000, 3, 1000
    t = np.arange(1, m + 1) * 5e-4
    cmd = np.where((np.arange(m) > 400) & (np.arange(m) < 2200), 1.0, 0.0)[:, None] * np.ones((1, n))
    p_in = 20e6 - 2e6 * cmd + 1e5 * rng.standard_normal((m, n))
    p_out = 0.5e6 * cmd + 1e5 * rng.standard_normal((m, n))

    def make(k=n):
        return StrokeEstimator(_model("extend"), _model("retract"), 0.9, n=k)

    for readings, k, run in (((cmd, p_in, p_out), n, "update"), ((cmd[:, 0], p_in[:, 0], p_out[:, 0]), 1, "update"),
                             ((cmd.T, p_in.T, p_out.T), n, "update_by_cylinder")):
        whole = getattr(make(k), run)(t, *readings)
        est = make(k)
        by_time = run == "update"
        out = est.outputs(block, single=readings[0].ndim == 1) if by_time else {
            key: np.empty((n, block), v.dtype) for key, v in whole.items()}
        for b in range(0, m, block):
            part = (a[b:b + block] if by_time else a[:, b:b + block] for a in readings)
            assert getattr(est, run)(t[b:b + block], *part, out=out) is out
            for key, v in whole.items():
                np.testing.assert_array_equal(out[key], v[b:b + block] if by_time else v[:, b:b + block])


def test_wrong_outputs_are_a_clear_error_and_change_nothing():
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, n=2)
    t = np.arange(1, 11) * 5e-4
    readings = (np.ones((10, 2)), np.full((10, 2), 20e6), np.zeros((10, 2)))
    good = est.outputs(10)
    before = est.state.copy()
    cases = [({k: v for k, v in good.items() if k != "load"}, r"out: expected a dict with the keys x, sigma"),
             ({**good, "flags": np.empty((10, 2))}, r"out\['flags'\]: expected a writable uint8 array of shape \(10, 2\)"),
             ({**good, "x": np.empty((11, 2))}, r"out\['x'\]: expected a writable float64 array of shape \(10, 2\)"),
             ({**good, "x": np.empty((10, 2))}, r"out\['x'\]: .* laid out as outputs\(\) makes it"),  # C-ordered
             ({**good, "sigma": good["x"]}, r"out\['sigma'\]: shares its memory with another output")]
    for out, message in cases:
        with pytest.raises(HydraposError, match=message):
            est.update(t, *readings, out=out)
    np.testing.assert_array_equal(est.state, before)
    with pytest.raises(HydraposError, match=r"\(M,\) outputs are for one cylinder; this estimator has 2"):
        est.outputs(10, single=True)


def test_clamped_to_the_stroke():
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, x0=0.85)
    t = np.arange(1, 4001) * 0.0005
    o = est.update(t, np.ones(4000), np.full(4000, 30e6), np.zeros(4000))
    assert o["x"].max() == 0.9


def test_identified_valve_delays_bring_the_error_within_1_percent_of_stroke(dn20, calibration, tmp_path):
    """Delays identified on two sensor-equipped logs of the working cycle (10 and 28 MPa: each
    delay a line in the supply pressure; the cycle has every kind of start the estimator tells
    apart) and applied to other pressures, seeds and moves: the stroke error stays within 9 mm
    (1 % of stroke, issue 4's target at 10-31.5 MPa) at every sample; without them it is about
    10-20 mm. Measured: 3.9 / 5.3 / 3.8 mm at 12 / 25 / 31.5 MPa (4.7 / 6.9 / 8.6 before the
    output's run-on slowed after the off command: the worst samples were 90 ms after an
    extension's; 3.1 / 4.7 / 4.0 with the delays fitted to the shaped output, not the
    integration). From a schedule without a retraction from mid-stroke (SCHEDULE above) that
    retraction takes the stop's start delay, 101 ms against 50, and misses by up to 9.7 mm."""
    from hydrapos.calibration.delays import WORKING_CYCLE, identify_delays
    from hydrapos.calibration.model import Calibration
    from hydrapos.io import read_log

    paths = [Plant(dn20, supply_pressure=p, seed=s).run(WORKING_CYCLE)[0].to_parquet(tmp_path / f"train{s}.parquet")
             for p, s in ((10e6, 9), (28e6, 8))]
    tuned, rms = identify_delays([read_log(path) for path in paths], calibration, 0.9, "DN20")
    assert isinstance(tuned, Calibration) and all(0.03 < v < 0.25 for k, v in tuned.delays.items()
                                                  if k.startswith(("delay_on", "delay_off")))
    assert rms < 2.5e-3  # the cycle's own moves, RMS over every sample: 2.0 mm measured
    for supply, seed in ((12e6, 21), (25e6, 22), (31.5e6, 23)):
        r = Plant(dn20, supply_pressure=supply, seed=seed).run(
            [Step(0, 1.0), Step(1, 0.8), Step(0, 0.7), Step(1, 1.1), Step(0, 0.5), Step(-1, 0.9), Step(0, 0.5),
             Step(1, 12.0, True), Step(1, 0.3), Step(0, 0.5), Step(-1, 30.0, True), Step(-1, 0.3)])[0]
        est = StrokeEstimator.from_calibration(tuned, 0.9, pipe="DN20")
        o = est.update(r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
        assert np.abs(o["x"] - r.true["x"]).max() < 9e-3, supply


def test_estimate_and_calibrate_delays_commands(dn20, calibration, tmp_path, capsys):
    import pandas as pd

    from hydrapos.cli import main

    calibration.save(tmp_path / "cal.toml")
    r = Plant(dn20, supply_pressure=20e6, seed=31).run(SCHEDULE)[0]
    r.to_parquet(tmp_path / "log.parquet")
    code = main(["calibrate", "delays", str(tmp_path / "log.parquet"), "--calibration", str(tmp_path / "cal.toml"),
                 "--pipe", "DN20", "-o", str(tmp_path / "cal2.toml")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "extend on" in out and "retract on" in out
    code = main(["estimate", str(tmp_path / "log.parquet"), "--calibration", str(tmp_path / "cal2.toml"),
                 "-o", str(tmp_path / "est.csv"), "--plot", str(tmp_path / "est.png")])
    out, err = capsys.readouterr()
    assert code == 0, err
    df = pd.read_csv(tmp_path / "est.csv")
    assert len(df) == len(r) and {"x_est_mm", "sigma_mm", "flow_est_lpm", "flags", "x_sensor_mm"} <= set(df.columns)
    assert "against the displacement sensor" in out and (tmp_path / "est.png").exists()
    assert "stall" not in out  # the piston went where the flow said
    # a log without a displacement sensor cannot identify delays: one line, non-zero
    (tmp_path / "nox.csv").write_text("time_s,valve_cmd,p_in_mpa,p_out_mpa\n0,0,20,0\n0.0005,1,19,0.1\n")
    code = main(["calibrate", "delays", str(tmp_path / "nox.csv"), "--calibration", str(tmp_path / "cal.toml"),
                 "-o", str(tmp_path / "x.toml")])
    _, err = capsys.readouterr()
    assert code != 0 and err.count("\n") == 1 and "needs a displacement sensor" in err


def test_estimate_every_cylinder_of_a_face_log(dn20, calibration, tmp_path, capsys):
    """A face's log holds several cylinders (a ``cylinder`` column), its logger's rows
    interleaved: ``estimate`` without ``--cylinder`` estimates every one (the two on one time
    axis through one estimator, the third on its own), writes the log's rows in the log's order,
    and gives each cylinder what it gets alone (``--cylinder``), which follows its own true
    stroke (the bound of test_stroke_follows_the_true_stroke_and_stops_re_zero_it at 27 MPa)."""
    import pandas as pd

    from hydrapos.cli import main

    calibration.save(tmp_path / "cal.toml")
    runs = {"A": Plant(dn20, supply_pressure=12e6, seed=41).run(SCHEDULE)[0],
            "B": Plant(dn20, supply_pressure=25e6, seed=42).run(SCHEDULE)[0],
            "C": Plant(dn20, supply_pressure=18e6, seed=43).run(SCHEDULE[:5])[0]}
    face = pd.concat([r.to_dataframe().assign(cylinder=name) for name, r in runs.items()])
    face = face.sort_values("time_s", kind="stable").reset_index(drop=True)  # A, B, C, A, B, C, ... as a logger writes
    face.to_parquet(tmp_path / "face.parquet", index=False)
    code = main(["estimate", str(tmp_path / "face.parquet"), "--calibration", str(tmp_path / "cal.toml"),
                 "-o", str(tmp_path / "est.parquet"), "--plot", str(tmp_path / "face.png")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert out.splitlines()[0].endswith(f"3 cylinders, {len(face)} samples -> {tmp_path / 'est.parquet'}")
    assert [line.split(":")[0].strip() for line in out.splitlines()[1::2]] == ["A", "B", "C"]
    est = pd.read_parquet(tmp_path / "est.parquet")
    assert list(est["cylinder"]) == list(face["cylinder"])
    np.testing.assert_array_equal(est["time_s"], face["time_s"])
    assert (tmp_path / "face.png").stat().st_size > 10_000
    for name, r in runs.items():
        code = main(["estimate", str(tmp_path / "face.parquet"), "--calibration", str(tmp_path / "cal.toml"),
                     "--cylinder", name, "-o", str(tmp_path / f"{name}.parquet")])
        assert code == 0, capsys.readouterr().err
        alone, mine = pd.read_parquet(tmp_path / f"{name}.parquet"), est[est["cylinder"] == name]
        for column in ("x_est_mm", "sigma_mm", "flow_est_lpm", "flags"):
            np.testing.assert_array_equal(mine[column], alone[column])
        assert np.abs(mine["x_est_mm"].to_numpy() - r.true["x"] * 1e3).max() < 24.0, name
    capsys.readouterr()


def test_delays_from_logs_at_two_pressures_drift_with_pressure(dn20, calibration, tmp_path):
    from hydrapos.calibration.delays import identify_delays
    from hydrapos.calibration.model import Calibration
    from hydrapos.io import read_log

    logs = []
    for p, seed in ((10e6, 5), (28e6, 6)):
        r = Plant(dn20, supply_pressure=p, seed=seed).run(SCHEDULE)[0]
        logs.append(read_log(r.to_parquet(tmp_path / f"l{seed}.parquet")))
    tuned, rms = identify_delays(logs, calibration, 0.9, "DN20")
    assert {"delay_slope_on", "delay_slope_off_retract", "delay_pressure"} <= set(tuned.delays)
    assert 10e6 < tuned.delays["delay_pressure"] < 28e6 and rms < 5e-3
    tuned.save(tmp_path / "cal.toml")
    back = Calibration.load(tmp_path / "cal.toml")
    for key, value in tuned.delays.items():
        assert back.delays[key] == pytest.approx(value, rel=1e-9, abs=1e-15), key
    est = StrokeEstimator.from_calibration(back, 0.9, pipe="DN20")
    assert est.settings.delay_slope_on == pytest.approx(tuned.delays["delay_slope_on"])


def test_the_stop_delay_changes_with_the_assumed_load_by_hand():
    """delay_off + delay_load_off * load: with 2 ms/kN and a 10 kN load the flow of a 1 s move
    ends 20 ms later. Q = k sqrt(A2 p_in - F - L) = 5e-6 sqrt(508940 - 10000 - 10000) = 3.4962e-3
    m3/s, 0.137392 m/s: the stroke after the move is 0.137392 * (1 + 0.040 + 0.020 - 0.0005) m
    (the first sample has no time step)."""
    from hydrapos.estimation.estimator import EstimatorSettings

    settings = EstimatorSettings(delay_on=0.0, delay_off=0.040, delay_load_off=2e-6)
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, load0=10e3, settings=settings)
    t = np.arange(0, 4000) * 0.0005
    cmd = np.where(t < 1.0, 1.0, 0.0)
    o = est.update(t, cmd, np.full(4000, 20e6), np.zeros(4000))
    assert o["load"][0] == 10e3 and o["flow"][100] == pytest.approx(3.4962e-3, rel=1e-4)
    assert o["x"][-1] == pytest.approx(0.137392 * (1.0 + 0.060 - 0.0005), rel=1e-4)


def test_the_run_on_slows_in_the_output_and_ends_where_it_did_by_hand():
    """After a valve-off the estimate integrates the model's flow at full rate to the stop delay
    and stops; its output follows a piston that slows instead: full speed v for run_on_hold h
    after the off command, then v·exp(-(t - h)/tau), tau = delay_off - h (the same distance
    v·delay_off), the end unchanged. Constant pressures: v = 0.13879 m/s (as above); h = 20 ms,
    delay_off 60 ms, tau 40 ms. Past the off command, by hand: at 60 ms the output has gone
    v·(0.020 + 0.040·(1 - e^-1)) = v·0.045285 = 6.285 mm, the integration v·0.060 = 8.327 mm; at
    100 ms the output v·(0.020 + 0.040·(1 - e^-2)) = v·0.054587 = 7.576 mm (within the gap's
    release: the same pace, the same distance); 0.5 s after, both v·0.060."""
    from hydrapos.estimation.estimator import EstimatorSettings

    t = np.arange(0, 4000) * 0.0005
    cmd = np.where(t < 1.0, 1.0, 0.0)
    out = {}
    for hold in (0.02, 10.0):  # 10 s: the shape never starts, the output is the integration
        settings = EstimatorSettings(delay_on=0.0, delay_off=0.060, run_on_hold=hold)
        est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, settings=settings)
        out[hold] = est.update(t, cmd, np.full(4000, 20e6), np.zeros(4000))["x"]
    off = 2000  # the off command's sample (t = 1.0 s)
    v = 0.13879
    x0 = out[0.02][off - 1] + v * 0.0005  # where the piston is at the off command
    assert out[10.0][off + 120] - x0 == pytest.approx(v * 0.060, abs=2e-4)  # 60 ms: the integration
    assert out[0.02][off + 120] - x0 == pytest.approx(v * 0.045285, abs=2e-4)  # ... and the output
    assert out[0.02][off + 200] - x0 == pytest.approx(v * 0.054587, abs=2e-4)
    assert out[0.02][off + 30] == pytest.approx(out[10.0][off + 30], abs=1e-9)  # full speed to h
    assert out[0.02][off + 1000] == pytest.approx(out[10.0][off + 1000], abs=1e-6)  # the same end
    assert np.all(np.diff(out[0.02][off:off + 1000]) >= 0.0)  # it slows, it does not turn back


def test_at_a_reversal_the_old_flow_ends_without_the_loads_run_on_by_hand():
    """delay_load_off_retract 2 ms/kN, a 10 kN load, delay_off 40 ms, delay_on 0, 20 MPa:
    retracting Q = 5e-6 sqrt(A1 p_in - F + L) = 5e-6 sqrt(282740) = 2.65867e-3 m3/s, 0.188065 m/s;
    extending 0.137392 m/s (above). Retract 1 s then rest: the run-on 40 + 20 ms, x = 0.5 -
    0.188065 * (1.060 - 0.0005). Retract 1 s then extend 1 s at once (a reversal): the old side
    opens to the return, so the retraction's flow ends after 40 ms without the load's 20 ms, and
    the extension flows from there for its 1 s: x = 0.5 - 0.188065 * 1.0395 + 0.137392 * 1.000."""
    from hydrapos.estimation.estimator import EstimatorSettings

    settings = EstimatorSettings(delay_on=0.0, delay_off=0.040, delay_load_off_retract=2e-6)
    t = np.arange(0, 6000) * 0.0005
    for cmd, expected in ((np.where(t < 1.0, -1.0, 0.0), 0.5 - 0.188065 * 1.0595),
                          (np.select([t < 1.0, t < 2.0], [-1.0, 1.0], 0.0), 0.5 - 0.188065 * 1.0395 + 0.137392)):
        est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, x0=0.5, load0=10e3, settings=settings)
        o = est.update(t, cmd, np.full(6000, 20e6), np.zeros(6000))
        assert o["x"][-1] == pytest.approx(expected, rel=1e-4)


def test_an_extension_from_the_retracted_stop_starts_undrained_whether_or_not_the_stop_was_seen():
    """delay_on 80 ms after a retraction from mid-stroke (the rod-less chamber drained),
    delay_on_undrained 30 ms otherwise; no stop delays, 20 MPa throughout (so no drop to detect a
    stop by). Retracting 0.184712 m/s (Q = 5e-6 sqrt(A1 p_in - F) = 5e-6 sqrt(272740), over A1),
    extending 0.13879 m/s. Retract 1 s from 0.5 m (at once: delay_on_retract 0): the estimate ends
    at 0.5 - 0.184712 * 0.9995 = 0.31538 m (the first sample has no time step), mid-stroke; the
    extension 1 s later then starts 80 ms after its command and ends at 0.31538 + 0.13879 * 0.920.
    From 0.1 m the estimate runs into the retracted stop (clamped at 0, no stop detected): there
    the rod-less chamber is its dead volume, nothing drained, and the extension starts after
    30 ms: 0.13879 * 0.970. Each within one sample's travel (0.07 mm)."""
    from hydrapos.estimation.estimator import EstimatorSettings

    settings = EstimatorSettings(delay_on=0.080, delay_on_undrained=0.030, delay_on_retract=0.0, delay_off=0.0)
    t = np.arange(0, 8000) * 0.0005
    cmd = np.select([t < 1.0, t < 2.0, t < 3.0], [-1.0, 0.0, 1.0], 0.0)
    for x0, expected in ((0.5, 0.5 - 0.184712 * 0.9995 + 0.13879 * 0.920), (0.1, 0.13879 * 0.970)):
        est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, x0=x0, settings=settings)
        o = est.update(t, cmd, np.full(8000, 20e6), np.zeros(8000))
        assert not (o["flags"] & FLAGS["stop_detected"]).any()
        assert o["x"][-1] == pytest.approx(expected, abs=1e-4)


def test_stop_delays_identified_at_two_loads_follow_the_load(dn20, calibration):
    """Sensor logs of the working cycle at 18 MPa with no load and with 15 kN: the stop delays
    become lines in the load, a load pushing the rod in shortening the extension's run-on and
    lengthening the retraction's (the physical run-on measured from the sensor moves the same
    way: ``identify_run_on``). On runs under 20 kN that no identification saw (the benchmark's
    partial moves, holds and reversals), the estimator told the load does better with the lines
    than with the no-load delays: measured 4.9 / 7.3 / 7.1 mm against 15.5 / 18.7 / 20.6 mm
    at 12 / 25 / 31 MPa; 10.0 / 12.3 / 13.4 mm with the lines while they also lengthened the
    old flow at a reversal (where the simulator's flow ends as soon under load as without)."""
    from hydrapos.experiments.accuracy import MOVES
    from dataclasses import replace

    from hydrapos.calibration.delays import identify_delays, identify_run_on

    logs = [Plant(dn20, supply_pressure=18e6, seed=seed).run([replace(s, external_force=load) for s in SCHEDULE])[0]
            .as_log(f"load{load:g}") for seed, load in ((9, 0.0), (10, 15e3))]
    with_load, _ = identify_delays(logs, calibration, 0.9, "DN20", loads=[0.0, 15e3])
    without, _ = identify_delays(logs[:1], calibration, 0.9, "DN20")
    d = with_load.delays
    run_on = [identify_run_on([log]) for log in logs]
    for key, direction in (("delay_load_off", 1), ("delay_load_off_retract", -1)):
        physical = (run_on[1][direction] - run_on[0][direction]) / 15e3
        assert np.sign(d[key]) == np.sign(physical) == direction * -1 and 0.3 < d[key] / physical < 3, key
    r = Plant(dn20, supply_pressure=25e6, seed=45).run([replace(s, external_force=20e3) for s in MOVES])[0]
    errors = []
    for cal in (with_load, without):
        o = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", load0=20e3).update(
            r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
        errors.append(np.abs(o["x"] - r.true["x"]).max())
    assert errors[0] < 9e-3 and errors[0] < 0.8 * errors[1]
    with pytest.raises(CalibrationError, match="one load per log"):
        identify_delays(logs, calibration, 0.9, "DN20", loads=[0.0])


def test_calibrate_delays_with_loads_command(dn20, calibration, tmp_path, capsys):
    """``--load-kn`` once per log: the stop delays' lines in the load are printed and saved
    (ms/kN in the TOML, read back to s/N); given the wrong number of times, one line, non-zero."""
    from dataclasses import replace

    from hydrapos.calibration.model import Calibration
    from hydrapos.cli import main

    calibration.save(tmp_path / "cal.toml")
    paths = []
    for seed, load in ((9, 0.0), (10, 15e3)):
        r = Plant(dn20, supply_pressure=18e6, seed=seed).run([replace(s, external_force=load) for s in SCHEDULE])[0]
        paths.append(str(r.to_parquet(tmp_path / f"load{seed}.parquet")))
    args = ["calibrate", "delays", *paths, "--calibration", str(tmp_path / "cal.toml"), "--pipe", "DN20",
            "-o", str(tmp_path / "cal2.toml")]
    assert main(args + ["--load-kn", "0", "--load-kn", "15"]) == 0
    out, _ = capsys.readouterr()
    assert "change with the load (ms/kN): extend -" in out
    back = Calibration.load(tmp_path / "cal2.toml")
    assert back.delays["delay_load_off"] < 0 < back.delays["delay_load_off_retract"] < 1e-5  # s/N
    assert main(args + ["--load-kn", "0"]) != 0
    _, err = capsys.readouterr()
    assert err.strip().count("\n") == 0 and "once per log" in err


def test_load_observer_finds_an_unknown_load(dn20, calibration):
    """A 30 kN load the calibration never saw, at 7 MPa: with the supply relation the observer
    estimates it (within 6 kN after a long stroke; the prior pulls it toward 0 by about
    the weight its Kalman gain gives: under 5 % here), and the stroke error falls well below
    that of the model that assumes no load."""
    from dataclasses import replace

    from hydrapos.estimation import EstimatorSettings

    load = 30e3
    sched = [replace(s, external_force=load) for s in SCHEDULE]
    r = Plant(dn20, supply_pressure=7e6, seed=78).run(sched)[0]
    errors = {}
    for observe in (False, True):
        est = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20",
                                               settings=EstimatorSettings(observe_load=observe))
        o = est.update(r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
        errors[observe] = np.abs(o["x"] - r.true["x"]).max()
        if observe:
            assert o["load"][-1] == pytest.approx(load, abs=6e3)
        else:
            assert np.all(o["load"] == 0.0)
    assert errors[True] < 0.4 * errors[False]


def test_the_loop_without_the_observers_code_is_the_loop_with_it_switched_off(dn20, calibration):
    """The kernel is compiled twice, with the observer's code and without it (faster); with
    the observer off both must give the same estimate to the last bit, and a face where one
    cylinder observes runs the others as the plain loop would."""
    from dataclasses import replace

    from hydrapos.estimation import EstimatorSettings
    from hydrapos.estimation import kernel as EK

    r = Plant(dn20, supply_pressure=12e6, seed=79).run([replace(s, external_force=20e3) for s in SCHEDULE])[0]
    rows = [np.tile(np.asarray(a, dtype=float), (3, 1)) for a in (r.valve_cmd, r.measured["p_in"], r.measured["p_out"])]
    est = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20", n=3,
                                           settings=EstimatorSettings(observe_load=True))
    results = {}
    for name, kernel, observing in (("plain", EK._kernel(False), ()), ("observed", EK._kernel(True), ()),
                                    ("mixed", EK._kernel(True), (1,))):
        prm = est.prm.copy()
        prm[:, EK.OBSERVE] = 0.0
        prm[list(observing), EK.OBSERVE] = 1.0
        outs = [np.zeros(rows[0].shape) for _ in range(4)] + [np.zeros(rows[0].shape, np.uint8)]
        assert kernel(r.time, *rows, prm, np.zeros_like(est.state), *outs, 0) == -1
        results[name] = outs
    for a, b in zip(results["plain"], results["observed"]):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(results["plain"], results["mixed"]):
        np.testing.assert_array_equal(a[[0, 2]], b[[0, 2]])
    assert results["mixed"][3][1, -1] > 10e3  # the observing cylinder found the 20 kN load
    assert np.all(results["plain"][3] == 0.0)


@pytest.fixture(scope="module")
def calibration_dn10(dn10):
    runs = bench_sweep_runs(presets=("paper-dn10",), pressures_mpa=(5.0, 12.0, 20.0, 31.0))
    return calibrate_points(points_from_logs([r.as_log() for *_, r in runs], dn10, "DN10"), dn10).calibration


def test_load_observer_learns_from_a_small_supply_drop(dn10, calibration_dn10):
    """DN10 retracting at 5 MPa under an unknown 20 kN: the supply line's drop is only ~35 kPa
    and the 0.1 MPa sensor noise leaves ~7-11 kPa on its filtered values, so the drop dips below
    60 % of its level now and then. The observer must learn through those dips (it once took
    back all it had learnt at every dip and ended each move at its prior, 0 kN). Its own
    standard error is 8-10 kN here, so over nine runs: the load's rms error within 8 kN
    (measured 5.9 kN with a 0.5 s hold level, 6.0 with the 30 s one: a 2 s rest), every run
    learnt (above 3 kN), and the stroke errors a third of the no-load model's on average
    (measured 17 against 49 mm after 280 mm) and below 70 % of it in the worst run (63 %)."""
    from dataclasses import replace

    from hydrapos.estimation import EstimatorSettings

    load, n = 20e3, 9
    sched = [replace(s, external_force=load) for s in (Step(0, 2.0), Step(-1, 15.0), Step(0, 1.0))]
    runs = Plant(dn10, n=n, supply_pressure=5e6, x0=0.8, seed=80).run(sched)
    p_in, p_out = (np.stack([r.measured[k] for r in runs]) for k in ("p_in", "p_out"))
    cmd = np.stack([r.valve_cmd for r in runs])
    true_x = np.stack([r.true["x"] for r in runs])
    errors = {}
    for observe in (False, True):
        est = StrokeEstimator.from_calibration(calibration_dn10, 0.9, pipe="DN10", n=n, x0=0.8,
                                               settings=EstimatorSettings(observe_load=observe))
        o = est.update_by_cylinder(runs[0].time, cmd, p_in, p_out)
        errors[observe] = np.abs(o["x"] - true_x).max(axis=1)
        if observe:
            found = o["load"][:, -1]
            assert np.sqrt(np.mean((found - load) ** 2)) < 8e3 and np.all(found > 3e3), found
    assert errors[True].mean() < 0.5 * errors[False].mean(), (errors[True], errors[False])
    assert np.all(errors[True] < 0.7 * errors[False]), (errors[True], errors[False])


def test_the_hold_levels_standard_error_by_hand():
    """At rest the supply pressure is read by two means of its samples, each a plain one for
    its first 1/g = (tau + dt)/dt samples and then a running one of gain g: over tau_hold
    (0.5 s: 1001 samples) and over hold_memory (30 s: 60001). The long one is the level; its
    standard error is shared by every drop of the next move, so the observer counts it. For
    white noise of sigma = 0.1 MPa: sigma/sqrt(N) after N = 600 samples (4082 Pa) and after
    20000 (10 s: 707 Pa); with hold_memory = tau_hold the level is the short mean,
    sigma*sqrt(g/(2 - g)) = 0.1 MPa/sqrt(2001) = 2236 Pa after 10 s (the sample variance of 600
    is good to ~6 %, so 10 % tolerance). The level itself is within 3 of its standard errors
    of the true 20 MPa."""
    from hydrapos.estimation import EstimatorSettings
    from hydrapos.estimation import kernel as EK

    rng = np.random.default_rng(5)
    m = 20000
    t = 1.0 + np.arange(m) * 0.0005
    p = 20e6 + 0.1e6 * rng.standard_normal(m)
    for memory, se_end in ((30.0, 0.1e6 / np.sqrt(m)), (0.5, 0.1e6 / np.sqrt(2001))):
        settings = EstimatorSettings(supply_a=1e8, supply_b=1e10, observe_load=True, hold_memory=memory)
        est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, settings=settings)
        est.update(t[:600], np.zeros(600), p[:600], np.zeros(600))
        assert np.sqrt(est.state[0, EK.HOLD_SE2]) == pytest.approx(0.1e6 / np.sqrt(600), rel=0.1)
        est.update(t[600:], np.zeros(m - 600), p[600:], np.zeros(m - 600))
        assert np.sqrt(est.state[0, EK.HOLD_SE2]) == pytest.approx(se_end, rel=0.1), memory
        assert abs(est.state[0, EK.P_HOLD] - 20e6) < 3 * se_end


def test_a_rest_before_any_command_counts_from_its_first_sample():
    """Before the first command nothing has just closed, so the supply level is every sample
    at rest from the first, wherever the clock starts (it was the first sample and then none
    for hold_settle when the clock started at 0: 0.6 of a 1 s rest lost). Expected by hand:
    the plain mean of the 2000 samples (the long mean is plain for its first 60000). After a
    1 s move and 1 s at rest, the samples from hold_settle (0.6 s) after the close are added:
    (1.0 - 0.6) / 0.5 ms = 800, within one."""
    from hydrapos.estimation import EstimatorSettings
    from hydrapos.estimation import kernel as EK

    rng = np.random.default_rng(8)
    p = 20e6 + 0.1e6 * rng.standard_normal(2000)
    for t0 in (0.0, 1000.0):
        t = t0 + np.arange(2000) * 0.0005
        est = StrokeEstimator(_model("extend"), _model("retract"), 0.9,
                              settings=EstimatorSettings(supply_a=1e8, supply_b=1e10, observe_load=True))
        est.update(t, np.zeros(2000), p, np.zeros(2000))
        assert est.state[0, EK.N_HOLD] == 2000
        assert est.state[0, EK.P_HOLD] == pytest.approx(np.mean(p), rel=1e-12)
        t_more = t[-1] + 0.0005 * np.arange(1, 4001)
        cmd = np.r_[np.ones(2000), np.zeros(2000)]
        est.update(t_more, cmd, 20e6 + 0.1e6 * rng.standard_normal(4000), np.zeros(4000))
        assert abs(est.state[0, EK.N_HOLD] - 2800) <= 1


def _filter_state(x, P, H):
    from hydrapos.estimation import kernel as EK

    st = np.zeros(EK.N_STATE)
    st[EK.KM:EK.KM + 4], st[EK.KP:EK.KP + 16], st[EK.KH:EK.KH + 4] = x, np.asarray(P).ravel(), H
    return st


def test_the_four_state_update_is_the_kalman_filters_by_matrix():
    """The observer's update of (load L, hold-level error b, the supply relation's error
    extending e and retracting e') from a move's evidence, written out in scalars in the kernel,
    against the Kalman filter in matrices: R = scatter / independent samples, K = P Hᵀ (H P Hᵀ +
    R)⁻¹, x' = x + K (m − H x), P' = (I − K H) P. With no sensitivity to b and the relation and no
    correlation it is the one-state filter of the load alone. And where the evidence lies beyond
    2 standard deviations of its spread about a prior that earlier moves narrowed, the load's
    variance is raised to match the miss (covariance matching); not for the first prior, the
    assumed spread of loads."""
    from hydrapos.estimation import kernel as EK

    dt, n, s, ss = 0.0005, 1000.0, 1000.0 * 12e3, 1000.0 * (12e3 ** 2 + 3e3 ** 2)
    m = s / n
    r = (ss / n - m * m) / (n * dt / EK.T_CORR)
    rng = np.random.default_rng(4)
    a = rng.standard_normal((4, 4)) * np.array([[6e3], [900.0], [0.7], [0.7]])
    P = a @ a.T + np.diag([1e6, 1e4, 0.1, 0.1])  # correlated, positive definite
    x = np.array([5e3, 1.5e3, 0.3, -0.2])
    for H in ((1.0, -0.8, -2.5e3, 0.0), (1.0, 1.7, 0.0, 6e3), (1.0, 0.0, 0.0, 0.0)):  # extending, retracting
        H = np.array(H)
        st = _filter_state(x, P, H)
        K = P @ H / (H @ P @ H + r)
        x_new, P_new = x + K * (m - H @ x), (np.eye(4) - np.outer(K, H)) @ P
        assert EK._posterior(st, n, s, ss, dt, 15e3 ** 2, False) == pytest.approx(x_new[0], rel=1e-9)
        np.testing.assert_array_equal(st, _filter_state(x, P, H))  # without keep nothing is written
        EK._posterior(st, n, s, ss, dt, 15e3 ** 2, True)
        np.testing.assert_allclose(st[EK.KM:EK.KM + 4], x_new, rtol=1e-9)
        np.testing.assert_allclose(st[EK.KP:EK.KP + 16].reshape(4, 4), P_new, rtol=1e-7, atol=1e-9 * np.abs(P).max())
    diag = np.diag([15e3 ** 2, 2.2e3 ** 2, 1.0, 1.0])  # uncorrelated, no sensitivity: the load alone
    st = _filter_state(x, diag, (1.0, 0.0, 0.0, 0.0))
    gain = 15e3 ** 2 / (15e3 ** 2 + r)
    assert EK._posterior(st, n, s, ss, dt, 15e3 ** 2, True) == pytest.approx(5e3 + gain * (m - 5e3), rel=1e-12)
    assert st[EK.LOAD_VAR] == pytest.approx((1 - gain) * 15e3 ** 2, rel=1e-12)
    np.testing.assert_array_equal(st[EK.KM + 1:EK.KM + 4], x[1:])
    # a prior of 5 +/- 1 kN and evidence of 12 kN, more than 2 standard deviations of the spread
    # 1 kN² + r away (r 4.5 kN²): the load has changed; its variance grows to (12 - 5)² - r, so
    # that the spread matches the miss, and the update follows the evidence
    narrow = np.diag([1e3 ** 2, 2.2e3 ** 2, 1.0, 1.0])
    assert (m - 5e3) ** 2 > 4 * (1e3 ** 2 + r)
    st = _filter_state(x, narrow, (1.0, 0.0, 0.0, 0.0))
    EK._posterior(st, n, s, ss, dt, 1e3 ** 2, True)  # the first prior itself: no matching
    assert st[EK.LOAD_VAR] == pytest.approx(1e6 * r / (1e6 + r), rel=1e-12)
    st = _filter_state(x, narrow, (1.0, 0.0, 0.0, 0.0))
    p_ll = (m - 5e3) ** 2 - r
    gain = p_ll / (p_ll + r)
    assert EK._posterior(st, n, s, ss, dt, 15e3 ** 2, True) == pytest.approx(5e3 + gain * (m - 5e3), rel=1e-12)
    assert st[EK.LOAD_VAR] == pytest.approx((1 - gain) * p_ll, rel=1e-12)


def test_the_supply_relations_error_is_learnt_per_direction_and_a_load_change_shows_against_it():
    """Moves under 20 kN whose extensions read the load right and whose retractions read it
    12 kN high (the supply relation's error there, 1.5 of its standard errors of 8 kN): as
    shared errors per direction (not each move's own) the filter puts the 12 kN on the
    retraction's relation error and the load within 1.5 kN of 20 (errors of the same sizes
    drawn anew for each move leave it at 22.4 kN). Then the load goes: the next retraction reads
    12 kN, 20 below what the learnt error predicts, and the load follows it down to within 5 kN
    of 0 (with errors drawn anew for each move: 20.8 kN, the miss inside their spread)."""
    from hydrapos.estimation import kernel as EK

    var0, dt, n = 15e3 ** 2, 0.0005, 2000.0  # 1 s moves, scatter 1 kN over 7 independent samples
    st = _filter_state(np.zeros(4), np.diag([var0, 0.0, 1.0, 1.0]), (1.0, 0.0, 0.0, 0.0))

    def move(reading, h_relation, direction):
        st[EK.KH + 2:EK.KH + 4] = (h_relation, 0.0) if direction > 0 else (0.0, h_relation)
        load = EK._posterior(st, n, n * reading, n * (reading ** 2 + 1e3 ** 2), dt, var0, True)
        st[EK.LOAD_VAR] += 2e3 ** 2  # the load's step per move
        return load

    for _ in range(6):
        move(20e3, -3e3, 1)  # extending: the relation's error is 3 kN as a load, here 0
        move(32e3, 8e3, -1)  # retracting: 8 kN per standard error, here +1.5
    assert abs(st[EK.LOAD_PRIOR] - 20e3) < 1.5e3
    assert st[EK.E_RET] == pytest.approx(1.5, abs=0.4)
    assert move(12e3, 8e3, -1) < 5e3


def test_the_supply_relations_error_is_forgotten_as_the_supply_moves():
    """What the moves showed of the supply relation's error holds at the supply pressure it was
    learnt at: a move that starts from a hold level Δ away keeps ρ = exp(−Δ / 3 MPa) of it
    (mean and covariances × ρ, variance ρ²·var + 1 − ρ², in its standard errors): about exp(−1)
    here, the supply having moved from 20 to 23 MPa."""
    from hydrapos.estimation import EstimatorSettings
    from hydrapos.estimation import kernel as EK

    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9,
                          settings=EstimatorSettings(supply_a=1e8, supply_b=1e10, observe_load=True))
    t = np.arange(1, 8001) * 0.0005
    supply = np.r_[np.full(3000, 20e6), np.full(5000, 23e6)]
    cmd = np.r_[np.zeros(2000), np.ones(1000), np.zeros(5000)]
    est.update(t, cmd, supply, np.zeros(8000))  # rest at 20 MPa, a move, rest at 23 MPa
    st = est.state[0]
    assert st[EK.HOLD_AT_MOVE] == pytest.approx(20e6, rel=1e-12)
    st[EK.E_EXT], st[EK.VAR_EXT] = 1.5, 0.1
    est.update(t[-1] + 0.0005 * np.arange(1, 201), np.ones(200), np.full(200, 23e6), np.zeros(200))  # past delay_on
    rho = np.exp(-abs(st[EK.HOLD_AT_MOVE] - 20e6) / 3e6)
    assert abs(st[EK.HOLD_AT_MOVE] - 23e6) < 0.2e6  # the short mean still closing in on the new level
    assert st[EK.E_EXT] == pytest.approx(1.5 * rho, rel=1e-12)
    assert st[EK.VAR_EXT] == pytest.approx(rho ** 2 * 0.1 + 1 - rho ** 2, rel=1e-12)


def test_the_hold_levels_error_is_carried_in_the_share_the_new_samples_left():
    """The hold level is a plain mean of its first 60000 samples at rest: after a move and a
    second rest of 800 more samples (from hold_settle on) the first rest's 2000 samples make
    2000/2800 of it (the product of 1 - 1/n over n = 2001 ... 2800, by hand), and that share of
    the first level's error carries into the next move."""
    from hydrapos.estimation import EstimatorSettings
    from hydrapos.estimation import kernel as EK

    rng = np.random.default_rng(9)
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9,
                          settings=EstimatorSettings(supply_a=1e8, supply_b=1e10, observe_load=True))
    t = np.arange(6000) * 0.0005
    cmd = np.r_[np.zeros(2000), np.ones(2000), np.zeros(2000)]
    est.update(t, cmd, 20e6 + 0.1e6 * rng.standard_normal(6000), np.zeros(6000))
    assert est.state[0, EK.N_HOLD] == 2800
    assert est.state[0, EK.HOLD_W] == pytest.approx(2000 / 2800, rel=1e-9)


def test_the_load_observer_learns_within_a_short_move(dn20, calibration):
    """A 0.8 s extension under an unknown 20 kN load after a 1 s rest, at 6, 9 and 15 MPa:
    the observer takes an extension's evidence from load_min_time (0.15 s) into the move, so
    it finds the load within the move (measured 18.6-19.3 kN; within 5 kN asserted) and the
    stroke at its end errs by under 40 % of what the no-load model's does (measured 11-23 %).
    Waiting 0.5 s, as before, left such moves with no evidence at all: the load stayed 0."""
    from hydrapos.estimation import EstimatorSettings

    load = 20e3
    sched = [Step(0, 1.0, external_force=load), Step(1, 0.8, external_force=load), Step(0, 1.0, external_force=load)]
    for p, seed in ((6e6, 11), (9e6, 12), (15e6, 13)):
        r = Plant(dn20, supply_pressure=p, seed=seed).run(sched)[0]
        ends = {}
        for observe in (False, True):
            est = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20",
                                                   settings=EstimatorSettings(observe_load=observe))
            o = est.update(r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
            ends[observe] = abs(o["x"][-1] - r.true["x"][-1])
        assert o["load"][-1] == pytest.approx(load, abs=5e3), p
        assert ends[True] < 0.4 * ends[False], p


def test_the_hold_level_follows_a_supply_that_moves():
    """10 s at rest at 20 MPa, then another consumer lowers the supply by 50 kPa: the long
    mean would take tens of seconds to follow, but it leaves the short one's 4 standard errors
    (~9 kPa) within a fraction of a second and starts again from it, so 1.5 s later the level
    is where the short mean is (within 50 kPa·exp(-1.5/0.5) = 2.5 kPa of the new supply, plus
    its noise), not at the 30 s mean of both (which would be ~10 kPa off)."""
    from hydrapos.estimation import EstimatorSettings
    from hydrapos.estimation import kernel as EK

    rng = np.random.default_rng(6)
    m, k = 23000, 20000
    t = 1.0 + np.arange(m) * 0.0005
    p = 20e6 + 0.1e6 * rng.standard_normal(m)
    p[k:] -= 50e3
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9,
                          settings=EstimatorSettings(supply_a=1e8, supply_b=1e10, observe_load=True))
    est.update(t, np.zeros(m), p, np.zeros(m))
    assert est.state[0, EK.P_HOLD] == pytest.approx(20e6 - 50e3, abs=2.5e3 + 3 * 2.3e3)
    assert np.sqrt(est.state[0, EK.HOLD_SE2]) < 3e3  # and says it is the short mean's


def test_noise_alone_rarely_restarts_the_hold_level():
    """White noise at rest for 30 s on 200 cylinders: the long mean's difference from the short
    one has about the short one's standard error, and is looked at 2000 times a second; at 4
    standard errors (one-sided tails 3e-5) a restart comes in a few % of the rests (measured
    3.5 %), at 3 (1.3e-3) in about half (44.5 %)."""
    from hydrapos.estimation import EstimatorSettings
    from hydrapos.estimation import kernel as EK

    n, m = 200, 60000
    t = 0.5 + np.arange(1, m + 1) * 5e-4
    p = 10e6 + 0.1e6 * np.random.default_rng(3).standard_normal((n, m))
    restarted = {}
    for drift in (3.0, 4.0):
        est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, n=n,
                              settings=EstimatorSettings(hold_drift=drift))
        counts = []
        for k in range(0, m, 2000):
            est.update_by_cylinder(t[k:k + 2000], np.zeros((n, 2000)), p[:, k:k + 2000], np.zeros((n, 2000)))
            counts.append(est.state[:, EK.N_HOLD].copy())
        restarted[drift] = float((np.diff(counts, axis=0) < 0).any(axis=0).mean())
    assert restarted[4.0] < 0.05 < 0.3 < restarted[3.0], restarted


def test_supply_relation_inverts_exactly():
    from hypothesis import given, strategies as st

    from hydrapos.calibration.supply import SupplyModel

    @given(st.floats(1e6, 1e9), st.floats(0.0, 1e11), st.floats(0.0, 0.02))
    def check(a, b, q):
        m = SupplyModel(a, b)
        assert float(m.flow(m.drop(q))) == pytest.approx(q, rel=1e-9, abs=1e-15)

    check()


@settings(max_examples=300, deadline=None)
@given(n=st.floats(0.3, 1.0), d0=st.floats(1e2, 1e7), u=st.floats(-0.2, 0.2))
def test_the_power_forms_series_matches_the_power(n, d0, u):
    """The kernel's drive**n from an anchor (Taylor to u⁴ within ±10 %, exact beyond) against
    Python's power: the series' remainder bound is 1e-6 relative (kernel._power's docstring)."""
    from hydrapos.estimation.kernel import _power

    drive = d0 * (1.0 + u)
    p, inv_anchor, p_anchor = _power(drive, n, 1.0 / d0, d0**n)
    assert p == pytest.approx(drive**n, rel=1e-6)
    if abs(u) < 0.099:
        assert inv_anchor == 1.0 / d0  # the anchor kept
    elif abs(u) > 0.101:
        assert (inv_anchor, p_anchor) == (1.0 / drive, p)  # beyond 10 %: exact, and the new anchor


def test_load_change_runs_switch_the_load_at_the_given_move(dn20):
    """The benchmark's runs with a changing load: the simulator's external force is the first
    load up to the command of move ``at`` of the schedule and the second from there on, in every
    run of both bands (one per pressure)."""
    from hydrapos.experiments import accuracy

    runs = accuracy.load_change_runs(dn20, 0.0, 20e3, at=13)
    assert {band: len(rr) for band, rr in runs.items()} == {band: len(p) for band, (p, _) in accuracy.BANDS.items()}
    for rr in runs.values():
        for r in rr:
            f, cmd = r.true["f_ext"], r.valve_cmd
            i = int(np.argmax(f != 0.0))  # the load's one change: where move 13, the last retraction, begins
            assert np.all(f[:i] == 0.0) and np.all(f[i:] == 20e3)
            assert cmd[i - 1] == 0 and np.all(cmd[i:] == -1)


@pytest.mark.parametrize("supply_mpa", [27.0, 31.5])
def test_the_first_extensions_reading_is_not_the_supply_lines_ringing(dn20, calibration, supply_mpa):
    """No load, no sensor noise: the first extension from the retracted stop (1.5 s after a 2 s
    rest). The supply line rings for a few tenths of a second after the valve opens, and the
    supply relation reads that as flow the model does not see: weighing every sample of the
    evidence alike, the observer read +4.0 / +2.9 kN at 27 / 31.5 MPa (measured; the load's
    truth is 0). With each sample weighed 1 - exp(-(t - t0)/0.15 s) from the evidence's start
    (``load_ramp``) it reads +1.6 / +1.5 kN; within 2.5 kN asserted."""
    from hydrapos.estimation import EstimatorSettings
    from hydrapos.sim.sensors import SensorSettings

    sched = [Step(0, 2.0), Step(1, 1.5), Step(0, 1.0)]
    r = Plant(dn20, supply_pressure=supply_mpa * 1e6, seed=1, sensors=SensorSettings(noise=False)).run(sched)[0]
    est = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20", settings=EstimatorSettings(observe_load=True))
    o = est.update(r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
    assert abs(o["load"][-1]) < 2.5e3


def _small_drop_retractions(evidence, n=8, drop=35e3, arrive=38.0, seed=3):
    """n retractions at 5 MPa whose supply drop (DN10's at 5 MPa: 35 kPa) is small against the
    sensor's noise (0.1 MPa, white), until the pistons arrive at ``arrive`` s; the estimate (k
    large) has reached the stop long before. Returns the times and the flags."""
    from hydrapos.estimation import EstimatorSettings

    rng = np.random.default_rng(seed)
    t = np.arange(1, int(42.0 / 0.0005) + 1) * 0.0005
    rest, cmd = t < 2.0, np.where(t < 2.0, 0.0, -1.0)
    mean = np.where(rest | (t >= arrive), 5e6, 5e6 - drop)
    p_in = mean[:, None] + 0.1e6 * rng.standard_normal((len(t), n))
    fast = FlowModel("X", "retract", "orifice", 0.014137, 0.025447, k=1e-4, force=1e3)  # 0.6 m in ~1 s
    est = StrokeEstimator(_model("extend"), fast, 0.9, n=n, x0=0.6, settings=EstimatorSettings(stop_evidence=evidence))
    return t, est.update(t, np.repeat(cmd[:, None], n, 1), p_in, np.zeros_like(p_in))["flags"]


def test_a_small_drop_in_noise_is_not_taken_for_a_stop_until_the_stop():
    """The stop detector asks, besides the filtered drop staying below 30 % of its level for
    50 ms, for the evidence that the drop has gone: Page's CUSUM of each sample's
    log-likelihood ratio of "no drop" against "the drop at its level L". On DN10 at 5 MPa the
    drop (35 kPa) is 1.5 sigma of the 20 ms filter's noise (0.1 MPa * sqrt(0.0005/0.04) =
    11 kPa), so over a 36 s move the filter alone dips below the threshold for 50 ms now and
    then: with the evidence not asked for (0) these 8 cylinders, already at the stop in the
    estimate, take such a dip for the stop or flag a stall before the pistons arrive. With the
    default (25) none does. At the arrival the evidence grows by L^2/(2 sigma^2) per sample, for
    L from 35 kPa to the 0.2 s filter's noisy peak (+3 sigma of 3.5 kPa: 46 kPa) 0.061-0.106:
    25 comes after 236-410 samples, 0.12-0.21 s, beside the filters' own ~0.05-0.1 s: every
    stop seen within 0.35 s of the arrival."""
    from hydrapos.estimation import kernel as EK

    arrive = 38.0
    t, flags = _small_drop_retractions(0.0, arrive=arrive)
    early = (t < arrive)[:, None] & ((flags & (EK.STOP_DETECTED | EK.STALLED)) > 0)
    assert early.any()  # the filtered drop alone
    t, flags = _small_drop_retractions(25.0, arrive=arrive)
    assert not ((t < arrive)[:, None] & ((flags & (EK.STOP_DETECTED | EK.STALLED)) > 0)).any()
    seen = np.array([t[np.flatnonzero(flags[:, j] & EK.STOP_DETECTED)[0]] for j in range(flags.shape[1])])
    assert np.all((seen > arrive) & (seen < arrive + 0.35)), seen - arrive


def test_a_large_drop_gives_the_evidence_at_once():
    """At 20 MPa with a 1 MPa supply drop the log-likelihood ratio of a sample with the drop
    gone is L^2/(2 sigma^2) = 1e12/2e10 = 50 > 25: the evidence is there at the first sample,
    and the stop is seen where the filtered drop alone sees it (to the sample)."""
    from hydrapos.estimation import EstimatorSettings
    from hydrapos.estimation import kernel as EK

    rng = np.random.default_rng(4)
    t = np.arange(1, 12001) * 0.0005
    p_in = np.where((t < 2.0) | (t >= 5.0), 20e6, 19e6) + 0.1e6 * rng.standard_normal(len(t))
    cmd = np.where(t < 2.0, 0.0, 1.0)
    seen = []
    for evidence in (0.0, 25.0):
        est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, x0=0.5,
                              settings=EstimatorSettings(stop_evidence=evidence))
        flags = est.update(t, cmd, p_in, np.zeros_like(t))["flags"]
        seen.append(np.flatnonzero(flags & EK.STOP_DETECTED))
    assert seen[0].size == 1 and np.array_equal(seen[0], seen[1])
    assert 5.0 < t[seen[1][0]] < 5.15


def test_a_noisy_sensor_without_a_drop_arms_no_stop():
    """With no supply drop at all (the estimate at its stop, the piston not) the drop's level is
    the peak of noise through the 0.2 s means. For a sensor four times Table 2's (0.4 MPa) their
    sigma is 0.4 MPa * sqrt(0.0005/0.4) = 14 kPa, and a 30 s move's peak of it (3-4 sigma,
    40-56 kPa) lies above stop_min_drop (20 kPa): only the noise-relative floor, 5 sigma = 71
    kPa, keeps the evidence, which noise alone then drives up, from re-zeroing the estimate.
    A true 150 kPa drop on the same sensor is armed, and its stop seen within 0.5 s: at most
    L^2/(2 sigma^2) = 1.5e5^2/3.2e11 = 0.07 per sample, 25 after 0.18 s, the level's peak
    being higher."""
    from hydrapos.estimation import EstimatorSettings
    from hydrapos.estimation import kernel as EK

    rng = np.random.default_rng(6)
    n, arrive = 6, 25.0
    t = np.arange(1, int(30.0 / 0.0005) + 1) * 0.0005
    cmd = np.where(t < 2.0, 0.0, -1.0)
    fast = FlowModel("X", "retract", "orifice", 0.014137, 0.025447, k=1e-4, force=1e3)
    noise = 0.4e6 * rng.standard_normal((len(t), n))
    for drop, stops in ((0.0, False), (150e3, True)):
        mean = np.where((t < 2.0) | (t >= arrive), 5e6, 5e6 - drop)
        est = StrokeEstimator(_model("extend"), fast, 0.9, n=n, x0=0.6, settings=EstimatorSettings())
        flags = est.update(t, np.repeat(cmd[:, None], n, 1), mean[:, None] + noise, np.zeros((len(t), n)))["flags"]
        early = (t < arrive)[:, None] & ((flags & (EK.STOP_DETECTED | EK.STALLED)) > 0)
        assert not early.any(), drop
        seen = [np.flatnonzero(flags[:, j] & EK.STOP_DETECTED) for j in range(n)]
        if stops:
            assert all(s.size and arrive < t[s[0]] < arrive + 0.5 for s in seen), [t[s[0]] - arrive for s in seen if s.size]
        else:
            assert not any(s.size for s in seen)


def _extension(p_in_of_t, x0=0.0, end=10.0, **settings):
    """One extension from ``x0`` (the model of ``_model``, k = 5e-6, F = 10 kN) after 2 s at rest,
    the inlet pressure a function of time with 0.05 MPa of noise; returns t and the outputs."""
    from hydrapos.estimation import EstimatorSettings

    rng = np.random.default_rng(8)
    t = np.arange(1, int(end / 0.0005) + 1) * 0.0005
    p_in = p_in_of_t(t) + 0.05e6 * rng.standard_normal(len(t))
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, x0=x0, settings=EstimatorSettings(**settings))
    return t, est.update(t, np.where(t < 2.0, 0.0, 1.0), p_in, np.zeros_like(t))


def test_a_flow_stopped_far_from_the_stop_holds_the_estimate():
    """A ram blocked mid-stroke: the 1 MPa drop of a 20 MPa supply vanishes at 3 s, far from
    the stop. By hand the estimate moves at Q/A2 = 5e-6 * sqrt(0.025447 * 19e6 - 1e4) / 0.025447
    = 0.1352 m/s from the valve's opening (35 ms): 0.1305 m at 3 s. The stop is 0.77 m on, far
    beyond 4 sigma (1.3 mm), 5 % of the stroke (45 mm) and what a load of 30 kN (2 x load_sigma)
    would have added ((1 + 3e4/473.5e3)^0.5 - 1 = 3.1 %: 4 mm): a stall. The estimate holds where
    the stall was seen (after the filtered drop's 50 ms below 30 %: within 0.1 s, 13.5 mm),
    flagged to the end, never re-zeroed at the stop it would otherwise run on to."""
    from hydrapos.estimation import kernel as EK

    t, out = _extension(lambda t: np.where((t >= 2.0) & (t < 3.0), 19e6, 20e6))
    at_3 = out["x"][np.searchsorted(t, 3.0)]
    assert abs(at_3 - 0.1305) < 2e-3
    assert 0.0 <= out["x"][-1] - at_3 < 0.0135
    stalled = np.flatnonzero(out["flags"] & EK.STALLED)
    assert 3.0 < t[stalled[0]] < 3.1 and stalled[-1] == len(t) - 1 and stalled.size == len(t) - stalled[0]
    assert not (out["flags"] & EK.STOP_DETECTED).any()
    assert out["flow"][-1] == 0.0


def test_a_dip_that_was_no_stall_gives_back_what_it_held():
    """The same drop gone for 70 ms only (3.00-3.07 s), then back: the stall the detector calls
    at ~3.05 s ends once the drop's 0.2 s means are back near its level, and the distance the
    model's flow integrated meanwhile is restored, so the estimate at 4 s is the one without the
    dip to within what the dip's own higher flow adds (70 ms at Q(20 MPa) - Q(19 MPa) = 3.5 mm/s:
    0.25 mm). The stall lasted long enough for the restore to matter (over 5 mm held)."""
    from hydrapos.estimation import kernel as EK

    t, dip = _extension(lambda t: np.where((t >= 2.0) & ((t < 3.0) | (t >= 3.07)), 19e6, 20e6), end=4.0)
    _, plain = _extension(lambda t: np.where(t >= 2.0, 19e6, 20e6), end=4.0)
    stalled = np.flatnonzero(dip["flags"] & EK.STALLED)
    assert stalled.size and (t[stalled[-1]] - t[stalled[0]]) * 0.1352 > 5e-3
    assert abs(dip["x"][-1] - plain["x"][-1]) < 0.5e-3


def test_a_stop_the_estimate_lags_is_taken_within_an_unknown_load_s_reach():
    """An estimate behind a piston that an unknown load helped along: at 5 MPa the drop (0.1
    MPa) vanishes at 7 s, when by hand the estimate is 0.5 + 0.06654 m/s * (7 - 2.035 s) = 0.830
    m (Q/A2 = 5e-6 * sqrt(0.025447 * 4.9e6 - 1e4) / 0.025447), 70 mm short of the stop: beyond
    4 sigma (13 mm) and 5 % of the stroke (45 mm), within what 30 kN helping (2 x load_sigma)
    would have added to its 0.33 m ((1 + 3e4/114.7e3)^0.5 - 1 = 12.3 %: 41 mm; 86 mm in all; the
    drive from the move's mean flow, the 35 ms opening in its time, 1.4 % lower: 41.5 mm):
    the stop, re-zeroed at once (the old rule waited for the estimate to run on to 45 mm from it:
    0.38 s more). Assuming loads of 1 kN at most (0.29 %, 1 mm: 46 mm) it is a stall."""
    from hydrapos.estimation import kernel as EK

    def p_in(t):
        return np.where((t >= 2.0) & (t < 7.0), 4.9e6, 5e6)

    t, out = _extension(p_in, x0=0.5, end=9.0)
    assert abs(out["x"][np.searchsorted(t, 7.0)] - 0.830) < 2e-3
    seen = np.flatnonzero(out["flags"] & EK.STOP_DETECTED)
    assert seen.size == 1 and 7.0 < t[seen[0]] < 7.15 and out["x"][-1] == 0.9
    assert not (out["flags"] & EK.STALLED).any()
    t, out = _extension(p_in, x0=0.5, end=9.0, load_sigma=1e3)
    assert not (out["flags"] & EK.STOP_DETECTED).any() and (out["flags"][-1] & EK.STALLED)
    assert out["x"][-1] < 0.845


@pytest.mark.parametrize("pulse, delay_off, travel", [
    (0.300, 0.10, 0.13879 * 0.320),  # the valve open as long as the command, 80 ms late
    (0.060, 0.10, 0.13879 * 0.080),  # the command ends before the flow starts: it still comes
    (0.020, 0.10, 0.13879 * 0.040 * 0.5),  # shorter than the valve's travel: its port half open
    (0.020, 0.05, 0.0),  # its flow would end (at 70 ms) before it starts (80 ms): none
])
def test_a_pulse_shorter_than_the_on_delay_still_moves_the_piston(pulse, delay_off, travel):
    """A command pulse, 1 s after rest, at a constant 20 MPa (no noise, no drop): the valve follows
    its commands a delay late, so the flow runs from ``delay_on`` (80 ms) after the pulse began
    to ``delay_off`` after it ended, even where the pulse ends before the flow starts (the
    simulator's DN20 at 31.5 MPa: a 60 ms extending pulse moves the piston 19 mm, which the
    estimate read as 0 before release 34). By hand Q/A2 = 5e-6 * sqrt(0.025447 * 20e6 - 1e4) /
    0.025447 = 0.13879 m/s; a pulse shorter than the valve's travel (``run_on_hold`` 40 ms)
    opens its port that share of the way."""
    from hydrapos.estimation import EstimatorSettings

    t = np.arange(1, int(2.0 / 0.0005) + 1) * 0.0005
    cmd = np.where((t > 1.0 + 1e-9) & (t <= 1.0 + pulse + 1e-9), 1.0, 0.0)
    settings = EstimatorSettings(delay_on=0.08, delay_off=delay_off, run_on_hold=0.04)
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, x0=0.4, settings=settings)
    out = est.update(t, cmd, np.full_like(t, 20e6), np.zeros_like(t))
    assert out["x"][-1] - 0.4 == pytest.approx(travel, abs=1.5e-4)  # (a sample, 0.07 mm, each end)


@settings(max_examples=30, deadline=None)
@given(st.floats(0.02, 0.12), st.floats(0.02, 0.15), st.floats(0.0, 0.25), st.floats(0.0, 0.25))
def test_a_longer_pulse_never_moves_the_piston_less(delay_on, delay_off, a, b):
    """At constant pressures a longer command never moves the piston less, pulse or not (a
    physical law the delay line and the part-open port must keep, across the pulse's end at
    the start delay too); within a sample's travel (0.07 mm) for the clock's steps."""
    from hydrapos.estimation import EstimatorSettings

    def travel(pulse):
        t = np.arange(1, int(1.8 / 0.0005) + 1) * 0.0005
        cmd = np.where((t > 1.0 + 1e-9) & (t <= 1.0 + pulse + 1e-9), 1.0, 0.0)
        settings = EstimatorSettings(delay_on=delay_on, delay_off=delay_off, run_on_hold=0.04)
        est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, x0=0.4, settings=settings)
        return est.update(t, cmd, np.full_like(t, 20e6), np.zeros_like(t))["x"][-1]

    short, long = sorted((a, b))
    assert travel(short) <= travel(long) + 7e-5


def test_where_a_pulse_would_end_is_told_before_its_flow_starts():
    """20 ms into a command at 20 MPa (its flow due at 80 ms), asked where a valve-off at the next
    sample would leave the estimate: by hand the pulse of 20.5 ms runs its flow from 80 to 120.5 ms
    at 0.13879 m/s (as in the pulse test above), half open (20.5 / 40 ms of the valve's travel):
    2.88 mm; the estimator's own state is left as it was (it then ends where it was told)."""
    from hydrapos.estimation import EstimatorSettings

    t = np.arange(1, int(1.0205 / 0.0005) + 1) * 0.0005
    settings = EstimatorSettings(delay_on=0.08, delay_off=0.10, run_on_hold=0.04)
    est = StrokeEstimator(_model("extend"), _model("retract"), 0.9, x0=0.4, settings=settings)
    p_in = np.full_like(t, 20e6)
    est.update(t, np.where(t > 1.0 + 1e-9, 1.0, 0.0), p_in, np.zeros_like(t))
    before = est.state.copy()
    end = est.end_if_off([True], [20e6], [0.0], 0.0005, 0.5)
    assert end[0] - 0.4 == pytest.approx(0.13879 * 0.0405 * 0.0205 / 0.04, abs=1.5e-4)
    assert np.array_equal(est.state, before)
    t2 = t[-1] + np.arange(1, 1001) * 0.0005
    out = est.update(t2, np.zeros_like(t2), np.full_like(t2, 20e6), np.zeros_like(t2))
    assert out["x"][-1] == pytest.approx(end[0], abs=1e-12)


def test_the_rest_is_known_after_0_2_s_of_samples_however_the_clock_rounds():
    """0.2 s of rest at 2 kHz is 400 samples; a clock that adds 0.5 ms steps rounds them (a step
    of 0.0004999999999999727 s, 28 ulp short, puts 400 of them at 0.19999999999998908 s, and a
    test of n*dt >= 0.2 flipped with every step): 400 samples are the rest, 399 are not."""
    from hydrapos.estimation import kernel as EK

    est = StrokeEstimator(FlowModel("X", "extend", "orifice", 0.025447, 0.014137, k=5e-6, force=1e4),
                          FlowModel("X", "retract", "orifice", 0.014137, 0.025447, k=5e-6, force=1e4), 0.9, n=3)
    est.state[:, EK.N_FAST] = 399.0, 400.0, 4000.0
    for dt in (0.0005, 0.0004999999999999727, 0.0005000000000000004):
        assert list(est.knows_the_rest(dt)) == [False, True, True]
    assert not est.knows_the_rest(float("nan")).any()  # no step seen yet
    assert EK.knows_rest(400.0, 0.0004999999999999727) and not EK.knows_rest(399.0, 0.0005)


def test_estimate_says_where_the_flow_stopped_short_of_any_stop(dn20, calibration, tmp_path, capsys):
    """A ram blocked mid-stroke (a 2 MN force, far beyond what 20 MPa pushes, from 1.5 s into an
    extension from the retracted stop: the piston stops near 250 mm by the simulator) takes no
    flow: the supply drop vanishes far from the stop (650 mm, where a 30 kN load would explain
    some 50 mm at 20 MPa). ``estimate`` says that the flow stopped and when: within 0.6 s of the
    block (the drop gone for 50 ms past the hoses' settling); the estimate holds where the stall
    was seen, past where it was when the block came by what the piston moves (0.185 m/s) in the
    drop's fall and the detector's 50 ms, 13-17 mm: under 20 mm (before, it ran on to the stop)."""
    from hydrapos.cli import main

    calibration.save(tmp_path / "cal.toml")
    r = Plant(dn20, supply_pressure=20e6, seed=3).run(
        [Step(0, 1.5), Step(1, 1.5), Step(1, 5.0, external_force=2.0e6), Step(0, 1.0)])[0]
    assert 0.2 < r.true["x"][np.searchsorted(r.time, 6.0)] < 0.3  # blocked
    r.to_parquet(tmp_path / "blocked.parquet")
    code = main(["estimate", str(tmp_path / "blocked.parquet"), "--calibration", str(tmp_path / "cal.toml"),
                 "-o", str(tmp_path / "est.csv")])
    out, err = capsys.readouterr()
    assert code == 0, err
    line = next(ln for ln in out.splitlines() if "the flow stopped far from any stop" in ln)
    first = float(line.split("flagged from ")[1].split(" to")[0])
    assert 3.0 < first < 3.6, line
    import pandas as pd

    est = pd.read_csv(tmp_path / "est.csv")
    x = est["x_est_mm"].to_numpy()
    assert 0.0 <= x[np.searchsorted(r.time, 6.0)] - x[np.searchsorted(r.time, 3.0)] < 20.0


def test_the_pre_read_reads_one_value_of_every_cache_line():
    """``kernel.pre_read`` sums one value per 64 bytes of each reading and each's last, so the
    compiler cannot leave the reads out. By hand: 0..29 as (3, 10) has 0, 8, 16, 24 and 29 (77);
    ten ones (0 and 8, and the last) 3; an empty stretch 0."""
    from hydrapos.estimation import kernel as EK

    a = np.arange(30.0).reshape(3, 10)
    ro = np.ones((1, 10))
    ro.flags.writeable = False  # a log's channel may be read-only
    assert EK.pre_read(a, ro, np.empty((0, 4))) == 77.0 + 3.0

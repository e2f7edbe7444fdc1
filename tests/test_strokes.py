"""Calibration from logs: steady strokes with a displacement sensor (Eq. 31), and
self-calibration from full strokes without one."""

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hydrapos.calibration.model import CalibrationError
from hydrapos.calibration.strokes import full_strokes, points_from_logs, self_calibrate
from hydrapos.cli import main
from hydrapos.physics.operating_point import solve
from hydrapos.sim.plant import Plant, Step

CYCLE = [Step(0, 1.0), Step(1, 12.0, True), Step(1, 0.4), Step(0, 1.0), Step(-1, 30.0, True), Step(-1, 0.4),
         Step(0, 1.0), Step(1, 12.0, True), Step(1, 0.4), Step(0, 0.5)]


@pytest.fixture(scope="module")
def runs(dn20):
    return [Plant(dn20, supply_pressure=p, seed=s).run(CYCLE)[0] for p, s in ((8e6, 1), (16e6, 2), (28e6, 3))]


def _log(r, with_x):
    return r.as_log("sim", displacement=with_x)


def test_full_strokes_are_found_from_pressure_alone(runs):
    log = _log(runs[1], with_x=False)
    strokes = full_strokes(log)
    # the first extension starts from rest at 0, but nothing says so in the log: it does not
    # count; the retraction (stop to stop) and the second extension do
    assert [s.direction for s in strokes] == ["retract", "extend"]
    x = runs[1].true["x"]
    for s in strokes:
        assert abs(x[s.stop] - (0.0 if s.direction == "retract" else 0.9)) < 2e-3  # at the stop
        # ... having left the other; in hold after a retraction the locked rod-less chamber
        # decompresses and pushes the rod out a little (2 mm here), so allow 3 mm
        assert abs(x[s.start] - (0.9 if s.direction == "retract" else 0.0)) < 3e-3


@pytest.mark.parametrize("closures, tol", [(False, 0.03), (True, 0.015)])
def test_self_calibration_recovers_the_flow(dn20, runs, closures, tol):
    """Three logs without a displacement sensor, 8-28 MPa: the self-calibrated model's flow
    against the steady model of the same circuit. Measured: from the full strokes' own flow
    window 1.2-2.7 % low (it runs 40-80 ms longer than the motion, while the hoses fill and
    after the stop); refitted on the closures between stops with the circuit's valve delays
    kept, extending 0.3-0.4 % low and retracting 0.4-1.1 % (the closures' own delays, the code
    before: 0.1-0.7 %, but 30-90 ms off the true delays, which cost partial moves their stroke:
    test_closure). The issue's target for the steady flow: 3 %."""
    cal, strokes = self_calibrate([_log(r, False) for r in runs], dn20, "DN20", closures=closures)
    assert len(strokes) == 6
    for direction in ("extend", "retract"):
        m = cal.model("DN20", direction)
        for p_in in (8e6, 16e6, 28e6):
            model = float(m.flow(p_in, 0.05e6))
            truth = float(solve(dn20, direction, p_in, 0.05e6).flow)
            assert model == pytest.approx(truth, rel=tol), (direction, p_in)


def test_points_from_sensor_logs(dn20, runs):
    pts = points_from_logs([_log(r, True) for r in runs], dn20, "DN20")
    assert len(pts) == 9  # every move crosses 20-80 % of the stroke
    for i in range(len(pts)):
        model = float(solve(dn20, pts.direction[i], pts.p_in[i], pts.p_out[i]).flow)
        assert pts.flow[i] == pytest.approx(model, rel=0.02)


def test_self_calibration_needs_full_strokes(dn20):
    r = Plant(dn20, supply_pressure=20e6).run([Step(0, 1.0), Step(1, 1.0), Step(0, 1.0)])[0]
    with pytest.raises(CalibrationError, match="no full extend stroke"):
        self_calibrate([_log(r, False)], dn20, "DN20")


def test_calibrate_logs_commands(runs, tmp_path, capsys):
    paths = []
    for i, r in enumerate(runs):
        paths.append(str(r.to_parquet(tmp_path / f"run{i}.parquet")))
    code = main(["calibrate", "logs", *paths, "--pipe", "DN20", "--self", "-o", str(tmp_path / "self.toml")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "from 3 full strokes" in out and "supply relation" in out and (tmp_path / "self.toml").exists()
    code = main(["calibrate", "logs", *paths, "--pipe", "DN20", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    import json

    assert len(json.loads(out)) == 9
    code = main(["estimate", paths[1], "--calibration", str(tmp_path / "self.toml"), "--pipe", "DN20",
                 "-o", str(tmp_path / "est.csv"), "--observe-load"])
    out, err = capsys.readouterr()
    assert code == 0, err
    import pandas as pd

    est = pd.read_csv(tmp_path / "est.csv")
    assert "load_est_kn" in est and abs(est["load_est_kn"].iloc[-1]) < 10.0  # these runs had no load
    # --delays-from keeps another calibration's valve delays (a sensor cylinder's) and refits k, F
    from dataclasses import replace

    from hydrapos.calibration.model import Calibration

    delays = {"delay_on": 0.08, "delay_off": 0.11, "delay_on_retract": 0.1, "delay_off_retract": 0.05}
    replace(Calibration.load(tmp_path / "self.toml"), delays=delays).save(tmp_path / "sensor.toml")
    replace(Calibration.load(tmp_path / "self.toml"), delays={}).save(tmp_path / "none.toml")
    code = main(["calibrate", "logs", *paths, "--pipe", "DN20", "--self", "--delays-from", str(tmp_path / "sensor.toml"),
                 "-o", str(tmp_path / "kept.toml")])
    out, err = capsys.readouterr()
    assert code == 0, err
    kept = Calibration.load(tmp_path / "kept.toml")
    assert {k: kept.delays[k] for k in delays} == pytest.approx(delays) and "delays kept" in kept.source
    assert set(kept.delays) - set(delays) == {k for k in kept.delays if k.startswith("compression_")}  # the circuit's
    for args in (["--self", "--delays-from", str(tmp_path / "none.toml")], ["--delays-from", str(tmp_path / "sensor.toml")]):
        code = main(["calibrate", "logs", *paths, "--pipe", "DN20", *args])
        _, err = capsys.readouterr()
        assert code != 0 and err.strip().count("\n") == 0 and ("no valve delays" in err or "goes with --self" in err)


def test_a_face_log_calibrates_as_its_cylinders_logs_do(runs, tmp_path, capsys):
    """A face's log (the three runs as cylinders A, B, C, their rows interleaved as a logger
    writes them) gives what the three logs give one by one: the same self-calibration (every
    number of the TOML but its date and source) and the same operating points. Except the full
    strokes' reference (``stroke_reference``): one-cylinder logs are one cylinder's, which stroked
    at three pressures and so tells the window's lag; the face's three cylinders stroked at one
    pressure each, and tell none."""
    import json

    import pandas as pd

    paths = [str(r.to_parquet(tmp_path / f"run{i}.parquet")) for i, r in enumerate(runs)]
    face = pd.concat([r.to_dataframe().assign(cylinder=name) for name, r in zip("ABC", runs)])
    face.sort_values("time_s", kind="stable").to_parquet(tmp_path / "face.parquet", index=False)
    texts = []
    for args, name in (([str(tmp_path / "face.parquet")], "face"), (paths, "apart")):
        code = main(["calibrate", "logs", *args, "--pipe", "DN20", "--self", "-o", str(tmp_path / f"{name}.toml")])
        out, err = capsys.readouterr()
        assert code == 0, err
        lines = (tmp_path / f"{name}.toml").read_text().splitlines()
        assert sum(line.startswith(("stroke_k_si", "stroke_lag_ms")) for line in lines) == (0 if name == "face" else 4)
        texts.append([line for line in lines if not line.startswith(("created", "source", "stroke_k_si", "stroke_lag_ms"))])
        if name == "face":
            assert "face.parquet (cylinder B): " in out  # its full strokes named by cylinder
        code = main(["calibrate", "logs", *args, "--pipe", "DN20", "--json"])
        out, err = capsys.readouterr()
        assert code == 0, err
        texts[-1].append([{k: v for k, v in row.items() if k != "log"} for row in json.loads(out)])
    assert texts[0] == texts[1] and len(texts[0][-1]) == 9


WORN = 0.8  # the fouled valve's port coefficient against the preset's


@pytest.fixture(scope="module")
def worn_face(dn20, tmp_path_factory):
    """Two logs of a face of three cylinders, the middle one's valve fouled (its ports' k times
    WORN), at 12 and 24 MPa: the files and the circuits, A and C the preset."""
    import pandas as pd
    from dataclasses import replace

    worn = replace(dn20, valve=replace(dn20.valve, k=dn20.valve.k * WORN))
    folder, paths = tmp_path_factory.mktemp("face"), []
    for p, seed in ((12e6, 1), (24e6, 2)):
        face = pd.concat([r.to_dataframe().assign(cylinder=name)
                          for name, r in zip("ABC", Plant([dn20, worn, dn20], supply_pressure=p, seed=seed).run(CYCLE))])
        paths.append(str(folder / f"face{p / 1e6:.0f}.parquet"))
        face.sort_values("time_s", kind="stable").to_parquet(paths[-1], index=False)
    return paths, (dn20, worn, dn20)


def test_a_face_calibrated_per_cylinder_finds_its_fouled_valve(worn_face, tmp_path, capsys):
    """Self-calibration per cylinder on a face whose cylinder B has a fouled valve: B's k
    against A's and C's is the steady model's flow ratio of the two circuits (the circuit's
    physics, Eqs. 1-14, not the calibration: 0.898-0.899 at 12-24 MPa, the valve being one of
    several restrictions in series), and on runs none of the calibration saw (9-30 MPa, partial
    moves, other seeds) every cylinder's stroke is within 11 mm, where the face's one k misses
    B by ~60 mm and A, C by ~33 (it is fitted on the mixture). Measured: A and C 5.5-6.8 mm (a
    face of three good cylinders calibrated alike: 5.8-6.7), B 5.5 / 6.3 / 10.3 at 9 / 18 / 30
    MPa; B's 30 MPa is its starts' and stops' transients (its steady speed within 1.3 %, as A's),
    whose valve delays are the face's: 11 is the issue's 9 mm and those 2 mm."""
    from dataclasses import replace

    from hydrapos.calibration.model import Calibration
    from hydrapos.estimation import StrokeEstimator

    paths, (good, worn, _) = worn_face
    code = main(["calibrate", "logs", *paths, "--pipe", "DN20", "--self", "--per-cylinder", "-o", str(tmp_path / "cyl.toml"),
                 "--report", str(tmp_path / "report")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "k per cylinder against the face's" in out
    assert "standing out from the face" in out and "B extend k 0.93" in out and "A extend" not in out
    assert {f.name for f in (tmp_path / "report").iterdir()} == {"cylinder_factors.csv", "cylinder_factors.png"}
    import pandas as pd

    table = pd.read_csv(tmp_path / "report" / "cylinder_factors.csv")
    assert list(table["cylinder"]) == list("AABBCC") and list(table["direction"]) == ["extend", "retract"] * 3
    cal = Calibration.load(tmp_path / "cyl.toml")
    assert len(cal.cylinders) == 6 and all(v.n_strokes == 2 for v in cal.cylinders.values())
    for d in ("extend", "retract"):
        a, b, c = (cal.cylinders[(name, "DN20", d)].factor for name in "ABC")
        truth = float(np.mean([solve(worn, d, p, 0.05e6).flow / solve(good, d, p, 0.05e6).flow for p in (12e6, 24e6)]))
        assert b / a == pytest.approx(truth, rel=0.005) and c / a == pytest.approx(1.0, abs=0.003), d
        assert cal.model("DN20", d, "B").k == pytest.approx(cal.model("DN20", d).k * b)
        assert cal.model("DN20", d, "Z") == cal.model("DN20", d)  # a cylinder it has not seen: the face's
    unseen = [Step(0, 1.0), Step(1, 12.0, True), Step(0, 1.0), Step(-1, 3.0), Step(0, 1.0), Step(-1, 30.0, True),
              Step(0, 1.0), Step(1, 3.0), Step(0, 1.0), Step(-1, 2.0), Step(0, 1.0)]
    for p, seed in ((9e6, 8), (18e6, 7), (30e6, 9)):
        for name, r in zip("ABC", Plant(list(worn_face[1]), supply_pressure=p, seed=seed).run(unseen)):
            log = r.as_log("sim", displacement=False)
            errors = []
            for names in ([name], None):  # its own k; the face's
                est = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", cylinders=names)
                x = est.update(log.time, log.valve_cmd, log.channels["p_in"], log.channels["p_out"])["x"]
                errors.append(np.max(np.abs(x - r.true["x"])))
            assert errors[0] <= 11e-3 and errors[1] > 4 * errors[0], (p, name, errors)
    # in closed loop (pressure-based control, 18 MPa, 200 -> 700 and 700 -> 250 mm after a 1 s rest):
    # measured 1.3-3.2 mm with their own k; with the face's, B 29.5-32.7 mm and A, C 16.8-20.6
    from hydrapos.control.controllers import PressureBased
    from hydrapos.control.loop import run_moves

    for x0, target in ((0.2, 0.7), (0.7, 0.25)):
        for calibration, bound in ((cal, lambda e: e <= 5e-3),
                                   (replace(cal, cylinders={}, cylinder_valves={}), lambda e: e > 15e-3)):
            plant = Plant(list(worn_face[1]), supply_pressure=18e6, x0=x0, seed=3)
            plant.run([Step(0, 0.5)])
            ctl = PressureBased(calibration, 0.9, pipe="DN20", cylinders=list("ABC"))
            errors = [abs(r.error) for r in run_moves(plant, ctl, np.full(3, target), rest=1.0)]
            assert all(bound(e) for e in errors), (x0, target, errors)
    # the estimate of the face takes each cylinder's own k, and says so
    code = main(["estimate", paths[0], "--calibration", str(tmp_path / "cyl.toml"), "--pipe", "DN20",
                 "-o", str(tmp_path / "est.parquet")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "B: " in out and "(its own extend k x0.9" in out


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.7, 1.4), min_size=2, max_size=6), st.lists(st.floats(6e6, 30e6), min_size=1, max_size=3),
       st.floats(0.0, 20e3))
def test_cylinder_factors_recover_the_flow_coefficients_strokes_were_made_with(factors, pressures, force):
    """Full strokes made by hand: cylinder c at supply p (its own pressures) fills V = stroke x
    A_in at the flow k_c * sqrt(A_in p - A_out p_out - F), so it flows for V / that flow (rounded
    to whole 0.5 ms samples). Its factor against the face's is then k_c over the k one least-squares fit
    to every stroke makes of them, residuals k/k_s − 1: d/dk Σ (k/k_s − 1)² = 0 gives k = Σ(1/k_s) /
    Σ(1/k_s²); to the rounding of the samples (< 1e-4 of a stroke of more than 3 s)."""
    from hydrapos.calibration.model import Calibration, FlowModel
    from hydrapos.calibration.strokes import FullStroke, cylinder_factors

    a_in, a_out, volume, k, p_out, dt = 0.0254, 0.0141, 0.0254 * 0.9, 5e-6, 0.2e6, 5e-4
    cal = Calibration({("DN20", d): FlowModel("DN20", d, "orifice", a_in, a_out, k, force, 0.5)
                       for d in ("extend", "retract")})
    strokes, made = [], []
    for c, f in enumerate(factors):
        for p in np.array(pressures) + c * 1e6:  # each cylinder at pressures of its own: F does not cancel
            n = int(round(volume / (k * f * np.sqrt(a_in * p - a_out * p_out - force)) / dt))
            strokes.append(FullStroke("hand", "extend", str(c), 0, n, np.full(n, p), np.full(n, p_out), np.full(n, dt), p))
            made.append(f)
    found = cylinder_factors(strokes, cal, "DN20")
    assert set(found) == {(str(c), "DN20", "extend") for c in range(len(factors))}  # no retraction: none made
    for c, f in enumerate(factors):
        own = found[(str(c), "DN20", "extend")]
        face = np.sum(1 / np.array(made)) / np.sum(1 / np.array(made) ** 2)
        assert own.factor == pytest.approx(f / face, rel=1e-4) and own.n_strokes == len(pressures)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(0.7, 1.4), min_size=2, max_size=6), st.floats(0.0, 20e3))
def test_the_face_fit_times_each_cylinder_s_factor_is_that_cylinder_s_k(factors, force):
    """The round trip a face's self-calibration makes: full strokes made by hand (as above) by
    cylinders of k x factors, every one at the same three pressures; the face's one fit of k and F
    to all of them (``_fit_direction``), then each cylinder's factor against it. At the true F
    each stroke's residual k/k_c - 1 is the same at every pressure, so the fit's F is the true
    one, and its k times a cylinder's factor must be that cylinder's k (to the samples'
    rounding). Taken against the strokes' plain mean, factors of 0.7-1.4 missed by up to 4 %."""
    from hydrapos.calibration.model import Calibration, FlowModel
    from hydrapos.calibration.strokes import FullStroke, _fit_direction, cylinder_factors

    a_in, a_out, volume, k, p_out, dt = 0.0254, 0.0141, 0.0254 * 0.9, 5e-6, 0.2e6, 5e-4
    strokes = []
    for c, f in enumerate(factors):
        for p in (8e6, 16e6, 28e6):
            n = int(round(volume / (k * f * np.sqrt(a_in * p - a_out * p_out - force)) / dt))
            strokes.append(FullStroke("hand", "extend", str(c), 0, n, np.full(n, p), np.full(n, p_out), np.full(n, dt), p))
    k_face, f_face, *_ = _fit_direction(strokes, (a_in, a_out), volume, 10e3)
    assert f_face == pytest.approx(force, abs=50.0)  # N, against the strokes' rounding to samples
    cal = Calibration({("DN20", "extend"): FlowModel("DN20", "extend", "orifice", a_in, a_out, k_face, f_face, 0.5)})
    found = cylinder_factors(strokes, cal, "DN20")
    for c, f in enumerate(factors):
        assert k_face * found[(str(c), "DN20", "extend")].factor == pytest.approx(k * f, rel=2e-4)


@pytest.fixture(scope="module")
def valve_face(dn20):
    """A face of three cylinders whose valves open in 50, 100 and 150 ms (dead time and travel
    scaled together): their circuits, the face's logs (``experiments.face``'s schedule at 12 and
    24 MPa) and its self-calibration per cylinder, with its full strokes."""
    from dataclasses import replace

    from hydrapos.calibration.valve import with_valve_response
    from hydrapos.experiments.face import CAL_RUNS, CALIBRATE

    circuits = [with_valve_response(dn20, r) for r in (0.05, 0.1, 0.15)]
    logs = [replace(r.as_log(f"face-{p / 1e6:g}MPa", displacement=False), cylinder=c) for p, seed in CAL_RUNS
            for c, r in zip("ABC", Plant(circuits, supply_pressure=p, seed=seed).run(CALIBRATE))]
    return circuits, logs, *self_calibrate(logs, dn20, "DN20", per_cylinder=True)


def test_a_face_calibrated_per_cylinder_finds_each_valve_s_delays(valve_face):
    """The face of three valves (50, 100, 150 ms), self-calibrated per cylinder: each valve's
    delays, read off the circuit's at its own opening dip, come within 12 ms of those the
    circuit with that very valve gives (measured: 10.2 ms at most, A's retraction start; the
    rest within 6), and on a run none of it saw at 30 MPa the slow valve's cylinder is within 11
    mm with them (measured 7.6) where the face's delays (its valve matched to the median dip)
    leave 15 or more, and the fast one's within 8.5 mm (7.0; 10.0 with the factors of its full
    strokes alone, before they were refitted on its closures). Each valve's run-on keeps full
    speed for its dead time and half its closing (the preset's 20 + 40/2 ms times 1, 2 and 3: 40,
    80 and 120 ms), read off at its dip within 10 ms."""
    from dataclasses import replace

    from hydrapos.calibration.valve import circuit_delays
    from hydrapos.estimation import StrokeEstimator
    from hydrapos.experiments.face import UNSEEN

    circuits, _, cal, _ = valve_face
    assert list(cal.cylinder_valves) == list("ABC")
    for c, circuit in zip("ABC", circuits):
        truth = circuit_delays([], circuit, "DN20")[0]
        for k in ("delay_on", "delay_off", "delay_on_retract", "delay_off_retract"):
            assert abs(cal.cylinder_valves[c][k] - truth[k]) <= 12e-3, (c, k)
    for c, hold in zip("ABC", (0.040, 0.080, 0.120)):
        assert cal.cylinder_valves[c]["run_on_hold"] == pytest.approx(hold, abs=10e-3), c

    def worst(j, calibration):
        r = Plant(circuits[j], supply_pressure=30e6, seed=13).run(UNSEEN)[0]
        log = r.as_log("unseen", displacement=False)
        est = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20", cylinders=["ABC"[j]])
        x = est.update(log.time, log.valve_cmd, log.channels["p_in"], log.channels["p_out"])["x"]
        return np.max(np.abs(x - r.true["x"]))

    errors = [worst(2, cal), worst(2, replace(cal, cylinder_valves={}))]
    assert errors[0] <= 11e-3 and errors[1] > errors[0] + 4e-3, errors
    assert worst(0, cal) <= 8.5e-3


def test_a_learner_reads_each_cylinder_against_its_own_full_strokes(valve_face, tmp_path):
    """From the face's calibration per cylinder (through its TOML file), a day of work at 18 MPa
    after B's valve fouled by 10 % (its ports' k × 0.9): each learnt factor over the calibrated
    one is the steady model's flow ratio of the circuit now to then (Eqs. 1-14: B 0.9535
    extending, 0.9541 retracting; A and C 1), within 0.4 % (measured: 0.2 % at most). Read
    against the face's full-stroke reference instead of each cylinder's own strokes (a
    calibration without the readings), the slow valve's factor comes out 0.5 % or more low
    (measured 0.8 %): its strokes' window runs longer than the face's lag says, which its
    closures' k has taken out."""
    from dataclasses import replace

    from hydrapos.calibration.learning import StrokeLearner
    from hydrapos.calibration.model import Calibration
    from hydrapos.experiments.face import CALIBRATE

    circuits, _, cal, _ = valve_face
    cal.save(tmp_path / "cal.toml")
    cal = Calibration.load(tmp_path / "cal.toml")
    assert all(own.stroke_k > 0 for own in cal.cylinders.values())
    fouled = [circuits[0], replace(circuits[1], valve=replace(circuits[1].valve, k=circuits[1].valve.k * 0.9)),
              circuits[2]]
    work = [replace(r.as_log("work", displacement=False), cylinder=c)
            for c, r in zip("ABC", Plant(fouled, supply_pressure=18e6, seed=5).run(CALIBRATE))]

    def learnt(calibration):
        learner = StrokeLearner(calibration, "DN20", list("ABC"), 0.9, 2000.0, at_stop=-1)
        for lg in work:
            learner.update(lg.time, lg.valve_cmd, lg.channels["p_in"], lg.channels["p_out"], cylinders=[lg.cylinder])
        assert learner.count["extend"].tolist() == [2, 2, 2] and learner.count["retract"].tolist() == [1, 1, 1]
        return {key: f.factor / cal.cylinders[key].factor for key, f in learner.factors().items()}

    own = learnt(cal)
    for d in ("extend", "retract"):
        truth = float(solve(fouled[1], d, 18e6, 0.05e6).flow / solve(circuits[1], d, 18e6, 0.05e6).flow)
        for c, expected in zip("ABC", (1.0, truth, 1.0)):
            assert own[(c, "DN20", d)] == pytest.approx(expected, rel=0.004), (c, d)
    against_face = learnt(replace(cal, cylinders={k: replace(v, stroke_k=None) for k, v in cal.cylinders.items()}))
    assert against_face[("C", "DN20", "extend")] < 0.995


def test_the_cylinders_that_stand_out_from_the_face_are_named():
    """Five cylinders by hand: k 1.00, 1.01, 0.99, 1.00 and 0.80 extending (median 1.00, median
    absolute deviation 0.01, so a robust sigma of 0.0148: 0.80 is 13.5 of them out, 1.01 is
    0.7); dips 36.0-36.5 ms and one of 60 ms (the 1 ms floor: 24 out). Retracting, all alike."""
    from hydrapos.calibration.strokes import standing_out

    rows = []
    for c, k, dip in zip("ABCDE", (1.0, 1.01, 0.99, 1.0, 0.8), (36.0, 36.5, 35.8, 36.2, 60.0)):
        rows += [{"cylinder": c, "direction": "extend", "k_factor": k, "opening_dip_ms": dip},
                 {"cylinder": c, "direction": "retract", "k_factor": 1.0, "opening_dip_ms": dip}]
    assert standing_out(rows) == ["E extend k 0.800 (face 1.000)", "E valve dip 60.0 ms (face 36.2 ms)"]
    assert standing_out(rows[:4]) == []  # two cylinders: no face to stand out from


def test_per_cylinder_json_is_one_object_per_cylinder_and_direction(worn_face, capsys):
    """One log of the face: one full stroke a direction per cylinder, so no scatter to judge a
    factor by: its sigma is null (strict JSON, no NaN), and only JSON is on standard output."""
    import json

    code = main(["calibrate", "logs", worn_face[0][0], "--pipe", "DN20", "--self", "--per-cylinder", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err

    def no_nan(name):
        raise AssertionError(f"{name} in the JSON")

    rows = json.loads(out, parse_constant=no_nan)
    assert [(r["cylinder"], r["direction"]) for r in rows] == [(c, d) for c in "ABC" for d in ("extend", "retract")]
    assert all(r["n_strokes"] == 1 and r["k_factor_sigma"] is None for r in rows)
    assert rows[2]["k_factor"] < 0.95 * rows[0]["k_factor"]  # B's fouled valve (0.898 of A's flow: the test above)


def test_per_cylinder_calibration_needs_a_face_s_logs(runs, worn_face, tmp_path, capsys):
    log = str(runs[0].to_parquet(tmp_path / "one.parquet"))
    for args, says in (([log, "--self", "--per-cylinder"], f"{log}: no cylinder column"),
                       ([worn_face[0][0], "--per-cylinder"], "--per-cylinder goes with --self"),
                       ([worn_face[0][0], "--self", "--report", str(tmp_path)], "--report goes with --self --per-cylinder"),
                       ([worn_face[0][0], "--self", "--json"], "--json with --self goes with --per-cylinder")):
        code = main(["calibrate", "logs", *args, "--pipe", "DN20"])
        _, err = capsys.readouterr()
        assert code != 0 and says in err and len(err.strip().splitlines()) == 1, err


def test_a_calibration_s_bad_cylinder_row_is_named(tmp_path, dn20, runs):
    from hydrapos.calibration.model import Calibration, CalibrationError, CylinderK
    from dataclasses import replace

    cal, _ = self_calibrate([_log(r, False) for r in runs], dn20, "DN20", closures=False)
    valves = {"A": {"opening_dip": 0.0367, "delay_on": 0.091, "delay_off_retract": 0.047, "delay_load_off": -1e-6,
                    "run_on_hold": 0.062}}
    rows = {("A", "DN20", "extend"): CylinderK(0.95, 0.01, 2, 7.1e-6), ("A", "DN20", "retract"): CylinderK(0.97, 0.01, 1)}
    replace(cal, cylinders=rows, cylinder_valves=valves).save(tmp_path / "ok.toml")
    back = Calibration.load(tmp_path / "ok.toml")
    assert back.cylinders == rows
    assert back.cylinder_valves.keys() == valves.keys() and back.cylinder_valves["A"] == pytest.approx(valves["A"])
    text = (tmp_path / "ok.toml").read_text()
    for old, new, says in (("k_factor = 0.95", "k_factor = -1.0", "cylinder[1]: k_factor -1 out of range"),
                           ('pipe = "DN20"\ndirection = "extend"\nk_factor', 'pipe = "DN10"\ndirection = "extend"\nk_factor',
                            "cylinder[1]: no extend model for pipe 'DN10'"),
                           ("k_factor = 0.95", "", "cylinder[1]: missing field 'k_factor'"),
                           ("stroke_k_si = 7.1e-06", "stroke_k_si = 0.0", "cylinder[1]: stroke_k_si 0: must be positive"),
                           ("stroke_k_si = 7.1e-06", 'stroke_k_si = "x"', "cylinder[1]: could not convert string to float"),
                           ("opening_dip_ms = 36.7", "", "cylinder_valve[1]: missing field 'opening_dip_ms'"),
                           ("delay_on_ms = 91.0", "delay_on_ms = -5.0", "cylinder_valve[1]: delay_on_ms = -5: must be >= 0"),
                           ("run_on_hold_ms = 62.0", "run_on_hold_ms = -1.0", "cylinder_valve[1]: run_on_hold_ms = -1: must be >= 0"),
                           # the calibration's own settings and a model's force, each was taken as it came
                           ("compression_air = 0.005", "compression_air = -1",
                            "[calibration]: compression_air = -1: must be within 0 to 0.5"),
                           ("compression_modulus_mpa = 2010.0", "compression_modulus_mpa = nan",
                            "[calibration]: compression_modulus_mpa = nan: must be a finite number"),
                           (re.search(r"force_kn = [^\n]+", text).group(0), "force_kn = inf",
                            "model[1]: direction, k, force, areas or exponent out of range")):
        assert old in text, old
        (tmp_path / "bad.toml").write_text(text.replace(old, new, 1))
        with pytest.raises(CalibrationError, match=re.escape(says)):
            Calibration.load(tmp_path / "bad.toml")


def test_observe_load_needs_a_supply_relation(tmp_path, capsys, dn20, runs):
    from dataclasses import replace

    cal, _ = self_calibrate([_log(r, False) for r in runs], dn20, "DN20")
    replace(cal, supply=None).save(tmp_path / "plain.toml")
    log = str(runs[0].to_parquet(tmp_path / "run.parquet"))
    code = main(["estimate", log, "--calibration", str(tmp_path / "plain.toml"), "-o", str(tmp_path / "e.csv"),
                 "--observe-load"])
    _, err = capsys.readouterr()
    assert code == 2 and "needs a supply relation" in err and len(err.strip().splitlines()) == 1


def _supply_truth(circuit, q):
    """The supply relation of the simulated circuit by hand: the relief's linear override
    (it passes the pump flow at p_set and closes override lower, so the cylinder's flow Q
    lowers the pump pressure by override * Q / Q_pump) plus the supply line's friction and
    joint losses (Eqs. 19-21)."""
    from hydrapos.physics.pipes import pipe_dp

    pump = circuit.pump
    return pump.relief_override * q / pump.nominal_flow + float(pipe_dp(q, circuit.supply_line, circuit.fluid))


def test_supply_relation_from_sensor_logs_and_from_full_strokes(dn20, runs):
    """The ways of fitting the load-independent supply relation against the circuit's own
    (by hand above), at 100 and 250 L/min. From the displacement sensor within 3 % (measured
    0.7-1.5 %); from full strokes alone within 6 % (measured 4.7-5.3 % high: over a stroke the
    supply also fills the vented inlet hose to working pressure, ~1 % more volume, and the
    flow window runs long); against the closures' flow model within 2 % (measured 0.9-1.0 %)."""
    from_points = points_from_logs([_log(r, True) for r in runs], dn20, "DN20")
    from hydrapos.calibration.points import calibrate_points

    fitted = calibrate_points(from_points, dn20).calibration.supply
    strokes_only, _ = self_calibrate([_log(r, False) for r in runs], dn20, "DN20", closures=False)
    closures, _ = self_calibrate([_log(r, False) for r in runs], dn20, "DN20")
    for model, tol in ((fitted, 0.03), (strokes_only.supply, 0.06), (closures.supply, 0.02)):
        for q_lpm in (100.0, 250.0):
            q = q_lpm / 60000
            assert float(model.drop(q)) == pytest.approx(_supply_truth(dn20, q), rel=tol), q_lpm
            assert float(model.flow(model.drop(q))) == pytest.approx(q, rel=1e-12)


def _rest_log(levels, rests, noise=0.1e6, seed=0):
    """A log of rests at the supply levels ``levels`` [Pa] lasting ``rests`` [s], each followed
    by a 1 s move (p_in 1 MPa lower while it moves), 2 kHz."""
    from pathlib import Path

    from hydrapos.io.tables import Log

    rng = np.random.default_rng(seed)
    cmd, p_in = [], []
    for level, rest in zip(levels, rests):
        n = int(rest * 2000)
        cmd += [0] * n + [1] * 2000
        p_in += [level] * n + [level - 1e6] * 2000
    p_in = np.array(p_in) + noise * rng.standard_normal(len(p_in))
    t = np.arange(len(cmd)) / 2000.0
    return Log(Path("rests.csv"), t, np.array(cmd, float), {"p_in": p_in, "p_out": np.zeros(len(t))},
               metadata={"sample_rate_hz": 2000.0})


def test_hold_levels_pool_the_settled_rests_of_a_steady_supply():
    """Three rests of 1.2 s at one supply level: each move's hold level is the mean of the three
    rests' last 0.5 s (by hand: 3000 samples), within 0.1 MPa / sqrt(3000) x 4 of the truth; a
    0.5 s rest is not settled and keeps its own; a supply that moved by 0.1 MPa between rests
    (20 standard errors of a 0.5 s mean) is not pooled."""
    from hydrapos.calibration.strokes import hold_levels

    log = _rest_log([20e6] * 4, [1.2, 1.2, 0.5, 1.2])
    levels = hold_levels(log)
    starts = [2400, 2400 + 2000 + 2400, 2400 + 2000 + 2400 + 2000 + 1000, 2400 + 2000 + 2400 + 2000 + 1000 + 2000 + 2400]
    assert sorted(levels) == starts
    p = log.channels["p_in"]
    by_hand = np.mean(np.r_[p[starts[0] - 1000:starts[0]], p[starts[1] - 1000:starts[1]], p[starts[3] - 1000:starts[3]]])
    for a in (starts[0], starts[1], starts[3]):
        assert levels[a] == pytest.approx(by_hand, rel=1e-12)
    assert abs(by_hand - 20e6) < 4 * 0.1e6 / np.sqrt(3000)
    assert levels[starts[2]] == pytest.approx(np.mean(p[starts[2] - 1000:starts[2]]), rel=1e-12)  # its own
    moved = _rest_log([20e6, 20e6, 20.1e6], [1.2, 1.2, 1.2])
    p = moved.channels["p_in"]
    for a, level in hold_levels(moved).items():
        assert level == pytest.approx(np.mean(p[a - 1000:a]), rel=1e-12)


def test_a_run_s_error_split_by_move_by_hand():
    """An error trace built by hand (1 kHz): extending from 0.5 s to 1.5 s, the error rises 0 -> 2
    mm over the move's first 0.4 s, on to 5 mm by its last sample (1.499 s) and falls to 1 mm by
    0.6 s after it; retracting from 2.2 s to 2.7 s it falls to -1 mm by 2.6 s and stays. Rows
    (start, mid, off): (2, 3, -4) and (-2, 0, 0); the moves' labels as the face's unseen runs
    name them, steps of one command in a row one move."""
    from hydrapos.experiments.face import move_labels, move_split
    from hydrapos.sim.plant import Step

    t = np.arange(3000) * 1e-3
    cmd = np.select([t < 0.4995, t < 1.4995, t < 2.1995, t < 2.6995], [0.0, 1.0, 0.0, -1.0], 0.0)
    err = np.interp(t, [0.0, 0.5, 0.9, 1.499, 2.099, 2.2, 2.6, 3.0], [0.0, 0.0, 2.0, 5.0, 1.0, 1.0, -1.0, -1.0])
    rows = move_split(err, t, cmd)
    assert rows == pytest.approx(np.array([[2.0, 3.0, -4.0], [-2.0, 0.0, 0.0]]), abs=1e-9)
    assert move_labels([Step(0, 1.0), Step(1, 20.0, True), Step(1, 0.4), Step(0, 1.0), Step(-1, 3.0), Step(0, 1.0),
                        Step(-1, 2.0)]) == ["extend to the stop", "retract 3 s", "retract 2 s"]

"""Each cylinder's k learnt from its full strokes as a face works (calibration/learning.py), and
the full strokes' reference it reads them against (strokes.stroke_reference)."""

import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hydrapos.calibration.learning import StrokeLearner
from hydrapos.calibration.model import Calibration, CalibrationError, FlowModel
from hydrapos.calibration.strokes import FullStroke, _integrals, full_strokes, self_calibrate, stroke_reference
from hydrapos.cli import main
from hydrapos.estimation import StrokeEstimator
from hydrapos.errors import HydraposError
from hydrapos.io.tables import Log
from hydrapos.physics.operating_point import solve
from hydrapos.sim.plant import Plant, Step

CYCLE = [Step(0, 1.0), Step(1, 12.0, True), Step(1, 0.4), Step(0, 1.0), Step(-1, 30.0, True), Step(-1, 0.4),
         Step(0, 1.0), Step(1, 12.0, True), Step(1, 0.4), Step(0, 0.5)]
WORN = 0.8  # cylinder B's valve port coefficient against the preset's
NAMES = list("ABC")


def _fouled(circuit, factor):
    return replace(circuit, valve=replace(circuit.valve, k=circuit.valve.k * factor))


def _logs(circuits, p, seed):
    return [replace(r.as_log(f"face-{p / 1e6:g}MPa", displacement=False), cylinder=name)
            for name, r in zip(NAMES, Plant(circuits, supply_pressure=p, seed=seed).run(CYCLE))]


@pytest.fixture(scope="module")
def face(dn20):
    """A face of three cylinders, B's valve fouled (its ports' k times WORN): its calibration from
    two logs (12 and 24 MPa, the face's one k), and a day of work at 18 MPa it did not see."""
    circuits = [dn20, _fouled(dn20, WORN), dn20]
    logs = _logs(circuits, 12e6, 1) + _logs(circuits, 24e6, 2)
    cal, _ = self_calibrate(logs, dn20, "DN20")
    return circuits, logs, cal, _logs(circuits, 18e6, 5)


def _feed(learner, logs, rng=None):
    """Every log through the learner, each on its own time axis (its cylinder's), one after
    another in time; in chunks of random sizes with ``rng``."""
    offset = {}
    for lg in logs:
        t = lg.time + offset.get(lg.cylinder, 0.0)
        offset[lg.cylinder] = t[-1] + 1.0 - lg.time[0]
        k = 0
        while k < len(t):
            b = len(t) if rng is None else k + int(rng.integers(1, 3000))
            learner.update(t[k:b], lg.valve_cmd[k:b], lg.channels["p_in"][k:b], lg.channels["p_out"][k:b],
                           cylinders=[lg.cylinder])
            k = b
    return learner


@pytest.mark.parametrize("seed", [0, 1])
def test_the_learner_finds_the_strokes_full_strokes_finds_in_any_chunks(face, dn20, seed):
    """Fed in chunks of 1-3000 samples, the learner finds each full stroke the batch function finds
    in the whole log (the same window, so the same k_s = V / its integral, and the same duration),
    and no other: the logs' first extensions start from a stop nothing told it of."""
    _, logs, cal, _ = face
    learner = _feed(StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0), logs, np.random.default_rng(seed))
    expected = []
    for lg in logs:
        for s in full_strokes(lg):
            m = cal.model("DN20", s.direction)
            k_s = 0.9 * m.area_in / _integrals([s], (m.area_in, m.area_out), m.force, m.exponent)[0]
            expected.append((s.cylinder, s.direction, k_s, float(np.sum(s.dt))))
    found = sorted((c, d, k, t) for c, d, _, k, t in learner.strokes)
    assert len(found) == len(sorted(expected)) == 12
    for f, e in zip(found, sorted(expected)):
        assert f[:2] == e[:2] and f[2] == pytest.approx(e[2], rel=1e-12) and f[3] == pytest.approx(e[3], abs=1e-9)


def test_a_start_s_first_sample_of_noise_is_not_the_flow_s_start(face):
    """A hand-made log at 2 kHz without noise: 1 s at rest at 20 MPa, then an extension and a
    retraction from stop to stop, each with 1 s of rest before, whose supply drop (0.34 MPa, a
    retraction's at 18 MPa) rises 60 samples after the command and falls 4000 samples later; the
    retraction's first sample reads 0.3 MPa low (one sample's noise at 3 sigma). The drop's 20 ms
    (40-sample) mean, the samples before the command at the hold level, reaches half the level
    when 20 of its samples are the drop's, 79 samples after the command (by hand), and falls
    below it when 19 are, 4080 after; the spike is 0.3/40 MPa of it. Restarted at the command,
    a mean of one sample took the spike for the start (79 samples, 40 ms, early)."""
    _, _, cal, _ = face
    rate, level, p_hold = 2000.0, 0.34e6, 20e6
    cmd, drop = [0.0] * 2000, [0.0] * 2000
    starts = []
    for direction in (1.0, -1.0):
        starts.append(len(cmd))
        move = np.zeros(6000)
        move[60:4060] = level
        if direction < 0:
            move[0] = 0.3e6
        cmd += [direction] * 6000 + [0.0] * 2000
        drop += list(move) + [0.0] * 2000
    t = np.arange(len(cmd)) / rate
    p_in = p_hold - np.array(drop)
    lg = Log(Path("spike.csv"), t, np.array(cmd), {"p_in": p_in, "p_out": np.full(len(t), 0.2e6)},
             metadata={"sample_rate_hz": rate}, cylinder="A")
    (stroke,) = full_strokes(lg)  # the retraction: the extension came from a stop not seen
    assert stroke.direction == "retract"
    assert (stroke.start - starts[1], stroke.stop - starts[1]) == (79, 4080)
    learner = StrokeLearner(cal, "DN20", ["A"], 0.9, rate)
    learner.update(t, lg.valve_cmd, p_in, lg.channels["p_out"], cylinders=["A"])
    ((name, direction, _, _, duration),) = learner.strokes
    assert (name, direction) == ("A", "retract") and duration == pytest.approx((4080 - 79) / rate, abs=1e-9)


def test_a_face_on_one_time_axis_gives_the_same_strokes_fed_together(face, dn20):
    """The face's cylinders logged on one time axis (a schedule of fixed durations, long enough to
    reach the stops) and fed together, (M, 3) in chunks of random sizes: the same strokes as the
    batch function finds in each cylinder's log."""
    circuits, _, cal, _ = face
    schedule = [Step(0, 1.0), Step(1, 9.0), Step(0, 1.0), Step(-1, 11.0), Step(0, 1.0), Step(1, 9.0), Step(0, 0.5)]
    runs = Plant(circuits, supply_pressure=18e6, seed=9).run(schedule)
    learner = StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0)
    t = runs[0].time
    cmd, p_in, p_out = (np.column_stack(a) for a in zip(*[(r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
                                                          for r in runs]))
    rng, k = np.random.default_rng(3), 0
    while k < len(t):
        b = k + int(rng.integers(1, 3000))
        learner.update(t[k:b], cmd[k:b], p_in[k:b], p_out[k:b])
        k = b
    expected = []
    for name, r in zip(NAMES, runs):
        for s in full_strokes(replace(r.as_log("one axis", displacement=False), cylinder=name)):
            m = cal.model("DN20", s.direction)
            expected.append((name, s.direction, 0.9 * m.area_in / _integrals([s], (m.area_in, m.area_out), m.force,
                                                                             m.exponent)[0]))
    found = sorted((c, d, k) for c, d, _, k, _ in learner.strokes)
    assert len(found) == len(expected) == 6  # each cylinder's retraction and second extension
    for f, e in zip(found, sorted(expected)):
        assert f[:2] == e[:2] and f[2] == pytest.approx(e[2], rel=1e-12)


def test_a_face_learns_its_fouled_valve_from_a_day_of_work(face, dn20, tmp_path):
    """From the face's one calibration, a day of work at 18 MPa (each cylinder 2 full strokes)
    gives B's k against A's as the steady model's flow ratio of the two circuits (Eqs. 1-14:
    0.899 at 18 MPa, the valve one of several restrictions in series) and C's as A's; each
    learnt model's flow is within 1.5 % of its own circuit's steady flow at 18 MPa, where the
    face's misses B by more than 5 %. On a run none of it saw (partial moves, other seed) B is
    then estimated within 11 mm, four times better than with the face's k."""
    circuits, _, cal, work = face
    learner = _feed(StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0, at_stop=-1), work)
    assert all(learner.count[d].tolist() == [2 if d == "extend" else 1] * 3 for d in learner.count)
    learnt = learner.calibration_learnt()
    for d in ("extend", "retract"):
        a, b, c = (learnt.cylinders[(name, "DN20", d)].factor for name in NAMES)
        truth = float(solve(circuits[1], d, 18e6, 0.05e6).flow / solve(dn20, d, 18e6, 0.05e6).flow)
        assert b / a == pytest.approx(truth, rel=0.005) and c / a == pytest.approx(1.0, abs=0.003), d
        for name, circuit in zip(NAMES, circuits):
            steady = solve(circuit, d, 18e6, 0.05e6)
            model = learnt.model("DN20", d, name)
            assert float(model.flow(steady.p_in, steady.p_out)) == pytest.approx(steady.flow, rel=0.015), (d, name)
        steady = solve(circuits[1], d, 18e6, 0.05e6)
        assert abs(float(cal.model("DN20", d).flow(steady.p_in, steady.p_out)) / steady.flow - 1.0) > 0.05
    unseen = [Step(0, 1.0), Step(1, 12.0, True), Step(0, 1.0), Step(-1, 3.0), Step(0, 1.0), Step(-1, 30.0, True),
              Step(0, 1.0), Step(1, 3.0), Step(0, 1.0), Step(-1, 2.0), Step(0, 1.0)]
    r = Plant(circuits[1], supply_pressure=18e6, seed=7).run(unseen)[0]
    log = r.as_log("sim", displacement=False)
    errors = []
    for calibration in (learnt, cal):
        est = StrokeEstimator.from_calibration(calibration, 0.9, pipe="DN20", cylinders=["B"])
        x = est.update(log.time, log.valve_cmd, log.channels["p_in"], log.channels["p_out"])["x"]
        errors.append(np.max(np.abs(x - r.true["x"])))
    assert errors[0] <= 11e-3 and errors[1] > 4 * errors[0], errors
    learnt.save(tmp_path / "learnt.toml")  # the learnt factors and the reference round-trip
    back = Calibration.load(tmp_path / "learnt.toml")
    assert back.cylinders.keys() == learnt.cylinders.keys()
    for key, own in learnt.cylinders.items():
        assert (back.cylinders[key].factor, back.cylinders[key].n_strokes) == (own.factor, own.n_strokes)
        np.testing.assert_equal(back.cylinders[key].sigma, own.sigma)  # NaN where one stroke judges nothing
    assert back.model("DN20", "extend").stroke_lag == pytest.approx(cal.model("DN20", "extend").stroke_lag)


def test_the_learner_sees_the_whole_face_age_where_the_calibration_has_a_stroke_reference(face, dn20):
    """Every valve fouls further by 10 % after calibration. Against the calibration's full-stroke
    reference the learnt factors fall by the steady model's flow ratio of the fouled circuits to
    the old (Eqs. 1-14); against the face's median (a calibration without the reference) they
    cannot: the face moves together, and each factor stays its share of the face."""
    circuits, _, cal, _ = face
    aged = [_fouled(c, 0.9) for c in circuits]
    work = _logs(aged, 18e6, 6)
    before = _feed(StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0, at_stop=-1), face[3]).factors()
    after = _feed(StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0, at_stop=-1), work).factors()
    blind = replace(cal, models={k: replace(m, stroke_k=np.nan, stroke_lag=np.nan) for k, m in cal.models.items()})
    relative = _feed(StrokeLearner(blind, "DN20", NAMES, 0.9, 2000.0, at_stop=-1), work).factors()
    for d in ("extend", "retract"):
        for name, old, new in zip(NAMES, circuits, aged):
            truth = float(solve(new, d, 18e6, 0.05e6).flow / solve(old, d, 18e6, 0.05e6).flow)
            key = (name, "DN20", d)
            assert after[key].factor / before[key].factor == pytest.approx(truth, rel=0.004), key
        assert np.median([relative[(name, "DN20", d)].factor for name in NAMES]) == pytest.approx(1.0, abs=1e-12)


def test_a_stroke_under_a_load_is_read_with_the_load_it_is_told(face, dn20):
    """The day of work under a 20 kN load pushing the rod in: a learner not told of it reads every
    extension's k low and every retraction's high (the load takes from the extension's drive and
    adds to the retraction's: measured 2.7 % and 4.3 %); told the load, the same factors as the
    day without it, to 0.3 %."""
    circuits, _, cal, work = face
    free = _feed(StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0, at_stop=-1), work).factors()
    loaded = [replace(r.as_log("loaded", displacement=False), cylinder=name) for name, r in
              zip(NAMES, Plant(circuits, supply_pressure=18e6, seed=5).run([replace(s, external_force=20e3) for s in CYCLE]))]
    blind = _feed(StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0, at_stop=-1), loaded).factors()
    told = StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0, at_stop=-1)
    for lg in loaded:
        told.update(lg.time, lg.valve_cmd, lg.channels["p_in"], lg.channels["p_out"], cylinders=[lg.cylinder],
                    load=np.full(len(lg.time), 20e3))
    for key, own in free.items():
        off = blind[key].factor / own.factor - 1.0
        assert (off < -0.02) if key[2] == "extend" else (off > 0.03), (key, off)
        assert told.factors()[key].factor == pytest.approx(own.factor, rel=0.003), key
    with pytest.raises(CalibrationError, match=r"load: expected shape \(4, 3\)"):
        StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0).update(np.arange(4) * 5e-4, np.zeros((4, 3)), np.zeros((4, 3)),
                                                              np.zeros((4, 3)), load=np.zeros(2))


def test_the_learner_follows_a_valve_over_its_memory(face, dn20):
    """With a memory of one stroke a cylinder's k is its last stroke's; with the default, the
    running mean of all of them while fewer than ``memory`` came (by hand from the strokes' k_s)."""
    _, logs, cal, work = face
    one = _feed(StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0, memory=1), logs)
    every = _feed(StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0), logs)
    m = cal.model("DN20", "extend")
    for name in NAMES:
        values = [np.log(k) + m.stroke_lag / t for c, d, _, k, t in every.strokes if c == name and d == "extend"]
        assert one.factors()[(name, "DN20", "extend")].factor == pytest.approx(np.exp(values[-1]) / m.stroke_k, rel=1e-12)
        assert every.factors()[(name, "DN20", "extend")].factor == pytest.approx(np.exp(np.mean(values)) / m.stroke_k,
                                                                                 rel=1e-12)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(0.7, 1.4), min_size=1, max_size=5), st.floats(0.0, 0.2),
       st.lists(st.floats(3.0, 12.0), min_size=2, max_size=4).filter(lambda d: max(d) >= 1.2 * min(d)))
def test_stroke_reference_recovers_the_lag_and_k_strokes_were_made_with(factors, lag, durations):
    """Strokes made by hand to the model ln k_s = ln k_c − lag/T: cylinder c's window of T s (whole
    0.5 ms samples) at the p_in that makes V / ∫ √(A_in·p_in − A_out·p_out − F) dt = k_c·exp(−lag/T).
    The fit within cylinders gives the lag, and stroke_k the k one least-squares fit to all the
    cylinders' strokes, residuals k/k_c − 1, makes of them: d/dk Σ (k/k_c − 1)² = 0 gives
    k = Σ(1/k_c) / Σ(1/k_c²) (durations at least 20 % apart: 10 % is the least ``stroke_reference``
    reads a lag from)."""
    a_in, a_out, k, force, p_out, dt = 0.0254, 0.0141, 5e-6, 20e3, 0.2e6, 5e-4
    volume = 0.9 * a_in
    model = FlowModel("DN20", "extend", "orifice", a_in, a_out, k, force, 0.5)
    strokes = []
    for c, f in enumerate(factors):
        for duration in durations:
            n = int(round(duration / dt))
            t = n * dt
            root = volume / (k * f * np.exp(-lag / t) * t)
            p_in = (root ** 2 + force + a_out * p_out) / a_in
            strokes.append(FullStroke("hand", "extend", str(c), 0, n, np.full(n, p_in), np.full(n, p_out),
                                      np.full(n, dt), p_in))
    found_k, found_lag = stroke_reference(strokes, model, volume)
    assert found_lag == pytest.approx(lag, abs=1e-9)
    f = np.array(factors)
    assert found_k == pytest.approx(k * np.sum(1 / f) / np.sum(1 / f ** 2), rel=1e-9)


def test_stroke_reference_needs_strokes_of_two_durations():
    """One duration per cylinder (one pressure) cannot tell a lag: NaN, and the learner then reads
    against the face's median."""
    model = FlowModel("DN20", "extend", "orifice", 0.0254, 0.0141, 5e-6, 20e3, 0.5)
    strokes = [FullStroke("hand", "extend", c, 0, 10000, np.full(10000, 20e6), np.full(10000, 0.2e6),
                          np.full(10000, 5e-4), 20e6) for c in "AB"]
    assert all(np.isnan(stroke_reference(strokes, model, 0.9 * 0.0254)))


def test_the_learner_s_bad_input_is_a_clear_error(face):
    _, _, cal, _ = face
    with pytest.raises(CalibrationError, match="a name of its own"):
        StrokeLearner(cal, "DN20", ["A", "A"], 0.9, 2000.0)
    with pytest.raises(CalibrationError, match="memory 0"):
        StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0, memory=0)
    learner = StrokeLearner(cal, "DN20", NAMES, 0.9, 2000.0)
    t = np.arange(4) * 5e-4
    with pytest.raises(CalibrationError, match=r"p_in: expected shape \(4, 3\)"):
        learner.update(t, np.zeros((4, 3)), np.zeros((4, 2)), np.zeros((4, 3)))
    with pytest.raises(CalibrationError, match="cylinder 'Z'"):
        learner.update(t, np.zeros(4), np.zeros(4), np.zeros(4), cylinders=["Z"])
    learner.update(t, np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((4, 3)))
    cmd = np.zeros((4, 3))
    cmd[2, 1] = np.nan
    with pytest.raises(CalibrationError, match=r"valve_cmd of cylinder B, sample 6 .*: nan is not -1, 0 or \+1"):
        learner.update(t + 2e-3, cmd, np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(CalibrationError, match="sample 4 .*time must strictly increase"):
        learner.update(t + 1e-3, np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((4, 3)))
    est = StrokeEstimator.from_calibration(cal, 0.9, pipe="DN20", n=3)
    with pytest.raises(HydraposError, match="every retract k must be positive"):
        est.set_k(1e-6, [1e-6, -1.0, 1e-6])


def test_estimate_learn_writes_the_face_s_learnt_calibration(face, tmp_path, capsys):
    """`hydrapos estimate FACE --learn FILE` estimates with the k learnt as the log goes and
    writes them per cylinder; a log of one cylinder learns against the calibration's full strokes'
    reference, and without one is one line of error."""
    import pandas as pd

    circuits, _, cal, _ = face
    cal.save(tmp_path / "face.toml")
    runs = Plant(circuits, supply_pressure=18e6, seed=5).run(CYCLE)
    frame = pd.concat([r.to_dataframe().drop(columns="x_mm").assign(cylinder=n) for n, r in zip(NAMES, runs)])
    frame.sort_values("time_s", kind="stable").to_parquet(tmp_path / "work.parquet", index=False)
    code = main(["estimate", str(tmp_path / "work.parquet"), "--calibration", str(tmp_path / "face.toml"), "--pipe",
                 "DN20", "-o", str(tmp_path / "est.parquet"), "--learn", str(tmp_path / "learnt.toml")])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "learnt from 6 extending and 3 retracting full strokes, against the full strokes' reference" in out
    a, b = (float(re.search(rf"  {name}: extend k x(\S+) \(2 strokes; ", out).group(1)) for name in "AB")
    # each against the calibration's (here the face's one: B's the most below it, and named)
    assert re.search(r"  B: extend k x0\.9\d\d \(2 strokes; -\d\.\d % on the calibration's\)", out)
    assert "changed apart from the face since the calibration" in out and "B extend k" in out
    assert b / a == pytest.approx(0.899, abs=0.005)  # the steady model's flow ratio at 18 MPa, to the 3 digits printed
    learnt = Calibration.load(tmp_path / "learnt.toml")
    assert {c for c, _, _ in learnt.cylinders} == set(NAMES)

    # a log of one cylinder (no cylinder column): its k against the calibration's full strokes' reference,
    # written as the pipe layout's models; A's and B's apart, their ratio the steady model's again
    factor = {}
    for name, r in zip("AB", runs):
        r.to_dataframe().drop(columns="x_mm").to_csv(tmp_path / f"{name}.csv", index=False)
        code = main(["estimate", str(tmp_path / f"{name}.csv"), "--calibration", str(tmp_path / "face.toml"), "--pipe",
                     "DN20", "-o", str(tmp_path / f"{name}.parquet"), "--learn", str(tmp_path / f"{name}.toml")])
        out, err = capsys.readouterr()
        assert code == 0, err
        factor[name] = float(re.search(rf"  {name}: extend k x(\S+) \(2 strokes; ", out).group(1))
        own = Calibration.load(tmp_path / f"{name}.toml")
        assert not own.cylinders
        m, face_m = own.model("DN20", "extend"), cal.model("DN20", "extend")
        assert m.k == pytest.approx(face_m.k * factor[name], rel=1e-3) and m.stroke_k / m.k == pytest.approx(
            face_m.stroke_k / face_m.k, rel=1e-12)
    assert factor["B"] / factor["A"] == pytest.approx(0.899, abs=0.005)
    # ... which a calibration without that reference cannot do: one line of error
    bare = replace(cal, models={k: replace(m, stroke_k=float("nan"), stroke_lag=float("nan")) for k, m in cal.models.items()})
    bare.save(tmp_path / "bare.toml")
    code = main(["estimate", str(tmp_path / "A.csv"), "--calibration", str(tmp_path / "bare.toml"), "--pipe",
                 "DN20", "-o", str(tmp_path / "x.parquet"), "--learn", str(tmp_path / "x.toml")])
    out, err = capsys.readouterr()
    assert code != 0 and "no `cylinder` column" in err and "full strokes' reference" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) <= 3


def test_a_pressure_based_controller_learns_its_valves_at_work(face, dn20):
    """In closed loop from the face's one calibration: each cylinder driven to the extended stop
    and back to the retracted one (18 MPa; a target at a stop is on until the estimator detects the
    stop), which the controller learns from (``learn``). Each move ends at its stop (within 3 mm)
    with the valve off within 0.3 s of the arrival; B's k against A's comes out as the steady model's flow ratio
    (0.899 at 18 MPa, to 0.5 %); a partial move then (from the retracted stop to 700 mm) ends within 5 mm on every
    cylinder, where the same controller without learning misses B by more than 15 mm."""
    from hydrapos.control.controllers import PressureBased
    from hydrapos.control.loop import run_moves

    circuits, _, cal, _ = face
    ctl = PressureBased(cal, 0.9, pipe="DN20", cylinders=NAMES, learn=True)
    plant = Plant(circuits, supply_pressure=18e6, seed=3)
    plant.run([Step(0, 0.5)])
    for target in (0.9, 0.0):
        for r in run_moves(plant, ctl, np.full(3, target), rest=1.0, max_time=40.0):
            # (at rest after a retraction the locked rod-less chamber decompresses and pushes the rod out
            # a little: test_strokes' 2 mm)
            assert r.status == "done" and abs(r.final - target) < 3e-3, (target, r.status, r.final)
            arrival = r.time[np.flatnonzero(np.abs(r.x - target) < 1e-4)[0]]
            assert 0.0 < r.time[0] + r.time_to_target - arrival < 0.3, (target, r.time_to_target)
    factors = ctl.learner.factors()
    for d in ("extend", "retract"):
        a, b = (factors[(name, "DN20", d)].factor for name in "AB")
        truth = float(solve(circuits[1], d, 18e6, 0.05e6).flow / solve(dn20, d, 18e6, 0.05e6).flow)
        assert b / a == pytest.approx(truth, rel=0.005) and factors[("B", "DN20", d)].n_strokes == 1, d
    errors = {"learnt": [abs(r.error) for r in run_moves(plant, ctl, np.full(3, 0.7), rest=1.0)]}  # (on from the stop)
    fresh = Plant(circuits, supply_pressure=18e6, seed=4)
    fresh.run([Step(0, 0.5)])
    errors["face"] = [abs(r.error) for r in run_moves(fresh, PressureBased(cal, 0.9, pipe="DN20", cylinders=NAMES),
                                                      np.full(3, 0.7), rest=1.0)]
    assert max(errors["learnt"]) <= 5e-3 and errors["face"][1] > 15e-3, errors

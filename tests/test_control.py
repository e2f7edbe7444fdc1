"""Closed-loop position control: each strategy reaches its target on fixed conditions, and
every fault ends with the valve off within one control period."""

import re

import numpy as np
import pytest

from hydrapos.calibration.delays import identify_delays
from hydrapos.calibration.points import calibrate_points
from hydrapos.calibration.strokes import points_from_logs
from hydrapos.control import PressureBased, SensorFeedback, TimeBased, run_move, run_moves
from hydrapos.estimation import kernel as EK
from hydrapos.experiments.paper import bench_sweep_runs
from hydrapos.physics.operating_point import solve
from hydrapos.sim.plant import Plant, Step


@pytest.fixture(scope="module")
def tuned(dn20):
    runs = bench_sweep_runs(presets=("paper-dn20",), pressures_mpa=(5.0, 12.0, 20.0, 31.0))
    cal = calibrate_points(points_from_logs([r.as_log() for *_, r in runs], dn20, "DN20"), dn20).calibration
    train = Plant(dn20, supply_pressure=18e6, seed=9).run(
        [Step(0, 1.0), Step(1, 1.5), Step(0, 1.0), Step(1, 12.0, True), Step(1, 0.5), Step(0, 1.0),
         Step(-1, 1.0), Step(0, 0.5), Step(-1, 30.0, True), Step(-1, 0.5), Step(0, 0.5)])[0]
    return identify_delays([train.as_log()], cal, 0.9, "DN20")[0]


def _time_based(dn20):
    """Today's practice: speeds measured once, at 20 MPa."""
    v_e = float(solve(dn20, "extend", 19e6, 0.05e6).speed)
    v_r = float(solve(dn20, "retract", 19.5e6, 0.05e6).speed)
    return TimeBased(0.9, v_e, v_r)


@pytest.mark.parametrize("supply_mpa", [12.0, 30.0])
def test_pressure_based_beats_time_based_away_from_its_calibration(dn20, tuned, supply_mpa):
    """0 -> 400 mm at pressures other than the time-based controller's 20 MPa."""
    pressure = run_move(Plant(dn20, supply_pressure=supply_mpa * 1e6, seed=2),
                        PressureBased(tuned, 0.9, pipe="DN20"), 0.4)
    timed = run_move(Plant(dn20, supply_pressure=supply_mpa * 1e6, seed=2), _time_based(dn20), 0.4)
    assert pressure.status == "done" and abs(pressure.error) < 9e-3  # 1 % of the stroke
    assert abs(timed.error) > 5 * abs(pressure.error)


def test_sensor_feedback_reaches_its_target(dn20):
    """Its lead identified from one sensor log (18 MPa): 124 ms extending, the true run-on
    of the loop's own move (measured 125 ms); then within 5 mm at 20 MPa."""
    from hydrapos.calibration.delays import identify_run_on
    from hydrapos.control.compare import TRAINING

    run_on = identify_run_on([Plant(dn20, supply_pressure=18e6, seed=9).run(TRAINING)[0].as_log()])
    assert run_on[1] == pytest.approx(0.125, abs=0.01)
    r = run_move(Plant(dn20, supply_pressure=20e6, seed=3), SensorFeedback(0.9, run_on_time=run_on[1]), 0.5)
    assert r.status == "done" and abs(r.error) < 5e-3 and r.switchings == 1


def test_a_load_changes_the_time_based_move_but_not_the_pressure_based_target(dn20, tuned):
    """A 20 kN load pushing the rod in slows the extension: time-based falls short by more;
    the pressure-based controller (whose model assumed no load) still stops near the target."""
    runs = {load: run_move(Plant(dn20, supply_pressure=20e6, seed=7), _time_based(dn20), 0.4,
                           external_force=load) for load in (0.0, 20e3)}
    assert runs[20e3].final < runs[0.0].final - 5e-3
    r = run_move(Plant(dn20, supply_pressure=20e6, seed=7), PressureBased(tuned, 0.9, pipe="DN20"), 0.4,
                 external_force=20e3)
    assert abs(r.error) < 18e-3


def test_retracting_move(dn20, tuned):
    plant = Plant(dn20, supply_pressure=25e6, x0=0.7, seed=4)
    r = run_move(plant, PressureBased(tuned, 0.9, pipe="DN20"), 0.3)
    assert r.status == "done" and abs(r.error) < 9e-3


def test_time_based_by_hand():
    # 0.3 m at 0.15 m/s: the valve on for 2.0 s
    # and 0.1 m back at 0.1 m/s: 1.0 s, for a second cylinder of the same controller
    c = TimeBased(0.9, 0.15, 0.1, n=2)
    c.start([0.3, 0.4], [0.0, 0.5], t0=0.0)
    assert list(c.command(0.999, [1, -1], {"p_in": [20e6, 20e6]})) == [1, -1]
    assert list(c.command(1.0, [1, -1], {"p_in": [20e6, 20e6]})) == [1, 0]
    assert list(c.command(2.0, [1, 0], {"p_in": [20e6, 20e6]})) == [0, 0]
    assert list(c.status) == ["done", "done"] and list(c.switchings) == [1, 1]


def test_time_based_scaled_with_the_supply_it_reads_at_rest_by_hand(dn20):
    """Speeds 0.15 / 0.10 m/s at 20 MPa; 1 s at rest at 5 MPa (p_in exactly 5 MPa): scaled by
    √(5/20) = 0.5, so 0.3 m extending takes 0.3 / 0.075 = 4.0 s and 0.2 m retracting 0.2 / 0.05 =
    4.0 s. In closed loop on DN20 at 5 MPa, 0 -> 400 mm without a load: the plain controller is on
    for 0.4 m / its 20 MPa speed (0.19 m/s by Eq. 15's steady flow: 2.1 s) where the piston moves
    at 0.089 m/s, about 210 mm short; scaled it is on about twice as long, but the orifice law's
    0.5 is above the steady model's speed ratio (0.465), so it is on about 7 % too short: about 30
    mm short, and the start's delay and the chamber's filling take some more (measured 47)."""
    c = TimeBased(0.9, 0.15, 0.1, n=2, reference_pressure=20e6)
    for k in range(2000):
        c.command(k * 5e-4, [0, 0], {"p_in": [5e6, 5e6]})
    c.start([0.3, 0.3], [0.0, 0.5], t0=1.0)
    assert c.on_time == pytest.approx([4.0, 4.0])
    with pytest.raises(ValueError, match="reference_pressure -1 Pa"):
        TimeBased(0.9, 0.15, 0.1, reference_pressure=-1.0)
    v = [float(solve(dn20, "extend", 20e6, 0.05e6).speed), float(solve(dn20, "retract", 20e6, 0.05e6).speed)]
    plain, scaled = (run_moves(Plant(dn20, supply_pressure=5e6, seed=2), TimeBased(0.9, *np.abs(v), **kw), 0.4,
                               rest=1.0)[0] for kw in ({}, {"reference_pressure": 20e6}))
    assert -250e-3 < plain.error < -170e-3 and -80e-3 < scaled.error < -20e-3, (plain.error, scaled.error)


def test_time_based_holds_a_move_to_a_stop_on_for_its_margin_more():
    # 0 -> the extended stop (0.9 m) at 0.15 m/s: 6.0 s, and 25 % more: 7.5 s; 0.5 m -> the
    # retracted stop at 0.1 m/s: 5.0 s, 6.25 s with the margin, 5.0 s without
    c = TimeBased(0.9, 0.15, 0.1, n=2, stop_margin=0.25)
    c.start([0.9, 0.0], [0.0, 0.5], t0=0.0)
    assert c.on_time == pytest.approx([7.5, 6.25])
    plain = TimeBased(0.9, 0.15, 0.1, stop_margin=0.0)
    plain.start(0.0, 0.5)
    assert plain.on_time == pytest.approx([5.0])
    with pytest.raises(ValueError, match="stop_margin -0.1"):
        TimeBased(0.9, 0.15, 0.1, stop_margin=-0.1)


class _Faulty(Plant):
    """A plant whose sensors fail at ``t_fault``: ``kind`` is dropout, frozen, spike or collapse."""

    def __init__(self, *a, kind="dropout", t_fault=1.0, **kw):
        super().__init__(*a, **kw)
        self.kind, self.t_fault, self._held = kind, t_fault, None

    def step(self, command, external_force=None):
        r = super().step(command, external_force)
        if r.time[0] >= self.t_fault:
            m = r.measured
            if self.kind == "dropout":
                m["p_in"] = np.array([np.nan])
            elif self.kind == "frozen":
                self._held = m["p_in"].copy() if self._held is None else self._held
                m["p_in"] = self._held.copy()
            elif self.kind == "spike":
                m["p_in"] = np.array([55e6])
        return r


@pytest.mark.parametrize("kind", ["dropout", "frozen", "spike"])
def test_a_sensor_fault_turns_the_valve_off_within_one_period(dn20, tuned, kind):
    plant = _Faulty(dn20, supply_pressure=20e6, seed=5, kind=kind, t_fault=1.0)
    r = run_move(plant, PressureBased(tuned, 0.9, pipe="DN20"), 0.8, settle=0.3)
    assert r.status == "fault" and r.fault
    first_bad = np.searchsorted(r.time, 1.0)
    frozen_delay = 50 if kind == "frozen" else 0  # a frozen signal shows after 25 ms
    assert np.all(r.command[first_bad + frozen_delay + 1:] == 0)
    assert r.final < 0.9 - 0.05  # short of the stop


def test_supply_collapsing_mid_move_stops_at_the_maximum_on_time(dn20, tuned):
    """With the supply gone the piston stalls short of its target: the move's on-time limit
    switches the valve off and reports it."""
    plant = Plant(dn20, supply_pressure=20e6, seed=6)
    plant.run([Step(0, 0.5)])
    ctl = PressureBased(tuned, 0.9, pipe="DN20", max_on_time=1.5)
    from hydrapos.sim import layout as L

    plant.prm[0, L.P_Q_PUMP] = 20.0 / 60000  # the pump delivers 20 L/min only
    r = run_move(plant, ctl, 0.8, settle=0.2)
    assert r.status == "fault" and "maximum on-time" in r.fault
    assert r.final < 0.8


@pytest.mark.parametrize("supply, distance", [(20e6, 0.005), (20e6, 0.010), (31.5e6, 0.005), (31.5e6, 0.010)])
def test_a_short_extension_is_a_pulse_that_ends_at_its_target(dn20, tuned, supply, distance):
    """A move shorter than a valve-off lets the piston run (DN20 extending at 20-31.5 MPa: the flow
    comes 77 ms after the command and runs 111 ms after the off, 20-27 mm): the controller goes
    off before the flow has started, where its estimator, run on with the valve off, ends at the
    target, and the piston stops within 3.5 mm of it (the estimator reads such pulses within
    2.9 mm on the simulator, plus a control period's travel). Before release 34 it went off at
    the flow's first sample, as its speed times the run-on reached the target: 9-19 mm past a
    5-10 mm target, the same distance whatever the target."""
    plant = Plant(dn20, supply_pressure=supply, x0=0.45, seed=5)
    ctl = PressureBased(tuned, 0.9, pipe="DN20")
    r = run_moves(plant, ctl, 0.45 + distance, settle=0.5, rest=1.0)[0]
    assert r.status == "done" and abs(r.error) < 3.5e-3, (r.status, r.error)
    assert r.time_to_target < ctl.estimator.prm[0, EK.DELAY_ON_EU]  # a pulse: off before the flow came


class _Obstacle(Plant):
    """A plant whose piston meets an obstacle at ``at`` [m] while extending: from the first
    sample past it a 2 MN force (far beyond what the supply pushes) holds the rod."""

    def __init__(self, *a, at=0.35, **kw):
        super().__init__(*a, **kw)
        self.at, self.blocked_at = at, None

    def step(self, command, external_force=None):
        r = super().step(command, 2.0e6 if self.blocked_at is not None else external_force)
        if self.blocked_at is None and r.true["x"][0] >= self.at:
            self.blocked_at = float(r.time[0])
        return r


def test_a_blocked_ram_is_switched_off_and_reported_where_it_stands(dn20, tuned):
    """An obstacle at 350 mm on the way to 700 mm (DN20, 20 MPa): the flow stops far from any
    stop, the estimator holds its estimate there (before, it ran on to the target, and the move
    was "done" 350 mm short of it). The controller switches the valve off ``stall_time`` after
    the stall is seen (the drop gone for 50 ms past its fall: within 0.2 s of the block), says
    where, and believes the piston within 20 mm past where the block caught it (what it moves
    at 0.185 m/s in the detector's 70-90 ms). After 1 s at rest, as on a face: the estimator weighs
    the stall's evidence by the noise it saw at rest, and without 0.2 s of it only flags a stall."""
    plant = _Obstacle(dn20, supply_pressure=20e6, seed=9)
    ctl = PressureBased(tuned, 0.9, pipe="DN20")
    r = run_moves(plant, ctl, 0.7, settle=0.3, rest=1.0)[0]
    assert r.status == "fault" and "blocked ram" in r.fault, r.fault
    assert r.command[0] == 1  # the rest seen: it drives at once
    t_off = r.time[np.flatnonzero(r.command)[-1] + 1]
    assert ctl.stall_time < t_off - plant.blocked_at < ctl.stall_time + 0.2
    assert 0.0 <= ctl.believed_position()[0] - 0.35 < 0.02
    assert r.final < 0.36


@pytest.mark.parametrize("supply, at, target", [(20e6, 0.35, 0.7), (20e6, 0.35, 0.9), (20e6, 0.7, 0.9), (5e6, 0.7, 0.9)])
def test_a_blocked_ram_is_switched_off_without_a_rest_before_the_move(dn20, tuned, supply, at, target):
    """An obstacle with no rest before the move, on the way to 700 mm and to the extended stop:
    the controller waits, valve off, until its estimator has seen 0.2 s of rest (the noise that
    a stall's evidence is weighed by), so the stall is held and switched off as after a rest:
    ``stall_time`` after it is called (within 0.2 s of the block; at 5 MPa the blocked ram's
    water hammer lifts the drop's 0.2 s means back once, 0.17 s after the block, and the stall
    is called again 0.09 s later: off 0.76 s after the block, as after a 1 s rest), the fault naming where the
    estimate was held, past the obstacle by what the piston moves in the detector's 70-90 ms
    and what the estimate was ahead of it (measured: 17 mm at 20 MPa, 25 mm at 5 MPa; the
    piston itself is pushed back from the obstacle by its 2 MN). Before release 34 the move drove at once
    and its estimator only flagged the stall now and then and ran on: the obstacle at 700 mm
    at 5 and 20 MPa was "done" at the stop, 200 mm past where the piston stood."""
    plant = _Obstacle(dn20, supply_pressure=supply, seed=9, at=at)
    ctl = PressureBased(tuned, 0.9, pipe="DN20")
    r = run_moves(plant, ctl, target, settle=0.3)[0]
    assert r.status == "fault" and "blocked ram" in r.fault, (r.status, r.fault)
    on = np.flatnonzero(r.command)
    assert r.time[on[0]] - r.time[0] == pytest.approx(EK.MIN_EVIDENCE, abs=1e-3)  # waited for the rest
    assert np.all(r.command[on[0]:on[-1] + 1] == 1)  # then drove, once
    t_off = r.time[on[-1] + 1]
    assert ctl.stall_time < t_off - plant.blocked_at < ctl.stall_time + (0.3 if supply < 10e6 else 0.2)
    said = float(re.search(r"stopped at (\d+) mm", r.fault).group(1)) * 1e-3
    assert 0.0 <= said - at < 0.03 and r.final < at + 0.01


def test_sensor_feedback_switches_a_blocked_ram_off_and_a_slow_start_on(dn10, dn20):
    """The obstacle at 350 mm on the way to 700 mm (DN20, 20 MPa) under sensor feedback: its
    sensor's 50 ms mean gains its last 2 mm between 11 ms before the block (2 mm at 0.185 m/s)
    and 50 ms after it (the mean lags the piston by 25 ms, 5 mm), and the valve goes off
    ``stall_time`` after that; the fault says where the sensor has it (where the piston stands,
    pushed back from the obstacle by its force). And a slow start of the full grid's slowest
    circuit (DN10 at 5 MPa, a 150 ms valve, 0 -> 100 mm; traced: its first 2 mm 0.26 s after
    the command from 0 under 30 kN, 0.35 s from mid-stroke without a load) is not taken for a
    stall: it is done within 5 mm, with no fault."""
    from hydrapos.calibration.valve import with_valve_response

    plant = _Obstacle(dn20, supply_pressure=20e6, seed=9)
    ctl = SensorFeedback(0.9, run_on_time=0.124)
    r = run_moves(plant, ctl, 0.7, settle=0.3, rest=1.0)[0]
    assert r.status == "fault" and "blocked ram" in r.fault, r.fault
    t_off = r.time[np.flatnonzero(r.command)[-1] + 1]
    assert ctl.stall_time - 0.012 <= t_off - plant.blocked_at < ctl.stall_time + 0.051
    said = float(re.search(r"stands at (\d+) mm", r.fault).group(1)) * 1e-3
    assert said == pytest.approx(r.final, abs=2e-3) and r.final < 0.36
    slow = with_valve_response(dn10, 0.150)
    plant = Plant(slow, supply_pressure=5e6, seed=1)
    plant.run([Step(0, 0.5)])
    r = run_move(plant, SensorFeedback(0.9, run_on_time=0.1), 0.1)
    assert r.status == "done" and abs(r.error) < 5e-3, (r.status, r.fault, r.error)


class _ShortSensor(Plant):
    """A plant whose displacement sensor reads 4 mm short (mounted off)."""

    def step(self, command, external_force=None):
        r = super().step(command, external_force)
        r.measured["x"] = r.measured["x"] - 4e-3
        return r


def test_sensor_feedback_takes_a_stop_its_sensor_reads_short_for_the_stop(dn20):
    """A move to the 900 mm stop (DN20, 20 MPa) whose sensor reads 896 mm there, never within the
    1 mm tolerance: the piston standing within 1 % of the stroke (9 mm) of the stop has reached
    it, the move is done, not a blocked ram. The obstacle at 350 mm on the way to the same stop,
    550 mm short of it, is still a fault."""
    plant = _ShortSensor(dn20, supply_pressure=20e6, x0=0.7, seed=3)
    r = run_move(plant, SensorFeedback(0.9, run_on_time=0.124), 0.9, settle=0.2)
    assert r.status == "done" and r.fault == "", r.fault
    assert r.final == pytest.approx(0.9, abs=1e-3)
    plant = _Obstacle(dn20, supply_pressure=20e6, x0=0.3, seed=3)
    r = run_move(plant, SensorFeedback(0.9, run_on_time=0.124), 0.9, settle=0.2)
    assert r.status == "fault" and "blocked ram" in r.fault, r.fault


def test_compare_writes_the_documented_summary(dn20, tmp_path):
    import json

    from hydrapos.control.compare import Condition, compare

    # no load: an unknown load is what the plain pressure-based controller cannot see
    conds = [Condition(12.0, 0.0, 400.0, 0.0, 1), Condition(28.0, 800.0, 300.0, 0.0, 1)]
    summary = compare({"paper-dn20": dn20}, tmp_path, conditions=conds, workers=1)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk == summary
    assert {s["strategy"] for s in summary} == {"time-based", "time-based, pressure-scaled", "pressure-based",
                                                 "pressure + load observer",
                                                 "self-calibrated + load observer", "self-calibrated, sensor delays + observer",
                                                 "sensor-feedback"}
    for s in summary:
        assert set(s) == {"strategy", "supply_mpa", "n_runs", "mean_error_mm", "p95_error_mm", "max_error_mm",
                          "mean_time_s"}
    pressure = [s for s in summary if s["strategy"] == "pressure-based"]
    timed = [s for s in summary if s["strategy"] == "time-based"]
    assert all(s["max_error_mm"] < 9.0 for s in pressure)
    assert all(t["max_error_mm"] > p["max_error_mm"] for t, p in zip(timed, pressure))
    # no displacement sensor in its calibration at all (measured 5.8 and 4.4 mm): the 1 % target
    assert all(s["max_error_mm"] < 9.0 for s in summary if s["strategy"] == "self-calibrated + load observer")
    for name in ("runs.csv", "bands.json", "error_vs_pressure.png", "error_distribution.png", "trajectory.png"):
        assert (tmp_path / name).exists(), name


def test_compare_takes_the_tunings_it_is_given_and_calibrates_the_rest(dn20, tmp_path, monkeypatch):
    """``compare(tunings=...)`` (the demo's, made on its second core) runs the grid with them and
    calibrates only the circuits they leave out."""
    from hydrapos.control import compare as C

    timed = C.Tuning(None, (0.2, 0.3), {}, (0.0, 0.0), None, None)  # time-based needs only its speeds
    called = []
    monkeypatch.setattr(C, "calibrate_for", lambda circuit, pipe: called.append(circuit.name) or timed)
    conds = [C.Condition(20.0, 0.0, 100.0, 0.0, 1), C.Condition(20.0, 0.0, 100.0, 0.0, 1, valve_ms=80.0)]
    given = {("paper-dn20", 0.0): timed, ("paper-dn10", 0.0): None}  # the second is not in the grid: left
    summary = C.compare({"paper-dn20": dn20}, tmp_path, conditions=conds, strategies=("time-based",), workers=1,
                        tunings=given)
    assert called == [f"{dn20.name}-valve80ms"]  # the 80 ms valve's circuit only
    assert summary[0]["n_runs"] == 2


def test_the_grids_rest_before_a_move_is_the_one_asked_for(dn20):
    """Each grid move starts after the plant's 0.5 s settle and the rest its controller watches
    (``compare(rest=...)``, ``--rest``): the loop reads one sample at rest, steps through the
    rest, then the move's first step, so its trajectory begins two 0.5 ms steps past 0.5 s + rest."""
    from hydrapos.control.compare import Condition, Group, Tuning, run_group

    cond = Condition(20.0, 0.0, 100.0, 0.0, 1)
    timed = Tuning(None, (0.2, 0.3), {}, (0.0, 0.0), None, None)  # time-based needs only its speeds
    for rest in (0.3, 2.0):
        rows, kept = run_group(Group("time-based", dn20, [cond], timed, frozenset({cond}), rest))
        assert kept[("time-based", cond)].time[0] == pytest.approx(0.5 + rest + 2 * 5e-4, abs=1e-6)
        assert rows[0]["status"] == "done"


def test_the_load_observer_brings_an_unknown_load_inside_the_target(dn20, tuned):
    """0 -> 400 mm at 10 MPa against 20 kN that the calibration never saw: the plain
    pressure-based controller stops about 20 mm short (the load takes 10 % of its flow); with
    the load observer (the supply relation of the same calibration) within 1 % of the stroke."""
    from hydrapos.control import run_moves

    errors = {}
    for observe in (False, True):
        plant = Plant(dn20, supply_pressure=10e6, seed=11)
        plant.run([Step(0, 0.5, external_force=20e3)])
        ctl = PressureBased(tuned, 0.9, pipe="DN20", observe_load=observe)
        r = run_moves(plant, ctl, 0.4, external_force=20e3, rest=1.0)[0]
        assert r.status == "done"
        errors[observe] = r.error
    assert errors[False] < -15e-3
    assert abs(errors[True]) < 9e-3


def test_one_controller_drives_several_cylinders_at_once(dn20, tuned):
    """Three circuits at 12, 20 and 28 MPa, one controller: each reaches its own target
    (measured +1.8, -6.8 and +2.4 mm; within 1 % of the stroke and a little)."""
    from hydrapos.control import run_moves

    plant = Plant(dn20, n=3, supply_pressure=np.array([12e6, 20e6, 28e6]), x0=np.array([0.0, 0.8, 0.1]), seed=12)
    results = run_moves(plant, PressureBased(tuned, 0.9, pipe="DN20", n=3), np.array([0.4, 0.3, 0.7]))
    assert [r.status for r in results] == ["done"] * 3
    assert all(abs(r.error) < 10e-3 for r in results), [r.error for r in results]


def test_a_return_at_tank_pressure_is_not_a_frozen_sensor(dn10):
    """DN10's return reads exactly 0 for long stretches (the sensor clips at 0): not a fault.
    (The full grid's first run faulted 26 DN10 moves on it.)"""
    c = TimeBased(0.9, 0.05, 0.05)
    c.channels = ("p_in", "p_out")
    c.start(0.4, 0.0)
    for k in range(200):
        cmd = c.command(k * 5e-4, 1, {"p_in": [20e6 + k], "p_out": [0.0]})
    assert list(cmd) == [1] and c.status[0] == "moving"
    for k in range(200, 260):
        cmd = c.command(k * 5e-4, 1, {"p_in": [20.5e6], "p_out": [0.0]})  # p_in frozen: a fault
    assert list(cmd) == [0] and "p_in is frozen" in c.fault[0]


def test_sensor_feedback_does_not_stop_on_its_first_noisy_samples(dn20):
    """0 -> 100 mm under 30 kN: a line through 3 noisy samples once gave 0.5 m/s and stopped the
    valve after 1 ms (the full grid's first run); the slope waits for its 50 ms window. Measured:
    5.4 mm short after 0.62 s (the load shortens the run-on it identified without load)."""
    plant = Plant(dn20, supply_pressure=15e6, seed=1)
    plant.run([Step(0, 0.5, external_force=30e3)])
    r = run_move(plant, SensorFeedback(0.9, run_on_time=0.124), 0.1, external_force=30e3)
    assert r.time_to_target > 0.3 and abs(r.error) < 18e-3


def test_moves_in_sequence_start_from_the_controllers_belief(dn20, tuned):
    """A face's second move is not told where the piston is. Time-based believes the first move
    got where it was sent; the pressure-based controller starts from its estimate. An estimate
    put 50 mm high after the first move (as a bias would) must carry: the second move, 400 ->
    200 mm, then stops ~50 mm short of its target in true position, 150 mm (a fresh start
    told the truth would not)."""
    from hydrapos.control import run_moves, run_sequence
    from hydrapos.estimation import kernel as EK

    timed = TimeBased(0.9, 0.15, 0.1)
    with pytest.raises(ValueError, match="first move needs x0"):
        timed.start(0.3)
    timed.start(0.3, 0.0)
    assert timed.believed_position() == pytest.approx([0.3])
    sensed = SensorFeedback(0.9, run_on_time=0.1)
    assert np.isnan(sensed.believed_position()).all()
    sensed.command(0.0, [0], {"x": [0.42]})
    assert sensed.believed_position() == pytest.approx([0.42])

    plant = Plant(dn20, supply_pressure=20e6, seed=5)
    ctl = PressureBased(tuned, 0.9, pipe="DN20")
    first = run_moves(plant, ctl, 0.4, rest=0.5)[0]
    assert abs(first.error) < 9e-3
    ctl.estimator.state[:, EK.X] += 0.05
    second = run_moves(plant, ctl, 0.2, rest=0.5, known_start=False)[0]
    assert second.final == pytest.approx(0.15, abs=9e-3)
    assert second.x0 == pytest.approx(first.final, abs=1e-3)  # the record keeps the true start

    moves = run_sequence(Plant(dn20, supply_pressure=20e6, n=2, seed=5), PressureBased(tuned, 0.9, pipe="DN20", n=2),
                         [[0.4, 0.3], [0.2, 0.6]], rest=0.5)
    assert [len(m) for m in moves] == [2, 2]
    assert all(abs(r.error) < 9e-3 for m in moves for r in m)


def test_the_sequence_comparison_compounds_a_time_based_miss(dn20, tmp_path):
    """The chain of ``hydrapos compare --sequence``, two moves 0 -> 400 -> 100 mm at the time-based
    controller's calibration pressure (20 MPa, no load). Time-based control believes the first
    move got to 400 mm, so in sequence it times the second for 300 mm where the piston has
    400 + e1 - 100 to go: at about its calibrated speed the second move's error is its single
    move's error plus e1 (first move measured -6.8 mm, so the test can fail). Sensor feedback
    believes its sensor: the same errors either way. The files hold every move."""
    import json

    import pandas as pd

    from hydrapos.control.sequence import compare_sequence

    table = compare_sequence({"paper-dn20": dn20}, tmp_path, strategies=("time-based", "sensor-feedback"),
                             chain=(400.0, 100.0), pressures=(20.0,), loads_kn=(0.0,), workers=1)
    moves = pd.read_csv(tmp_path / "sequence.csv")
    assert len(moves) == 2 * 2 * 2 and (moves["status"] == "done").all()
    err = moves.set_index(["strategy", "sequence", "move"])["error_mm"]
    e1 = err["time-based", False, 1]
    assert abs(e1) > 3.0 and err["time-based", True, 1] == pytest.approx(e1, abs=1e-9)
    assert err["time-based", True, 2] == pytest.approx(err["time-based", False, 2] + e1, abs=1.0)
    for seq in (False, True):
        assert abs(err["sensor-feedback", seq, 2]) < 9.0
    assert err["sensor-feedback", True, 2] == pytest.approx(err["sensor-feedback", False, 2], abs=0.1)
    on_disk = json.loads((tmp_path / "sequence.json").read_text())
    assert on_disk["table"] == table and on_disk["chain_mm"] == [400.0, 100.0]
    assert [r["band"] for r in table] == ["10-31.5 MPa"] * 2
    assert (tmp_path / "sequence.png").stat().st_size > 0


@pytest.fixture(scope="module")
def load_lines(dn20, tuned):
    """``tuned`` with its stop delays as lines in the load, from sensor logs at 0 and 15 kN."""
    import dataclasses

    from hydrapos.control.compare import TRAINING, TRAINING_LOAD

    logs = [Plant(dn20, supply_pressure=18e6, seed=s).run(
        [dataclasses.replace(st, external_force=f) for st in TRAINING])[0].as_log() for s, f in ((9, 0.0), (10, TRAINING_LOAD))]
    return identify_delays(logs, tuned, 0.9, "DN20", loads=[0.0, TRAINING_LOAD])[0]


def _retract_under_20_kn(dn20, ctl):
    """800 -> 300 mm at 20 MPa under 20 kN that no calibration saw (it helps the retraction)."""
    from hydrapos.control import run_moves

    plant = Plant(dn20, supply_pressure=20e6, x0=0.8, seed=6)
    plant.run([Step(0, 0.5, external_force=20e3)])
    return run_moves(plant, ctl, 0.3, external_force=20e3, rest=1.0)[0]


def test_under_a_load_the_estimate_ends_where_the_piston_does(dn20, tuned, load_lines):
    """What a face's next move starts from: where the estimate ends after a retraction under 20 kN
    (no calibration saw it), 800 -> 300 mm at 20 MPa. The run-on grows with a load that helps a
    retraction (DN20 at 18 MPa: 47 -> 92 ms from 0 to 15 kN), and with stop delays identified from
    an unloaded sensor log alone the estimate ends 14 mm short of the piston (measured); with the
    stop delays as lines in the load, from a second log at 15 kN, within 0.2 mm (measured; 9 mm
    short before the filling chamber's compression and the start delays by where a move starts
    from were modelled)."""
    left = {}
    for name, cal in (("unloaded log", tuned), ("load lines", load_lines)):
        ctl = PressureBased(cal, 0.9, pipe="DN20", observe_load=True)
        r = _retract_under_20_kn(dn20, ctl)
        left[name] = float(ctl.estimator.x[0] - r.final)  # > 0: the estimate ended short (above the piston)
    assert left["unloaded log"] > 10e-3
    assert abs(left["load lines"]) < 2e-3


def test_without_a_sensors_run_on_the_lead_follows_the_stop_delays_load_line(dn20, load_lines):
    """The same retraction, the controller given no run-on of a sensor's (as self-calibration has
    none): it leads its off command by the stop delay its own estimator follows at the estimated
    load (identified +2.9 ms/kN retracting: 58 ms more at 20 kN). Leading by the unloaded stop
    delay instead, the piston runs on past the target by about 58 ms × 0.14 m/s (the steady
    retraction at 19 MPa under 20 kN) ≈ 8 mm (hand estimate; measured 7.5 mm, and 0.3 mm with the
    load line)."""
    assert load_lines.delays["delay_load_off_retract"] > 2e-6  # s/N: what the lead now follows
    errors = {}
    for name, slopes in (("none", (0.0, 0.0)), ("stop delays' load line", None)):
        r = _retract_under_20_kn(dn20, PressureBased(load_lines, 0.9, pipe="DN20", observe_load=True,
                                                     run_on_per_load=slopes))
        assert r.status == "done"
        errors[name] = r.error  # < 0: past the target (retracting)
    assert errors["none"] < -5e-3
    assert abs(errors["stop delays' load line"]) < 3e-3


def test_each_cylinder_s_run_on_follows_its_own_valve_s_load_line():
    """A face whose cylinder B has a valve of its own (a ``[[cylinder_valve]]`` row with its stop
    delay's change with the load): B's run-on changes with the load by its own line, A's by the
    face's, extending and retracting (the lines as written)."""
    from hydrapos.calibration.model import Calibration, FlowModel

    models = {("DN20", d): FlowModel("DN20", d, "orifice", 0.025, 0.014, 5e-6, 20e3) for d in ("extend", "retract")}
    cal = Calibration(models, delays={"delay_load_off": -1e-6, "delay_load_off_retract": 3e-6},
                      cylinder_valves={"B": {"opening_dip": 0.04, "delay_load_off": -2e-6}})
    ctl = PressureBased(cal, 0.9, pipe="DN20", cylinders=["A", "B"])
    assert ctl.run_on_per_load[0].tolist() == [-1e-6, -2e-6] and ctl.run_on_per_load[1].tolist() == [3e-6, 3e-6]


def test_moves_to_a_stop_time_based_falls_short_or_holds_on_the_pressure_based_arrives(dn20, tuned, tmp_path,
                                                                                         monkeypatch):
    """A full extension of DN20 from the retracted stop (``hydrapos compare --to-stop``, one move).
    Time-based, its speed measured at 20 MPa (0.9 m in 4.7 s: on for 5.9 s with the 25 % margin):
    at 5 MPa the piston moves at about 0.09 m/s (10.1 s for the stroke, Eq. 15's steady flow), so
    it rests about 0.9 - 5.9 x 0.09 = 0.37 m short; at 31.5 MPa it arrives after about 3.7 s and
    the valve stays on for about 2 s more. The pressure-based controller arrives at both and holds
    the valve on only until its estimator sees the stop (the supply line's drop gone for 50 ms,
    the drop's filters' lag besides: within 0.3 s in test_learning's closed loop); sensor feedback
    until its sensor reads the stop (within 1 mm: the valve goes off as the piston arrives)."""
    import json

    from hydrapos.control import to_stop as T
    from hydrapos.control.compare import Tuning

    speeds = tuple(abs(float(solve(dn20, d, 20e6, 0.05e6).speed)) for d in ("extend", "retract"))
    monkeypatch.setattr(T, "calibrate_for", lambda circuit, pipe: Tuning(tuned, speeds, {}, (0.0, 0.0), None, None))
    table = T.compare_to_stop({"paper-dn20": dn20}, tmp_path, strategies=("time-based", "pressure-based", "sensor-feedback"),
                              moves=((0.0, None),), pressures=(5.0, 31.5), loads_kn=(0.0,), margins=(0.25,), workers=1)
    row = {(r["strategy"], r["supply_mpa"]): r for r in table}
    low, high = row["time-based, margin 25 %", 5.0], row["time-based, margin 25 %", 31.5]
    assert low["n_arrived"] == 0 and 300.0 < low["max_off_stop_mm"] < 450.0
    assert high["n_arrived"] == 1 and 1.5 < high["mean_on_at_stop_s"] < 2.5
    for p in (5.0, 31.5):
        r = row["pressure-based", p]
        assert r["n_arrived"] == 1 and r["max_off_stop_mm"] < 2.0 and 0.0 < r["mean_on_at_stop_s"] < 0.2
        r = row["sensor-feedback", p]
        assert r["n_arrived"] == 1 and r["max_off_stop_mm"] < 2.0 and r["mean_on_at_stop_s"] < 0.002
    on_disk = json.loads((tmp_path / "to_stop.json").read_text())
    assert on_disk["table"] == table and on_disk["overall"] == T.overall(table)
    assert (tmp_path / "to_stop.csv").exists() and (tmp_path / "to_stop.png").stat().st_size > 0


def test_the_moves_to_a_stop_table_by_hand():
    """Three moves of one strategy: at 5 MPa one short of its stop by 300 mm (never arrived) and
    one that arrived and stayed on 0.5 s; at 20 MPa one on 1.0 s. Per pressure: 1 of 2 and 1 of
    1 arrived, the worst rest 300 and 1 mm, on 0.5 and 1.0 s; together 2 of 3, on (0.5 + 1.0) / 2
    = 0.75 s, worst 1.0 s; the mean move times (4 + 6) / 2 = 5 s and 3 s."""
    from hydrapos.control import to_stop as T

    def row(p, short, arrival, on, time):
        return {"circuit": "c", "strategy": "s", "supply_mpa": p, "abs_error_mm": short, "arrival_s": arrival,
                "on_at_stop_s": on, "time_s": time, "status": "done"}

    rows = [row(5.0, 300.0, float("nan"), 0.0, 4.0), row(5.0, 0.2, 5.5, 0.5, 6.0), row(20.0, 1.0, 2.0, 1.0, 3.0)]
    table = T.table(rows)
    assert [(r["n_arrived"], r["n_moves"], r["max_off_stop_mm"], r["mean_on_at_stop_s"]) for r in table] == [
        (1, 2, 300.0, 0.5), (1, 1, 1.0, 1.0)]
    (both,) = T.overall(table)
    assert (both["n_arrived"], both["n_moves"], both["max_off_stop_mm"]) == (2, 3, 300.0)
    assert both["mean_on_at_stop_s"] == pytest.approx(0.75) and both["max_on_at_stop_s"] == 1.0
    assert both["supply_mpa"] == [5.0, 20.0] and both["mean_time_s"] == [5.0, 3.0]
    none = T.table([row(5.0, 300.0, float("nan"), 0.0, 4.0)])
    assert none[0]["mean_on_at_stop_s"] is None and T.overall(none)[0]["mean_on_at_stop_s"] is None
    assert "-" in T.format_table(none)

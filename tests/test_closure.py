"""Self-calibration from the closures between stops: the pressure signatures it reads, and
the round trip (simulate without a sensor, calibrate, estimate unseen runs against the truth)."""

import numpy as np
import pytest

from hydrapos.calibration.closure import _detection_lag, _wave_time, fit_closures
from hydrapos.calibration.strokes import self_calibrate
from hydrapos.control.compare import TRAINING
from hydrapos.estimation import StrokeEstimator
from hydrapos.sim.plant import Plant, Step

RATE = 2000.0
CYCLE = [Step(0, 1.0), Step(1, 12.0, True), Step(1, 0.4), Step(0, 1.0), Step(-1, 30.0, True), Step(-1, 0.4),
         Step(0, 1.0), Step(1, 12.0, True), Step(1, 0.4), Step(0, 0.5)]
UNSEEN = [Step(0, 1.0), Step(1, 0.8), Step(0, 0.7), Step(1, 1.1), Step(0, 0.5), Step(-1, 0.9), Step(0, 0.5),
          Step(1, 12.0, True), Step(1, 0.3), Step(0, 0.5), Step(-1, 1.2), Step(0, 0.6), Step(-1, 30.0, True),
          Step(0, 0.3)]


def test_wave_time_is_half_the_openings_round_trip():
    """A trace by hand: the valve opens at 0.030 s, the inlet pressure dips there and the
    wave's reflection returns as a peak at 0.060 s: the travel one way is 15 ms."""
    t = np.arange(0, 2.0, 1 / RATE)
    p = np.full_like(t, 20e6)
    p += np.where((t > 0.5) & (t < 0.6), -3e6 * np.exp(-((t - 0.530) / 0.004) ** 2), 0.0)
    p += np.where((t > 0.5) & (t < 0.7), 2e6 * np.exp(-((t - 0.560) / 0.004) ** 2), 0.0)
    runs = [(int(0.5 * RATE), int(1.5 * RATE))]
    assert _wave_time(t, p, runs, RATE) == pytest.approx(0.015, abs=1e-3)


def test_detection_lag_extrapolates_the_rise_back_to_its_onset():
    """A trace by hand: steady at 18 MPa (noise 0.03 MPa), rising at 50 MPa/s from 1.000 s,
    the stop detected at 1.080 s, the wave 15 ms: the piston arrived at 0.985 s, so the
    detection came 95 ms after it. A 3 σ threshold alone would say ~85 ms."""
    rng = np.random.default_rng(1)
    t = np.arange(0, 1.2, 1 / RATE)
    p = 18e6 + 0.03e6 * rng.standard_normal(len(t)) + np.where(t > 1.0, 50e6 * (t - 1.0), 0.0)
    det = int(np.searchsorted(t, 1.080))
    assert _detection_lag(t, p, det, 0.015) == pytest.approx(0.095, abs=4e-3)
    assert np.isnan(_detection_lag(t, p, det, np.nan))  # no wave time: not measured


@pytest.fixture(scope="module")
def logs_and_runs(dn20):
    """Logs without a displacement sensor: full strokes at 8, 16, 28 MPa and the field's cycle
    (partial moves between full strokes, twice) at 10 and 28 MPa."""
    runs = [Plant(dn20, supply_pressure=p, seed=s).run(CYCLE)[0] for p, s in ((8e6, 1), (16e6, 2), (28e6, 3))]
    runs += [Plant(dn20, supply_pressure=p, seed=s).run(TRAINING + TRAINING)[0] for p, s in ((10e6, 9), (28e6, 8))]
    return [r.as_log("sim", displacement=False) for r in runs], runs


def test_measured_detection_lags_against_the_true_arrivals(dn20, logs_and_runs):
    """Each closure's last move: its measured lag against the simulator's true arrival.
    Measured: 9 ms short to 6 ms long (mean 1 ms short); bound 15 ms."""
    logs, runs = logs_and_runs
    cal0, _ = self_calibrate(logs, dn20, "DN20", closures=False)
    _, fit = fit_closures(logs, cal0, dn20.cylinder.stroke, "DN20")
    assert sum(c.partial for c in fit.closures) >= 4  # the cycles' partial moves close on a stop
    for c in fit.closures:
        m = c.moves[-1]
        r = runs[m.log]
        end = dn20.cylinder.stroke if m.direction > 0 else 0.0
        away = np.abs(r.true["x"][r.time <= m.end] - end) > 2e-4
        arrival = r.time[np.flatnonzero(away)[-1]]
        assert m.lag == pytest.approx(m.end - arrival, abs=0.015)
    assert fit.rms_after < 0.25 * fit.rms_before


@pytest.mark.parametrize("supply_mpa, bound_mm", [(7.0, 12.0), (20.0, 9.0)])
def test_self_calibration_alone_estimates_unseen_partial_moves(dn20, logs_and_runs, supply_mpa, bound_mm):
    """Round trip with no displacement sensor anywhere: calibrate on the logs above, estimate
    an unseen run (other seed and pressure; partial moves, holds, full strokes) against the
    true stroke. Measured worst: 4.2 mm at 7 MPa and 6.2 mm at 20 MPa with the closures and the
    circuit's valve delays (with the closures' own delays, the code before: 6.1 / 7.5; at 27 and
    31.5 MPa 7.7 / 7.5 against 9.5 / 10.4); from the full strokes alone (default delays, a long
    flow window) 10.1 and 21.9 mm."""
    logs, _ = logs_and_runs
    r = Plant(dn20, supply_pressure=supply_mpa * 1e6, seed=77).run(UNSEEN)[0]
    worst = {}
    for closures in (False, True):
        cal, _ = self_calibrate(logs, dn20, "DN20", closures=closures)
        o = StrokeEstimator.from_calibration(cal, dn20.cylinder.stroke, pipe="DN20").update(
            r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])
        worst[closures] = float(np.abs(o["x"] - r.true["x"]).max())
    assert worst[True] < bound_mm * 1e-3
    assert worst[True] < 0.75 * worst[False]


def test_delays_of_a_sensor_cylinder_are_kept_and_only_k_and_f_refitted(dn20, logs_and_runs):
    """A face's workflow, where a few cylinders carry a displacement sensor: the valve delays
    identified on one of them (same valve and hoses, here two sensor logs at 10 and 28 MPa)
    are kept, and this cylinder's k and F come from its own closures. On the unseen run (12 /
    20 / 27 MPa) the worst error measured 5.9 / 7.4 / 7.4 mm with the sensor's delays against
    4.5 / 6.2 / 7.7 with the circuit's (self-calibration alone: its valve matched to the logs'
    opening dips); with the closures' own delays, the code before, 6.3 / 7.5 / 9.5."""
    from hydrapos.calibration.delays import identify_delays

    logs, _ = logs_and_runs
    own, _ = self_calibrate(logs, dn20, "DN20")
    sensor = [Plant(dn20, supply_pressure=p, seed=s).run(TRAINING)[0].as_log("sensor") for p, s in ((10e6, 19), (28e6, 18))]
    delays = identify_delays(sensor, own, dn20.cylinder.stroke, "DN20")[0].delays
    kept, _ = self_calibrate(logs, dn20, "DN20", delays=delays)
    assert kept.delays == delays and "delays kept" in kept.source
    assert kept.model("DN20", "extend").k != own.model("DN20", "extend").k  # refitted with the kept delays
    r = Plant(dn20, supply_pressure=20e6, seed=77).run(UNSEEN)[0]
    worst = [float(np.abs(StrokeEstimator.from_calibration(cal, dn20.cylinder.stroke, pipe="DN20").update(
        r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])["x"] - r.true["x"]).max()) for cal in (own, kept)]
    assert worst[1] < 9e-3 and worst[0] < 9e-3

"""The valve's response from the inlet pressure's opening dip, and self-calibration with the
circuit's delays on a valve that is slower and worn against the circuit's data."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from hydrapos.calibration.closure import fit_closures
from hydrapos.calibration.strokes import self_calibrate
from hydrapos.calibration.valve import matched_valve, opening_dips, with_valve_response
from hydrapos.control.compare import TRAINING
from hydrapos.estimation import StrokeEstimator
from hydrapos.io.tables import Log
from hydrapos.params import load_preset
from hydrapos.physics.operating_point import solve
from hydrapos.sim.plant import Plant
from test_closure import CYCLE, UNSEEN  # the round trip's field cycle and unseen run

RATE = 2000.0


def _log(t, cmd, p_in):
    return Log(Path("hand"), t, cmd, {"p_in": p_in, "p_out": np.full_like(t, 0.1e6)})


def test_opening_dip_by_hand():
    """A trace by hand: rest at 20 MPa, the command at 1.000 s, the inlet pressure dipping 2 MPa
    around 1.040 s: the dip comes 40 ms after the command. A second move 0.2 s after the first
    ended (not at rest for 0.5 s) does not count."""
    t = np.arange(0, 3.0, 1 / RATE)
    cmd = np.where((t >= 1.0) & (t < 1.5), 1.0, 0.0) + np.where((t >= 1.7) & (t < 2.0), -1.0, 0.0)
    p = 20e6 - 2e6 * np.exp(-((t - 1.040) / 0.006) ** 2) - 2e6 * np.exp(-((t - 1.760) / 0.006) ** 2)
    assert opening_dips(_log(t, cmd, p)) == [pytest.approx(0.040, abs=1e-3)]


@pytest.mark.parametrize("preset, response, supply_mpa", [("paper-dn20", 0.030, 22.0), ("paper-dn20", 0.100, 22.0),
                                                        ("paper-dn20", 0.150, 6.0), ("paper-dn10", 0.080, 6.0)])
def test_the_valve_is_recovered_from_its_dips(preset, response, supply_mpa):
    """The simulator's valve at 30-150 ms (dead time + opening; the circuit's data say 50 ms): its
    dips in a working cycle, matched on the circuit, give the valve back within 5 % or 3 ms
    (measured on both presets at 6 and 28 MPa: 30 ms within 2.2 ms, 50-200 ms within 4 %)."""
    circuit = load_preset(preset)
    truth = with_valve_response(circuit, response)
    log = Plant(truth, supply_pressure=supply_mpa * 1e6, seed=4).run(TRAINING)[0].as_log("field", displacement=False)
    dips = opening_dips(log)
    assert len(dips) >= 6 and np.ptp(dips) < 3e-3  # sharp from move to move
    v = matched_valve(circuit, float(np.median(dips)), supply_mpa * 1e6).valve
    assert v.dead_time + v.opening_time == pytest.approx(response, rel=0.05, abs=3e-3)


@pytest.fixture(scope="module")
def worn(dn20):
    """The field's circuit differs from its data: the valve 80 ms instead of 50 and its flow
    coefficient 15 % lower (wear, or another valve of the type). Logs without a sensor: full
    strokes at 8, 16, 28 MPa and the working cycle twice at 10 and 28 MPa."""
    truth = with_valve_response(dn20, 0.080)
    truth = dataclasses.replace(truth, valve=dataclasses.replace(truth.valve, k=0.85 * truth.valve.k))
    runs = [Plant(truth, supply_pressure=p, seed=s).run(CYCLE)[0] for p, s in ((8e6, 1), (16e6, 2), (28e6, 3))]
    runs += [Plant(truth, supply_pressure=p, seed=s).run(TRAINING + TRAINING)[0] for p, s in ((10e6, 9), (28e6, 8))]
    return truth, [r.as_log("field", displacement=False) for r in runs]


def test_self_calibration_on_a_worn_slower_valve(dn20, worn):
    """Round trip: self-calibration given the circuit's data (50 ms valve, nominal k) on the
    worn circuit's logs, an unseen run of the worn circuit at 20 MPa against its true stroke.
    Measured worst 5.4 mm with the circuit's delays (its valve matched to the dips), 8.5 mm with
    the closures' own (12 / 27 MPa: 4.9 / 6.0 against 6.6 / 10.4). The flow against the worn
    circuit's steady model: extending 0.0-0.2 % low, retracting 0.7-1.2 % (the issue's target: 3 %)."""
    truth, logs = worn
    cal, _ = self_calibrate(logs, dn20, "DN20")
    assert "valve matched" in cal.source
    r = Plant(truth, supply_pressure=20e6, seed=77).run(UNSEEN)[0]
    own, _ = fit_closures(logs, self_calibrate(logs, dn20, "DN20", closures=False)[0], dn20.cylinder.stroke, "DN20")
    worst = [float(np.abs(StrokeEstimator.from_calibration(c, dn20.cylinder.stroke, pipe="DN20").update(
        r.time, r.valve_cmd, r.measured["p_in"], r.measured["p_out"])["x"] - r.true["x"]).max()) for c in (cal, own)]
    assert worst[0] < 9e-3 and worst[0] < 0.75 * worst[1]
    for direction in ("extend", "retract"):
        for p_in in (10e6, 25e6):
            model = float(cal.model("DN20", direction).flow(p_in, 0.05e6))
            assert model == pytest.approx(float(solve(truth, direction, p_in, 0.05e6).flow), rel=0.015), (direction, p_in)

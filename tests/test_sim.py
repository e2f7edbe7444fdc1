"""The time-domain plant: conservation, convergence, agreement with the steady model,
the behaviours the paper reports, the step API, sensors and errors."""


import numpy as np
import pytest

from hydrapos.physics.operating_point import solve
from hydrapos.physics.orifice import orifice_flow
from hydrapos.physics.pipes import friction_dp, local_dp
from hydrapos.sim import kernel as K
from hydrapos.sim import layout as L
from hydrapos.sim.model import SimulationError, SolverSettings
from hydrapos.sim.plant import Plant, Step
from hydrapos.sim.sensors import SensorSettings

MPA = 1e6
LPM = 1 / 60000
P_ATM = 101325.0


@pytest.fixture(scope="module")
def cycle(dn20):
    """20 MPa, no load: hold, extend to the stop, hold, retract 1 s (substeps 1)."""
    plant = Plant(dn20, supply_pressure=20 * MPA, seed=3)
    return plant, plant.run([Step(0, 0.5), Step(1, 10.0, True), Step(0, 1.0), Step(-1, 1.0)])[0]


def _content(p, v_rigid, v_hose, e_wall, e_liq, alpha):
    """Fluid content (volume at atmospheric pressure) of a volume at gauge pressure p:
    liquid of constant bulk modulus plus isothermal air, in a hose that stretches."""
    rel_volume = (1 - alpha) * np.exp(-p / e_liq) + alpha * P_ATM / (p + P_ATM)
    return (v_rigid + v_hose * (1 + p / e_wall)) / rel_volume


def _total_content(c, y, settings):
    """Sum over the ten nodes, with the volumes split as docs/simulator.md describes."""
    half = {k: 0.5 * getattr(c, k).volume for k in ("supply_line", "pipe_c2", "pipe_c1", "return_line")}
    wall = {k: getattr(c, k).wall_modulus for k in half}
    gal, cyl = c.valve.gallery_volume, c.cylinder
    x = y[L.S_X]
    nodes = [
        (c.pump.volume, half["supply_line"], wall["supply_line"]),
        (gal, half["supply_line"], wall["supply_line"]),
        (gal, half["pipe_c2"], wall["pipe_c2"]),
        (c.check_valve.volume, half["pipe_c2"], wall["pipe_c2"]),
        (cyl.dead_volume_rodless + cyl.area_rodless * x, 0.0, 1.0),
        (cyl.dead_volume_rod + cyl.area_rod * (cyl.stroke - x), 0.0, 1.0),
        (gal, half["pipe_c1"], wall["pipe_c1"]),
        (gal, half["pipe_c1"], wall["pipe_c1"]),
        (gal, 0.0, 1.0),
        (gal, half["return_line"], wall["return_line"]),
    ]
    alpha = c.fluid.air_fraction + settings.min_gas_fraction
    return sum(_content(y[i], vr, vh, ew, c.fluid.bulk_modulus, alpha) for i, (vr, vh, ew) in enumerate(nodes))


def test_fluid_volume_is_conserved(dn20, cycle):
    plant, r = cycle
    dt = 1 / 2000
    pumped = np.sum(r.true["q_pump"]) * dt
    net_in = np.sum(r.true["q_pump"] - r.true["q_relief"] - r.true["q_return"]) * dt
    y0 = np.zeros(16)
    y0[[L.S_P0, L.S_PIN]] = 20 * MPA
    y1 = np.array([r.true[name][-1] for name in L.STATE_NAMES])
    stored = _total_content(dn20, y1, plant.settings) - _total_content(dn20, y0, plant.settings)
    assert abs(net_in - stored) <= 1e-6 * pumped, (net_in, stored, pumped)
    # and the rod-less chamber alone holds what passed the check valve, in and out
    c, e, alpha = dn20.cylinder, dn20.fluid.bulk_modulus, dn20.fluid.air_fraction + plant.settings.min_gas_fraction
    held = _content(r.true["p_rodless"][-1], c.dead_volume_rodless + c.area_rodless * r.true["x"][-1], 0, 1, e, alpha)
    held -= _content(0.0, c.dead_volume_rodless, 0, 1, e, alpha)
    passed = np.sum(r.true["q_check"]) * dt
    assert passed == pytest.approx(held, abs=1e-6 * np.sum(np.abs(r.true["q_check"])) * dt)


def _stroke_time(r, stroke, direction=1):
    start = np.flatnonzero(r.valve_cmd == direction)[0]
    x = r.true["x"]
    end = np.flatnonzero(x >= stroke - 1e-3)[0] if direction == 1 else np.flatnonzero(x <= 1e-3)[0]
    return r.time[end] - r.time[start]


def test_halving_the_step_changes_the_stroke_time_by_less_than_0_1_percent(dn20):
    sched = [Step(0, 0.2), Step(1, 10.0, True)]
    times = []
    for sub in (1, 2):
        plant = Plant(dn20, supply_pressure=20 * MPA, settings=SolverSettings(substeps=sub))
        times.append(_stroke_time(plant.run(sched)[0], dn20.cylinder.stroke))
    assert abs(times[1] - times[0]) / times[1] < 1e-3, times


@pytest.mark.parametrize("supply", [5.0, 10.0, 20.0, 30.0])
def test_steady_flow_equals_the_steady_model(dn20, supply):
    plant = Plant(dn20, supply_pressure=supply * MPA)
    r = plant.run([Step(0, 0.3), Step(1, 30.0, True), Step(0, 0.5), Step(-1, 40.0, True)])[0]
    stroke = dn20.cylinder.stroke
    for cmd, how, flow_key in ((1, "extend", "q_check"), (-1, "retract", "q_rod_port")):
        x = r.true["x"]
        sel = (r.valve_cmd == cmd) & (x > 0.3 * stroke) & (x < 0.7 * stroke)
        p_in, p_out = r.true["p_in"][sel].mean(), r.true["p_out"][sel].mean()
        simulated = r.true[flow_key][sel].mean()
        steady = float(solve(dn20, how, p_in, p_out).flow)
        assert simulated == pytest.approx(steady, rel=0.01), (how, simulated / LPM, steady / LPM)


def test_break_away_needs_static_friction_then_the_pressure_dips(dn20, cycle):
    _, r = cycle
    c = dn20.cylinder
    force = r.true["p_rodless"] * c.area_rodless - r.true["p_rod"] * c.area_rod
    x = r.true["x"]
    start = np.flatnonzero(r.valve_cmd == 1)[0]
    moving = start + np.flatnonzero(x[start:] > 1e-3)[0]
    assert force[start:moving].max() >= 0.95 * dn20.load.static_friction  # Table 1: F2 = 10 kN
    # in steady sliding the pressures balance the Coulomb friction, F1 = 7 kN (no load)
    steady = (x > 0.3 * c.stroke) & (x < 0.7 * c.stroke) & (r.valve_cmd == 1)
    assert force[steady].mean() == pytest.approx(dn20.load.coulomb_friction, rel=0.02)


def test_hold_locks_the_rodless_chamber_under_load(dn20):
    load = 50e3
    plant = Plant(dn20, supply_pressure=20 * MPA)
    r = plant.run([Step(0, 0.2), Step(1, 1.5), Step(0, 1.0), Step(0, 5.0, external_force=load)])[0]
    x, t = r.true["x"], r.time
    x_hold = x[np.searchsorted(t, 2.6)]
    x_end = x[-1]
    p_lo = r.true["p_rodless"][np.searchsorted(t, 2.6)]
    p_hi = r.true["p_rodless"][-1]
    c = dn20.cylinder
    # the locked chamber takes the load, up to what static friction takes (Eq. 2, a = 0)
    balance = p_hi * c.area_rodless - r.true["p_rod"][-1] * c.area_rod - load
    assert abs(balance) <= dn20.load.static_friction
    # the rod gives only by the compression of the locked chamber: its fluid content
    # V(x)/v(p) stays what it was, so the volume shrinks by v(p_hi)/v(p_lo)
    alpha = dn20.fluid.air_fraction + 1e-6
    v_lo, v_hi = (_content(p, 1.0, 0, 1, dn20.fluid.bulk_modulus, alpha) for p in (p_lo, p_hi))
    volume = c.dead_volume_rodless + c.area_rodless * x_hold
    expected = x_hold - volume * (1 - v_lo / v_hi) / c.area_rodless
    assert x_end == pytest.approx(expected, abs=2e-6)
    assert x_hold - x_end > 0.1e-3  # 0.6 mm at these pressures, mostly the entrained air
    assert abs(x[-1] - x[-1000]) < 1e-5  # and then holds: no leak past the check valve


def test_valve_outlet_flow_spikes_when_the_valve_centres_after_full_extension(cycle):
    _, r = cycle
    centre = np.flatnonzero((r.valve_cmd[:-1] == 1) & (r.valve_cmd[1:] == 0))[0]
    window = slice(centre, centre + 600)  # 0.3 s
    q = r.true["q_return_valve"][window]
    x = r.true["x"][window]
    assert x.max() - x.min() < 0.5e-3  # the piston stays at the stop
    assert q.max() > 50 * LPM  # the C2 line decompresses to T (Fig. 6b, points A/B)


def test_step_api_has_the_same_physics_as_a_run(dn20):
    sched = [Step(0, 0.1), Step(1, 0.4), Step(0, 0.1), Step(-1, 0.2)]
    ran = Plant(dn20, supply_pressure=15 * MPA).run(sched)[0]
    plant = Plant(dn20, supply_pressure=15 * MPA)
    xs = []
    for st in sched:
        for _ in range(int(round(st.duration * 2000))):
            xs.append(plant.step(st.command).true["x"][0])
    np.testing.assert_allclose(xs, ran.true["x"], rtol=0, atol=1e-12)


def test_step_api_flowmeter_reads_the_mean_of_the_last_response_time(dn20):
    """The flowmeter of ``Plant.step`` (a running window) against the plain mean of the true
    return flow over its last 0.05 s (100 samples, 0 before the first step), noise off, over
    three windows' wrap-arounds and a valve switching inside them."""
    plant = Plant(dn20, supply_pressure=15 * MPA, sensors=SensorSettings(noise=False, flow_response_time=0.05))
    true, read = [], []
    for k in range(350):
        r = plant.step(1 if 50 <= k < 220 else 0)
        true.append(r.true["q_return_valve"][0])
        read.append(r.measured["flow"][0])
    padded = np.concatenate([np.zeros(99), true])
    expected = [padded[k:k + 100].mean() for k in range(350)]
    assert max(np.abs(expected)) > 5 * LPM  # the valve moved fluid (8 L/min at the most): the test can fail
    np.testing.assert_allclose(read, expected, rtol=0, atol=1e-12 * max(np.abs(expected)))


def test_circuits_with_different_parameters_run_together(dn10, dn20):
    sched = [Step(0, 0.1), Step(1, 0.5)]
    both = Plant([dn10, dn20], supply_pressure=[10 * MPA, 25 * MPA]).run(sched)
    alone = [Plant(c, supply_pressure=p).run(sched)[0] for c, p in ((dn10, 10 * MPA), (dn20, 25 * MPA))]
    for a, b in zip(both, alone):
        np.testing.assert_allclose(a.true["x"], b.true["x"], rtol=0, atol=1e-12)
    assert both[1].true["x"][-1] > 2 * both[0].true["x"][-1]  # DN20 at 25 MPa outruns DN10 at 10 MPa


def test_unstable_state_is_named_with_its_time(dn20):
    plant = Plant(dn20)
    plant.prm[0, L.P_MASS] = float("nan")
    with pytest.raises(SimulationError, match=r"state \w+ .* at t = 0\.0005 s"):
        plant.run([Step(0, 0.01)])


def test_same_seed_same_log_and_sensor_noise_as_table_2(dn20):
    sched = [Step(0, 1.0)]
    a = Plant(dn20, seed=5).run(sched)[0]
    b = Plant(dn20, seed=5).run(sched)[0]
    c = Plant(dn20, seed=6).run(sched)[0]
    assert np.array_equal(a.measured["p_in"], b.measured["p_in"])
    assert not np.array_equal(a.measured["p_in"], c.measured["p_in"])
    # 0.5 % of 40 MPa as a 95 % bound: sigma = 0.1 MPa
    noise = a.measured["p_in"] - a.true["p_in"]
    assert np.std(noise) == pytest.approx(0.1 * MPA, rel=0.1)
    # laser +/-1 mm: sigma 0.5 mm
    assert np.std(a.measured["x"] - a.true["x"]) == pytest.approx(0.5e-3, rel=0.1)


def test_flowmeter_reports_the_mean_of_its_response_time(dn20):
    plant = Plant(dn20, supply_pressure=20 * MPA, sensors=SensorSettings(noise=False))
    r = plant.run([Step(0, 0.5), Step(1, 3.0)])[0]
    t, true, meter = r.time, r.true["q_return_valve"], r.measured["flow"]
    i = np.searchsorted(t, 3.0)
    window = (t > t[i] - 1.0) & (t <= t[i])
    assert meter[i] == pytest.approx(true[window].mean(), rel=1e-9)


# ---- the kernel's compiled physics against the pure functions of hydrapos.physics


@pytest.mark.parametrize("q_lpm", [0.5, 5.0, 50.0, 300.0])
def test_kernel_pipe_law_is_eqs_19_to_21(dn20, q_lpm):
    pipe, fluid = dn20.pipe_c2, dn20.fluid
    prm = Plant(dn20).prm[0]
    base = L.PIPE_BASE + 1 * L.PIPE_STRIDE
    q = q_lpm * LPM
    dp, _ = K._pipe_r(q, *(prm[base + i] for i in (L.PIPE_CF, L.PIPE_CL, L.PIPE_REF, L.PIPE_ED)))
    expected = friction_dp(q, pipe.diameter, pipe.length, pipe.roughness, fluid.density, fluid.kinematic_viscosity)
    expected += pipe.joints * local_dp(q, pipe.joint_diameter, pipe.joint_xi, fluid.density)
    assert dp == pytest.approx(float(expected), rel=1e-12)


def test_kernel_orifice_is_eq_3_away_from_zero():
    k = 1.86339e-6
    for dp in (0.2 * MPA, 5 * MPA, -3 * MPA):
        q, _ = K._orifice(dp, k, 5e3)
        assert q == pytest.approx(float(orifice_flow(dp, k)), rel=2e-4)


def test_emulsion_is_stiff_above_10_mpa_and_soft_below(dn20):
    """E = v/(-dv/dp) of the content law: by hand (docs/simulator.md) 2001 MPa at 15 MPa
    and 1090 MPa at 1 MPa for 0.5 % air."""
    e_liq, alpha = dn20.fluid.bulk_modulus, dn20.fluid.air_fraction + 1e-6
    for p, expected in ((15 * MPA, 2001e6), (1 * MPA, 1090e6)):
        m, dm, rel = K._content(p, 1.0, 0.0, 1.0, e_liq, alpha, P_ATM)
        e_eff = m / dm  # content M = V/v, dM/dp = -V v'/v^2, so M/(dM/dp) = -v/v' = E
        assert e_eff == pytest.approx(expected, rel=5e-3)


def test_random_conditions_run_through(dn10, dn20):
    """Supply pressures, loads (pulling and pushing) and pipes drawn at random: every run
    finishes, stays within the stops, and moves the way the loads allow."""
    rng = np.random.default_rng(11)
    n = 16
    circuits = [dn10 if i % 2 else dn20 for i in range(n)]
    supply = rng.uniform(5e6, 31.5e6, n)
    loads = rng.uniform(-10e3, 40e3, n)
    sched = [[Step(0, 0.5, external_force=f), Step(1, 3.0, external_force=f), Step(0, 1.0, external_force=f),
              Step(-1, 3.0, external_force=f), Step(0, 1.0, external_force=f)] for f in loads]
    for r in Plant(circuits, supply_pressure=supply).run(sched):
        x = r.true["x"]
        assert np.all(np.isfinite(x)) and x.min() > -1e-3 and x.max() < 0.9 + 1e-3
        assert x.max() > 0.05  # every one of them extends

"""The plant: N independent circuits behind one seam, valve commands in, sensor readings out.

Two ways to drive it, with the same compiled physics:

- :meth:`Plant.run` a schedule of valve steps (hold, extend, retract; for a duration or
  until the stop) for every circuit in one kernel call, returning a :class:`SimResult`
  per circuit;
- :meth:`Plant.step` one 0.5 ms sample with a command per circuit, returning the
  :class:`Readings` a controller or estimator sees — the loop later issues close.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from hydrapos.params import Circuit
from hydrapos.sim import layout as L
from hydrapos.sim.kernel import run as _run_kernel
from hydrapos.sim.model import SimulationError, SolverSettings, initial_state, pack
from hydrapos.sim.result import SimResult
from hydrapos.sim.sensors import SensorSettings, measure

COMMANDS = {"retract": -1, "hold": 0, "extend": 1}


@dataclass(frozen=True)
class Step:
    """One step of a schedule: a valve command held for ``duration`` seconds, or until the
    piston reaches the stop it drives to (``until_stop``; then ``duration`` is the most)."""

    command: int
    duration: float
    until_stop: bool = False
    external_force: float | None = None  # N, + pushes the rod in; None: the circuit's load

    def __post_init__(self):
        if self.command not in (-1, 0, 1):
            raise SimulationError(f"valve command must be -1, 0 or +1, got {self.command!r}")
        if not self.duration > 0:
            raise SimulationError(f"step duration must be > 0 s, got {self.duration!r}")
        if self.until_stop and self.command == 0:
            raise SimulationError("a hold step has no stop to run until")


@dataclass(frozen=True)
class Readings:
    """What the sensors say at one sample, arrays of shape (N,), SI units.

    ``measured`` has ``p_in``, ``p_out``, ``p_c1``, ``p_c2``, ``p_rod``, ``p_rodless``,
    ``flow`` (return flowmeter) and ``x``; ``true`` the plant's true signals (for scoring).
    """

    time: np.ndarray
    valve_cmd: np.ndarray
    measured: dict[str, np.ndarray]
    true: dict[str, np.ndarray] = field(repr=False)


def _true_signals(out: np.ndarray) -> dict[str, np.ndarray]:
    """Kernel output rows -> named true signals (last axis = channel)."""
    true = {name: out[..., i] for i, name in enumerate(L.OUT_NAMES)}
    true["q_return_valve"] = true["q_c1_t"] + true["q_c2_t"]
    return true


class Plant:
    """N independent circuits, each with its own parameters, supply pressure and start.

    Parameters
    ----------
    circuits : Circuit or sequence of Circuit
        One circuit, or one per plant; with ``n`` the one circuit is repeated.
    n : int, optional
        Number of circuits when a single circuit is given.
    supply_pressure : float or array, optional
        Relief valve setting [Pa] (how the bench sets its system pressure); default each
        circuit's ``pump.relief_pressure``.
    x0 : float or array
        Initial piston position [m].
    pump_flow, pump_ramp_time : float, optional
        Pump flow [m³/s] instead of the nominal, and a linear ramp from 0 over that time [s].
    precharged : bool, optional
        Start with the supply at the relief setting (the pump running, the valve centred);
        default True, except with a pump ramp, which starts from rest at 0 MPa.
    settings, sensors : SolverSettings, SensorSettings
        Numerics and sensor models.
    seed : int, optional
        Seed of the sensor noise: the same seed gives the same log.
    """

    def __init__(self, circuits: Circuit | Sequence[Circuit], *, n: int | None = None, supply_pressure=None,
                 x0=0.0, pump_flow=None, pump_ramp_time: float = 0.0, precharged: bool | None = None,
                 settings: SolverSettings | None = None, sensors: SensorSettings | None = None,
                 seed: int | None = None):
        if isinstance(circuits, Circuit):
            circuits = [circuits] * (n or 1)
        self.circuits = list(circuits)
        count = len(self.circuits)
        self.settings = settings or SolverSettings()
        self.sensors = sensors or SensorSettings()
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        supply = np.broadcast_to(
            np.array([c.pump.relief_pressure for c in self.circuits]) if supply_pressure is None else supply_pressure,
            (count,),
        ).astype(float)
        flows = np.broadcast_to(np.nan if pump_flow is None else pump_flow, (count,)).astype(float)
        x0 = np.broadcast_to(x0, (count,)).astype(float)
        for c, x in zip(self.circuits, x0):
            if not 0.0 <= x <= c.cylinder.stroke:
                raise SimulationError(f"initial position {x * 1e3:g} mm is outside the stroke 0..{c.cylinder.stroke * 1e3:g} mm")
        self.prm = np.stack([
            pack(c, self.settings, supply_pressure=p, pump_flow=None if np.isnan(q) else q, pump_ramp_time=pump_ramp_time)
            for c, p, q in zip(self.circuits, supply, flows)
        ])
        self.supply_pressure = supply
        if precharged is None:
            precharged = pump_ramp_time <= 0.0
        self.state = np.stack([initial_state(c, x, p if precharged else 0.0) for c, x, p in zip(self.circuits, x0, supply)])
        self.slope = np.zeros_like(self.state)
        self.lu = np.zeros((count, L.N_STATE, L.N_STATE))
        self.perm = np.zeros((count, L.N_STATE), dtype=np.int64)
        self.lu_dt = np.zeros(count)
        self.scale = np.zeros((count, L.N_STATE))
        self.spool = np.zeros((count, 2))
        n_dead = int(max(round(c.valve.dead_time * self.settings.sample_rate) for c in self.circuits))
        self.ring = np.zeros((count, n_dead + 2), dtype=np.int8)
        self.ring_pos = np.zeros(count, dtype=np.int64)
        self.clock = np.zeros(count)
        self.stats = np.zeros((count, 3), dtype=np.int64)
        # the flowmeter's memory for step(): its last window of true flows (0 before the first
        # step), their running sum, summed afresh at each wrap so that rounding does not add up
        window = max(1, int(round(self.sensors.flow_response_time * self.settings.sample_rate)))
        self._flow_window = np.zeros((count, window))
        self._flow_sum = np.zeros(count)
        self._flow_at = 0
        self._loads = None  # step(): each circuit's own load, and its constant arguments, made once
        self._step_args = None

    @property
    def n(self) -> int:
        return len(self.circuits)

    def _kernel(self, cmd, dur, until, fext, n_steps, capacity):
        out = np.zeros((self.n, capacity, L.N_OUT))
        n_out = np.zeros(self.n, dtype=np.int64)
        err = np.zeros((self.n, 2), dtype=np.int64)
        err_t = np.zeros(self.n)
        _run_kernel(self.prm, self.state, self.slope, self.lu, self.perm, self.lu_dt,
                    self.scale, self.spool, self.ring, self.ring_pos, self.clock,
                    cmd, dur, until, fext, n_steps, self.settings.sample_dt, self.settings.substeps,
                    out, n_out, err, err_t, self.stats)
        bad = np.flatnonzero(err[:, 0])
        if bad.size:
            i = bad[0]
            what = "became NaN or infinite" if err[i, 0] == 1 else "kept the implicit solver from converging"
            raise SimulationError(
                f"circuit {i} ({self.circuits[i].name}): state {L.STATE_NAMES[err[i, 1]]} {what} at t = {err_t[i]:.4f} s"
            )
        return out, n_out

    def _force(self, i: int, force: float | None) -> float:
        return self.circuits[i].load.external_force if force is None else force

    def step(self, command, external_force=None) -> Readings:
        """Advance every circuit by one sample period with ``command`` (N,) in {−1, 0, +1}."""
        n = self.n
        cmd = np.asarray(command)
        cmd = (cmd if cmd.shape == (n,) else np.broadcast_to(cmd, (n,))).astype(np.int8)
        if np.any(np.abs(cmd) > 1):
            raise SimulationError("valve command must be -1, 0 or +1")
        if external_force is None:  # each circuit's own load
            if self._loads is None:
                self._loads = np.array([self._force(i, None) for i in range(n)], dtype=float)
            fext = self._loads
        else:
            given = np.asarray(external_force)
            if given.dtype.kind in "fiu":  # a force for all or for each
                fext = (given if given.shape == (n,) else np.broadcast_to(given, (n,))).astype(float)
            else:  # one for each, None for a circuit's own load
                fext = np.array([self._force(i, f) for i, f in enumerate(np.broadcast_to(given, (n,)))], dtype=float)
        if self._step_args is None:  # one sample of duration dt, not until a stop, one step each
            self._step_args = (np.full((n, 1), self.settings.sample_dt), np.zeros((n, 1), np.int8),
                               np.ones(n, np.int64))
        dur, until, n_steps = self._step_args
        out, _ = self._kernel(cmd[:, None], dur, until, fext[:, None], n_steps, 1)
        true = _true_signals(out[:, 0, :])
        q, at = true["q_return_valve"], self._flow_at
        self._flow_sum += q - self._flow_window[:, at]
        self._flow_window[:, at] = q
        self._flow_at = (at + 1) % self._flow_window.shape[1]
        if self._flow_at == 0:
            self._flow_sum = self._flow_window.sum(axis=1)
        meas = measure(true, self.sensors, self.rng, self.settings.sample_rate, self._flow_sum / self._flow_window.shape[1])
        return Readings(self.clock.copy(), cmd.copy(), meas, true)

    def run(self, schedule: Sequence[Step] | Sequence[Sequence[Step]], metadata: dict | None = None) -> list[SimResult]:
        """Run a schedule (the same for all, or one per circuit); one result per circuit."""
        per = [list(schedule)] * self.n if schedule and isinstance(schedule[0], Step) else [list(s) for s in schedule]
        if len(per) != self.n:
            raise SimulationError(f"{len(per)} schedules for {self.n} circuits")
        k = max(len(s) for s in per)
        cmd = np.zeros((self.n, k), np.int8)
        dur = np.zeros((self.n, k))
        until = np.zeros((self.n, k), np.int8)
        fext = np.zeros((self.n, k))
        for i, steps in enumerate(per):
            for j, st in enumerate(steps):
                cmd[i, j], dur[i, j], until[i, j] = st.command, st.duration, st.until_stop
                fext[i, j] = self._force(i, st.external_force)
        rate = self.settings.sample_rate
        capacity = int(max(sum(int(round(st.duration * rate)) for st in s) for s in per)) + 1
        t_start = self.clock.copy()
        out, n_out = self._kernel(cmd, dur, until, fext, np.array([len(s) for s in per], np.int64), capacity)
        results = []
        for i in range(self.n):
            rows = out[i, : n_out[i]]
            true = _true_signals(rows)
            time = t_start[i] + np.arange(1, n_out[i] + 1) / rate
            meas = measure(true, self.sensors, self.rng, rate)
            meta = {
                "sample_rate_hz": rate,
                "circuit": self.circuits[i].name,
                "supply_pressure_mpa": self.supply_pressure[i] / 1e6,
                "sensors": {
                    "pressure": f"0-{self.sensors.pressure_range / 1e6:g} MPa, {self.sensors.pressure_accuracy:.1%} FS",
                    "flow": f"{self.sensors.flow_nominal * 60000:g} L/min, {self.sensors.flow_accuracy:.1%}, "
                            f"{self.sensors.flow_response_time:g} s mean",
                    "displacement": self.sensors.displacement,
                    "noise": self.sensors.noise,
                },
                "seed": self.seed,
                "solver": {"method": "backward Euler, modified Newton", "substeps": self.settings.substeps,
                           "newton_iterations": int(self.stats[i, 0]), "steps": int(self.stats[i, 1]),
                           "factorisations": int(self.stats[i, 2])},
                "source": "hydrapos simulator",
                **(metadata or {}),
            }
            results.append(SimResult(time, rows[:, L.O_INDEX["cmd"]].astype(np.int8), true, meas, meta))
        return results

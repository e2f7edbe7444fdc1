"""Scenario files (TOML): what to simulate, in engineering units.

.. code-block:: toml

    preset = "paper-dn20"            # or: params = "my-circuit.toml" (relative to this file)
    supply_pressure_mpa = 31.5       # relief setting, up to the sensors' 40; default the circuit's
    load_kn = 0.0                    # external force for every step (+ pushes the rod in)
    x0_mm = 0.0                      # initial position
    seed = 1                         # sensor noise: same seed, same log

    [sensors]                        # optional
    displacement = "laser"           # or "magnetostrictive"
    noise = true

    [solver]                         # optional
    substeps = 1
    inertance = true

    [[step]]
    action = "hold"                  # hold | extend | retract
    duration_s = 2.0

    [[step]]
    action = "extend"
    until = "stop"                   # end the step at the stop; duration_s is then the most
    duration_s = 20.0
    load_kn = 5.0                    # optional, this step only

Every error names the file and the field, in one line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydrapos.errors import HydraposError, read_toml
from hydrapos.params import Circuit, load_circuit, load_preset
from hydrapos.sim.model import SolverSettings
from hydrapos.sim.plant import COMMANDS, Plant, Step
from hydrapos.sim.result import SimResult
from hydrapos.sim.sensors import DISPLACEMENT_SENSORS, SensorSettings
from hydrapos.units import to_si


class ScenarioError(HydraposError, ValueError):
    """A scenario file is invalid: the message names the file and the field."""


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario: circuit, conditions, steps, sensors and solver settings (SI)."""

    circuit: Circuit
    steps: tuple[Step, ...]
    supply_pressure: float
    x0: float = 0.0
    seed: int | None = None
    sensors: SensorSettings = field(default_factory=SensorSettings)
    solver: SolverSettings = field(default_factory=SolverSettings)
    name: str = ""

    def simulate(self) -> SimResult:
        """Run it: one :class:`SimResult`."""
        plant = Plant(self.circuit, supply_pressure=self.supply_pressure, x0=self.x0, seed=self.seed,
                      sensors=self.sensors, settings=self.solver)
        return plant.run(list(self.steps), metadata={"scenario": self.name})[0]


_TOP = {"preset", "params", "supply_pressure_mpa", "load_kn", "x0_mm", "seed", "sensors", "solver", "step", "name"}
_STEP = {"action", "duration_s", "until", "load_kn"}
_SENSORS = {"displacement", "noise"}
_SOLVER = {"substeps", "inertance"}


def _number(where: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    if not math.isfinite(value):
        raise ScenarioError(f"{where}: expected a finite number, got {value!r}")
    if positive and not value > 0:
        raise ScenarioError(f"{where}: must be > 0, got {value!r}")
    if nonneg and not value >= 0:
        raise ScenarioError(f"{where}: must be >= 0, got {value!r}")
    return float(value)


def _load(where: str, value: Any, circuit: Circuit) -> float:
    force = to_si(_number(where, value), "kn")
    problem = circuit.load_problem(force)
    if problem:
        raise ScenarioError(f"{where}: {problem}")
    return force


def _unknown(where: str, table: dict, known: set[str]) -> None:
    extra = sorted(set(table) - known)
    if extra:
        raise ScenarioError(f"{where}: unknown key {extra[0]!r} (known: {', '.join(sorted(known))})")


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file."""
    path = Path(path)
    return parse_scenario(read_toml(path, ScenarioError, "scenario"), path)


def parse_scenario(raw: dict[str, Any], path: Path) -> Scenario:
    """Validate a scenario table (see the module docstring); ``path`` names it in errors."""
    w = str(path)
    _unknown(w, raw, _TOP)
    if ("preset" in raw) == ("params" in raw):
        raise ScenarioError(f"{w}: give exactly one of 'preset' or 'params'")
    if "preset" in raw:
        if not isinstance(raw["preset"], str):
            raise ScenarioError(f"{w}: preset: expected text, got {raw['preset']!r}")
        try:
            circuit = load_preset(raw["preset"])
        except HydraposError as e:
            raise ScenarioError(f"{w}: preset: {e}") from None
    else:
        circuit = load_circuit(path.parent / str(raw["params"]))
    supply, field = circuit.pump.relief_pressure, "supply_pressure_mpa (not given: the circuit's relief pressure)"
    if "supply_pressure_mpa" in raw:
        supply = to_si(_number(f"{w}: supply_pressure_mpa", raw["supply_pressure_mpa"], positive=True), "mpa")
        field = "supply_pressure_mpa"
    load = None
    if "load_kn" in raw:
        load = _load(f"{w}: load_kn", raw["load_kn"], circuit)
    x0 = to_si(_number(f"{w}: x0_mm", raw.get("x0_mm", 0.0), nonneg=True), "mm")
    if x0 > circuit.cylinder.stroke:
        raise ScenarioError(f"{w}: x0_mm: {x0 * 1e3:g} mm is beyond the stroke {circuit.cylinder.stroke * 1e3:g} mm")
    seed = raw.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise ScenarioError(f"{w}: seed: expected a whole number >= 0, got {seed!r}")
    sensors = SensorSettings()
    if "sensors" in raw:
        s = raw["sensors"]
        if not isinstance(s, dict):
            raise ScenarioError(f"{w}: sensors: expected a table")
        _unknown(f"{w}: sensors", s, _SENSORS)
        disp = s.get("displacement", "laser")
        if disp not in DISPLACEMENT_SENSORS:
            raise ScenarioError(f"{w}: sensors.displacement: unknown sensor {disp!r} (known: {', '.join(DISPLACEMENT_SENSORS)})")
        noise = s.get("noise", True)
        if not isinstance(noise, bool):
            raise ScenarioError(f"{w}: sensors.noise: expected true or false, got {noise!r}")
        sensors = SensorSettings(displacement=disp, noise=noise)
    if supply > sensors.pressure_range:  # every reading at rest would clip: the log would say nothing true
        raise ScenarioError(f"{w}: {field}: {supply / 1e6:g} MPa is beyond the pressure sensors' "
                            f"{sensors.pressure_range / 1e6:g} MPa range")
    solver = SolverSettings()
    if "solver" in raw:
        s = raw["solver"]
        if not isinstance(s, dict):
            raise ScenarioError(f"{w}: solver: expected a table")
        _unknown(f"{w}: solver", s, _SOLVER)
        sub = s.get("substeps", 1)
        if isinstance(sub, bool) or not isinstance(sub, int) or sub < 1:
            raise ScenarioError(f"{w}: solver.substeps: expected a whole number >= 1, got {sub!r}")
        inert = s.get("inertance", True)
        if not isinstance(inert, bool):
            raise ScenarioError(f"{w}: solver.inertance: expected true or false, got {inert!r}")
        solver = SolverSettings(substeps=sub, inertance=inert)
    steps_raw = raw.get("step")
    if not isinstance(steps_raw, list) or not steps_raw:
        raise ScenarioError(f"{w}: needs at least one [[step]]")
    steps = []
    for i, st in enumerate(steps_raw, start=1):
        where = f"{w}: step[{i}]"
        if not isinstance(st, dict):
            raise ScenarioError(f"{where}: expected a table")
        _unknown(where, st, _STEP)
        action = st.get("action")
        if action not in COMMANDS:
            raise ScenarioError(f"{where}.action: unknown action {action!r} (known: {', '.join(COMMANDS)})")
        if "duration_s" not in st:
            raise ScenarioError(f"{where}: missing field 'duration_s'")
        duration = _number(f"{where}.duration_s", st["duration_s"], positive=True)
        until = st.get("until")
        if until not in (None, "stop"):
            raise ScenarioError(f"{where}.until: expected \"stop\", got {until!r}")
        if until == "stop" and action == "hold":
            raise ScenarioError(f"{where}.until: a hold step has no stop to run until")
        f = load if "load_kn" not in st else _load(f"{where}.load_kn", st["load_kn"], circuit)
        steps.append(Step(COMMANDS[action], duration, until == "stop", f))
    name = raw.get("name", path.stem)
    return Scenario(circuit, tuple(steps), supply, x0, seed, sensors, solver, str(name))

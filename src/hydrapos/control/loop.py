"""The closed loop: a controller drives one circuit of a plant, sample by sample."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hydrapos.control.controllers import Controller
from hydrapos.sim.plant import Plant


@dataclass(frozen=True)
class MoveResult:
    """How one move went (SI): where the piston came to rest against where it was sent."""

    target: float
    x0: float
    final: float
    error: float  # final − target
    time_to_target: float  # from the first command to the valve going off
    overshoot: float  # the farthest beyond the target, along the move (>= 0)
    switchings: int
    status: str  # done or fault
    fault: str
    time: np.ndarray  # the trajectory, for figures
    x: np.ndarray
    command: np.ndarray


def run_move(plant: Plant, controller: Controller, target: float, settle: float = 1.0,
             max_time: float = 60.0, external_force: float | None = None) -> MoveResult:
    """Drive circuit 0 of ``plant`` to ``target`` [m] from where it rests, then hold for
    ``settle`` seconds and report where it stopped. ``external_force`` [N] acts throughout
    (+ pushes the rod in); default the circuit's load."""
    if plant.n != 1:
        raise ValueError("run_move drives a plant of one circuit")
    dt = plant.settings.sample_dt
    readings = plant.step(0, external_force)  # one sample at rest: the first readings
    x0 = float(readings.true["x"][0])
    t_begin = float(readings.time[0])
    controller.start(target, x0, t_begin)
    cmd = 0
    ts, xs, cs = [], [], []
    t_off = None
    settle_left = int(round(settle / dt))
    for _ in range(int(round(max_time / dt))):
        measured = {k: float(v[0]) for k, v in readings.measured.items()}
        t = float(readings.time[0])
        cmd = controller.command(t, cmd, measured)
        if controller.status != "moving" and t_off is None:
            t_off = t
        readings = plant.step(cmd, external_force)
        ts.append(float(readings.time[0]))
        xs.append(float(readings.true["x"][0]))
        cs.append(cmd)
        if t_off is not None:
            settle_left -= 1
            if settle_left <= 0:
                break
    x = np.asarray(xs)
    direction = controller.direction or 1
    over = float(max(0.0, np.max((x - target) * direction))) if len(x) else 0.0
    final = float(x[-1]) if len(x) else x0
    return MoveResult(target, x0, final, final - target, (t_off or ts[-1]) - t_begin, over, controller.switchings,
                      controller.status, controller.fault, np.asarray(ts), x, np.asarray(cs, dtype=np.int8))

"""The closed loop: a controller drives the circuits of a plant, sample by sample."""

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
    t0: float = 0.0  # the move's first command [s], on the trajectory's clock

    def arrival(self, within: float = 1e-3) -> float:
        """Seconds from the first command until the piston first came within ``within`` [m] of
        its target (NaN if it never did)."""
        near = np.flatnonzero(np.abs(self.x - self.target) <= within)
        return float(self.time[near[0]] - self.t0) if near.size else float("nan")


def run_moves(plant: Plant, controller: Controller, targets, settle: float = 1.0, max_time: float = 60.0,
              external_force=None, rest: float = 0.0, known_start: bool = True) -> list[MoveResult]:
    """Drive every circuit of ``plant`` to its target [m] from where it rests, hold each for
    ``settle`` seconds after its valve went off, and report where each stopped.
    ``external_force`` [N, scalar or per circuit] acts throughout (+ pushes the rod in);
    default each circuit's load. ``rest`` [s] at rest first, the controller watching (as
    one on a face always is: its estimator learns the supply pressure at rest). The
    controller must be made for ``plant.n`` cylinders. ``known_start`` False: the controller is
    not told where the pistons start, it moves from where it believes they are (a face's
    moves after the first: :func:`run_sequence`)."""
    n = plant.n
    if controller.n != n:
        raise ValueError(f"the controller drives {controller.n} cylinders, the plant has {n}")
    dt = plant.settings.sample_dt
    idle = np.zeros(n, np.int8)
    readings = plant.step(idle, external_force)  # one sample at rest: the first readings
    for _ in range(int(round(rest / dt))):
        controller.command(float(readings.time[0]), idle, readings.measured)  # idle: observes, returns 0
        readings = plant.step(idle, external_force)
    x0 = readings.true["x"].copy()
    t_begin = float(readings.time[0])
    controller.start(targets, x0 if known_start else None, t_begin)
    cmd = np.zeros(n, np.int8)
    t_off = np.where(controller.status != "moving", t_begin, np.nan)
    settle_steps = int(round(settle / dt))
    left = np.where(np.isnan(t_off), -1, settle_steps)  # samples of settling still to go (-1: moving)
    end = np.full(n, -1)
    ts, xs, cs = [], [], []
    for k in range(int(round(max_time / dt))):
        t = float(readings.time[0])
        cmd = controller.command(t, cmd, readings.measured)
        off = (controller.status != "moving") & np.isnan(t_off)
        t_off[off] = t
        left[off] = settle_steps
        readings = plant.step(cmd, external_force)
        ts.append(float(readings.time[0]))
        xs.append(readings.true["x"].copy())
        cs.append(cmd)
        settling = left >= 0
        left[settling] -= 1
        end[settling & (left <= 0) & (end < 0)] = k
        if np.all(end >= 0):
            break
    time, x, command = np.asarray(ts), np.asarray(xs), np.asarray(cs, dtype=np.int8)
    end[end < 0] = len(time) - 1
    results = []
    for i in range(n):
        xi = x[: end[i] + 1, i]
        direction = controller.direction[i] or 1
        target = float(controller.target[i])
        over = float(max(0.0, np.max((xi - target) * direction)))
        final = float(xi[-1])
        off = t_off[i] if np.isfinite(t_off[i]) else time[end[i]]
        results.append(MoveResult(target, float(x0[i]), final, final - target, float(off - t_begin), over,
                                  int(controller.switchings[i]), str(controller.status[i]), str(controller.fault[i]),
                                  time[: end[i] + 1], xi, command[: end[i] + 1, i], t_begin))
    return results


def run_sequence(plant: Plant, controller: Controller, targets, rest: float = 1.0, settle: float = 1.0,
                 max_time: float = 60.0, external_force=None) -> list[list[MoveResult]]:
    """Moves one after another on the same plant and controller, as a face runs them: ``targets``
    (K, N) [m], move k of every circuit to ``targets[k]``, ``rest`` [s] at rest before each
    (the controller watching). The first move starts from a known position (a piston resting
    at its stop); the others from where the controller believes it is, so an estimate's error
    carries from move to move until a stop re-zeros it, and what an estimator has learnt
    (the load, the supply pressure at rest) carries too. Per move, the circuits' results."""
    targets = np.atleast_2d(np.asarray(targets, dtype=float))
    return [run_moves(plant, controller, row, settle, max_time, external_force, rest, known_start=k == 0)
            for k, row in enumerate(targets)]


def run_move(plant: Plant, controller: Controller, target: float, settle: float = 1.0,
             max_time: float = 60.0, external_force: float | None = None) -> MoveResult:
    """One circuit: :func:`run_moves` for a plant of one circuit."""
    if plant.n != 1:
        raise ValueError("run_move drives a plant of one circuit; use run_moves for more")
    return run_moves(plant, controller, target, settle, max_time, external_force)[0]

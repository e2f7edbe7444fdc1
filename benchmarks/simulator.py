"""Speed and accuracy of the hydrapos plant, measured on this machine.

    python benchmarks/simulator.py [--json FILE] [--batch N] [--repeats K]

Prints:

- the wall time of the 20 s paper-fig6 cycle after JIT warm-up (median of K runs) and
  its real-time factor;
- the same equations integrated by ``scipy.integrate.solve_ivp`` (BDF, rtol 1e-6, the
  valve spools and pump flow given as the same inputs) and the ratio of the two;
- the error of both against a tight reference (the kernel with 32 sub-steps per sample,
  a 15.6 µs step): the largest position difference during the extension and the
  difference in its full-stroke time; and the kernel with 2, 4, 8 sub-steps, to compare
  the two at equal accuracy;
- the wall time of one step of the step API for 24 circuits (a closed loop's plant: the kernel's
  one sample and the sensors' readings);
- the wall time of N independent circuits × 20 s (default 1500; different supply
  pressures and loads), on one core.

Targets (issue 3): the cycle in <= 0.05 s, >= 20x faster than solve_ivp at equal
accuracy, 1500 circuits x 20 s in <= 60 s on one core.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

from hydrapos.experiments.paper import FIG6_SCHEDULE
from hydrapos.params import load_preset
from hydrapos.sim import kernel as K
from hydrapos.sim import layout as L
from hydrapos.sim.model import SolverSettings
from hydrapos.sim.plant import Plant, Step

CYCLE = FIG6_SCHEDULE  # hold 2 s, extend to the stop, hold 3 s, retract to the stop, hold 2 s
SUPPLY = 31.5e6


def cycle_schedule(seconds=20.0):
    """The fig6 cycle padded with a final hold to exactly ``seconds``."""
    return [Step(0, 2.0), Step(1, 5.0), Step(0, 3.0), Step(-1, 7.0), Step(0, seconds - 17.0)]


def run_cycle(substeps=1):
    plant = Plant(load_preset("paper-dn20"), supply_pressure=SUPPLY, settings=SolverSettings(substeps=substeps))
    t0 = time.perf_counter()
    r = plant.run(cycle_schedule())[0]
    return time.perf_counter() - t0, r


@njit(cache=True)
def _rhs(t, y, prm, t_grid, s1_grid, s2_grid, out):
    """dy/dt of the plant's 16 states, from the kernel's own residual (dt = 1, y_n = y)."""
    s1 = np.interp(t, t_grid, s1_grid)
    s2 = np.interp(t, t_grid, s2_grid)
    r = np.empty(L.N_STATE)
    jac = np.empty((L.N_STATE, L.N_STATE))
    flows = np.empty(9)
    vr = np.empty(10)
    vh = np.empty(10)
    ew = np.empty(10)
    f = np.empty(10)
    m_old = np.empty(10)
    alpha = prm[L.P_AIR] + prm[L.P_AIR_MIN]
    K._volumes(prm, y[14], vr, vh, ew)
    dm = np.empty(10)
    vs = np.empty(10)
    for i in range(10):
        m_old[i], dm[i], vs[i] = K._content(y[i], vr[i], vh[i], ew[i], prm[L.P_E_LIQ], alpha, prm[L.P_P_ATM])
    K._evaluate(prm, y, y, m_old, 1.0, t, s1, s2, 0.0, r, jac, flows, vr, vh, ew, f, False)
    v = -r[14]
    for i in range(10):
        dmdx = 0.0
        if i == 4:
            dmdx = prm[L.P_A2] / vs[i]
        elif i == 5:
            dmdx = -prm[L.P_A1] / vs[i]
        out[i] = (-r[i] - dmdx * v) / dm[i]
    for k in range(4):
        inert = prm[L.PIPE_BASE + k * L.PIPE_STRIDE + L.PIPE_INERT]
        out[10 + k] = -r[10 + k] / inert
    out[14] = v
    out[15] = -r[15] / prm[L.P_MASS]
    return out


def run_solve_ivp(inputs: dict):
    """The same plant integrated by solve_ivp (BDF, rtol 1e-6) with the spools as inputs."""
    from scipy.integrate import solve_ivp

    prm = inputs["prm"]
    t_grid, s1, s2 = inputs["t"], inputs["s1"], inputs["s2"]
    out = np.empty(L.N_STATE)

    def fun(t, y):
        return _rhs(t, y, prm, t_grid, s1, s2, out).copy()

    atol = np.r_[np.full(10, 1.0), np.full(4, 1e-9), 1e-7, 1e-6]
    fun(0.0, inputs["y0"])  # compile
    t0 = time.perf_counter()
    sol = solve_ivp(fun, (0.0, t_grid[-1]), inputs["y0"], method="BDF", rtol=1e-6, atol=atol,
                    t_eval=t_grid, max_step=0.01)
    wall = time.perf_counter() - t0
    return wall, sol


def extension_error(t, x, t_ref, x_ref, stroke):
    """Largest position difference during the first extension, up to the reference's stop.

    After the stop the schedules of two runs can differ by a sample (the step that waits
    for the stop ends on a sample), which says nothing about the integrator."""
    end = np.flatnonzero(x_ref >= stroke - 1e-3)[0]
    n = min(end, len(x))
    return float(np.max(np.abs(x[:n] - x_ref[:n])))


def extension_time(t, x, stroke, start=2.0):
    end = np.flatnonzero(x >= stroke - 1e-3)
    return t[end[0]] - start if end.size else float("nan")


def batch(n: int, chunk: int = 50) -> float:
    """n circuits x 20 s, different supply pressures and loads, in chunks (one core)."""
    base = load_preset("paper-dn20")
    rng = np.random.default_rng(0)
    supply = rng.uniform(10e6, 31.5e6, n)
    loads = rng.uniform(0.0, 30e3, n)
    t0 = time.perf_counter()
    done = 0
    while done < n:
        m = min(chunk, n - done)
        plant = Plant(base, n=m, supply_pressure=supply[done:done + m])
        sched = [[Step(0, 2.0, external_force=f), Step(1, 5.0, external_force=f), Step(0, 3.0, external_force=f),
                  Step(-1, 7.0, external_force=f), Step(0, 3.0, external_force=f)] for f in loads[done:done + m]]
        plant.run(sched)
        done += m
        print(f"  batch: {done}/{n} circuits, {time.perf_counter() - t0:.1f} s", file=sys.stderr, end="\r")
    print(file=sys.stderr)
    return time.perf_counter() - t0


def step_api(n: int = 24, seconds: float = 2.0, repeats: int = 3) -> float:
    """Median wall time [s] of one ``Plant.step`` of ``n`` circuits (a closed loop's plant: the
    quick control grid's 24), over ``seconds`` of 0.5 s at rest then extending, at 5-31.5 MPa:
    the kernel's one sample and the sensors' readings, as ``control.run_moves`` calls it."""
    base = load_preset("paper-dn20")
    supply = np.linspace(5e6, 31.5e6, n)
    walls = []
    for _ in range(repeats + 1):  # the first compiles
        plant = Plant(base, n=n, supply_pressure=supply, seed=1)
        forces = np.zeros(n)
        steps = int(round(seconds / plant.settings.sample_dt))
        t0 = time.perf_counter()
        for k in range(steps):
            plant.step(np.int8(k * plant.settings.sample_dt >= 0.5), forces)
        walls.append((time.perf_counter() - t0) / steps)
    return statistics.median(walls[1:])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="also write the figures as one JSON object")
    ap.add_argument("--batch", type=int, default=1500, help="circuits in the batch run (default 1500)")
    ap.add_argument("--repeats", type=int, default=5, help="runs of the cycle for the median (default 5)")
    args = ap.parse_args(argv)

    run_cycle()  # JIT warm-up
    walls = []
    for _ in range(args.repeats):
        wall, r = run_cycle()
        walls.append(wall)
    cycle_wall = statistics.median(walls)
    duration = r.time[-1]
    print(f"paper-fig6 cycle, {duration:.1f} s simulated at 2 kHz: median {cycle_wall:.3f} s "
          f"(min {min(walls):.3f}) -> {duration / cycle_wall:.0f}x real time")
    stroke = 0.9
    _, ref = run_cycle(substeps=32)
    err_kernel = extension_error(r.time, r.true["x"], ref.time, ref.true["x"], stroke)
    t_ref = extension_time(ref.time, ref.true["x"], stroke)
    dt_kernel = abs(extension_time(r.time, r.true["x"], stroke) - t_ref)
    print(f"  kernel error vs reference (32 sub-steps): max |dx| while extending {err_kernel * 1e3:.3f} mm, "
          f"extension time {dt_kernel * 1e3:.2f} ms of {t_ref:.3f} s")

    # the kernel at the accuracy solve_ivp reaches: more sub-steps per sample
    fine = {}
    for sub in (2, 4, 8):
        run_cycle(substeps=sub)  # warm
        w, rf = run_cycle(substeps=sub)
        fine[sub] = (w, extension_error(rf.time, rf.true["x"], ref.time, ref.true["x"], stroke))
        print(f"  kernel with {sub} sub-steps: {w:.3f} s, max |dx| {fine[sub][1] * 1e3:.3f} mm")

    plant = Plant(load_preset("paper-dn20"), supply_pressure=SUPPLY)
    inputs = {"prm": plant.prm[0], "t": np.r_[0.0, r.time], "s1": np.r_[0.0, r.true["spool_c1"]],
              "s2": np.r_[0.0, r.true["spool_c2"]], "y0": plant.state[0].copy()}
    ivp_wall, sol = run_solve_ivp(inputs)
    if sol.success:
        x_ivp = sol.y[14, 1:]
        err_ivp = extension_error(sol.t[1:], x_ivp, ref.time, ref.true["x"], stroke)
        dt_ivp = abs(extension_time(sol.t[1:], x_ivp, stroke) - t_ref)
        print(f"solve_ivp BDF rtol 1e-6: {ivp_wall:.2f} s ({sol.nfev} evaluations) -> kernel "
              f"{ivp_wall / cycle_wall:.0f}x faster")
        print(f"  solve_ivp error vs reference: max |dx| {err_ivp * 1e3:.3f} mm, extension time {dt_ivp * 1e3:.2f} ms")
        equal = [s for s, (_, e) in sorted(fine.items()) if e <= err_ivp]
        if equal:
            w_eq = fine[equal[0]][0]
            print(f"  at equal accuracy ({equal[0]} sub-steps, {fine[equal[0]][1] * 1e3:.3f} mm): kernel "
                  f"{ivp_wall / w_eq:.0f}x faster")
    else:
        err_ivp = dt_ivp = float("nan")
        print(f"solve_ivp BDF failed after {ivp_wall:.1f} s: {sol.message}")

    step_wall = step_api()
    print(f"the step API (a closed loop's plant), 24 circuits: {step_wall * 1e6:.0f} us per step, median of 3")

    batch_wall = batch(args.batch)
    print(f"{args.batch} circuits x 20 s on one core: {batch_wall:.1f} s "
          f"({batch_wall / args.batch * 1e3:.0f} ms per circuit)")
    figures = {
        "cycle_wall_s": cycle_wall,
        "realtime_factor": duration / cycle_wall,
        "solve_ivp_wall_s": ivp_wall,
        "speedup_vs_solve_ivp": ivp_wall / cycle_wall,
        "cycle_error": {"max_dx_mm": err_kernel * 1e3, "extension_time_ms": dt_kernel * 1e3},
        "substeps": {str(k): {"wall_s": w, "max_dx_mm": e * 1e3} for k, (w, e) in fine.items()},
        "solve_ivp_error": {"max_dx_mm": err_ivp * 1e3, "extension_time_ms": dt_ivp * 1e3},
        "step_api_24_circuits_us": step_wall * 1e6,
        "batch_1500_wall_s" if args.batch == 1500 else f"batch_{args.batch}_wall_s": batch_wall,
    }
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2))
    return figures


if __name__ == "__main__":
    main()

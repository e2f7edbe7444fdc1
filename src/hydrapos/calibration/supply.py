"""The supply relation: the drop from the supply pressure seen at rest to p_in, against the
flow the cylinder draws — a second flow relation that does not depend on the load.

While a cylinder moves, the inlet pressure falls below its hold level by

    d = p_hold − p_in = a·Q + b·Q·|Q|,

Q the flow into the filling chamber. The linear term is the pump's relief characteristic
(the relief passes the pump flow the cylinder does not take, and its override makes the
pressure fall in proportion to what the cylinder takes); the quadratic term is the supply
line and the valve's P edge ahead of the sensor (turbulent). Both are the same for extension
and retraction, and neither sees the load: the estimator uses this relation to estimate the
load as a move goes (``estimation/kernel.py``).

The flows are volumes at the fluid's reference density, and the supply line carries the fluid
at about p_in, denser than in the filling chamber: mass is conserved, so the line's flow is the
piston's A·v times ρ(p_chamber)/ρ_ref. The entrained air's part of that is nearly the same in
both directions (compressed by the first MPa) and goes into a and b; the liquid's part, p_ch/E,
is not: a retraction's rod chamber runs at about 0.87 p_in, an extension's rod-less chamber at
about 0.16 p_in (the DN20 preset's steady solution), so at 30 MPa a retraction's line flow
exceeds its piston flow by 1.3 % and an extension's by 0.25 %, and one relation for both
directions read a retraction's load 10-15 kN high there. So Q above is the line's flow,
Q_line = Q_piston·(1 + g_d·p_in), with g_d = β_d/E, β_d the inlet chamber's share of p_in in the
circuit's steady solution (``line_factors``; measured on the simulator, the supply flow exceeds
A·v by 0.5-0.7 % extending and 0.7-1.8 % retracting at 5-31 MPa, docs/estimation-log.md).

Assumptions, named: the supply pressure at rest just before a move is the one during it
apart from what this cylinder draws (no other consumer on the line moves at the same time,
the pump delivers more than the cylinder takes so its relief stays open); a cylinder that
takes the whole pump flow collapses the supply and the relation no longer holds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares, nnls

from hydrapos.calibration.model import CalibrationError


@dataclass(frozen=True)
class SupplyModel:
    """d = a·Q + b·Q·|Q| (SI: a in Pa·s/m³, b in Pa·s²/m⁶), with standard errors."""

    a: float
    b: float
    a_sigma: float = 0.0
    b_sigma: float = 0.0
    n_points: int = 0
    rms_error_pct: float = float("nan")
    #: the scatter of the drops about the fit, split as sqrt(drop_sigma² + (rel_sigma·d)²):
    #: an absolute part (the hold level's noise, Pa) and a relative one (NaN: not fitted)
    drop_sigma: float = float("nan")
    rel_sigma: float = float("nan")
    #: the line's flow per piston flow, 1 + g·p_in, per direction [1/Pa] (``line_factors``)
    g_extend: float = 0.0
    g_retract: float = 0.0

    def line_factor(self, direction, p_in):
        """Q_line / Q_piston at inlet pressure ``p_in`` [Pa] for ``direction`` (+1/−1 or a name)."""
        extending = direction in (1, "extend") if not isinstance(direction, np.ndarray) else direction > 0
        return 1.0 + np.where(extending, self.g_extend, self.g_retract) * np.asarray(p_in, dtype=float)

    def drop(self, flow):
        """Supply drop [Pa] at inflow ``flow`` [m³/s]."""
        q = np.asarray(flow, dtype=float)
        return self.a * q + self.b * q * np.abs(q)

    def flow(self, drop):
        """Inflow [m³/s] at supply drop ``drop`` [Pa] (0 for no drop)."""
        d = np.maximum(np.asarray(drop, dtype=float), 0.0)
        if self.b <= 0.0:
            return d / self.a
        return 2.0 * d / (self.a + np.sqrt(self.a * self.a + 4.0 * self.b * d))  # the root, written stably

    def to_table(self) -> dict:
        return {"form": "p_hold - p_in = a*Q + b*Q*|Q|, SI", "a_si": self.a, "b_si": self.b,
                "a_sigma_si": self.a_sigma, "b_sigma_si": self.b_sigma, "n_points": self.n_points,
                "rms_error_pct": self.rms_error_pct, "drop_sigma_kpa": self.drop_sigma / 1e3,
                "rel_sigma_pct": 100.0 * self.rel_sigma, "g_extend_pct_per_mpa": 1e8 * self.g_extend,
                "g_retract_pct_per_mpa": 1e8 * self.g_retract}

    @classmethod
    def from_table(cls, t: dict, where: str) -> "SupplyModel":
        try:
            m = cls(float(t["a_si"]), float(t["b_si"]), float(t.get("a_sigma_si", 0.0)),
                    float(t.get("b_sigma_si", 0.0)), int(t.get("n_points", 0)),
                    float(t.get("rms_error_pct", "nan")), float(t.get("drop_sigma_kpa", "nan")) * 1e3,
                    float(t.get("rel_sigma_pct", "nan")) / 100.0, float(t.get("g_extend_pct_per_mpa", 0.0)) / 1e8,
                    float(t.get("g_retract_pct_per_mpa", 0.0)) / 1e8)
        except KeyError as e:
            raise CalibrationError(f"{where}: [supply]: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{where}: [supply]: {e}") from None
        if not (m.a >= 0 and m.b >= 0 and m.a + m.b > 0):
            raise CalibrationError(f"{where}: [supply]: a and b must be >= 0 and not both 0")
        return m


def line_factors(circuit) -> tuple[float, float]:
    """(g_extend, g_retract) [1/Pa]: the inlet chamber's pressure as a share of p_in in the
    circuit's steady solution (``chamber.shares``), over the fluid's bulk modulus: the liquid's
    compression from the line to the piston (module docstring)."""
    from hydrapos.calibration.chamber import shares

    return tuple(share / circuit.fluid.bulk_modulus for share in shares(circuit))


def describe_supply(m: SupplyModel) -> str:
    """One line for people: the relation and its drop at two flows, in engineering units."""
    at = ", ".join(f"{m.drop(q / 60000) / 1e6:.3f} MPa at {q:g} L/min" for q in (100.0, 300.0))
    return (f"supply relation p_hold - p_in = a*Q + b*Q*|Q| from {m.n_points} moves: {at} "
            f"(rms {m.rms_error_pct:.2f} %)")


def _standard_errors(jac: np.ndarray, resid: np.ndarray) -> tuple[float, float]:
    dof = len(resid) - 2
    if dof <= 0:
        return math.nan, math.nan
    try:
        cov = np.linalg.inv(jac.T @ jac) * float(resid @ resid) / dof
    except np.linalg.LinAlgError:
        return math.nan, math.nan
    return float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1]))


def _error_model(resid, d) -> tuple[float, float]:
    """The residuals' size against the drop, r² = σ_abs² + σ_rel²·d² (non-negative least
    squares on the squared residuals): (σ_abs [Pa], σ_rel)."""
    (var_abs, var_rel), _ = nnls(np.column_stack([np.ones(len(d)), d * d]), resid**2)
    return float(np.sqrt(var_abs)), float(np.sqrt(var_rel))


def fit_supply_points(drop, flow, iterations: int = 3, p_in=None, direction=None,
                      g: tuple[float, float] = (0.0, 0.0)) -> SupplyModel:
    """Fit a, b (both >= 0) from steady (drop [Pa], inflow [m³/s]) pairs, by weighted least
    squares on the drop: first relative to itself (every pressure weighs alike), then weighed
    by the scatter the residuals show, σ² = σ_abs² + σ_rel²·d², re-estimated ``iterations``
    times. The absolute part is mostly the hold level's noise (a mean of 0.5 s of samples at
    rest: 3 kPa at Table 2's 0.1 MPa), which is 10 % of DN10's smallest drops and 0.2 % of its
    largest: weighing every point alike would let the noisiest decide the relation at small
    flows. Over ten simulated calibrations the weighted fit errs less at the smallest flows:
    from sensor logs at DN20's retraction flows about half as much (0.6 against 1.4 kPa rms at
    51 L/min), on DN10 10-20 % less; from the closures 1.5 against 1.9 kPa (DN20, 50 L/min) and
    1.0 against 1.3 (DN10, 13 L/min), though slightly more at DN10's middle flows (1.9 against
    1.7 kPa at 38 L/min) and not on every single calibration."""
    d, q = np.asarray(drop, dtype=float), np.asarray(flow, dtype=float)
    if p_in is not None:  # piston flows -> the line's (``g`` per direction, +1 / -1 or names)
        line = SupplyModel(1.0, 0.0, g_extend=g[0], g_retract=g[1])
        dirs = np.array([1 if v in (1, "extend") else -1 for v in np.asarray(direction).tolist()])
        q = q * line.line_factor(dirs, p_in)
    ok = np.isfinite(d) & np.isfinite(q) & (q > 0) & (d > 0)
    if ok.sum() < 2:
        raise CalibrationError(f"the supply relation needs at least 2 moves with a supply drop, got {ok.sum()}")
    d, q = d[ok], q[ok]
    basis = np.column_stack([q, q * q])
    sigma = d  # relative to itself first
    theta = np.linalg.lstsq(basis / sigma[:, None], np.ones(len(d)), rcond=None)[0].clip(0)
    for k in range(iterations + 1):
        w = basis / sigma[:, None]
        res = least_squares(lambda th: w @ th - d / sigma, x0=theta, bounds=([0.0, 0.0], [np.inf, np.inf]))
        theta = res.x
        s_abs, s_rel = _error_model(basis @ theta - d, d)
        if k == iterations or not s_abs + s_rel > 0:  # exact data: nothing to weigh by
            break
        sigma = np.sqrt(max(s_abs, 1.0) ** 2 + (s_rel * d) ** 2)
    a, b = (float(v) for v in theta)
    sa, sb = _standard_errors(w, res.fun)
    rel = (basis @ theta) / d - 1.0
    return SupplyModel(a, b, sa, sb, int(ok.sum()), 100.0 * float(np.sqrt(np.mean(rel**2))), s_abs, s_rel, *g)


def fit_supply_strokes(strokes, volumes, g: tuple[float, float] = (0.0, 0.0)) -> SupplyModel:
    """Fit a, b from full strokes (no displacement sensor): over each stroke the piston flow the
    supply drop implies must add up to the stroke's known volume, ∫Q(p_hold − p_in)/(1 + g·p_in)dt = V."""
    strokes, volumes = list(strokes), np.asarray(volumes, dtype=float)
    if len(strokes) < 2:
        raise CalibrationError(f"the supply relation needs at least 2 full strokes, got {len(strokes)}")
    drops = [np.maximum(s.p_hold - s.p_in, 0.0) for s in strokes]
    line = SupplyModel(1.0, 0.0, g_extend=g[0], g_retract=g[1])
    dts = [s.dt / line.line_factor(s.direction, s.p_in) for s in strokes]

    def residual(theta):
        m = SupplyModel(math.exp(theta[0]), math.exp(theta[1]))
        return np.array([np.nansum(m.flow(d) * dt) for d, dt in zip(drops, dts)]) / volumes - 1.0

    # a start from the mean level of each stroke: d = a·Q alone, then b alone
    q_mean = volumes / np.array([s.dt.sum() for s in strokes])
    d_mean = np.array([np.nanmedian(d) for d in drops])
    a0 = float(np.median(d_mean / q_mean))
    res = least_squares(residual, [math.log(0.5 * a0), math.log(0.5 * a0 / float(np.median(q_mean)))])
    a, b = math.exp(res.x[0]), math.exp(res.x[1])
    jac = res.jac / np.array([a, b])  # d/d(log a) -> d/da
    sa, sb = _standard_errors(jac, res.fun)
    return SupplyModel(a, b, sa, sb, len(strokes), 100.0 * float(np.sqrt(np.mean(res.fun**2))), g_extend=g[0],
                       g_retract=g[1])

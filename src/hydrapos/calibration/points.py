"""Calibration from steady operating points (shared/DATA.md §2).

For each pipe layout and direction: fit the flow model of :mod:`hydrapos.calibration.model`
to the measured flows by least squares on the *relative* error (what Eq. 32 reports), choose
its form by leave-one-out cross-validation (not by in-sample fit), and report per point the
measured and fitted flow, the paper's relative error δ = |Q_n − Q_s|/Q_s (Eq. 32) and the
leave-one-out error. Parameter uncertainties are the standard errors of the fit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from hydrapos.calibration.model import Calibration, CalibrationError, FlowModel
from hydrapos.calibration.chamber import compression_settings
from hydrapos.calibration.supply import describe_supply, fit_supply_points, line_factors
from hydrapos.io.tables import Points
from hydrapos.params import Circuit

#: form -> (free exponent?, fewest points it needs)
FORMS = {"orifice": (False, 3), "power": (True, 4)}


def _areas(circuit: Circuit, direction: str) -> tuple[float, float]:
    a2, a1 = circuit.cylinder.area_rodless, circuit.cylinder.area_rod
    return (a2, a1) if direction == "extend" else (a1, a2)


def fit_form(form: str, pipe: str, direction: str, areas, p_in, p_out, load, flow) -> FlowModel:
    """Least-squares fit of one form to points (SI arrays) -> a :class:`FlowModel`."""
    free_n, _ = FORMS[form]
    a_in, a_out = areas
    sign = 1.0 if direction == "extend" else -1.0
    drive = a_in * p_in - a_out * p_out - sign * load  # before the opposing force F
    f_max = float(np.min(drive))
    if f_max <= 0:
        raise CalibrationError(f"{pipe} {direction}: a point's pressures cannot move the piston at all")
    scale_f = f_max  # N: F is fitted as a fraction of the smallest driving force

    def unpack(theta):
        k = np.exp(theta[0])
        force = theta[1] * scale_f
        n = theta[2] if free_n else 0.5
        return k, force, n

    def residual(theta):
        k, force, n = unpack(theta)
        q = k * np.maximum(drive - force, 1e-9 * scale_f) ** n
        return q / flow - 1.0

    n0 = 0.5
    k0 = float(np.median(flow / drive**n0))
    theta0 = [np.log(k0), 0.0] + ([n0] if free_n else [])
    lower = [-np.inf, -1.0] + ([0.2] if free_n else [])
    upper = [np.inf, 0.99] + ([1.0] if free_n else [])
    res = least_squares(residual, theta0, bounds=(lower, upper), x_scale="jac")
    k, force, n = unpack(res.x)
    m, p = len(flow), len(res.x)
    sigma = np.full(p, np.nan)
    if m > p:
        s2 = float(res.fun @ res.fun) / (m - p)
        try:
            cov = np.linalg.inv(res.jac.T @ res.jac) * s2
            sigma = np.sqrt(np.diag(cov))
        except np.linalg.LinAlgError:
            pass
    return FlowModel(pipe=pipe, direction=direction, form=form, area_in=a_in, area_out=a_out, k=k, force=force,
                     exponent=n, k_sigma=k * sigma[0], force_sigma=sigma[1] * scale_f,
                     exponent_sigma=sigma[2] if free_n else 0.0, n_points=m,
                     rms_error_pct=100.0 * float(np.sqrt(np.mean(res.fun**2))))


def loo_errors(form: str, pipe: str, direction: str, areas, p_in, p_out, load, flow) -> np.ndarray:
    """Relative error (Eq. 32, signed) of each point predicted by a fit without it."""
    out = np.empty(len(flow))
    for i in range(len(flow)):
        keep = np.arange(len(flow)) != i
        m = fit_form(form, pipe, direction, areas, p_in[keep], p_out[keep], load[keep], flow[keep])
        out[i] = float(m.flow(p_in[i], p_out[i], load[i])) / flow[i] - 1.0
    return out


@dataclass
class PointFit:
    """The calibration and its per-point table, in input order."""

    calibration: Calibration
    rows: list[dict]


def calibrate_points(points: Points, circuit: Circuit) -> PointFit:
    """Fit every (pipe, direction) group of ``points``; cylinder areas from ``circuit``."""
    models: dict[tuple[str, str], FlowModel] = {}
    fitted = np.full(len(points), np.nan)
    loo = np.full(len(points), np.nan)
    for key in dict.fromkeys(zip(points.pipe, points.direction)):
        pipe, direction = key
        sel = (points.pipe == pipe) & (points.direction == direction)
        args = (pipe, direction, _areas(circuit, direction), points.p_in[sel], points.p_out[sel], points.load[sel],
                points.flow[sel])
        usable = [f for f, (_, need) in FORMS.items() if sel.sum() >= need]
        if not usable:
            raise CalibrationError(f"{points.path}: {pipe} {direction} has {sel.sum()} points; a fit needs at least "
                                   f"{min(need for _, need in FORMS.values())}")
        scores = {}
        for form in usable:
            errors = loo_errors(form, *args)
            scores[form] = (float(np.sqrt(np.mean(errors**2))), errors)
        best = min(scores, key=lambda f: scores[f][0])
        model = replace(fit_form(best, *args), loo_rms_error_pct=100.0 * scores[best][0])
        models[key] = model
        fitted[sel] = model.flow(points.p_in[sel], points.p_out[sel], points.load[sel])
        loo[sel] = scores[best][1]
    rows = []
    for i in range(len(points)):
        rows.append({
            "pipe": str(points.pipe[i]),
            "direction": str(points.direction[i]),
            "p_in_mpa": float(points.p_in[i] / 1e6),
            "p_out_mpa": float(points.p_out[i] / 1e6),
            "flow_lpm": float(points.flow[i] * 60000),
            "fitted_lpm": float(fitted[i] * 60000),
            "error_pct": float(100.0 * abs(fitted[i] - points.flow[i]) / points.flow[i]),  # Eq. (32)
            "loo_error_pct": float(100.0 * abs(loo[i])),
        })
    supply = None
    if points.supply_drop is not None and np.isfinite(points.supply_drop).sum() >= 2:
        supply = fit_supply_points(points.supply_drop, points.flow, p_in=points.p_in, direction=points.direction,
                                   g=line_factors(circuit))
    return PointFit(Calibration(models, source=str(points.path), delays=compression_settings(circuit), supply=supply),
                    rows)


def format_table(fit: PointFit) -> str:
    """The per-point table (the paper's Table 8, with the leave-one-out error beside it)."""
    head = (f"{'pipe':6s} {'direction':9s} {'p_in':>6s} {'p_out':>6s} {'measured':>9s} {'fitted':>9s} "
            f"{'error':>7s} {'LOO':>7s}\n{'':6s} {'':9s} {'MPa':>6s} {'MPa':>6s} {'L/min':>9s} {'L/min':>9s} "
            f"{'%':>7s} {'%':>7s}")
    lines = [head]
    for r in fit.rows:
        lines.append(f"{r['pipe']:6s} {r['direction']:9s} {r['p_in_mpa']:6.2f} {r['p_out_mpa']:6.2f} "
                     f"{r['flow_lpm']:9.2f} {r['fitted_lpm']:9.2f} {r['error_pct']:7.2f} {r['loo_error_pct']:7.2f}")
    lines.append("")
    lines.append("model per pipe and direction: Q = k*max(A_in*p_in - A_out*p_out - F, 0)^n  (+/- one standard error)")
    for m in fit.calibration.models.values():
        lines.append(f"  {m.pipe:6s} {m.direction:8s} {m.form:8s} F = {m.force / 1e3:7.2f} +/- {m.force_sigma / 1e3:.2f} kN"
                     f"  n = {m.exponent:.4f} +/- {m.exponent_sigma:.4f}  rms {m.rms_error_pct:.2f} %  "
                     f"LOO rms {m.loo_rms_error_pct:.2f} %")
    if fit.calibration.supply is not None:
        lines.append(describe_supply(fit.calibration.supply))
    return "\n".join(lines)


def write_report(fit: PointFit, out) -> list:
    """The table as CSV and a measured-against-fitted figure (the paper's Fig. 13) in ``out``."""
    from pathlib import Path

    import pandas as pd

    from hydrapos.report.figures import pyplot, save

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = pd.DataFrame(fit.rows)
    csv = out / "points_fit.csv"
    table.to_csv(csv, index=False, float_format="%.4f")
    fig, ax = pyplot().subplots(1, 2, figsize=(12, 5))
    for (pipe, direction), sub in table.groupby(["pipe", "direction"], sort=False):
        ax[0].plot(sub["flow_lpm"], sub["fitted_lpm"], "o", label=f"{pipe} {direction}")
        ax[1].plot(sub["p_in_mpa"], sub["error_pct"], "o-", label=f"{pipe} {direction} fit")
        ax[1].plot(sub["p_in_mpa"], sub["loo_error_pct"], "x--", label=f"{pipe} {direction} leave-one-out")
    lim = [0, max(table["flow_lpm"].max(), table["fitted_lpm"].max()) * 1.05]
    ax[0].plot(lim, lim, "k-", lw=0.8)
    ax[0].set_xlabel("measured flow [L/min]")
    ax[0].set_ylabel("fitted flow [L/min]")
    ax[1].set_xlabel("p_in [MPa]")
    ax[1].set_ylabel("relative error, Eq. (32) [%]")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.suptitle("calibration from operating points")
    return [csv, save(fig, out / "points_fit.png")]

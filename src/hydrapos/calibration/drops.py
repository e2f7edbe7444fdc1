"""Calibration from component pressure drops (shared/DATA.md §3; the paper's Figs. 9–10).

Each component of the path passes the system flow, so its flow coefficient follows from its
drop against flow by the orifice law, Eq. (3): Q = k_i·√Δp_i. The paper plots Q against √Δp
and finds straight lines; hydrapos fits both the line through the origin (k_i, the orifice)
and a free line Q = a·√Δp + b (b ≠ 0 shows a cracking pressure or a flow-dependent
loss such as a pipe's), with R². The components in series combine by Eqs. (11)/(14):
1/k² = Σ 1/k_i², per side of the cylinder when the names say which (``*_in``, ``*_out``,
as bench-sweep writes them), since the two sides pass different flows.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hydrapos.io.tables import DIRECTIONS, DataError, _frame, _numeric, _warn_extra
from hydrapos.physics.series import series_k
from hydrapos.units import to_si


@dataclass
class Drops:
    """Component drops (DATA.md §3) in SI, in file order."""

    path: Path
    pipe: np.ndarray
    direction: np.ndarray
    p_sys: np.ndarray
    flow: np.ndarray
    drops: dict[str, np.ndarray]  # component -> Δp [Pa]


def read_drops(path: str | Path) -> Drops:
    """Read and validate a component-drop table (CSV or Parquet)."""
    path = Path(path)
    df = _frame(path)
    if len(df) == 0:
        raise DataError(f"{path}: the file has a header but no rows")
    for col in ("pipe", "direction", "p_sys_mpa", "flow_lpm"):
        if col not in df.columns:
            raise DataError(f"{path}: missing required column {col!r} "
                            "(required: pipe, direction, p_sys_mpa, flow_lpm and dp_<component>_mpa columns)")
    comps = [c for c in df.columns if c.startswith("dp_") and c.endswith("_mpa")]
    if not comps:
        raise DataError(f"{path}: no dp_<component>_mpa column")
    _warn_extra(path, df.columns, {"pipe", "direction", "p_sys_mpa", "flow_lpm", *comps})
    direction = df["direction"].astype(str).str.strip().str.lower().to_numpy()
    for i, d in enumerate(direction):
        if d not in DIRECTIONS:
            raise DataError(f"{path}: row {i + 2}, column direction: {df['direction'].iloc[i]!r} is not extend or retract")
    flow = _numeric(path, df, "flow_lpm", allow_missing=False)
    for i in np.flatnonzero(flow <= 0):
        raise DataError(f"{path}: row {i + 2}, column flow_lpm: {flow[i]:g} must be > 0")
    drops = {}
    for c in comps:
        v = _numeric(path, df, c, allow_missing=False)
        for i in np.flatnonzero(v < 0):
            raise DataError(f"{path}: row {i + 2}, column {c}: {v[i]:g} is a negative pressure drop")
        drops[c[3:-4]] = to_si(v, "mpa")
    return Drops(path, df["pipe"].astype(str).str.strip().to_numpy(), direction,
                 to_si(_numeric(path, df, "p_sys_mpa", allow_missing=False), "mpa"), to_si(flow, "lpm"), drops)


def fit_drops(drops: Drops) -> list[dict]:
    """Per pipe, direction and component: k through the origin, the free line, R²; and the
    series combination of the components (Eqs. 11, 14). Engineering units."""
    unit_k = to_si(1.0, "lpm_sqrtmpa")
    rows = []
    for pipe, direction in dict.fromkeys(zip(drops.pipe, drops.direction)):
        sel = (drops.pipe == pipe) & (drops.direction == direction)
        q = drops.flow[sel]
        ks = []
        for name, dp in drops.drops.items():
            root = np.sqrt(dp[sel])
            k0 = float(np.sum(q * root) / np.sum(root * root))  # least squares through the origin
            a, b = np.polyfit(root, q, 1) if sel.sum() >= 2 else (k0, 0.0)
            fit = a * root + b
            r2 = 1.0 - float(np.sum((q - fit) ** 2) / max(np.sum((q - q.mean()) ** 2), 1e-300))
            ks.append(k0)
            rows.append({"pipe": pipe, "direction": direction, "component": name, "n_points": int(sel.sum()),
                         "k_lpm_sqrtmpa": k0 / unit_k, "slope_lpm_sqrtmpa": float(a) / unit_k,
                         "intercept_lpm": float(b) * 60000, "r2": r2})
        # components passing the same flow combine in series; names ending in _in and _out
        # (the bench's sides of the cylinder) combine per side
        names = list(drops.drops)
        sides = {"in": [k for n, k in zip(names, ks) if n.endswith("_in")],
                 "out": [k for n, k in zip(names, ks) if n.endswith("_out")]}
        groups = {f"{side} side in series (Eqs. 11, 14)": g for side, g in sides.items() if g}
        if not groups or sum(len(g) for g in groups.values()) < len(ks):
            groups = {"all in series (Eqs. 11, 14)": ks}
        for label, group in groups.items():
            rows.append({"pipe": pipe, "direction": direction, "component": label, "n_points": int(sel.sum()),
                         "k_lpm_sqrtmpa": float(series_k(*group)) / unit_k, "slope_lpm_sqrtmpa": float("nan"),
                         "intercept_lpm": float("nan"), "r2": float("nan")})
    return rows


def format_drops(rows: list[dict]) -> str:
    lines = [f"{'pipe':6s} {'direction':9s} {'component':30s} {'k':>9s} {'slope':>9s} {'intercept':>10s} {'R2':>7s}",
             f"{'':6s} {'':9s} {'':30s} {'(L/min)/sqrt(MPa)':>19s} {'L/min':>10s}"]
    for r in rows:
        lines.append(f"{r['pipe']:6s} {r['direction']:9s} {r['component']:30s} {r['k_lpm_sqrtmpa']:9.2f} "
                     f"{r['slope_lpm_sqrtmpa']:9.2f} {r['intercept_lpm']:10.2f} {r['r2']:7.4f}")
    return "\n".join(lines)

"""Readers for the measurement files of shared/DATA.md, with validation.

Every problem is one line naming the file and, where it applies, the row (as a spreadsheet
shows it: the header is row 1) and the column. Data is never dropped, reordered or invented:
a missing sample (an empty cell or NaN) stays NaN for the estimator to flag; what cannot be
read is an error; columns beyond the schema are reported as a warning and ignored.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hydrapos.errors import HydraposError
from hydrapos.units import to_si


class DataError(HydraposError, ValueError):
    """A measurement file cannot be used: the message names file, row and column."""


class ExtraColumnsWarning(UserWarning):
    """A file has columns the schema does not know; they are ignored."""


#: shared/DATA.md §1: column -> (unit suffix, required)
LOG_SCHEMA = {
    "time_s": ("s", True),
    "valve_cmd": ("1", True),
    "p_in_mpa": ("mpa", True),
    "p_out_mpa": ("mpa", True),
    "p_c1_mpa": ("mpa", False),
    "p_c2_mpa": ("mpa", False),
    "p_rod_mpa": ("mpa", False),
    "p_rodless_mpa": ("mpa", False),
    "flow_lpm": ("lpm", False),
    "x_mm": ("mm", False),
}
#: shared/DATA.md §2
POINTS_NUMERIC = {"p_in_mpa": "mpa", "p_out_mpa": "mpa", "flow_lpm": "lpm", "load_kn": "kn"}
DIRECTIONS = ("extend", "retract")


def _frame(path: Path):
    """A file as a DataFrame of strings (nothing converted yet), CSV or Parquet."""
    import pandas as pd

    if not path.is_file():
        raise DataError(f"{path}: no such file")
    if path.suffix.lower() == ".parquet":
        try:
            return pd.read_parquet(path).reset_index(drop=True)  # rows by position, as in a CSV
        except Exception as e:  # pyarrow raises several kinds for a bad file
            raise DataError(f"{path}: not a readable Parquet file ({type(e).__name__}: {e})") from None
    try:
        return pd.read_csv(path, dtype=str, keep_default_na=False, skipinitialspace=True)
    except pd.errors.EmptyDataError:
        raise DataError(f"{path}: the file is empty (no header row)") from None
    except (pd.errors.ParserError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: not a readable CSV file ({e})".replace("\n", " ")) from None


def _numeric(path: Path, df, column: str, *, allow_missing: bool) -> np.ndarray:
    """A column as floats; text is an error naming its row (the file's: ``df``'s index is the
    row's position in the file, kept when rows of one cylinder are taken); empty cells become NaN."""
    import pandas as pd

    raw = df[column]
    if pd.api.types.is_numeric_dtype(raw):
        values = raw.to_numpy(dtype=float)
    else:
        text = raw.astype(str).str.strip()
        empty = text.isin(["", "nan", "NaN", "NA"])
        values = pd.to_numeric(text.where(~empty, None), errors="coerce").to_numpy(dtype=float)
        bad = np.flatnonzero(np.isnan(values) & ~empty.to_numpy())
        if bad.size:
            i = bad[0]
            raise DataError(f"{path}: row {df.index[i] + 2}, column {column}: {raw.iloc[i]!r} is not a number")
    if not allow_missing:
        missing = np.flatnonzero(~np.isfinite(values))
        if missing.size:
            i = missing[0]
            what = "a value is required here" if np.isnan(values[i]) else f"{values[i]:g} is not a finite number"
            raise DataError(f"{path}: row {df.index[i] + 2}, column {column}: {what}")
    return values


def _split_unit(name: str) -> tuple[str, str]:
    """``q_rod_lpm`` -> (``q_rod``, ``lpm``); a name without a known unit suffix is unitless."""
    for suffix in ("mm_s", "mpa", "lpm", "mm", "kn"):
        if name.endswith("_" + suffix):
            return name[: -len(suffix) - 1], suffix
    return name, "1"


def _warn_extra(path: Path, columns, known) -> list[str]:
    extra = [c for c in columns if c not in known]
    if extra:
        warnings.warn(f"{path}: ignoring columns not in the schema: {', '.join(extra)}", ExtraColumnsWarning,
                      stacklevel=3)
    return extra


@dataclass
class Log:
    """A bench or field log (DATA.md §1) in SI: ``time`` [s], ``valve_cmd`` (−1/0/+1) and
    ``channels`` (``p_in``, ``p_out``, and whichever of ``p_c1``, ``p_c2``, ``p_rod``,
    ``p_rodless``, ``flow``, ``x`` the file has), all of one length, in file order; from a
    file of several cylinders, one of them (``cylinder``), and ``rows``, the file's data rows
    (from 0) its samples came from, to write results back in the file's order."""

    path: Path
    time: np.ndarray
    valve_cmd: np.ndarray
    channels: dict[str, np.ndarray]
    truth: dict[str, np.ndarray] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)
    cylinder: str | None = None
    rows: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.time)

    @property
    def name(self) -> str:
        """The file, and the cylinder where the file holds several: how messages name the log."""
        return str(self.path) if self.cylinder is None else f"{self.path} (cylinder {self.cylinder})"

    @property
    def sample_rate(self) -> float:
        """The metadata's ``sample_rate_hz``, else from the median time step, to 9 digits (a 2 kHz
        log's steps in floating point give 1999.9999999..., and counts of samples taken from the
        rate would come out one short)."""
        rate = self.metadata.get("sample_rate_hz")
        return float(rate) if rate else float(f"{1.0 / np.median(np.diff(self.time)):.9g}")


def read_log(path: str | Path, cylinder: str | None = None) -> Log:
    """Read and validate a log (CSV or Parquet). ``true_*`` columns (a simulator's truth)
    are kept apart in ``truth``; with a ``cylinder`` column, ``cylinder`` picks one (a file
    of several needs it: :func:`read_logs` reads them all)."""
    path = Path(path)
    df, names = _log_frame(path)
    if cylinder is None and len(names) > 1:
        raise DataError(f"{path}: holds cylinders {', '.join(names)}; choose one")
    if cylinder is not None and cylinder not in names:
        raise DataError(f"{path}: no cylinder {cylinder!r} " + (f"(has: {', '.join(names)})" if names else
                                                                 "(no cylinder column: the file is one cylinder's log)"))
    return _log(path, df, cylinder if cylinder is not None else (names[0] if names else None), _metadata(path))


def read_logs(path: str | Path) -> list[Log]:
    """Every cylinder of a log file (DATA.md §1: one with a ``cylinder`` column holds several),
    each validated as :func:`read_log` does, in the order they first appear; a file without
    the column is one log."""
    path = Path(path)
    df, names = _log_frame(path)
    meta = _metadata(path)
    return [_log(path, df, name, meta) for name in names] if names else [_log(path, df, None, meta)]


def _log_frame(path: Path):
    """The file's frame with its required columns checked, and its cylinders' names (none
    without a ``cylinder`` column); columns outside the schema are warned of once."""
    df = _frame(path)
    if len(df) == 0:
        raise DataError(f"{path}: the file has a header but no rows")
    missing = [c for c, (_, req) in LOG_SCHEMA.items() if req and c not in df.columns]
    if missing:
        raise DataError(f"{path}: missing required column {missing[0]!r} (required: time_s, valve_cmd, p_in_mpa, p_out_mpa)")
    _warn_extra(path, [c for c in df.columns if not c.startswith("true_")], set(LOG_SCHEMA) | {"cylinder"})
    names = list(dict.fromkeys(df["cylinder"].astype(str))) if "cylinder" in df.columns else []
    return df, names


def _metadata(path: Path) -> dict[str, Any]:
    """Parquet key-value metadata, or the ``.json`` beside a CSV (DATA.md §1)."""
    import json

    if path.suffix.lower() == ".parquet":
        from hydrapos.sim.result import read_metadata

        return read_metadata(path)
    if path.with_suffix(path.suffix + ".json").is_file():
        return json.loads(path.with_suffix(path.suffix + ".json").read_text())
    return {}


def _log(path: Path, df, cylinder: str | None, meta: dict[str, Any]) -> Log:
    """The rows of one cylinder (all rows for None) as a validated :class:`Log`; every error
    names the file's row."""
    if cylinder is not None:
        df = df[df["cylinder"].astype(str) == cylinder]
    rows = df.index.to_numpy()  # the file's data rows (from 0)
    time = _numeric(path, df, "time_s", allow_missing=False)
    steps = np.diff(time)
    bad = np.flatnonzero(steps <= 0)
    if bad.size:
        i = bad[0] + 1
        what = "repeats" if steps[bad[0]] == 0 else "goes back from"
        of = f" (cylinder {cylinder})" if cylinder is not None else ""
        raise DataError(f"{path}: row {rows[i] + 2}, column time_s: {time[i]:g} {what} the previous {time[i - 1]:g}"
                        f"{of}; time must strictly increase")
    cmd = _numeric(path, df, "valve_cmd", allow_missing=False)
    wrong = np.flatnonzero(~np.isin(cmd, (-1.0, 0.0, 1.0)))
    if wrong.size:
        i = wrong[0]
        raise DataError(f"{path}: row {rows[i] + 2}, column valve_cmd: {cmd[i]:g} is not -1, 0 or +1")
    channels = {}
    for col, (unit, _) in LOG_SCHEMA.items():
        if col in ("time_s", "valve_cmd") or col not in df.columns:
            continue
        channels[col.rsplit("_", 1)[0]] = to_si(_numeric(path, df, col, allow_missing=True), unit)
    truth = {}
    for col in df.columns:
        if col.startswith("true_"):
            name, unit = _split_unit(col[5:])
            truth[name] = to_si(_numeric(path, df, col, allow_missing=True), unit)
    return Log(path, time, cmd.astype(np.int8), channels, truth, meta, cylinder, rows)


@dataclass
class Points:
    """Steady operating points (DATA.md §2) in SI, in file order."""

    path: Path
    pipe: np.ndarray  # text
    direction: np.ndarray  # 'extend' / 'retract'
    p_in: np.ndarray
    p_out: np.ndarray
    flow: np.ndarray
    load: np.ndarray
    #: p_hold − p_in per point where known (from logs: the hold before each move), else None
    supply_drop: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.flow)


def read_points(path: str | Path) -> Points:
    """Read and validate an operating-point table (CSV or Parquet)."""
    path = Path(path)
    df = _frame(path)
    if len(df) == 0:
        raise DataError(f"{path}: the file has a header but no rows")
    for col in ("pipe", "direction", "p_in_mpa", "p_out_mpa", "flow_lpm"):
        if col not in df.columns:
            raise DataError(f"{path}: missing required column {col!r} "
                            "(required: pipe, direction, p_in_mpa, p_out_mpa, flow_lpm; optional load_kn)")
    _warn_extra(path, df.columns, {"pipe", "direction", *POINTS_NUMERIC})
    pipe = df["pipe"].astype(str).str.strip().to_numpy()
    for i, p in enumerate(pipe):
        if not p:
            raise DataError(f"{path}: row {i + 2}, column pipe: a pipe layout is required (e.g. DN20)")
    direction = df["direction"].astype(str).str.strip().str.lower().to_numpy()
    for i, d in enumerate(direction):
        if d not in DIRECTIONS:
            raise DataError(f"{path}: row {i + 2}, column direction: {df['direction'].iloc[i]!r} is not extend or retract")
    values = {col: _numeric(path, df, col, allow_missing=False) for col in POINTS_NUMERIC if col in df.columns}
    for i in np.flatnonzero(values["flow_lpm"] <= 0):
        raise DataError(f"{path}: row {i + 2}, column flow_lpm: {values['flow_lpm'][i]:g} must be > 0 (a steady stroke)")
    for i in np.flatnonzero(values["p_in_mpa"] <= values["p_out_mpa"]):
        raise DataError(f"{path}: row {i + 2}, column p_in_mpa: {values['p_in_mpa'][i]:g} must be above "
                        f"p_out_mpa {values['p_out_mpa'][i]:g}")
    load = values.get("load_kn", np.zeros(len(df)))
    return Points(path, pipe, direction, to_si(values["p_in_mpa"], "mpa"), to_si(values["p_out_mpa"], "mpa"),
                  to_si(values["flow_lpm"], "lpm"), to_si(load, "kn"))

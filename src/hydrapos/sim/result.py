"""Simulation results as labelled objects with units and metadata.

A :class:`SimResult` holds one circuit's run: true signals (SI) and the sensor log. It
writes the bench log format of shared/DATA.md §1 (engineering units in the column names)
to Parquet (with the metadata in the file) or CSV (with a ``.json`` beside it), and the
true signals alongside as ``true_*`` columns, so that estimators can be scored against
the plant.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from hydrapos.units import from_si

#: log column -> (key in measured, unit suffix) — shared/DATA.md §1
LOG_COLUMNS = {
    "p_in_mpa": ("p_in", "mpa"),
    "p_out_mpa": ("p_out", "mpa"),
    "p_c1_mpa": ("p_c1", "mpa"),
    "p_c2_mpa": ("p_c2", "mpa"),
    "p_rod_mpa": ("p_rod", "mpa"),
    "p_rodless_mpa": ("p_rodless", "mpa"),
    "flow_lpm": ("flow", "lpm"),
    "x_mm": ("x", "mm"),
}

#: true column -> (key in true, unit suffix)
TRUE_COLUMNS = {
    "true_x_mm": ("x", "mm"),
    "true_v_mm_s": ("v", "mm"),
    "true_q_rodless_lpm": ("q_check", "lpm"),
    "true_q_rod_lpm": ("q_rod_port", "lpm"),
    "true_q_return_valve_lpm": ("q_return_valve", "lpm"),
    "true_p_pump_mpa": ("p_pump", "mpa"),
    "true_p_in_mpa": ("p_in", "mpa"),
    "true_p_out_mpa": ("p_out", "mpa"),
    "true_p_rodless_mpa": ("p_rodless", "mpa"),
    "true_p_rod_mpa": ("p_rod", "mpa"),
    "true_p_c1_mpa": ("p_c1", "mpa"),
    "true_p_c2_mpa": ("p_c2", "mpa"),
    "true_q_relief_lpm": ("q_relief", "lpm"),
    "true_q_pump_lpm": ("q_pump", "lpm"),
    "true_spool_c1": ("spool_c1", "1"),
    "true_spool_c2": ("spool_c2", "1"),
    "true_f_ext_kn": ("f_ext", "kn"),
}


@dataclass
class SimResult:
    """One circuit's simulated run.

    Attributes
    ----------
    time : ndarray
        Sample times [s] (the end of each 0.5 ms step).
    valve_cmd : ndarray
        Valve command per sample (−1 retract, 0 hold, +1 extend).
    true : dict
        True signals, SI (states, branch flows, spools), 1-D arrays like ``time``.
    measured : dict
        Sensor readings, SI: ``p_in``, ``p_out``, ``p_c1``, ``p_c2``, ``p_rod``,
        ``p_rodless``, ``flow`` (the return flowmeter), ``x``.
    metadata : dict
        Sample rate, circuit, scenario, sensors, solver statistics, seed.
    """

    time: np.ndarray
    valve_cmd: np.ndarray
    true: dict[str, np.ndarray]
    measured: dict[str, np.ndarray]
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.time)

    def as_log(self, name: str = "simulated", displacement: bool = True):
        """The run as the estimator and calibration see a log (:class:`hydrapos.io.tables.Log`),
        with the sensor channels (without ``x`` unless ``displacement``) and the truth apart."""
        from pathlib import Path as _Path

        from hydrapos.io.tables import Log

        channels = {k: v for k, v in self.measured.items() if displacement or k != "x"}
        return Log(_Path(name), self.time, self.valve_cmd, channels, dict(self.true), dict(self.metadata))

    def to_dataframe(self, truth: bool = True):
        """The log as a pandas DataFrame in engineering units (DATA.md §1), with the true
        signals as ``true_*`` columns unless ``truth`` is False."""
        import pandas as pd

        cols: dict[str, np.ndarray] = {"time_s": self.time, "valve_cmd": self.valve_cmd.astype(np.int8)}
        for name, (key, unit) in LOG_COLUMNS.items():
            cols[name] = from_si(self.measured[key], unit)
        if truth:
            for name, (key, unit) in TRUE_COLUMNS.items():
                cols[name] = from_si(self.true[key], unit)
        if "cylinder" in self.metadata:
            cols["cylinder"] = np.full(len(self.time), str(self.metadata["cylinder"]))
        return pd.DataFrame(cols)

    def to_parquet(self, path: str | Path, truth: bool = True) -> Path:
        """Write the log as Parquet, with :attr:`metadata` as JSON under the key ``hydrapos``."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = pa.Table.from_pandas(self.to_dataframe(truth), preserve_index=False)
        meta = dict(table.schema.metadata or {})
        meta[b"hydrapos"] = json.dumps(self.metadata, default=_json_default).encode()
        path = Path(path)
        pq.write_table(table.replace_schema_metadata(meta), path)
        return path

    def to_csv(self, path: str | Path, truth: bool = True) -> Path:
        """Write the log as CSV and its metadata as ``<path>.json`` beside it."""
        path = Path(path)
        self.to_dataframe(truth).to_csv(path, index=False, float_format="%.6g")
        path.with_suffix(path.suffix + ".json").write_text(json.dumps(self.metadata, indent=2, default=_json_default))
        return path

    def plot(self, path: str | Path | None = None, title: str | None = None):
        """Displacement, flows and pressures against time; saved as PNG when ``path`` is given."""
        from hydrapos.report.figures import pyplot, save

        fig, ax = pyplot().subplots(3, 1, figsize=(9, 8), sharex=True)
        t = self.time
        ax[0].plot(t, self.measured["x"] * 1e3, lw=0.6, color="0.6", label="sensor")
        ax[0].plot(t, self.true["x"] * 1e3, lw=1.2, label="true")
        ax[0].set_ylabel("displacement [mm]")
        ax[1].plot(t, self.true["q_return_valve"] * 60000, lw=1.0, label="valve outlet (T port), true")
        ax[1].plot(t, self.measured["flow"] * 60000, lw=1.0, label="return flowmeter (1 s mean)")
        ax[1].plot(t, self.true["q_check"] * 60000, lw=0.8, label="into rod-less chamber")
        ax[1].set_ylabel("flow [L/min]")
        for key, label in (("p_in", "p_in"), ("p_rodless", "rod-less"), ("p_rod", "rod"), ("p_c1", "C1"), ("p_out", "p_out")):
            ax[2].plot(t, self.true[key] / 1e6, lw=0.9, label=label)
        ax[2].set_ylabel("pressure [MPa]")
        ax[2].set_xlabel("time [s]")
        for a in ax:
            a.grid(alpha=0.3)
            a.legend(fontsize=7, loc="best")
        fig.suptitle(title or self.metadata.get("title", "hydrapos simulation"))
        if path is not None:
            save(fig, path)
        else:
            fig.tight_layout()
        return fig


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The ``hydrapos`` metadata of a Parquet log written by :meth:`SimResult.to_parquet`."""
    import pyarrow.parquet as pq

    meta = pq.read_schema(path).metadata or {}
    return json.loads(meta.get(b"hydrapos", b"{}"))


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)

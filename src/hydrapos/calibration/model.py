"""The calibrated flow model of one direction of one pipe layout, and its TOML file.

The form is the paper's Eq. (15) for extension and the corrected Eq. (27) for retraction,

    Q = k · max(A_in·p_in − A_out·p_out − F, 0)^n,

with A_in, A_out the filling and emptying areas, F the effective opposing force (friction
and the cracking pressures times their areas, plus an external load that pushes against the
motion), k the combined flow coefficient (Eqs. 17, 29) and n = 1/2 for fixed orifices. The
``power`` form frees n: turbulent pipe friction makes a pipe's drop grow like Q^1.75 rather
than Q², so a circuit with long hoses sits a little above n = 1/2.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import tomli_w

from hydrapos.errors import HydraposError, read_toml

if TYPE_CHECKING:
    from hydrapos.calibration.supply import SupplyModel


class CalibrationError(HydraposError, ValueError):
    """A calibration cannot be made or read: the message says which and why."""


@dataclass(frozen=True)
class FlowModel:
    """Q = k·max(A_in·p_in − A_out·p_out − F, 0)^n for one pipe layout and direction (SI)."""

    pipe: str
    direction: str
    form: str
    area_in: float  # m²
    area_out: float  # m²
    k: float  # m³/s per N^n
    force: float  # N
    exponent: float = 0.5
    k_sigma: float = 0.0
    force_sigma: float = 0.0
    exponent_sigma: float = 0.0
    n_points: int = 0
    rms_error_pct: float = float("nan")
    loo_rms_error_pct: float = float("nan")
    #: what a full stroke of a cylinder with this k reads (``calibration.learning``): its window of
    #: duration T gives k_s = stroke_k·exp(−stroke_lag/T) (the window runs long by about
    #: stroke_lag); NaN where the calibration's strokes could not say (no full strokes, or all of
    #: one duration)
    stroke_k: float = float("nan")  # m³/s per N^n
    stroke_lag: float = float("nan")  # s

    @property
    def extending(self) -> bool:
        return self.direction == "extend"

    def driving_force(self, p_in, p_out, load=0.0):
        """A_in·p_in − A_out·p_out − F − (±load) [N]; the load counts against extension."""
        sign = 1.0 if self.extending else -1.0
        return self.area_in * np.asarray(p_in) - self.area_out * np.asarray(p_out) - self.force - sign * np.asarray(load)

    def flow(self, p_in, p_out, load=0.0):
        """Flow into the filling chamber [m³/s]; 0 where the pressures cannot move it."""
        return self.k * np.maximum(self.driving_force(p_in, p_out, load), 0.0) ** self.exponent

    def speed(self, p_in, p_out, load=0.0):
        """Piston speed [m/s], + extending."""
        return (1.0 if self.extending else -1.0) * self.flow(p_in, p_out, load) / self.area_in


@dataclass(frozen=True)
class CylinderK:
    """One cylinder's flow coefficient against its face's: its model is the face's with k times
    ``factor``, from its own full strokes (:func:`calibration.strokes.cylinder_factors`) and, where
    its logs close between stops, refitted on those closures with its own valve's delays
    (:func:`calibration.closure.cylinder_closure_factors`)."""

    factor: float
    sigma: float  # standard error; nan where nothing judges it (one stroke, no other cylinder with two)
    n_strokes: int
    #: what its own full strokes read at calibration, as ``FlowModel.stroke_k`` (each stroke's window
    #: lag taken out; :func:`calibration.strokes.stroke_levels`): the learner reads the cylinder's
    #: changes against it (``calibration.learning``); None where the calibration could not say
    stroke_k: float | None = None  # m³/s per N^n


@dataclass
class Calibration:
    """Flow models by (pipe, direction), with where they came from."""

    models: dict[tuple[str, str], FlowModel]
    source: str = ""
    created: str = field(default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    #: EstimatorSettings field -> value: the valve's response identified by ``calibration.delays`` [s, s/Pa,
    #: s/N], and the filling chamber's compression from the circuit (``calibration.chamber``)
    delays: dict[str, float] = field(default_factory=dict)
    #: the load-independent supply relation (``calibration.supply``), where the data gave one
    supply: SupplyModel | None = None
    #: (cylinder, pipe, direction) -> that cylinder's k against the model's, where a face was
    #: calibrated per cylinder (``calibrate logs --self --per-cylinder``)
    cylinders: dict[tuple[str, str, str], CylinderK] = field(default_factory=dict)
    #: cylinder -> its valve's ``opening_dip`` [s] and the delays (EstimatorSettings fields, as
    #: :attr:`delays`) read at it (``calibration.valve.cylinder_delays``)
    cylinder_valves: dict[str, dict[str, float]] = field(default_factory=dict)

    def model(self, pipe: str | None, direction: str, cylinder: str | None = None) -> FlowModel:
        """The model of a pipe layout and direction; with ``cylinder``, that cylinder's own
        where the calibration has one (k scaled, its uncertainty with the factor's), else the
        pipe layout's."""
        pipes = sorted({p for p, _ in self.models})
        if pipe is None:
            if len(pipes) != 1:
                raise CalibrationError(f"the calibration holds pipe layouts {', '.join(pipes)}: choose one")
            pipe = pipes[0]
        try:
            model = self.models[(pipe, direction)]
        except KeyError:
            raise CalibrationError(f"the calibration has no {direction} model for pipe {pipe!r} "
                                   f"(has: {', '.join(f'{p} {d}' for p, d in sorted(self.models))})") from None
        own = self.cylinders.get((cylinder, pipe, direction)) if cylinder is not None else None
        if own is None:
            return model
        sigma = np.hypot(model.k_sigma * own.factor, model.k * np.nan_to_num(own.sigma))
        return replace(model, k=model.k * own.factor, k_sigma=float(sigma))

    def valve_delays(self, cylinder: str | None) -> dict[str, float]:
        """The delays of one cylinder's own valve (:attr:`cylinder_valves`, its opening dip left
        out: what the estimator's settings take); empty where it has none."""
        return {k: v for k, v in self.cylinder_valves.get(cylinder, {}).items() if k != "opening_dip"}

    def of_cylinder(self, cylinder: str) -> "Calibration":
        """What one cylinder of a face is estimated with: every model with that cylinder's k
        (:meth:`model`), its valve's delays in place of the face's where it has them
        (:meth:`valve_delays`), and no rows per cylinder."""
        return replace(self, models={(p, d): self.model(p, d, cylinder) for p, d in self.models},
                       delays={**self.delays, **self.valve_delays(cylinder)}, cylinders={}, cylinder_valves={})

    def save(self, path: str | Path) -> None:
        rows = []
        for m in self.models.values():
            d = asdict(m)
            rows.append({
                "pipe": d["pipe"], "direction": d["direction"], "form": d["form"],
                "k_si": d["k"], "k_sigma_si": d["k_sigma"],
                "force_kn": d["force"] / 1e3, "force_sigma_kn": d["force_sigma"] / 1e3,
                "exponent": d["exponent"], "exponent_sigma": d["exponent_sigma"],
                "area_in_m2": d["area_in"], "area_out_m2": d["area_out"], "n_points": d["n_points"],
                "rms_error_pct": d["rms_error_pct"], "loo_rms_error_pct": d["loo_rms_error_pct"],
            })
            if np.isfinite(m.stroke_k) and np.isfinite(m.stroke_lag):
                rows[-1].update({"stroke_k_si": m.stroke_k, "stroke_lag_ms": m.stroke_lag * 1e3})
        meta = {"source": self.source, "created": self.created,
                "model_form": "Q = k * max(A_in*p_in - A_out*p_out - F, 0)^n (Eqs. 15, 27), SI"}
        meta.update(_delays_table(self.delays))
        doc = {"calibration": meta, "model": rows}
        if self.supply is not None:
            doc["supply"] = self.supply.to_table()
        if self.cylinders:
            doc["cylinder"] = [{"cylinder": c, "pipe": p, "direction": d, "k_factor": own.factor,
                                "k_factor_sigma": own.sigma, "n_strokes": own.n_strokes,
                                **({"stroke_k_si": own.stroke_k} if own.stroke_k is not None else {})}
                               for (c, p, d), own in self.cylinders.items()]
        if self.cylinder_valves:
            doc["cylinder_valve"] = [{"cylinder": c, "opening_dip_ms": v["opening_dip"] * 1e3,
                                      **_delays_table(self.valve_delays(c))}
                                     for c, v in self.cylinder_valves.items()]
        Path(path).write_text(tomli_w.dumps(doc), encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        path = Path(path)
        doc = read_toml(path, CalibrationError, "calibration")
        models = {}
        for i, row in enumerate(doc.get("model", []), start=1):
            try:
                m = FlowModel(
                    pipe=str(row["pipe"]), direction=str(row["direction"]), form=str(row["form"]),
                    area_in=float(row["area_in_m2"]), area_out=float(row["area_out_m2"]), k=float(row["k_si"]),
                    force=float(row["force_kn"]) * 1e3, exponent=float(row["exponent"]),
                    k_sigma=float(row.get("k_sigma_si", 0.0)), force_sigma=float(row.get("force_sigma_kn", 0.0)) * 1e3,
                    exponent_sigma=float(row.get("exponent_sigma", 0.0)), n_points=int(row.get("n_points", 0)),
                    rms_error_pct=float(row.get("rms_error_pct", "nan")),
                    loo_rms_error_pct=float(row.get("loo_rms_error_pct", "nan")),
                    stroke_k=float(row.get("stroke_k_si", "nan")), stroke_lag=float(row.get("stroke_lag_ms", "nan")) / 1e3,
                )
            except KeyError as e:
                raise CalibrationError(f"{path}: model[{i}]: missing field {e.args[0]!r}") from None
            except (TypeError, ValueError) as e:
                raise CalibrationError(f"{path}: model[{i}]: {e}") from None
            if m.direction not in ("extend", "retract") or not (m.k > 0 and m.area_in > 0 and 0 < m.exponent < 2
                                                                and np.isfinite(m.k) and np.isfinite(m.force)):
                raise CalibrationError(f"{path}: model[{i}]: direction, k, force, areas or exponent out of range")
            if not (np.isnan(m.stroke_k) or m.stroke_k > 0) or not (np.isnan(m.stroke_lag) or abs(m.stroke_lag) < 10.0):
                raise CalibrationError(f"{path}: model[{i}]: stroke_k_si or stroke_lag_ms out of range")
            models[(m.pipe, m.direction)] = m
        if not models:
            raise CalibrationError(f"{path}: no [[model]] in the calibration")
        meta = doc.get("calibration", {})
        try:
            delays = _delays_from_table(meta)
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{path}: [calibration]: {e}") from None
        _check_settings(delays, f"{path}: [calibration]")
        from hydrapos.calibration.supply import SupplyModel

        supply = SupplyModel.from_table(doc["supply"], str(path)) if "supply" in doc else None
        cylinders = {}
        for i, row in enumerate(doc.get("cylinder", []), start=1):
            try:
                key = (str(row["cylinder"]), str(row["pipe"]), str(row["direction"]))
                own = CylinderK(float(row["k_factor"]), float(row.get("k_factor_sigma", "nan")), int(row.get("n_strokes", 0)),
                                float(row["stroke_k_si"]) if "stroke_k_si" in row else None)
            except KeyError as e:
                raise CalibrationError(f"{path}: cylinder[{i}]: missing field {e.args[0]!r}") from None
            except (TypeError, ValueError) as e:
                raise CalibrationError(f"{path}: cylinder[{i}]: {e}") from None
            if key[1:] not in models:
                raise CalibrationError(f"{path}: cylinder[{i}]: no {key[2]} model for pipe {key[1]!r} to scale")
            if not 0.0 < own.factor < 10.0:
                raise CalibrationError(f"{path}: cylinder[{i}]: k_factor {own.factor:g} out of range (0, 10)")
            if own.stroke_k is not None and not 0.0 < own.stroke_k < np.inf:
                raise CalibrationError(f"{path}: cylinder[{i}]: stroke_k_si {own.stroke_k:g}: must be positive")
            cylinders[key] = own
        valves = {}
        for i, row in enumerate(doc.get("cylinder_valve", []), start=1):
            try:
                valve = {"opening_dip": float(row["opening_dip_ms"]) / 1e3, **_delays_from_table(row)}
            except KeyError as e:
                raise CalibrationError(f"{path}: cylinder_valve[{i}]: missing field {e.args[0]!r}") from None
            except (TypeError, ValueError) as e:
                raise CalibrationError(f"{path}: cylinder_valve[{i}]: {e}") from None
            _check_settings(valve, f"{path}: cylinder_valve[{i}]")
            valves[str(row["cylinder"])] = valve
        return cls(models, str(meta.get("source", "")), str(meta.get("created", "")), delays, supply, cylinders, valves)


_TIMES = ("delay_on", "delay_off", "delay_on_retract", "delay_off_retract")
#: what a delay or compression setting may be (SI): every one finite, and these within bounds
_BOUNDS = {"compression_air": (0.0, 0.5), "compression_modulus": (0.0, np.inf), "compression_share_extend": (0.0, 1.0),
           "compression_share_retract": (0.0, 1.0), "compression_release": (0.0, 1.0)}


def _check_settings(values: dict[str, float], where: str) -> None:
    """A calibration's delays and compression settings (and a valve's opening dip), or the
    first that is wrong, named as its file writes it: each finite, a time (a delay, the dip)
    >= 0 (to a microsecond: a delay moved along its pressure line may come out a rounding below
    0), the compression's within :data:`_BOUNDS`."""
    for name, v in values.items():
        time = name.startswith(("delay_on", "delay_off", "opening_dip", "run_on_hold"))
        lo, hi = (0.0, np.inf) if time else _BOUNDS.get(name, (-np.inf, np.inf))
        if np.isfinite(v) and lo - (1e-6 if time else 0.0) <= v <= hi:
            continue
        key, shown = (("opening_dip_ms", v * 1e3) if name == "opening_dip" else next(iter(_delays_table({name: v}).items())))
        why = ("a finite number" if not np.isfinite(v) else ">= 0" if hi == np.inf else f"within {lo:g} to {hi:g}")
        raise CalibrationError(f"{where}: {key} = {shown:g}: must be {why}")


def _delays_table(delays: dict[str, float]) -> dict[str, float]:
    """Delay and compression settings (SI) as a TOML table's fields in engineering units."""
    table = {}
    for name, value in delays.items():
        if name.startswith("delay_slope"):
            table[f"{name}_ms_per_mpa"] = value * 1e3 * 1e6
        elif name.startswith("delay_load"):
            table[f"{name}_ms_per_kn"] = value * 1e3 * 1e3
        elif name == "delay_pressure":
            table["delay_pressure_mpa"] = value / 1e6
        elif name == "compression_modulus":
            table["compression_modulus_mpa"] = value / 1e6
        elif name.startswith("compression_"):
            table[name] = value
        else:
            table[f"{name}_ms"] = value * 1e3
    return table


def _delays_from_table(table) -> dict[str, float]:
    """The settings :func:`_delays_table` writes, back in SI (fields it does not know are left)."""
    delays = {n: float(table[f"{n}_ms"]) / 1e3 for n in (*_TIMES, "delay_on_undrained", "delay_on_retract_stop",
                                                          "run_on_hold") if f"{n}_ms" in table}
    for n in _TIMES:
        slope = n.replace("delay_", "delay_slope_")
        if f"{slope}_ms_per_mpa" in table:
            delays[slope] = float(table[f"{slope}_ms_per_mpa"]) / 1e9
    for n in ("delay_load_off", "delay_load_off_retract"):
        if f"{n}_ms_per_kn" in table:
            delays[n] = float(table[f"{n}_ms_per_kn"]) / 1e6
    if "delay_pressure_mpa" in table:
        delays["delay_pressure"] = float(table["delay_pressure_mpa"]) * 1e6
    if "compression_modulus_mpa" in table:
        delays["compression_modulus"] = float(table["compression_modulus_mpa"]) * 1e6
    for n in ("compression_air", "compression_share_extend", "compression_share_retract", "compression_release"):
        if n in table:
            delays[n] = float(table[n])
    return delays

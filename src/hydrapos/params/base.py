"""Frozen parameter dataclasses with unit, bounds and source per field.

A field is declared with :func:`quantity`: its value is held in SI, its *file unit*
(a suffix of :data:`hydrapos.units.UNITS`) names the key in a TOML file
(``bore`` in mm is ``bore_mm``), and its bounds are checked when the object is built.
Classes derive from :class:`Params`; nested parameter groups are fields whose type is
another :class:`Params` subclass.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import MISSING, field
from typing import Any

from hydrapos.errors import ParameterError
from hydrapos.units import UNITS, from_si, to_si


class BoundError(ParameterError):
    """A value violates its bound; ``field`` names the dataclass field."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name
        self.detail = message


def quantity(
    unit: str,
    doc: str,
    *,
    gt: float | None = None,
    ge: float | None = None,
    lt: float | None = None,
    le: float | None = None,
    integer: bool = False,
    source: str = "",
    default: Any = MISSING,
):
    """Declare a numeric parameter field.

    Parameters
    ----------
    unit : str
        File unit, a suffix of :data:`hydrapos.units.UNITS`; the value is stored in SI.
    doc : str
        What the quantity is.
    gt, ge, lt, le : float, optional
        Bounds, in the *file unit* (so they read like the file).
    default : float, optional
        Default value in **SI** (like the stored value), for quantities a file may omit.
    integer : bool
        The value must be a whole number (a count).
    source : str
        Where the quantity appears in the paper (table, symbol, equation); a preset's
        ``[provenance]`` says where its *value* comes from.
    """
    if unit not in UNITS:
        raise KeyError(f"unknown unit suffix {unit!r}")
    meta = {"unit": unit, "doc": doc, "source": source, "gt": gt, "ge": ge, "lt": lt, "le": le, "integer": integer}
    return field(default=default, metadata=meta)


def toml_key(f: dataclasses.Field) -> str:
    """The TOML key of a field: its name with the unit suffix (none for pure numbers)."""
    unit = f.metadata.get("unit")
    return f.name if unit in (None, "1") else f"{f.name}_{unit}"


def _bound_message(f: dataclasses.Field, value_si: float) -> str | None:
    m = f.metadata
    v = from_si(value_si, m["unit"])
    shown = UNITS[m["unit"]][2]
    if not math.isfinite(v):
        return f"{v} is not a finite number"
    if m["integer"] and v != int(v):
        return f"{v} must be a whole number"
    for name, ok, text in (
        ("gt", lambda b: v > b, "must be > {b} {u}"),
        ("ge", lambda b: v >= b, "must be >= {b} {u}"),
        ("lt", lambda b: v < b, "must be < {b} {u}"),
        ("le", lambda b: v <= b, "must be <= {b} {u}"),
    ):
        b = m[name]
        if b is not None and not ok(b):
            return f"{v:g} {shown} " + text.format(b=b, u=shown)
    return None


@dataclasses.dataclass(frozen=True)
class Params:
    """Base of parameter groups: checks every field's bounds, then :meth:`_check`."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if "unit" not in f.metadata:
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise BoundError(f.name, f"expected a number, got {type(value).__name__} {value!r}")
            msg = _bound_message(f, float(value))
            if msg:
                raise BoundError(f.name, msg)
        self._check()

    def _check(self) -> None:
        """Cross-field checks of a subclass; raise :class:`BoundError`."""

    # ---- TOML tables (engineering units) <-> objects (SI) ----

    @classmethod
    def _normalise(cls, table: dict[str, Any], context: dict[str, Any]) -> dict[str, Any]:
        """Hook: rewrite alternative spellings of a table into the canonical keys."""
        return table

    @classmethod
    def from_table(cls, table: dict[str, Any], where: str, context: dict[str, Any] | None = None):
        """Build from a TOML table in file units; errors name ``where`` and the key."""
        context = context or {}
        if not isinstance(table, dict):
            raise ParameterError(f"{where}: expected a table, got {type(table).__name__}")
        table = cls._normalise(dict(table), {**context, "where": where})
        hints = typing.get_type_hints(cls)
        kwargs: dict[str, Any] = {}
        known: dict[str, dataclasses.Field] = {}
        for f in dataclasses.fields(cls):
            if not f.init:
                continue
            sub = hints[f.name]
            if isinstance(sub, type) and issubclass(sub, Params):
                known[f.name] = f
                if f.name not in table:
                    raise ParameterError(f"{where}: missing table [{f.name}]")
                kwargs[f.name] = sub.from_table(table[f.name], f"{where}.{f.name}", context)
                continue
            if "unit" not in f.metadata:
                continue
            key = toml_key(f)
            known[key] = f
            if key not in table:
                if f.default is MISSING:
                    raise ParameterError(f"{where}: missing field {key!r} ({f.metadata['doc']})")
                continue
            value = table[key]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ParameterError(
                    f"{where}.{key}: expected a number in {UNITS[f.metadata['unit']][2]}, "
                    f"got {type(value).__name__} {value!r}"
                )
            kwargs[f.name] = to_si(float(value), f.metadata["unit"])
        unknown = sorted(set(table) - set(known) - set(cls._extra_keys()))
        if unknown:
            raise ParameterError(
                f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})"
            )
        extra = {k: table[k] for k in cls._extra_keys() if k in table}
        try:
            return cls(**kwargs, **cls._extra_values(extra, where))
        except BoundError as e:  # a field of this table, or "group.field" of a sub-table's
            keys, owner = [], cls
            for name in e.field.split("."):
                keys.append(toml_key(next(x for x in dataclasses.fields(owner) if x.name == name)))
                owner = typing.get_type_hints(owner).get(name)
            raise ParameterError(f"{where}.{'.'.join(keys)}: {e.detail}") from None

    @classmethod
    def _extra_keys(cls) -> tuple[str, ...]:
        """Keys that are not quantities (e.g. a name); a subclass lists them."""
        return ()

    @classmethod
    def _extra_values(cls, extra: dict[str, Any], where: str) -> dict[str, Any]:
        return {}

    def to_table(self) -> dict[str, Any]:
        """The TOML table of this object, in file units (inverse of :meth:`from_table`)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Params):
                out[f.name] = value.to_table()
            elif "unit" in f.metadata:
                v = from_si(value, f.metadata["unit"])
                out[toml_key(f)] = int(round(v)) if f.metadata["integer"] else _tidy(v, value, f.metadata["unit"])
        return out


def _tidy(v: float, value_si: float, unit: str) -> float:
    """Drop the last-digit noise of a unit conversion (0.49999999999999994 -> 0.5), but
    only where the rounded value converts back to exactly the same SI value."""
    short = float(f"{v:.12g}")
    return short if to_si(short, unit) == value_si else float(v)

"""Circuit parameter files (TOML) and the built-in presets.

A file holds one circuit: a table per component with keys in engineering units
(``bore_mm = 180``), and a ``[provenance]`` table that says where each value comes
from (``"cylinder.bore_mm" = "Table 1: D"`` or ``"assumption: ..."``).
"""

from __future__ import annotations

from pathlib import Path

import tomli_w

from hydrapos.errors import ParameterError, read_toml
from hydrapos.params.circuit import Circuit

PRESETS_DIR = Path(__file__).with_name("presets")


def preset_names() -> list[str]:
    """Names of the built-in presets, sorted."""
    return sorted(p.stem for p in PRESETS_DIR.glob("*.toml"))


def preset_path(name: str) -> Path:
    """Path of a built-in preset; a clear error lists the known names."""
    path = PRESETS_DIR / f"{name}.toml"
    if not path.is_file():
        raise ParameterError(f"unknown preset {name!r} (known: {', '.join(preset_names())})")
    return path


def load_circuit(path: str | Path) -> Circuit:
    """Read a circuit parameter file; every error names the file and the field."""
    path = Path(path)
    table = read_toml(path, ParameterError, "parameter file")
    try:
        circuit = Circuit.from_table(table, "circuit")
    except ParameterError as e:
        raise ParameterError(f"{path}: {e}") from None
    _check_provenance(table, path)
    return circuit


def load_preset(name: str) -> Circuit:
    """A built-in preset by name (``hydrapos presets`` lists them)."""
    return load_circuit(preset_path(name))


def save_circuit(circuit: Circuit, path: str | Path) -> None:
    """Write a circuit as TOML in file units; :func:`load_circuit` reads it back equal.

    A restriction is written as its flow coefficient ``k_lpm_sqrtmpa``; provenance
    given for its rated point or geometry is kept, attached to that ``k``.
    """
    table = circuit.to_table()
    saved = set(_dotted_keys(table))
    provenance: dict[str, str] = {}
    for key, text in circuit.provenance.items():
        if key not in saved:
            key = f"{key.split('.')[0]}.k_lpm_sqrtmpa"
            text = f"{provenance[key]}; {text}" if key in provenance else text
        provenance[key] = text
    if provenance:
        table["provenance"] = provenance
    Path(path).write_text(tomli_w.dumps(table), encoding="utf-8")


def _check_provenance(table: dict, path: Path) -> None:
    """Every provenance entry must name a key of the file, so a typo there is caught too."""
    fields = set(_dotted_keys(table))
    for key in table.get("provenance", {}):
        if key not in fields:
            raise ParameterError(f"{path}: provenance entry {key!r} names no parameter of the file")


def _dotted_keys(table: dict, prefix: str = "") -> list[str]:
    out = []
    for k, v in table.items():
        if k in ("name", "description", "provenance") and not prefix:
            continue
        if isinstance(v, dict):
            out += _dotted_keys(v, f"{prefix}{k}.")
        else:
            out.append(f"{prefix}{k}")
    return out

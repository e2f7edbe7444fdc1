"""Unit conversions at the edges: engineering units <-> SI.

Every quantity inside hydrapos is SI. Files and the command line use the units
engineers use on a face, spelled in the name of the column, key or option
(``p_in_mpa``, ``flow_lpm``, ``bore_mm``). A unit is named by its suffix; its factor
converts a value in that unit to SI: ``si = value * FACTORS[suffix]``.
"""

from __future__ import annotations

MPA = 1.0e6  # Pa per MPa
KN = 1.0e3  # N per kN
MM = 1.0e-3  # m per mm
LITRE = 1.0e-3  # m³ per L
LPM = LITRE / 60.0  # m³/s per L/min
#: (L/min)/sqrt(MPa) in (m³/s)/sqrt(Pa): the engineer's unit for a flow coefficient.
LPM_PER_SQRT_MPA = LPM / MPA**0.5

#: suffix -> (factor to SI, SI unit, display text)
UNITS: dict[str, tuple[float, str, str]] = {
    "mpa": (MPA, "Pa", "MPa"),
    "kn": (KN, "N", "kN"),
    "n": (1.0, "N", "N"),
    "mm": (MM, "m", "mm"),
    "m": (1.0, "m", "m"),
    "l": (LITRE, "m³", "L"),
    "lpm": (LPM, "m³/s", "L/min"),
    "lpm_sqrtmpa": (LPM_PER_SQRT_MPA, "m³/(s·√Pa)", "(L/min)/√MPa"),
    "kg": (1.0, "kg", "kg"),
    "kg_m3": (1.0, "kg/m³", "kg/m³"),
    "mm2_s": (1.0e-6, "m²/s", "mm²/s"),
    "mm_s": (1.0e-3, "m/s", "mm/s"),
    "s": (1.0, "s", "s"),
    "ms": (1.0e-3, "s", "ms"),
    "1": (1.0, "1", "-"),
}


def to_si(value, unit: str):
    """Convert ``value`` given in ``unit`` (a suffix of :data:`UNITS`) to SI."""
    return value * UNITS[unit][0]


def from_si(value, unit: str):
    """Convert an SI ``value`` to ``unit`` (a suffix of :data:`UNITS`)."""
    return value / UNITS[unit][0]

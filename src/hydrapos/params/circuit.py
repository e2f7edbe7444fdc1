"""Parameters of one valve-controlled cylinder circuit (the paper's Figs. 1–3).

All values are SI. The bounds are physical (a length cannot be negative, a rod must
be thinner than its bore). Where each preset value comes from (paper table or a named
assumption with its reason) is recorded in the preset file's ``[provenance]`` table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from hydrapos.errors import ParameterError
from hydrapos.params.base import BoundError, Params, quantity
from hydrapos.physics.orifice import k_from_geometry, k_from_rated
from hydrapos.units import to_si

#: A component rated for a pressure bursts at this many times it: the 4:1 burst factor the
#: hydraulic hose standards (EN 853/856, ISO 1436) set. Assumed: every component of a circuit
#: is rated for its relief pressure.
BURST_FACTOR = 4.0


@dataclass(frozen=True)
class Fluid(Params):
    """The working fluid, a 5 % oil-in-water emulsion on a longwall face."""

    density: float = quantity("kg_m3", "emulsion density ρ", gt=0, source="Table 1 (ρ)")
    bulk_modulus: float = quantity("mpa", "effective bulk modulus E above ~10 MPa", gt=0, source="Table 1 (E); section 4.4")
    kinematic_viscosity: float = quantity("mm2_s", "kinematic viscosity ν", gt=0, source="Re in Eq. (20)")
    air_fraction: float = quantity(
        "1", "volume fraction of entrained air at atmospheric pressure (softens E at low pressure)",
        ge=0, lt=0.5, source="section 4.4: E falls at low pressure", default=0.0,
    )


@dataclass(frozen=True)
class Cylinder(Params):
    """A double-acting cylinder: A2 is the rod-less (piston) area, A1 the annulus."""

    bore: float = quantity("mm", "piston diameter D", gt=0, source="Table 1 (D)")
    rod: float = quantity("mm", "rod diameter d", gt=0, source="Table 1 (d)")
    stroke: float = quantity("mm", "stroke L", gt=0, source="Table 1 (L)")
    dead_volume_rodless: float = quantity("l", "rod-less chamber volume at x = 0, with its port", ge=0, source="not in the paper")
    dead_volume_rod: float = quantity("l", "rod chamber volume at x = stroke, with its port", ge=0, source="not in the paper")
    port_diameter: float = quantity("mm", "inlet/outlet port diameter d_r = d_c", gt=0, source="Table 1 (d_r, d_c)")
    port_cd: float = quantity("1", "discharge coefficient of a port", gt=0, le=1, source="Eq. (3) (C_V)")

    def _check(self) -> None:
        if self.rod >= self.bore:
            raise BoundError("rod", f"rod diameter {self.rod * 1e3:g} mm must be < bore {self.bore * 1e3:g} mm")

    @property
    def area_rodless(self) -> float:
        """A2 = π/4·D² [m²]."""
        return math.pi / 4.0 * self.bore**2

    @property
    def area_rod(self) -> float:
        """A1 = π/4·(D² − d²) [m²], the annulus."""
        return math.pi / 4.0 * (self.bore**2 - self.rod**2)


@dataclass(frozen=True)
class Restriction(Params):
    """A fixed restriction, Q = k·√(Δp − p_crack) (Eq. 3), with an optional cracking pressure.

    In a file, ``k`` may be written three ways (exactly one of them):
    ``k_lpm_sqrtmpa``; a rated point ``rated_flow_lpm`` at ``rated_dp_mpa`` (a
    catalogue's "250 L/min at 5 MPa"); or a geometry ``diameter_mm`` with ``cd``.
    """

    k: float = quantity("lpm_sqrtmpa", "flow coefficient k = Q/√Δp", gt=0, source="Eq. (3) (k_p); Table 1 (h_f)")
    cracking_pressure: float = quantity("mpa", "pressure before it passes flow", ge=0, default=0.0, source="not in the paper")

    _FORMS = {"k": ("k_lpm_sqrtmpa",), "rated": ("rated_flow_lpm", "rated_dp_mpa"), "geometry": ("diameter_mm", "cd")}

    @classmethod
    def _normalise(cls, table: dict[str, Any], context: dict[str, Any]) -> dict[str, Any]:
        where = context["where"]
        given = [name for name, keys in cls._FORMS.items() if any(k in table for k in keys)]
        if len(given) != 1:
            forms = " | ".join(" + ".join(keys) for keys in cls._FORMS.values())
            what = "none" if not given else " and ".join(given)
            raise ParameterError(f"{where}: give the flow coefficient exactly one way ({forms}); got {what}")
        keys = cls._FORMS[given[0]]
        for key in keys:
            if key not in table:
                raise ParameterError(f"{where}: missing field {key!r} (needed with {' + '.join(keys)})")
            v = table[key]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
                raise ParameterError(f"{where}.{key}: must be a number > 0, got {v!r}")
        if given[0] == "rated":
            k = k_from_rated(to_si(table.pop("rated_flow_lpm"), "lpm"), to_si(table.pop("rated_dp_mpa"), "mpa"))
            table["k_lpm_sqrtmpa"] = float(k) / to_si(1.0, "lpm_sqrtmpa")
        elif given[0] == "geometry":
            d = to_si(table.pop("diameter_mm"), "mm")
            cd = table.pop("cd")
            k = k_from_geometry(cd, math.pi / 4.0 * d**2, context["density"])
            table["k_lpm_sqrtmpa"] = float(k) / to_si(1.0, "lpm_sqrtmpa")
        return table


@dataclass(frozen=True)
class DirectionalValve(Restriction):
    """One 3/2 poppet section of the electro-hydraulic directional valve (FHS400/31.5).

    ``k`` is the coefficient of the fully open P→C or C→T path (Table 1: 250 L/min at
    5 MPa). Energised, the section opens P→C and closes C→T; de-energised the reverse.
    After a command the spool waits ``dead_time``, then moves over ``opening_time`` or
    ``closing_time``.
    """

    dead_time: float = quantity("ms", "delay from command to spool motion", ge=0, source="not in the paper", default=0.02)
    opening_time: float = quantity("ms", "spool travel time when energised", gt=0, source="not in the paper", default=0.03)
    closing_time: float = quantity("ms", "spool travel time when de-energised", gt=0, source="not in the paper", default=0.04)
    gallery_volume: float = quantity("l", "internal volume of one port (P, C1, C2 or T)", gt=0, source="not in the paper", default=5e-5)


@dataclass(frozen=True)
class CheckValve(Restriction):
    """Pilot-operated check valve (FDYA400/31.5): free flow to the rod-less chamber,
    reverse flow only while the C1 pilot pushes it open.

    Table 1 gives three diameters. hydrapos reads the 33 mm "valve spool" as the pilot
    (control) piston the C1 pressure acts on and the 13 mm "control piston" as the poppet
    seat the locked pressure acts on; the other reading (pilot area 0.16 of the seat) could
    not open the valve in the paper's own retraction. See docs/simulator.md.
    """

    pilot_piston_diameter: float = quantity("mm", "pilot piston pushed by the C1 pressure", gt=0, source="Table 1 (d_f)", default=0.033)
    seat_diameter: float = quantity("mm", "poppet seat the locked pressure acts on", gt=0, source="Table 1 (d_spool)", default=0.013)
    ejector_rod_diameter: float = quantity("mm", "ejector rod between pilot piston and poppet", gt=0, source="Table 1 (d_gan)", default=0.007)
    pilot_span: float = quantity("mpa", "rise of pilot pressure from cracking to fully open", gt=0, source="not in the paper", default=1e6)
    volume: float = quantity("l", "internal volume upstream of the seat", gt=0, source="not in the paper", default=5e-5)

    def _check(self) -> None:
        if self.ejector_rod_diameter >= self.seat_diameter:
            raise BoundError("ejector_rod_diameter", "must be < the seat diameter")


@dataclass(frozen=True)
class Pipe(Params):
    """A hose or pipe with joints: friction loss Eq. (19)–(20) plus local losses Eq. (21)."""

    diameter: float = quantity("mm", "inner diameter d_f", gt=0, source="Eq. (19) (d_f)")
    length: float = quantity("m", "length l", ge=0, source="Eq. (19) (l)")
    roughness: float = quantity("mm", "absolute roughness Δ", ge=0, source="Eq. (20) (Δ), section 2.1")
    joints: float = quantity("1", "number of joints", ge=0, integer=True, source="Eq. (21)")
    joint_diameter: float = quantity("mm", "inner diameter of a joint d_ξ", gt=0, source="Eq. (21) (d_ξ)")
    joint_xi: float = quantity("1", "local loss coefficient ξ of one joint", ge=0, source="Eq. (21) (ξ)")
    wall_modulus: float = quantity(
        "mpa", "effective bulk modulus of the hose wall (its expansion under pressure)",
        gt=0, source="not in the paper", default=1e12,
    )

    @property
    def volume(self) -> float:
        """Inner volume π/4·d²·l [m³]."""
        return math.pi / 4.0 * self.diameter**2 * self.length


@dataclass(frozen=True)
class Pump(Params):
    """Emulsion pump station with its relief (safety) valve."""

    nominal_flow: float = quantity("lpm", "nominal flow Q", gt=0, source="Table 1 (Q), Table 2")
    relief_pressure: float = quantity("mpa", "relief valve setting p_set", gt=0, source="Table 1 (p_set)")
    relief_override: float = quantity(
        "mpa", "rise from the relief valve's opening to passing the full nominal flow at p_set",
        gt=0, source="not in the paper", default=1e6,
    )
    volume: float = quantity("l", "volume of the pump outlet and manifold", gt=0, source="not in the paper", default=1e-3)

    def _check(self) -> None:
        if self.relief_override >= self.relief_pressure:
            raise BoundError("relief_override", "must be < the relief pressure")


@dataclass(frozen=True)
class Load(Params):
    """What the piston moves: mass, friction, and an external force.

    ``external_force`` is positive when it pushes the rod in (opposes extension).
    """

    mass: float = quantity("kg", "moving mass m", ge=0, source="Table 1 (m), Eq. (2)")
    static_friction: float = quantity("kn", "static (break-away) friction F2", ge=0, source="Table 1 (F2)")
    coulomb_friction: float = quantity("kn", "Coulomb (sliding) friction F1", ge=0, source="Table 1 (F1)")
    external_force: float = quantity("kn", "external force on the rod, + pushes it in", default=0.0, source="Eq. (2) (F)")
    stribeck_velocity: float = quantity(
        "mm_s", "speed over which friction falls from static to Coulomb", gt=0,
        source="not in the paper", default=0.01,
    )

    def _check(self) -> None:
        if self.coulomb_friction > self.static_friction:
            raise BoundError(
                "coulomb_friction",
                f"{self.coulomb_friction / 1e3:g} kN must be <= static friction {self.static_friction / 1e3:g} kN",
            )


@dataclass(frozen=True)
class Circuit(Params):
    """One cylinder unit: fluid, cylinder, the restrictions of Fig. 1, pipes, pump, load.

    Components (the paper's coefficients in brackets):
    ``filter`` (k2''), ``valve`` — each 3/2 section of the directional valve, P→C and
    C→T alike — (k2' for the C2 section, k1 for the C1 section), ``check_valve`` (k2),
    ``return_breaker`` (k1'), ``pipe_c2`` (valve C2 → check valve → rod-less chamber),
    ``pipe_c1`` (valve C1 → rod chamber), ``supply_line`` (pump → main inlet, where
    p_in is measured), ``return_line`` (main return, where p_out is measured → tank).
    The supply and return lines matter to the simulator; the steady model starts and
    ends at p_in and p_out.
    """

    fluid: Fluid
    cylinder: Cylinder
    filter: Restriction
    valve: DirectionalValve
    check_valve: CheckValve
    return_breaker: Restriction
    pipe_c2: Pipe
    pipe_c1: Pipe
    supply_line: Pipe
    return_line: Pipe
    pump: Pump
    load: Load
    name: str = ""
    description: str = ""
    provenance: dict[str, str] = field(default_factory=dict, compare=False, repr=False)

    def _check(self) -> None:
        problem = self.load_problem(self.load.external_force)
        if problem:
            raise BoundError("load.external_force", problem)

    def load_problem(self, force: float) -> str | None:
        """Why the models cannot take an external ``force`` [N] (+ pushes the rod in), or None.

        Holding F takes F / A in the chamber that meets it (the rod-less one for a push, the
        rod one for a pull). Beyond ``BURST_FACTOR`` × the relief pressure components burst,
        which nothing here models; the implicit solver then fails without saying why.
        """
        push = force >= 0.0
        area = self.cylinder.area_rodless if push else self.cylinder.area_rod
        limit = BURST_FACTOR * self.pump.relief_pressure * area
        if abs(force) <= limit:
            return None
        return (f"{force / 1e3:g} kN is beyond the {limit / 1e3:.0f} kN that {BURST_FACTOR:g} × the relief "
                f"pressure ({BURST_FACTOR * self.pump.relief_pressure / 1e6:g} MPa, where components rated "
                f"for it burst) holds on the {'rod-less' if push else 'rod'} side")

    @property
    def pipe_label(self) -> str:
        """The pipe layout's name in calibrations: DN of the connecting hoses ("DN20")."""
        return f"DN{self.pipe_c2.diameter * 1e3:.0f}"

    @classmethod
    def _extra_keys(cls) -> tuple[str, ...]:
        return ("name", "description", "provenance")

    @classmethod
    def _extra_values(cls, extra: dict[str, Any], where: str) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key in ("name", "description"):
            if key in extra:
                if not isinstance(extra[key], str):
                    raise ParameterError(f"{where}.{key}: expected text, got {extra[key]!r}")
                out[key] = extra[key]
        prov = extra.get("provenance", {})
        if not isinstance(prov, dict) or not all(isinstance(v, str) for v in prov.values()):
            raise ParameterError(f"{where}.provenance: expected a table of text entries")
        out["provenance"] = dict(prov)
        return out

    @classmethod
    def from_table(cls, table, where, context=None):
        # a restriction given by its geometry needs the density: read the fluid first
        context = dict(context or {})
        if isinstance(table, dict) and "fluid" in table:
            context["density"] = Fluid.from_table(table["fluid"], f"{where}.fluid").density
        return super().from_table(table, where, context)

    def to_table(self) -> dict[str, Any]:
        out: dict[str, Any] = {"name": self.name, "description": self.description}
        out.update(super().to_table())
        if self.provenance:
            out["provenance"] = dict(self.provenance)
        return out

"""Parameters: presets, TOML round trip, provenance, and every bad-input error."""

import dataclasses
import tomllib

import pytest

from hydrapos.errors import ParameterError
from hydrapos.params import Circuit, Cylinder, load_circuit, load_preset, preset_names, preset_path, save_circuit

PAPER_SOURCES = ("Table 1", "Table 2", "section")


def test_presets_are_listed():
    assert {"paper-dn10", "paper-dn20"} <= set(preset_names())


def test_preset_values_match_the_paper(dn20):
    # DESIGN.md: A2 = 0.025447 m2, A1 = 0.014137 m2; Table 1 values in SI
    assert dn20.cylinder.area_rodless == pytest.approx(0.025447, rel=2e-5)
    assert dn20.cylinder.area_rod == pytest.approx(0.014137, rel=2e-5)
    assert dn20.fluid.density == 998.0
    assert dn20.fluid.bulk_modulus == pytest.approx(2010e6)
    assert dn20.valve.k == pytest.approx(1.86339e-6, rel=1e-5)  # 250 L/min at 5 MPa
    assert dn20.pump.relief_pressure == pytest.approx(31.5e6)
    assert dn20.load.static_friction == pytest.approx(10e3) and dn20.load.coulomb_friction == pytest.approx(7e3)
    assert dn20.pipe_c2.diameter == pytest.approx(0.020)


def test_the_two_presets_differ_only_in_the_pipes(dn10, dn20):
    assert dn10.pipe_c1.diameter == pytest.approx(0.010)
    same = dataclasses.replace(dn10, pipe_c1=dn20.pipe_c1, pipe_c2=dn20.pipe_c2, name=dn20.name, description=dn20.description)
    assert same == dn20


@pytest.mark.parametrize("name", ["paper-dn10", "paper-dn20"])
def test_every_preset_value_says_where_it_comes_from(name):
    raw = tomllib.loads(preset_path(name).read_text())
    provenance = raw["provenance"]
    for section, table in raw.items():
        if not isinstance(table, dict) or section == "provenance":
            continue
        for key in table:
            source = provenance.get(f"{section}.{key}")
            assert source, f"{name}: {section}.{key} has no provenance"
            assert source.startswith(PAPER_SOURCES) or source.startswith("assumption: "), source


@pytest.mark.parametrize("name", ["paper-dn10", "paper-dn20"])
def test_save_and_load_round_trip(tmp_path, name):
    c = load_preset(name)
    path = tmp_path / "c.toml"
    save_circuit(c, path)
    back = load_circuit(path)
    assert back == c
    assert back.name == c.name
    # provenance survives, the rated point now attached to the flow coefficient
    assert "250 L/min at 5 MPa" in back.provenance["valve.k_lpm_sqrtmpa"]
    assert back.provenance["cylinder.bore_mm"] == c.provenance["cylinder.bore_mm"]


def test_flow_coefficient_forms_agree(tmp_path):
    base = preset_path("paper-dn20").read_text()
    k_form = base.replace("[valve]\nrated_flow_lpm = 250.0\nrated_dp_mpa = 5.0", "[valve]\nk_lpm_sqrtmpa = 111.80339887")
    # 250/sqrt(5) = 111.80339887 (L/min)/sqrt(MPa)
    (tmp_path / "k.toml").write_text(_strip_provenance(k_form))
    assert load_circuit(tmp_path / "k.toml").valve.k == pytest.approx(load_preset("paper-dn20").valve.k, rel=1e-9)
    # geometry: Cd 0.8 on 11.2 mm gives k = 3.52830e-6 (hand value in test_orifice_series)
    geo = base.replace("[filter]\nrated_flow_lpm = 400.0\nrated_dp_mpa = 0.5", "[filter]\ndiameter_mm = 11.2\ncd = 0.8")
    (tmp_path / "g.toml").write_text(_strip_provenance(geo))
    assert load_circuit(tmp_path / "g.toml").filter.k == pytest.approx(3.52830e-6, rel=1e-5)


def _strip_provenance(text):
    return text.split("\n[provenance]")[0]


def _edited(tmp_path, old, new):
    text = preset_path("paper-dn20").read_text()
    assert old in text, old
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    return path


BAD = [
    ("rod_mm = 120.0", "rod_mm = 180.0", "cylinder.rod_mm", "must be < bore"),
    ("length_m = 40.0", "length_m = -1.0", "pipe_c2.length_m", "must be >= 0"),
    ("density_kg_m3 = 998.0", "density_kg_m3 = 0.0", "fluid.density_kg_m3", "must be > 0"),
    ("stroke_mm = 900.0", "stroke_mm = 900.0\nstrok_mm = 1", "unknown key 'strok_mm'", "cylinder"),
    ("bore_mm = 180.0", 'bore_mm = "180"', "cylinder.bore_mm", "expected a number"),
    ("bore_mm = 180.0", "bore_mm = true", "cylinder.bore_mm", "expected a number"),
    ("stroke_mm = 900.0\n", "", "missing field 'stroke_mm'", "cylinder"),
    ("joints = 2", "joints = 1.5", "pipe_c2.joints", "whole number"),
    ("coulomb_friction_kn = 7.0", "coulomb_friction_kn = 12.0", "load.coulomb_friction_kn", "static friction"),
    ("rated_dp_mpa = 5.0", "rated_dp_mpa = 5.0\nk_lpm_sqrtmpa = 3", "circuit.valve", "exactly one way"),
    ("[pump]", "[pumps]\nx = 1\n[pump]", "unknown key 'pumps'", "circuit"),
    ("port_cd = 0.8", "port_cd = 1.2", "cylinder.port_cd", "must be <= 1"),
    ('"load.mass_kg"', '"load.mas_kg"', "provenance entry 'load.mas_kg'", "names no parameter"),
    # 4 × 31.5 MPa on π/4·(0.18 m)² = 3206 kN: a push beyond it bursts what is rated for 31.5 MPa
    ("external_force_kn = 0.0", "external_force_kn = 3300.0", "load.external_force_kn", "beyond the 3206 kN"),
]


@pytest.mark.parametrize("old, new, where, why", BAD)
def test_bad_parameters_name_file_field_and_bound(tmp_path, old, new, where, why):
    path = _edited(tmp_path, old, new)
    with pytest.raises(ParameterError) as err:
        load_circuit(path)
    msg = str(err.value)
    assert str(path) in msg and where in msg and why in msg, msg
    assert "\n" not in msg


def test_unreadable_and_invalid_files(tmp_path):
    with pytest.raises(ParameterError, match="cannot read"):
        load_circuit(tmp_path / "missing.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("[cylinder\nbore_mm = 1")
    with pytest.raises(ParameterError, match="not valid TOML"):
        load_circuit(bad)
    binary = tmp_path / "log.parquet"  # a wrong file given as parameters: not text at all
    binary.write_bytes(b"PAR1\xff\xfe\x00")
    with pytest.raises(ParameterError, match=r"log.parquet: not valid TOML: not UTF-8 text \(byte 4"):
        load_circuit(binary)


def test_unknown_preset():
    with pytest.raises(ParameterError, match="unknown preset 'nope' .known: paper-dn10, paper-dn20"):
        load_preset("nope")


def test_dataclasses_check_bounds_when_built_in_code():
    with pytest.raises(ParameterError, match="rod"):
        Cylinder(bore=0.1, rod=0.1, stroke=1, dead_volume_rodless=0, dead_volume_rod=0, port_diameter=0.01, port_cd=0.8)
    c = load_preset("paper-dn20")
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.name = "x"
    assert isinstance(c, Circuit)


def test_the_load_limit_is_four_times_the_relief_pressure_on_the_meeting_area():
    c = load_preset("paper-dn20")  # relief 31.5 MPa, bore 180 mm, rod 120 mm
    push = 4 * 31.5e6 * 3.14159265 / 4 * 0.18**2  # 3.2063e6 N on the rod-less area
    pull = 4 * 31.5e6 * 3.14159265 / 4 * (0.18**2 - 0.12**2)  # 1.7813e6 N on the annulus
    assert c.load_problem(0.999 * push) is None and c.load_problem(-0.999 * pull) is None
    assert "rod-less side" in c.load_problem(1.001 * push) and "rod side" in c.load_problem(-1.001 * pull)
    with pytest.raises(ParameterError, match="load.external_force: .* beyond the 3206 kN"):
        dataclasses.replace(c, load=dataclasses.replace(c.load, external_force=1.001 * push))


def test_every_field_declares_unit_bounds_and_source():
    import hydrapos.params.circuit as pc

    for cls in (pc.Fluid, pc.Cylinder, pc.Restriction, pc.DirectionalValve, pc.CheckValve, pc.Pipe, pc.Pump, pc.Load):
        for f in dataclasses.fields(cls):
            m = f.metadata
            assert m["unit"] and m["doc"] and m["source"], f"{cls.__name__}.{f.name}"

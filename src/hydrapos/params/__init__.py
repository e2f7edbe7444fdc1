"""Parameters: frozen dataclasses in SI, TOML files in engineering units, presets."""

from hydrapos.params.circuit import Circuit, CheckValve, Cylinder, Fluid, Load, Pipe, Pump, Restriction
from hydrapos.params.toml_io import PRESETS_DIR, load_circuit, load_preset, preset_names, preset_path, save_circuit

__all__ = [
    "Circuit", "CheckValve", "Cylinder", "Fluid", "Load", "Pipe", "Pump", "Restriction",
    "PRESETS_DIR", "load_circuit", "load_preset", "preset_names", "preset_path", "save_circuit",
]

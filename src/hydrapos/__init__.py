"""hydrapos: stroke estimation and position control of valve-controlled hydraulic
cylinders from pressure sensors alone.

Everything inside the package is SI (Pa, m³/s, m, N, kg, s). Engineering units (MPa,
L/min, mm, kN) appear only at the edges: files, the command line and plots; the
conversions live in :mod:`hydrapos.units`.
"""

from hydrapos.errors import HydraposError, ParameterError

__version__ = "0.1.0"
__all__ = ["HydraposError", "ParameterError", "__version__"]

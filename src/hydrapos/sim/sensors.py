"""Sensor models of the test bench (the paper's Table 2), turning true signals into a log.

Assumptions, named here once:

- a stated accuracy is a 95 % bound of Gaussian noise, so σ = accuracy / 2;
- pressure sensors (KYB18G10M1PXCX-II): 0–40 MPa, 0.5 % of full scale, output clipped to
  the range (a gauge reads 0 below atmospheric);
- return flowmeter (FD-Q 50C): reports the mean of the true flow over its response time
  (1 s on the bench, section 3.3), with 0.5 % of its 400 L/min nominal flow as noise; it
  sits on the return of the directional valve (its T port, upstream of the breaker);
- laser displacement sensor (DAN-10-150): ±1 mm; magnetostrictive (TMDYC): 0.1 % of its
  900 mm range; both report the rod position, 0 = fully retracted.

Same seed, same log: all noise comes from one ``numpy.random.Generator``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hydrapos.errors import HydraposError

#: displacement sensors: name -> (σ of noise [m], description)
DISPLACEMENT_SENSORS = {
    "laser": (0.5e-3, "laser DAN-10-150, +/-1 mm"),
    "magnetostrictive": (0.45e-3, "magnetostrictive TMDYC, 0.1 % of 900 mm"),
}


@dataclass(frozen=True)
class SensorSettings:
    """Which sensors a log carries and how noisy they are (Table 2 defaults)."""

    pressure_range: float = 40.0e6  # Pa
    pressure_accuracy: float = 0.005  # of full scale
    flow_nominal: float = 400.0 / 60000.0  # m³/s
    flow_accuracy: float = 0.005  # of nominal
    flow_response_time: float = 1.0  # s
    displacement: str = "laser"
    noise: bool = True

    def __post_init__(self):
        if self.displacement not in DISPLACEMENT_SENSORS:
            raise HydraposError(
                f"unknown displacement sensor {self.displacement!r} (known: {', '.join(DISPLACEMENT_SENSORS)})"
            )
        if self.flow_response_time <= 0:
            raise HydraposError("flow_response_time must be > 0 s")

    @property
    def pressure_sigma(self) -> float:
        return self.pressure_accuracy * self.pressure_range / 2.0

    @property
    def flow_sigma(self) -> float:
        return self.flow_accuracy * self.flow_nominal / 2.0

    @property
    def displacement_sigma(self) -> float:
        return DISPLACEMENT_SENSORS[self.displacement][0]


#: log channel -> true signal it measures
PRESSURE_CHANNELS = {
    "p_in": "p_in", "p_out": "p_out", "p_c1": "p_c1", "p_c2": "p_c2", "p_rod": "p_rod", "p_rodless": "p_rodless",
}


def moving_average(signal: np.ndarray, window: int) -> np.ndarray:
    """Mean over the last ``window`` samples along the last axis (fewer at the start)."""
    full = np.asarray(signal, dtype=float)
    c = np.cumsum(full, axis=-1)
    c = np.concatenate([np.zeros(full.shape[:-1] + (1,)), c], axis=-1)
    idx = np.arange(full.shape[-1])
    lo = np.maximum(idx + 1 - window, 0)
    return (c[..., idx + 1] - c[..., lo]) / (idx + 1 - lo)


def measure(true: dict[str, np.ndarray], settings: SensorSettings, rng: np.random.Generator,
            sample_rate: float, flow_mean: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Sensor readings (SI) from true signals; arrays of any shape, time on the last axis.

    ``true`` holds the pressures named in :data:`PRESSURE_CHANNELS`, ``q_return_valve``
    (the flow through the valve's T port) and ``x``. ``flow_mean``: the flowmeter's mean of
    that flow over its response time where the caller keeps it running (``Plant.step``, a
    sample at a time); else it is taken along the last axis.
    """
    out: dict[str, np.ndarray] = {}
    n_p = len(PRESSURE_CHANNELS)
    # every channel's standard normal noise in one draw, in the channels' order (the same numbers
    # as a draw per channel: Generator.normal(0, s) is s times the next standard normals)
    shape = (n_p + 2,) + np.shape(true["x"])
    z = rng.standard_normal(shape) if settings.noise else np.zeros(shape)
    pressures = np.stack([true[key] for key in PRESSURE_CHANNELS.values()])
    # the sensors clip to their range: all channels at once (the clip is the same per element)
    pressures = np.clip(pressures + settings.pressure_sigma * z[:n_p], 0.0, settings.pressure_range)
    for k, channel in enumerate(PRESSURE_CHANNELS):
        out[channel] = pressures[k]
    if flow_mean is None:
        flow_mean = moving_average(true["q_return_valve"], max(1, int(round(settings.flow_response_time * sample_rate))))
    out["flow"] = flow_mean + settings.flow_sigma * z[n_p]
    out["x"] = true["x"] + settings.displacement_sigma * z[n_p + 1]
    return out

"""Each cylinder's flow coefficient learnt from its full strokes while a face runs: no sensor, no
calibration session.

A full stroke (a move from one stop to the other, found as :func:`calibration.strokes.full_strokes`
finds it: after a hold, the supply drop rising and falling through half its level) is a known
volume, so it gives its cylinder's k as ``calibration.strokes`` does,

    k_s = stroke · A_in / ∫ max(A_in·p_in − A_out·p_out − F, 0)^n dt,

with the face's F and n over the stroke's window (duration T). :class:`StrokeLearner` takes the
readings as the estimator does, a chunk of samples (M, N) at a time, keeps of each cylinder only
the last ``HOLD`` of rest and the move it is in, and after each full stroke updates that
cylinder's running mean of ln k_s + lag/T over its last ``memory`` strokes of that direction (an
exponential mean: a valve that keeps ageing is followed, a stroke's noise averaged). The window
runs long by about a fixed lag (:func:`calibration.strokes.stroke_reference`), so a stroke's k_s
depends on its duration, 1.2 % between 8 and 30 MPa extending on the presets' runs: lag/T takes
that out where the calibration knows the lag. The factor against the face's k is

- where the calibration says what a full stroke reads (``FlowModel.stroke_k``, ``stroke_lag``:
  self-calibration from full strokes at two durations or more): exp(mean − ln stroke_k), so a
  change every valve shares (the emulsion's, wear alike) shows too;
- else against the face: exp(mean − ref), ref = the median over the cylinders learnt of
  (mean − ln f₀), f₀ a cylinder's factor in the calibration it started from (1 where it had
  none): what the face shares moves the reference with it and stays the face calibration's to
  refit (``calibrate logs --self``), and strokes at other pressures than the others' read apart
  by up to that 1.2 %.

Assumed, as for :func:`calibration.strokes.cylinder_factors`: what ages apart is k (worn or fouled
ports, a hose's deposits), F is the face's.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from hydrapos.calibration.model import Calibration, CalibrationError, CylinderK
from hydrapos.calibration.strokes import HOLD, _flow_window

MEMORY = 8  # full strokes of a direction a cylinder's k is a mean over (exponential)


class _Segment:
    """The chunks of the columns ``cols`` that moved through them together: one copy per chunk,
    not one per column (a face's moving cylinders at 10 ms chunks), each column's row read out
    when its move ends."""

    def __init__(self, cols: np.ndarray):
        self.cols = cols
        self.parts: list | None = []  # (time (m,), p_in (m, k), p_out (m, k)) per chunk
        self.arrays = None

    def close(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The chunks as one time (M,) and one p_in, p_out (M, k); no more chunks after."""
        if self.arrays is None:
            self.arrays = tuple(np.concatenate(a) for a in zip(*self.parts))
            self.parts = None
        return self.arrays


class StrokeLearner:
    """Per cylinder and direction, k from its full strokes as the readings come (module docstring).

    Parameters
    ----------
    calibration : Calibration
        The face's: its pipe layout's models give F, n and the areas; its per-cylinder factors,
        where it has them, are where each cylinder starts.
    pipe : str or None
        The pipe layout (None if the calibration holds one).
    cylinders : sequence of str
        The names of the N cylinders, in the readings' column order.
    stroke : float
        The cylinders' stroke [m].
    sample_rate : float
        The readings' rate [Hz] (the windows of ``calibration.strokes`` are in samples).
    at_stop : sequence of int, optional
        Where each piston rests when the readings start: -1 at the retracted stop, +1 at the
        extended one, 0 unknown (its first move then counts as no full stroke).
    memory : int
        Strokes of a direction a mean runs over.
    """

    def __init__(self, calibration: Calibration, pipe: str | None, cylinders, stroke: float, sample_rate: float,
                 at_stop=None, memory: int = MEMORY):
        self.names = [str(c) for c in cylinders]
        if len(set(self.names)) != len(self.names):
            raise CalibrationError("each cylinder of the learner needs a name of its own")
        if memory < 1:
            raise CalibrationError(f"memory {memory}: at least one stroke")
        n = len(self.names)
        self.calibration, self.memory, self.rate = calibration, int(memory), float(sample_rate)
        self.models = {d: calibration.model(pipe, d) for d in ("extend", "retract")}
        self.pipe = self.models["extend"].pipe
        self.volume = {d: stroke * m.area_in for d, m in self.models.items()}
        self.prior = {d: np.array([calibration.model(pipe, d, c).k / m.k for c in self.names])
                      for d, m in self.models.items()}
        self.hold = max(1, int(HOLD * self.rate))
        self.ring = np.full((self.hold, n), np.nan)  # the last HOLD of p_in, every cylinder (a sample's row: its index mod hold)
        self.rest = np.zeros(n, dtype=np.int64)  # samples at rest (command 0) up to the last one
        self.cmd = np.zeros(n)
        self.last_stop = np.zeros(n) if at_stop is None else np.broadcast_to(np.asarray(at_stop, float), (n,)).copy()
        self.moves: dict[int, dict] = {}  # column -> the move it is in: its samples so far, its direction, the hold level
        self.seen = np.zeros(n, dtype=np.int64)  # samples so far, per cylinder
        self.in_step = True  # every cylinder fed together so far (one count)
        self.moving = np.zeros(n, dtype=bool)  # in a move (one of ``moves``)
        self.segment: _Segment | None = None  # the open segment of the columns moving together
        self.t_last = np.full(n, np.nan)
        # per direction and cylinder: strokes learnt, the running mean of ln k_s and its running variance
        self.count = {d: np.zeros(n, dtype=np.int64) for d in self.models}
        self.mean = {d: np.zeros(n) for d in self.models}
        self.var = {d: np.zeros(n) for d in self.models}
        self.strokes: list[tuple[str, str, float, float, float]] = []  # (cylinder, direction, end time [s], k_s, T [s])

    def update(self, time, valve_cmd, p_in, p_out, cylinders=None) -> list[tuple[str, str, float, float, float]]:
        """Take a chunk of readings (SI): ``time`` (M,), the others (M, N) (or (M,) for one
        cylinder), as :meth:`StrokeEstimator.update` takes them; with ``cylinders`` (names), of
        those cylinders only, in that order (a face whose cylinders are logged on time axes of
        their own is fed axis by axis). Returns the full strokes that ended in it, each
        (cylinder, direction, end time [s], k_s, the window's duration T [s])."""
        cols = np.arange(len(self.names)) if cylinders is None else self._columns(cylinders)
        time = np.asarray(time, dtype=float)
        m, n = len(time), len(cols)
        arrays = []
        for name, a in (("valve_cmd", valve_cmd), ("p_in", p_in), ("p_out", p_out)):
            a = np.asarray(a, dtype=float)
            if not (a.shape == (m, n) or (n == 1 and a.shape == (m,))):
                raise CalibrationError(f"{name}: expected shape ({m}, {n}) (samples, cylinders), got {a.shape}")
            arrays.append(a.reshape(m, n))
        cmd, pin, pout = arrays
        if m == 0 or n == 0:
            return []
        last = self.t_last[cols]
        bad = np.flatnonzero(~(np.diff(time, prepend=np.max(last) if np.isfinite(last).any() else -np.inf) > 0.0))
        if len(bad):
            raise CalibrationError(f"sample {self.seen[cols].max() + bad[0]} (counting from 0): time {time[bad[0]]:g} s "
                                   "does not follow the one before; time must strictly increase")
        new = []
        changed = (cmd[0] != self.cmd[cols]) | (cmd[1:] != cmd[:-1]).any(axis=0)
        # a command other than -1, 0, +1 (NaN too) always shows as a change: checked there, before any is taken
        c = cmd[:, changed]
        wrong = np.argwhere((c != -1.0) & (c != 0.0) & (c != 1.0))
        if len(wrong):
            i, col = wrong[0]
            j = cols[np.flatnonzero(changed)[col]]
            raise CalibrationError(f"valve_cmd of cylinder {self.names[j]}, sample {self.seen[j] + i} (counting "
                                   f"from 0): {c[i, col]:g} is not -1, 0 or +1")
        for i in np.flatnonzero(changed):  # a command changes in the chunk: its runs one by one
            new += self._column(cols[i], time, cmd[:, i], pin[:, i], pout[:, i])
        going = np.flatnonzero(~changed & self.moving[cols])  # a move goes on through the chunk
        seg = self.segment
        if len(going):  # their samples into the segment of the columns moving together, at once
            if seg is None or not np.array_equal(seg.cols, cols[going]):
                if seg is not None:
                    seg.close()
                seg = self.segment = _Segment(cols[going])
                for r, j in enumerate(seg.cols):
                    self.moves[j]["pieces"].append((seg, r))
            seg.parts.append((time, pin[:, going], pout[:, going]))
        elif seg is not None:
            seg.close()
            self.segment = None
        resting = ~changed & (self.cmd[cols] == 0.0)
        self.rest[cols[resting]] += m
        k = max(m - self.hold, 0)  # the last HOLD of the chunk into the ring, each column at its own count
        if cylinders is None and self.in_step:  # every column at one count: one row per sample
            self.ring[(self.seen[0] + np.arange(k, m)) % self.hold] = pin[k:]
        else:
            rows = (self.seen[cols][None, :] + np.arange(k, m)[:, None]) % self.hold
            self.ring[rows, cols[None, :]] = pin[k:]  # (a moving column's rows are never read as rest)
            self.in_step = False
        self.seen[cols] += m
        self.t_last[cols] = time[-1]
        self.cmd[cols] = cmd[-1]
        return new

    def _columns(self, cylinders) -> np.ndarray:
        index = {c: j for j, c in enumerate(self.names)}
        unknown = [c for c in cylinders if str(c) not in index]
        if unknown:
            raise CalibrationError(f"cylinder {unknown[0]!r}: not one of the learner's ({', '.join(self.names)})")
        return np.array([index[str(c)] for c in cylinders], dtype=np.int64)

    def _extend(self, j, time, pin, pout):
        """Samples of column j's move from a chunk of its own (where its command changed)."""
        self.moves[j]["pieces"].append((None, (time, pin, pout)))

    def _column(self, j, time, cmd, pin, pout) -> list:
        """A column whose command changes within the chunk, run by run."""
        out = []
        edges = np.flatnonzero(cmd[1:] != cmd[:-1]) + 1
        bounds = [0, *edges.tolist(), len(cmd)]
        for a, b in zip(bounds[:-1], bounds[1:]):
            if a == b:
                continue
            if a > 0 or cmd[0] != self.cmd[j]:  # a new run starts at a: the one before ends
                out += self._end_move(j)
                if cmd[a] != 0.0:
                    self._start_move(j, a, time, cmd[a], pin)
                else:
                    self.rest[j] = 0
            if cmd[a] != 0.0:
                self._extend(j, time[a:b], pin[a:b], pout[a:b])
            else:
                self.rest[j] += b - a
            self.cmd[j] = cmd[a]
        return out

    def _start_move(self, j, a, time, direction, pin):
        """A move of column j starts at the chunk's sample a: its hold level from the rest before it
        (the median of the last ``HOLD`` of p_in, as ``full_strokes`` reads it; NaN without one)."""
        seen = self.seen[j]
        start = seen + a  # the move's first sample, counted from the column's first
        before = np.nan
        if start > 0 and self.rest[j] >= min(self.hold, start):
            lo = max(start - self.hold, 0)
            older = np.arange(lo, min(start, seen)) % self.hold  # rows of the ring: the chunks before
            values = np.concatenate((self.ring[older, j], pin[max(lo - seen, 0):a]))
            before = float(np.nanmedian(values)) if np.isfinite(values).any() else np.nan
        self.rest[j] = 0
        t_prev = time[a - 1] if a > 0 else self.t_last[j]
        self.moving[j] = True
        self.moves[j] = {"direction": float(direction), "before": before,
                         "pieces": [(None, (np.array([t_prev]), np.empty(0), np.empty(0)))]}

    def _end_move(self, j) -> list:
        """The move column j was in has ended: its full stroke, if it was one."""
        mv = self.moves.pop(j, None)
        if mv is None:
            return []
        self.moving[j] = False
        direction = mv["direction"]
        pieces = []  # (time, p_in, p_out) of the move's stretches, in order
        for seg, piece in mv["pieces"]:
            if seg is None:
                pieces.append(piece)
            else:  # the move's row of a segment of columns that moved together
                if seg is self.segment:
                    self.segment = None  # (closed now; the others still moving start a new one)
                time, pin, pout = seg.close()
                pieces.append((time, pin[:, piece], pout[:, piece]))
        t_all, pin, pout = (np.concatenate(a) for a in zip(*pieces))  # the time before the move, then the move's
        window = _flow_window(t_all[1:], pin, 0, len(pin), mv["before"], self.rate) if np.isfinite(mv["before"]) else None
        full = window is not None and self.last_stop[j] == -direction
        self.last_stop[j] = direction if window is not None else 0.0
        if not full:
            return []
        start, stop = window
        d = "extend" if direction > 0 else "retract"
        mdl = self.models[d]
        drive = np.maximum(mdl.area_in * pin[start:stop] - mdl.area_out * pout[start:stop] - mdl.force, 0.0)
        integral = float(np.nansum(drive ** mdl.exponent * np.diff(t_all[start:stop + 1])))
        if not integral > 0.0:
            return []
        k_s = self.volume[d] / integral
        duration = float(t_all[stop] - t_all[start])
        self._learn(j, d, np.log(k_s) + (mdl.stroke_lag / duration if np.isfinite(mdl.stroke_lag) else 0.0))
        stroke = (self.names[j], d, float(t_all[stop]), k_s, duration)
        self.strokes.append(stroke)
        return [stroke]

    def _learn(self, j, d, value):
        """One more stroke's ln k_s into the cylinder's running mean and variance."""
        self.count[d][j] += 1
        w = 1.0 / min(self.count[d][j], self.memory)
        delta = value - self.mean[d][j]
        self.mean[d][j] += w * delta
        self.var[d][j] = (1.0 - w) * (self.var[d][j] + w * delta * delta)

    def factors(self) -> dict[tuple[str, str, str], CylinderK]:
        """Each cylinder's k against the face's, per direction, keyed as :attr:`Calibration.cylinders`:
        the learnt ones (module docstring), and the calibration's own where nothing was learnt."""
        out = dict(self.calibration.cylinders)
        for d in self.models:
            learnt = self.count[d] > 0
            if not learnt.any():
                continue
            m = self.models[d]
            if np.isfinite(m.stroke_k) and np.isfinite(m.stroke_lag):
                ref = float(np.log(m.stroke_k))
            else:
                ref = float(np.median(self.mean[d][learnt] - np.log(self.prior[d][learnt])))
            n_eff = np.minimum(self.count[d], self.memory)
            spread = learnt & (n_eff > 1)
            # the strokes' scatter about their cylinders' means, pooled (one stroke judges none)
            scatter = float(np.sqrt(np.mean(self.var[d][spread] * n_eff[spread] / (n_eff[spread] - 1)))) if spread.any() else np.nan
            for j in np.flatnonzero(learnt):
                f = float(np.exp(self.mean[d][j] - ref))
                out[(self.names[j], self.pipe, d)] = CylinderK(f, float(f * scatter / np.sqrt(n_eff[j])), int(self.count[d][j]))
        return out

    def k(self, cylinders=None) -> tuple[np.ndarray, np.ndarray]:
        """Each cylinder's k (extend, retract) [m³/s per N^n] as learnt so far, (N,) each, or of
        ``cylinders`` (names) in that order: what :meth:`StrokeEstimator.set_k` takes."""
        own = self.factors()
        names = self.names if cylinders is None else [self.names[j] for j in self._columns(cylinders)]
        return tuple(np.array([self.models[d].k * (own[(c, self.pipe, d)].factor if (c, self.pipe, d) in own else 1.0)
                               for c in names]) for d in ("extend", "retract"))

    def calibration_learnt(self) -> Calibration:
        """The calibration it started from with the learnt factors as its ``[[cylinder]]`` rows."""
        source = self.calibration.source + "; k per cylinder learnt from full strokes in operation"
        return replace(self.calibration, cylinders=self.factors(), source=source)

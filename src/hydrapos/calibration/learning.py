"""Each cylinder's flow coefficient learnt from its full strokes while a face runs: no sensor, no
calibration session.

A full stroke (a move from one stop to the other, found as :func:`calibration.strokes.full_strokes`
finds it: after a hold, the supply drop rising and falling through half its level) is a known
volume, so it gives its cylinder's k as ``calibration.strokes`` does,

    k_s = stroke · A_in / ∫ max(A_in·p_in − A_out·p_out − F, 0)^n dt,

with the face's F and n over the stroke's window (duration T). :class:`StrokeLearner` takes the
readings as the estimator does, a chunk of samples (M, N) at a time, and finds each move's window
sample by sample in a compiled loop (the same sums as ``full_strokes`` over the whole move, so the
same window and k_s), keeping of each cylinder only its last ``HOLD`` of rest and the first
``SETTLE + LEVEL`` of the move it is in (where the move's level is read); after each full stroke it updates that
cylinder's running mean of ln k_s + lag/T over its last ``memory`` strokes of that direction (an
exponential mean: a valve that keeps ageing is followed, a stroke's noise averaged). The window
runs long by about a fixed lag (:func:`calibration.strokes.stroke_reference`), so a stroke's k_s
depends on its duration, 1.2 % between 8 and 30 MPa extending on the presets' runs: lag/T takes
that out where the calibration knows the lag. The factor against the face's k is

- where the calibration says what a full stroke reads (``FlowModel.stroke_k``, ``stroke_lag``:
  self-calibration from full strokes at two durations or more): exp(mean − ln stroke_k), so a
  change every valve shares (the emulsion's, wear alike) shows too; and where it says what the
  cylinder's own strokes read (``CylinderK.stroke_k``: its k refitted on its closures, a face
  calibrated per cylinder), f₀·exp(mean − ln stroke_k_c), its calibrated factor f₀ times the
  change since: a slower valve's window runs longer than the face's lag says, which its
  closures' k has taken out and a reading against the face's reference would put back;
- else against the face: exp(mean − ref), ref = the median over the cylinders learnt of
  (mean − ln f₀), f₀ a cylinder's factor in the calibration it started from (1 where it had
  none): what the face shares moves the reference with it and stays the face calibration's to
  refit (``calibrate logs --self``), and strokes at other pressures than the others' read apart
  by up to that 1.2 %.

Assumed, as for :func:`calibration.strokes.cylinder_factors`: what ages apart is k (worn or fouled
ports, a hose's deposits), F is the face's.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numba import njit

from hydrapos.calibration.model import Calibration, CalibrationError, CylinderK
from hydrapos.calibration.strokes import BELOW, HOLD, LEVEL, MEAN, MIN_LEVEL, MIN_READ, SETTLE

MEMORY = 8  # full strokes of a direction a cylinder's k is a mean over (exponential)

# a cylinder's state (columns of StrokeLearner.state)
(CMD, REST, SEEN, T_PREV, MOVING, DIR, BEFORE, T0, K, PHASE, HALF, START, I_FLOW, I_AT, RUN, T_START, T_AT,
 C_SUM, LAST_STOP, T_MOVE, N_STATE) = range(21)
# PHASE: 0 reading the level (the move's first SETTLE + LEVEL), 1 looking for the start and the stop,
# 2 the stop found (the window closed), -1 no window (no level, a level too small, no hold before)


@njit(cache=True)
def _nanmedian(values):
    v = values[~np.isnan(values)]
    return np.median(v) if v.size else np.nan


@njit(cache=True)
def _level(st, d_buf, t_buf, min_count):
    """The move's level and its half at the end of the level window (``_flow_window``'s, sample by
    sample): the median drop over SETTLE < t <= SETTLE + LEVEL, and the start if it came already."""
    k = int(st[K])
    inside = (t_buf[:k] > SETTLE) & (t_buf[:k] <= SETTLE + LEVEL)
    level = _nanmedian(d_buf[:k][inside]) if inside.sum() >= min_count else np.nan
    if not level > MIN_LEVEL:
        st[PHASE] = -1.0
        return
    st[PHASE], st[HALF] = 1.0, 0.5 * level
    for i in range(k):
        if d_buf[i] >= st[HALF]:
            st[START] = i
            break


@njit(cache=True)
def _chunk(time, cmd, p_in, p_out, load, cols, state, ring, write_ring, c_ring, d_buf, t_buf, q_buf, models, rate):
    """Every column ``cols[c]`` of a chunk through its cylinder's state, sample by sample: the flow
    window of each move as ``strokes._flow_window`` finds it in a whole move, and the integral of
    max(A_in·p_in − A_out·p_out − F ∓ load, 0)^n dt over it (``models``: rows extend, retract of
    A_in, A_out, F, n; ``load`` [N] (M, n) or (1, n), + pushing the rod in: against an extension,
    with a retraction). Returns the first bad command's (sample, column) or (-1, -1), and the
    moves that ended with a window: rows (column, direction, end time, integral, duration,
    the cylinder's stop before the move)."""
    m, n = cmd.shape
    per_sample = 1 if load.shape[0] == m else 0  # (a load per sample, or one per cylinder)
    ends = 0
    quiet = np.empty(n, dtype=np.bool_)  # at rest through the chunk: nothing to do but count
    for c in range(n):  # a command other than -1, 0, +1 (NaN too) before any sample is taken
        last = state[cols[c], CMD]
        changes = 0
        for i in range(m):
            u = cmd[i, c]
            if u != -1.0 and u != 0.0 and u != 1.0:
                return i, c, np.empty((0, 6))
            if u != last:
                changes += 1
                last = u
        ends += changes
        quiet[c] = changes == 0 and state[cols[c], MOVING] == 0.0
    out = np.empty((ends, 6))
    found = 0
    hold = ring.shape[0]
    width = c_ring.shape[1] - 1  # the running mean's samples (MEAN)
    run_need = int(BELOW * rate)
    min_count = int(MIN_READ * rate)
    cap = d_buf.shape[1]
    for c in range(n):
        j = cols[c]
        st = state[j]
        if quiet[c]:
            if write_ring:
                for i in range(m):
                    ring[int(st[SEEN] + i) % hold, j] = p_in[i, c]
            st[REST] += m
            st[T_PREV] = time[m - 1]
            st[SEEN] += m
            continue
        # in locals what every sample touches (a cylinder at rest touches nothing else)
        last, rest, t_prev, moving, seen = st[CMD], st[REST], st[T_PREV], st[MOVING] > 0.0, int(st[SEEN])
        pos = seen % hold  # the ring's place of this sample
        for i in range(m):
            t, u, pi = time[i], cmd[i, c], p_in[i, c]
            if u == last and not moving:
                rest += 1.0
                if write_ring:
                    ring[pos, j] = pi
                pos = pos + 1 if pos + 1 < hold else 0
                t_prev = t
                continue
            if u != last:
                if moving:  # the move ends: its window, if it closed
                    window = st[PHASE] == 2.0 and st[START] >= 0.0
                    if window:
                        out[found, 0], out[found, 1], out[found, 2] = j, st[DIR], st[T_AT]
                        out[found, 3], out[found, 4], out[found, 5] = st[I_AT], st[T_AT] - st[T_START], st[LAST_STOP]
                        found += 1
                    st[LAST_STOP] = st[DIR] if window else 0.0
                    moving = False
                if u != 0.0:  # a move starts: the supply at rest before it, as full_strokes reads it
                    start = seen + i
                    before = np.nan
                    if start > 0 and rest >= min(hold, start):
                        lo = max(start - hold, 0)
                        rows = np.empty(start - lo)
                        for r in range(lo, start):  # (this chunk's from the chunk: the ring may get it after)
                            rows[r - lo] = ring[r % hold, j] if r < seen else p_in[r - seen, c]
                        before = _nanmedian(rows)
                    moving = True
                    st[DIR], st[BEFORE], st[T0], st[K], st[T_MOVE] = u, before, t, 0.0, t_prev
                    st[PHASE] = 0.0 if before == before else -1.0
                    st[START], st[I_FLOW], st[RUN], st[C_SUM] = -1.0, 0.0, 0.0, 0.0
                    c_ring[j, 0] = 0.0
                rest = 0.0
                last = u
            if moving:
                k = int(st[K])
                # the drop from the rest level: p_in's running mean over the move's last MEAN, the
                # samples before the command in it at the hold level (as ``_flow_window`` has it),
                # the same sums as moving_average's cumulative one
                st[C_SUM] += pi
                c_ring[j, (k + 1) % (width + 1)] = st[C_SUM]
                lo = max(k + 1 - width, 0)
                mean = (st[C_SUM] - c_ring[j, lo % (width + 1)] + (width - (k + 1 - lo)) * st[BEFORE]) / width
                d = st[BEFORE] - mean
                dir_row = 0 if st[DIR] > 0.0 else 1
                a_in, a_out, force, expo = models[dir_row, 0], models[dir_row, 1], models[dir_row, 2], models[dir_row, 3]
                drive = max(a_in * pi - a_out * p_out[i, c] - force - st[DIR] * load[i * per_sample, c], 0.0)
                q = (math.sqrt(drive) if expo == 0.5 else drive ** expo) * (t - t_prev)  # (numpy's ** 0.5 is its sqrt)
                if q != q:
                    q = 0.0  # (as nansum)
                tk = t - st[T0]
                if st[PHASE] == 0.0 and tk > SETTLE + LEVEL:
                    _level(st, d_buf[j], t_buf[j], min_count)
                    if st[START] >= 0.0:  # the flow from the start so far
                        total = 0.0
                        for r in range(int(st[START]), k):
                            total += q_buf[j, r]
                        st[I_FLOW] = total
                        r = int(st[START])
                        st[T_START] = st[T0] + t_buf[j, r - 1] if r > 0 else st[T_MOVE]  # the sample's before it
                if st[PHASE] == 0.0:
                    if k < cap:
                        d_buf[j, k], t_buf[j, k], q_buf[j, k] = d, tk, q
                    else:
                        st[PHASE] = -1.0  # samples faster than the rate said
                elif st[PHASE] == 1.0:
                    if st[START] < 0.0 and d >= st[HALF]:
                        st[START], st[I_FLOW], st[T_START] = k, 0.0, t_prev
                    if d < st[HALF]:
                        if st[RUN] == 0.0:
                            st[I_AT], st[T_AT] = st[I_FLOW], t_prev
                        st[RUN] += 1.0
                        if st[RUN] >= run_need:
                            st[PHASE] = 2.0 if st[START] >= 0.0 else -1.0
                    else:
                        st[RUN] = 0.0
                    if st[START] >= 0.0:
                        st[I_FLOW] += q
                st[K] = k + 1
            else:
                rest += 1.0
            if write_ring:
                ring[pos, j] = pi
            pos = pos + 1 if pos + 1 < hold else 0
            t_prev = t
        st[CMD], st[REST], st[T_PREV], st[MOVING], st[SEEN] = last, rest, t_prev, 1.0 if moving else 0.0, seen + m
    return -1, -1, out[:found]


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
        if not sample_rate > 0:
            raise CalibrationError(f"sample rate {sample_rate}: must be positive")
        n = len(self.names)
        self.calibration, self.memory, self.rate = calibration, int(memory), float(sample_rate)
        self.models = {d: calibration.model(pipe, d) for d in ("extend", "retract")}
        self.pipe = self.models["extend"].pipe
        self.volume = {d: stroke * m.area_in for d, m in self.models.items()}
        self.prior = {d: np.array([calibration.model(pipe, d, c).k / m.k for c in self.names])
                      for d, m in self.models.items()}
        # what each cylinder's own strokes read at calibration (NaN: the face's reference, or none)
        own = {d: [calibration.cylinders.get((c, self.pipe, d)) for c in self.names] for d in self.models}
        self.reading = {d: np.array([np.nan if o is None or o.stroke_k is None else o.stroke_k for o in own[d]])
                        for d in self.models}
        self._models = np.array([[m.area_in, m.area_out, m.force, m.exponent] for m in self.models.values()])
        self.state = np.zeros((n, N_STATE))
        self.state[:, T_PREV] = np.nan
        self.state[:, LAST_STOP] = 0.0 if at_stop is None else np.broadcast_to(np.asarray(at_stop, float), (n,))
        # each cylinder's last HOLD of p_in (a sample's row: its count mod HOLD), the running mean's
        # cumulative sums, and a move's first SETTLE + LEVEL of drops, times and flow integrands
        self.ring = np.full((max(1, int(HOLD * self.rate)), n), np.nan)
        self.in_step = True  # every cylinder fed together so far: the ring written a row per sample
        self._every = np.arange(n)
        self.c_ring = np.zeros((n, max(1, int(MEAN * self.rate)) + 1))
        cap = int((SETTLE + LEVEL) * self.rate * 1.01) + 2
        self.d_buf, self.t_buf, self.q_buf = np.zeros((n, cap)), np.zeros((n, cap)), np.zeros((n, cap))
        # per direction and cylinder: strokes learnt, the running mean of ln k_s + lag/T and its running variance
        self.count = {d: np.zeros(n, dtype=np.int64) for d in self.models}
        self.mean = {d: np.zeros(n) for d in self.models}
        self.var = {d: np.zeros(n) for d in self.models}
        self.strokes: list[tuple[str, str, float, float, float]] = []  # (cylinder, direction, end time [s], k_s, T [s])

    def update(self, time, valve_cmd, p_in, p_out, cylinders=None, load=None) -> list[tuple[str, str, float, float, float]]:
        """Take a chunk of readings (SI): ``time`` (M,), the others (M, N) (or (M,) for one
        cylinder), as :meth:`StrokeEstimator.update` takes them; with ``cylinders`` (names), of
        those cylinders only, in that order (a face whose cylinders are logged on time axes of
        their own is fed axis by axis). ``load`` [N] (+ pushes the rod in): the load on each
        cylinder, (M, N) per sample as the estimator's ``load`` output gives it (its load
        observer's), (N,) or one for all; default none. A stroke under a load the learner is not
        told of reads k off by about half the load's share of the drive: 20 kN pushing the rod in
        at 18 MPa, 2.7 % low extending and 4.3 % high retracting (``tests/test_learning.py``).
        Returns the full strokes that ended in it, each (cylinder, direction, end time [s], k_s,
        the window's duration T [s])."""
        cols = self._every if cylinders is None else self._columns(cylinders)
        time = np.ascontiguousarray(time, dtype=float)
        m, n = len(time), len(cols)
        arrays = []
        for name, a in (("valve_cmd", valve_cmd), ("p_in", p_in), ("p_out", p_out)):
            a = np.asarray(a, dtype=float)
            if not (a.shape == (m, n) or (n == 1 and a.shape == (m,))):
                raise CalibrationError(f"{name}: expected shape ({m}, {n}) (samples, cylinders), got {a.shape}")
            arrays.append(a.reshape(m, n))
        if m == 0 or n == 0:
            return []
        load = np.zeros((1, n)) if load is None else np.asarray(load, dtype=float)
        if load.shape in ((), (n,)) or (n == 1 and load.shape == (1,)):
            load = np.ascontiguousarray(np.broadcast_to(load, (1, n)))
        elif load.shape == (m,) and n == 1:
            load = load.reshape(m, 1)
        if load.shape not in ((1, n), (m, n)):
            raise CalibrationError(f"load: expected shape ({m}, {n}), ({n},) or one value, got {np.shape(load)}")
        load = np.ascontiguousarray(load)
        self.in_step &= cylinders is None
        last = self.state[0, T_PREV] if self.in_step else np.nanmax(self.state[cols, T_PREV], initial=-np.inf)
        bad = np.flatnonzero(~(np.diff(time, prepend=last if last == last else -np.inf) > 0.0))
        if len(bad):
            raise CalibrationError(f"sample {int(self.state[cols, SEEN].max()) + bad[0]} (counting from 0): time "
                                   f"{time[bad[0]]:g} s does not follow the one before; time must strictly increase")
        seen = int(self.state[0, SEEN])
        i, c, rows = _chunk(time, *arrays, load, cols, self.state, self.ring, not self.in_step, self.c_ring, self.d_buf,
                            self.t_buf, self.q_buf, self._models, self.rate)
        if i >= 0:
            j = cols[c]
            raise CalibrationError(f"valve_cmd of cylinder {self.names[j]}, sample {int(self.state[j, SEEN]) + i} "
                                   f"(counting from 0): {arrays[0][i, c]:g} is not -1, 0 or +1")
        if self.in_step:  # the chunk's last HOLD of p_in into the ring, a row per sample (in two where it wraps)
            hold = len(self.ring)
            first = max(m - hold, 0)
            at = (seen + first) % hold
            k = min(m - first, hold - at)
            self.ring[at:at + k] = arrays[1][first:first + k]
            self.ring[:m - first - k] = arrays[1][first + k:]
        new = []
        for j, direction, end, integral, duration, before in rows:
            if before != -direction or not integral > 0.0:  # not from the other stop: no full stroke
                continue
            j, d = int(j), ("extend" if direction > 0 else "retract")
            k_s = self.volume[d] / integral
            lag = self.models[d].stroke_lag
            self._learn(j, d, np.log(k_s) + (lag / duration if np.isfinite(lag) else 0.0))
            new.append((self.names[j], d, float(end), float(k_s), float(duration)))
        self.strokes += new
        return new

    def _columns(self, cylinders) -> np.ndarray:
        index = {c: j for j, c in enumerate(self.names)}
        unknown = [c for c in cylinders if str(c) not in index]
        if unknown:
            raise CalibrationError(f"cylinder {unknown[0]!r}: not one of the learner's ({', '.join(self.names)})")
        return np.array([index[str(c)] for c in cylinders], dtype=np.int64)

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
                # each cylinder against its own reading where it has one, else the face's
                own = np.isfinite(self.reading[d])
                ref = np.where(own, np.log(np.where(own, self.reading[d], 1.0)) - np.log(self.prior[d]), np.log(m.stroke_k))
            else:
                ref = np.full(len(self.names), np.median(self.mean[d][learnt] - np.log(self.prior[d][learnt])))
            n_eff = np.minimum(self.count[d], self.memory)
            spread = learnt & (n_eff > 1)
            # the strokes' scatter about their cylinders' means, pooled (one stroke judges none)
            scatter = float(np.sqrt(np.mean(self.var[d][spread] * n_eff[spread] / (n_eff[spread] - 1)))) if spread.any() else np.nan
            for j in np.flatnonzero(learnt):
                f = float(np.exp(self.mean[d][j] - ref[j]))
                # and what its strokes read now, the reading the next learner starts from
                reading = float(np.exp(self.mean[d][j])) if np.isfinite(m.stroke_lag) else None
                out[(self.names[j], self.pipe, d)] = CylinderK(f, float(f * scatter / np.sqrt(n_eff[j])), int(self.count[d][j]),
                                                               reading)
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

    def calibration_of_one(self) -> Calibration:
        """For a learner of one cylinder (a log that names none): the calibration whose pipe
        layout's models are that cylinder's, each direction's k, its uncertainty and the full
        strokes' reference ``stroke_k`` times the factor learnt (where a stroke was). Its factors
        are read against that reference, so the calibration must have it: a lone cylinder has no
        face to be read against."""
        if len(self.names) != 1:
            raise CalibrationError(f"the learner has {len(self.names)} cylinders: their k are rows of "
                                   "calibration_learnt(), not the pipe layout's")
        if not all(np.isfinite(m.stroke_k) and np.isfinite(m.stroke_lag) for m in self.models.values()):
            raise CalibrationError("one cylinder's k is learnt against the calibration's full strokes' reference "
                                   "(stroke_k_si, stroke_lag_ms), which it has not: self-calibrate from full strokes "
                                   "at two pressures or more for one")
        models, own = dict(self.calibration.models), self.factors()
        for d, m in self.models.items():
            f = own.get((self.names[0], self.pipe, d))
            if f is not None and self.count[d][0]:
                sigma = float(np.hypot(m.k_sigma * f.factor, m.k * np.nan_to_num(f.sigma)))
                models[(self.pipe, d)] = replace(m, k=m.k * f.factor, k_sigma=sigma, stroke_k=m.stroke_k * f.factor)
        source = self.calibration.source + f"; k learnt from {self.names[0]}'s full strokes in operation"
        return replace(self.calibration, models=models, source=source)

"""The compiled loop of the stroke estimator: N cylinders, samples in time order.

Per sample and cylinder: the flow model of the commanded direction (Eqs. 15 and 27 as
calibrated, with the estimated load), the stroke by integrating flow over area (Eq. 18),
clamped to [0, stroke]; an uncertainty that grows with the integrated flow; a stop detector
on the inlet pressure; a load observer on the supply relation; fault flags. The state is carried between calls, so a log can be fed in chunks.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit, types

# parameter columns
(K_E, F_E, N_E, AIN_E, AOUT_E, K_R, F_R, N_R, AIN_R, AOUT_R, STROKE, SIG_REL, P_MAX, TAU_F, TAU_D,
 STOP_FRAC, STOP_MIN_DROP, STOP_MIN_TIME, STOP_SIGMA, STOP_HOLD, DELAY_ON_E, DELAY_OFF_E, DELAY_ON_R,
 DELAY_OFF_R, SLOPE_ON_E, SLOPE_OFF_E, SLOPE_ON_R, SLOPE_OFF_R, DELAY_P_REF, SUP_A, SUP_B, OBSERVE, LOAD_MAX,
 TAU_HOLD, HOLD_SETTLE, LOAD_FRAC, LOAD_MIN_TIME, LOAD_SIGMA, SUP_ERR, LOAD_STEP, SUP_DROP_ERR, LOAD_OFF_E,
 LOAD_OFF_R, HOLD_MEMORY, HOLD_DRIFT, LOAD_MIN_TIME_R, DELAY_ON_RS, SUP_G_E, SUP_G_R, AIR, MODULUS, SHARE_E,
 SHARE_R, RELEASE, DELAY_ON_EU, LOAD_MIN_TIME_MID, LOAD_RAMP, RUN_HOLD, STOP_EVIDENCE) = range(59)
N_PARAM = 59
P_ATM = 101325.0
# state columns
(X, SIG, T_LAST, CMD, P_HOLD, P_FILT, D_SLOW, D_PEAK, T_MOVE, AT_STOP, Q_LAST, HAVE_T, HAVE_HOLD, T_BELOW,
 CMD_RAW, T_CHANGE, LOAD, T_SNAP, N_HOLD, S_MOVE, D_LEVEL,
 ACC_N, ACC_S, ACC_SS, SNAP_N, SNAP_S, SNAP_SS, OK_N, OK_S, OK_SS, POW_INV, POW_P, D_LVL,
 T_UNSTEADY, HOLD_VAR, HOLD_SE2, P_FAST, N_FAST, HOLD_W, HOLD_SE2_0, HOLD_AT_MOVE) = range(41)
# the load observer's Kalman filter (``_posterior``): its states (the load, the hold level's error, the
# supply relation's error in extending moves and in retracting ones), their covariance (4 x 4, row-major),
# and the latest sample's sensitivity of the load it implies to each state (H; the load's own is 1)
N_KF = 4
KM, KP, KH = 41, 41 + N_KF, 41 + N_KF + N_KF * N_KF
MOVE_FROM_STOP = KH + N_KF  # whether the current move started at a stop (1) or from mid-stroke (0)
LAST_DIR = MOVE_FROM_STOP + 1  # the direction of the last move (+1, -1; 0 before the first)
REVERSAL = LAST_DIR + 1  # 1 while the latest command reversed a move without a rest
FILL = REVERSAL + 1  # m of stroke the move's flow still compresses into its chamber before the piston follows
RUN_ON = FILL + 1  # m (signed) the chamber's expansion still carries the piston after the valve-off
# the run-on's shape in the output (the estimate integrates at full flow to the stop delay; the piston
# slows from RUN_HOLD after the off command): the direction of the move running on (0: none), its
# speed at RUN_HOLD [m/s], the distance integrated since [m], the shape's time constant [s], and
# how far the output x lags the integrated one [m]
RUN_DIR, RUN_V, RUN_D, RUN_TAU, RUN_GAP = RUN_ON + 1, RUN_ON + 2, RUN_ON + 3, RUN_ON + 4, RUN_ON + 5
STOP_LLR = RUN_GAP + 1  # the stop detector's evidence that the drop has gone (a CUSUM of log-likelihood ratios)
STALL = STOP_LLR + 1  # the drop gone far from the stop, the flow held at 0: 1 (a stall or a dip), 2 (a stall)
X_START = STALL + 1  # m: the estimate where the move began
HELD = X_START + 1  # m: the distance the model's flow would have moved a stalled piston (restored if it was a dip)
D_LVL0 = HELD + 1  # Pa: the drop's 0.2 s means when the stall was called
# a command that ended before the flow it opens had started (a pulse shorter than the on delay): the
# valve still opens, the flow from the on delay after the pulse began to the off delay after it ended.
# While its opening is pending the command stays the pulse's (CMD_RAW), PULSE is 1 and T_PULSE is when
# the pulse began [s]. A pulse shorter than the valve's travel (``run_on_hold``: its dead time and half
# its closing) opens its port part way, in proportion: the share of its flow that leaves out
# (PULSE_CUT, m of stroke) is withheld at its start, as the chamber's compression is (FILL)
PULSE, T_PULSE, PULSE_CUT = D_LVL0 + 1, D_LVL0 + 2, D_LVL0 + 3
N_STATE = PULSE_CUT + 1
RUN_ON_TAU = 0.05  # s: the expansion's time constant after the valve-off (the estimate follows it, not jumps)
LOAD_PRIOR, B_HOLD, E_EXT, E_RET = KM, KM + 1, KM + 2, KM + 3
LOAD_VAR, P_BB, VAR_EXT, VAR_RET = (KP + (N_KF + 1) * i for i in range(N_KF))  # the variances
S_SENS = KH + 1
# flag bits
BAD_SAMPLE = 1  # a pressure is NaN or out of range: the flow is held, the uncertainty grows
STOP_DETECTED = 2  # the pressure signature of a stop: re-zeroed to the stop
AT_A_STOP = 4  # resting at a stop since it was detected
STALLED = 8  # flow stopped far from any stop (a stall or a load): not re-zeroed
NO_HOLD_REFERENCE = 16  # a move began without a hold before it: no stop detection
SNAPSHOT = 0.1  # s: the load observer keeps what it learnt only this long after
T_CORR = 0.14  # s: two samples of the filtered drop this far apart are independent (2 x 70 ms)
MIN_EVIDENCE = 0.2  # s of steady samples (their weights' sum) before a move's evidence counts (its scatter is known)
POW_SPAN = 0.1  # the power form's Taylor series holds within ±10 % of its anchor
TAU_LEVEL = 0.2  # s: the drop's level (the stop detector's, the load observer's) is the peak of the drop filtered this slowly
MATCH = 2.0  # standard deviations of a move's evidence about the prior beyond which the load has changed
RELATION_SPAN = 3e6  # Pa of supply pressure over which the supply relation's error changes (an assumption)
LEVEL_FROM = 0.5  # s into a move before that peak is taken: past the hoses' filling, whose swings would set it high
LEVEL_Z = 5.0  # the peak of noise alone through the 0.2 s means over a long move is ~3.5 of their sigma (750 samples of it in 300 s)
# a stop detected short of the estimate's reach may be the stop all the same, the estimate behind a
# piston that a load it does not know helped along: it is taken for the stop within how far a load of
# STALL_LOAD_Z of the load's spread (the observer's posterior, else ``load_sigma``: 2 x 15 kN, the
# loads assumed on a support) would have carried the piston ahead (``_lag``); beyond that, a stall
STALL_LOAD_Z = 2.0
# s: a stall that ends this soon was a dip of the drop, not a stall (its held distance restored);
# by then the 0.2 s means of a drop that did go have fallen to e^-2 of where they were
STALL_SETTLE = 2.0 * TAU_LEVEL


@njit(cache=True, inline="always")
def _posterior(st, n, s, ss, dt, var0, keep):
    """The load after a move's evidence, as a Kalman filter of four states (means ``KM``,
    covariance ``KP`` in the state row ``st``): the load L; the error b of the hold level (the
    supply pressure at rest every drop of the move is measured from); the supply relation's
    error in extending moves and in retracting ones, each in units of its standard error (prior
    N(0, 1)). ``n`` samples of the load at which the cylinder model and the supply relation
    agree (sum ``s``, sum of squares ``ss``) measure H·(L, b, e, e') with H as the latest sample
    had it (``KH``): 1 for the load; ∂load/∂b, of opposite sign extending and retracting, so
    moves of both directions from one hold level tell L from b; the size of the relation's
    error as a load, in this move's direction only. That error is one for every move of a
    direction at a supply pressure (the relation's bias there, not the move's own), so a move
    whose load has changed shows against what the earlier moves learnt of it. The mean's own
    variance is its scatter over the independent samples (one per T_CORR). Where the mean lies
    beyond MATCH standard deviations of its predicted spread about a prior that earlier moves
    have narrowed (the load's variance below the first prior's ``var0``), the load has changed
    by more than the prior allows: its variance grows by the excess, to make the two
    consistent (covariance matching, an adaptive Kalman filter's rule; the first prior is the
    spread of loads assumed, not an estimate that can go stale). Returns the load; with
    ``keep`` the posterior becomes the prior in ``st``."""
    if n * dt < MIN_EVIDENCE:
        return st[LOAD_PRIOR]
    m = s / n
    scatter = max(ss / n - m * m, 0.0) / max(n * dt / T_CORR, 1.0)
    y = m
    ph0 = ph1 = ph2 = ph3 = 0.0  # P·Hᵀ
    for j in range(N_KF):
        hj = st[KH + j]
        y -= hj * st[KM + j]
        ph0 += st[KP + j] * hj
        ph1 += st[KP + N_KF + j] * hj
        ph2 += st[KP + 2 * N_KF + j] * hj
        ph3 += st[KP + 3 * N_KF + j] * hj
    hph = ph0 * st[KH] + ph1 * st[KH + 1] + ph2 * st[KH + 2] + ph3 * st[KH + 3]
    spread = hph + scatter
    grow = 0.0
    if st[LOAD_VAR] < var0 and y * y > MATCH * MATCH * spread:
        grow = y * y - spread  # the load's variance grows by this: H = (1, ...) adds it to P·Hᵀ's first
        ph0 += grow
        hph += grow
    innovation_var = hph + scatter
    load = st[LOAD_PRIOR] + ph0 / innovation_var * y
    if keep:
        st[LOAD_VAR] += grow
        phs = (ph0, ph1, ph2, ph3)
        for i in range(N_KF):
            ki = phs[i] / innovation_var
            st[KM + i] += ki * y
            for j in range(N_KF):
                st[KP + N_KF * i + j] -= ki * phs[j]
    return load


@njit(cache=True, inline="always")
def _take_back(st, dt, var0):
    """The load observer forgets what it learnt since its last kept snapshot (0.1-0.2 s ago:
    it may have seen a stop coming) and returns the load from what it kept."""
    st[ACC_N], st[ACC_S], st[ACC_SS] = st[OK_N], st[OK_S], st[OK_SS]
    st[SNAP_N], st[SNAP_S], st[SNAP_SS] = st[OK_N], st[OK_S], st[OK_SS]
    return _posterior(st, st[ACC_N], st[ACC_S], st[ACC_SS], dt, var0, False)


@njit(cache=True, inline="always")
def _carry(st, i, w, var):
    """State ``i`` of the load observer's filter carried into a new move in the share ``w`` of
    it that still holds (the rest new and independent): its mean and its covariances with the
    others times w, its variance ``var``."""
    st[KM + i] *= w
    for j in range(N_KF):
        st[KP + N_KF * i + j] *= w
        st[KP + N_KF * j + i] *= w
    st[KP + (N_KF + 1) * i] = var


@njit(cache=True, inline="always")
def _power(drive, n, inv_d0, p0):
    """``drive**n`` and the anchor it was taken from: where ``drive`` is within ±10 % of the
    anchor d0 (given as ``inv_d0 = 1/d0``, ``p0 = d0**n``), p0·(1 + u)^n by its Taylor series
    to u⁴, u = drive/d0 − 1; the remainder is C(n, 5)·u⁵·(1 + ξ)^(n−5), below 1e-6 relative
    for 0 < n ≤ 1 (|C(n, 5)| ≤ 0.03, |u|⁵ ≤ 1e-5, (1 + ξ)^(n−5) ≤ 0.9^−5 = 1.7). Otherwise
    exactly, and it becomes the anchor. Within a move the drive changes by the pressure noise,
    so an exp and a log are paid now and then instead of at every sample."""
    u = drive * inv_d0 - 1.0
    if abs(u) <= POW_SPAN:
        c2 = n * (n - 1.0) * 0.5
        c3 = c2 * (n - 2.0) / 3.0
        c4 = c3 * (n - 3.0) * 0.25
        return p0 * (1.0 + u * (n + u * (c2 + u * (c3 + u * c4)))), inv_d0, p0
    p = math.exp(n * math.log(drive))
    return p, 1.0 / drive, p


@njit(cache=True, inline="always")
def _flow(k, force, n, a_in, a_out, p_in, p_out, inv_d0, p0):
    """Q = k·max(A_in·p_in − A_out·p_out − F, 0)^n (Eqs. 15, 27), and the power's anchor."""
    drive = a_in * p_in - a_out * p_out - force
    if drive <= 0.0:
        return 0.0, inv_d0, p0
    if n == 0.5:
        return k * math.sqrt(drive), inv_d0, p0
    p, inv_d0, p0 = _power(drive, n, inv_d0, p0)
    return k * p, inv_d0, p0


@njit(cache=True, inline="always")
def _level_sigma(scatter, dt):
    """The noise [Pa] of the drop's 0.2 s means (TAU_LEVEL) for samples of variance ``scatter``
    [Pa²] ``dt`` apart: σ² = scatter·dt/(2·TAU_LEVEL), an exponential mean's variance factor."""
    return math.sqrt(scatter * dt / (2.0 * TAU_LEVEL))


@njit(cache=True)
def _lag(dist, seconds, k, n, area, load_sd):
    """How far [m] a piston can be ahead of an estimate that integrated ``dist`` [m] in a move of
    ``seconds`` by Q = k·drive^n over ``area``: a load STALL_LOAD_Z·``load_sd`` [N] beyond the
    estimate's, helping, scales the flow by (1 + ΔL/drive)^n, the drive taken as the one that
    gives the move's mean flow (area·dist/seconds; the valve's opening in the seconds makes it
    lower, the lag larger). Evaluated where a stop is detected only: nothing per sample."""
    if dist <= 0.0 or seconds <= 0.0 or k <= 0.0:
        return 0.0
    drive = math.exp(math.log(area * dist / (seconds * k)) / n)
    return dist * (math.exp(n * math.log1p(STALL_LOAD_Z * load_sd / drive)) - 1.0)


@njit(cache=True, inline="always")
def _mean_step(x, mean, n, gain, fvar):
    """One more sample ``x`` into a mean: plain over the first samples, then running with
    ``gain`` = dt/(tau + dt) once n·gain >= 1. Returns the mean, the count, the sample's
    weight w, and the mean's variance as a multiple of the samples' (1/n plain; running
    ``fvar`` = g/(2 − g), the sum of the squared weights of an exponential mean)."""
    n += 1.0
    if n * gain >= 1.0:
        return mean + gain * (x - mean), n, gain, fvar
    w = 1.0 / n
    return mean + w * (x - mean), n, w, w


@njit(cache=True, inline="always")
def _compression(d, x, stroke, p_hold, load, air, modulus, share_e, share_r, area_e):
    """How far [m] a move in direction ``d`` starts short (and, times the release share, runs on)
    for the compression of its filling chamber's fluid: the chamber's length (the rod-less one
    is x long, the rod one stroke - x) times the fluid's relative volume change from the rest
    pressure to the moving one, share·p_hold. The emulsion's entrained air (``air`` of its
    volume at atmospheric pressure, compressed isothermally) and its liquid (bulk modulus
    ``modulus``), as the simulator's fluid. At rest the rod chamber is open to the return (0
    gauge) and the rod-less chamber locked by the check valve, holding a load that pushes the
    rod in (its air already compressed by it)."""
    if d > 0.0:
        length, p_ch, p_rest = x, share_e * p_hold, max(load, 0.0) / area_e
    else:
        length, p_ch, p_rest = stroke - x, share_r * p_hold, 0.0
    if p_ch <= p_rest:
        return 0.0
    dv = air * P_ATM * (1.0 / (p_rest + P_ATM) - 1.0 / (p_ch + P_ATM)) + (p_ch - p_rest) / modulus
    return dv * length


@njit(cache=True)
def release_at(prm, state, direction, target):
    """Per cylinder, how far [m] the filling chamber's expansion will carry a move in
    ``direction`` past the valve-off if it ends at ``target`` (what the estimator adds there)."""
    n = prm.shape[0]
    out = np.zeros(n)
    for j in range(n):
        pr, st = prm[j], state[j]
        if pr[MODULUS] > 0.0 and direction[j] != 0.0:
            out[j] = direction[j] * pr[RELEASE] * _compression(
                direction[j], min(max(target[j], 0.0), pr[STROKE]), pr[STROKE], st[P_HOLD] if st[HAVE_HOLD] > 0.0 else 0.0,
                st[LOAD], pr[AIR], pr[MODULUS], pr[SHARE_E], pr[SHARE_R], pr[AIN_E])
    return out


@njit(cache=True, inline="always")
def knows_rest(n_rest, dt):
    """Whether ``n_rest`` samples at rest ``dt`` [s] apart are MIN_EVIDENCE of them, to within half a
    sample (400 samples of 0.5 ms are 0.2 s however the clock's steps round). Scalars in the loop;
    arrays through its ``py_func`` (``StrokeEstimator.knows_the_rest``)."""
    return n_rest * dt >= MIN_EVIDENCE - 0.5 * dt


@njit(cache=True, inline="always")
def _reach(pr, st, c, x, sig, t_move, lag):
    """How far [m] short of the stop of a move in direction ``c`` a stop the drop shows is that
    stop: the estimate's own 4 sigma (``sig``) or 5 % of the stroke, and with ``lag`` how far a
    load of STALL_LOAD_Z of the load's spread (the observer's posterior, else ``load_sigma``)
    could have carried the piston ahead of the estimate ``x`` over the move so far (``_lag``)."""
    reach = max(4.0 * sig, 0.05 * pr[STROKE])
    if lag:
        observe = pr[OBSERVE] > 0.0 and pr[SUP_A] + pr[SUP_B] > 0.0
        load_sd = math.sqrt(st[LOAD_VAR]) if observe and st[LOAD_VAR] > 0.0 else pr[LOAD_SIGMA]
        ext = c > 0.0
        reach += _lag(c * (x - st[X_START]), t_move, pr[K_E] if ext else pr[K_R], pr[N_E] if ext else pr[N_R],
                      pr[AIN_E] if ext else pr[AIN_R], load_sd)
    return reach


# The loop's signatures: the readings (N, M) C-ordered rows (``update_by_cylinder``) or the
# F-ordered transposes ``update`` reads in place, read-only (a log's channels may be: a writable
# array converts), the rest C-ordered. numba's lazy dispatch compiled one loop per combination of
# layout and writeability it met, four per variant (64 s in all on this VM, 26 s for these two);
# one signature for any layout ('A') compiled once (21 s) but ran 4-5 % slower in one of two runs
# alternated with the lazy loops in one process (200 cylinders x 20 000 samples); these two as fast.
def _signature(layout):
    reading = types.Array(types.float64, 2, layout, readonly=True)
    out = types.Array(types.float64, 2, "C")
    return types.int64(types.Array(types.float64, 1, "C", readonly=True), reading, reading, reading,
                       types.Array(types.float64, 2, "C", readonly=True), out, out, out, out, out,
                       types.Array(types.uint8, 2, "C"), types.int64)


RUN_SIGNATURES = [_signature("C"), _signature("F")]


@functools.cache
def _kernel(observer):
    """The loop, compiled on first use with the load observer's code (``observer`` True; it runs
    for the cylinders whose parameters ask for it) or without it: ``observer`` is a constant to
    the compiler, and the loop without the observer's code keeps more of its state in registers
    (6-8 % faster in one session's A/B on benchmarks/estimation.py's two faces).

    ``fastmath={"contract"}`` lets the compiler fuse a multiply and an add into one FMA (one
    rounding instead of two; no other fast-math licence, so the NaN tests and the order of the
    operations stay): the chains of dependent arithmetic per sample get shorter, and the estimate
    moves by rounding only (at most 5e-12 mm over benchmarks/estimation.py's accuracy runs, every
    figure the same). With that and the outputs' column as an unsigned index (numba wraps a
    negative index around: a test and a select per store) the loop alone ran 1.27x as fast (two
    runs alternated with the loop before: 6.5-6.9 against 5.1-5.4e7 samples/s)."""

    @njit(RUN_SIGNATURES, cache=True, error_model="numpy", fastmath={"contract"})
    def run(time, cmd, p_in, p_out, prm, state, x_out, sig_out, q_out, load_out, flags_out, at):
        n, m = cmd.shape
        if n == 0 or m == 0:
            return -1
        t_prev = state[0, T_LAST]
        have = state[0, HAVE_T] > 0.0
        steps = np.empty(m)  # one time axis for all cylinders: check it and take its steps once
        for i in range(m):
            if have and not time[i] > t_prev:
                return i
            steps[i] = time[i] - t_prev if have else 0.0
            t_prev = time[i]
            have = True
        # the filters' gains dt/(tau + dt) per sample, shared by cylinders with the same taus
        gain_f, gain_d, gain_h, gain_s, gain_l = np.empty(m), np.empty(m), np.empty(m), np.empty(m), np.empty(m)
        fvar_h, fvar_s = np.empty(m), np.empty(m)  # the running means' variance factors g/(2 - g)
        for i in range(m):
            gain_l[i] = steps[i] / (TAU_LEVEL + steps[i])
        taus = np.full(4, -1.0)
        for j in range(n):
            pr = prm[j]
            if pr[TAU_F] != taus[0] or pr[TAU_D] != taus[1] or pr[TAU_HOLD] != taus[2] or pr[HOLD_MEMORY] != taus[3]:
                taus[0], taus[1], taus[2], taus[3] = pr[TAU_F], pr[TAU_D], pr[TAU_HOLD], pr[HOLD_MEMORY]
                for i in range(m):
                    gain_f[i] = steps[i] / (taus[0] + steps[i])
                    gain_d[i] = steps[i] / (taus[1] + steps[i])
                    gain_h[i] = steps[i] / (taus[2] + steps[i])
                    gain_s[i] = steps[i] / (taus[3] + steps[i])
                    fvar_h[i] = gain_h[i] / (2.0 - gain_h[i])
                    fvar_s[i] = gain_s[i] / (2.0 - gain_s[i])
            k_e, f_e, n_e, ain_e, aout_e = pr[K_E], pr[F_E], pr[N_E], pr[AIN_E], pr[AOUT_E]
            k_r, f_r, n_r, ain_r, aout_r = pr[K_R], pr[F_R], pr[N_R], pr[AIN_R], pr[AOUT_R]
            stroke, sig_rel, p_max = pr[STROKE], pr[SIG_REL], pr[P_MAX]
            inv_ain_e, inv_ain_r = 1.0 / ain_e, 1.0 / ain_r
            frac, min_drop = pr[STOP_FRAC], pr[STOP_MIN_DROP]
            min_time, stop_sig, stop_hold = pr[STOP_MIN_TIME], pr[STOP_SIGMA], pr[STOP_HOLD]
            on_e0, off_e0, on_r0, off_r0 = pr[DELAY_ON_E], pr[DELAY_OFF_E], pr[DELAY_ON_R], pr[DELAY_OFF_R]
            on_rs0, on_eu0 = pr[DELAY_ON_RS], pr[DELAY_ON_EU]
            s_on_e, s_off_e, s_on_r, s_off_r = pr[SLOPE_ON_E], pr[SLOPE_OFF_E], pr[SLOPE_ON_R], pr[SLOPE_OFF_R]
            p_ref = pr[DELAY_P_REF]
            g_off_e, g_off_r = pr[LOAD_OFF_E], pr[LOAD_OFF_R]
            sup_a, sup_b, load_max, load_step = pr[SUP_A], pr[SUP_B], pr[LOAD_MAX], pr[LOAD_STEP]
            sup_g_e, sup_g_r = pr[SUP_G_E], pr[SUP_G_R]
            air, modulus, share_e, share_r, release = pr[AIR], pr[MODULUS], pr[SHARE_E], pr[SHARE_R], pr[RELEASE]
            hold_settle, load_frac, load_t0_e, load_t0_r = pr[HOLD_SETTLE], pr[LOAD_FRAC], pr[LOAD_MIN_TIME], pr[LOAD_MIN_TIME_R]
            load_sig, sup_err, drop_err, ramp = pr[LOAD_SIGMA], pr[SUP_ERR], pr[SUP_DROP_ERR], pr[LOAD_RAMP]
            run_hold, evidence = pr[RUN_HOLD], pr[STOP_EVIDENCE]
            var0 = load_sig * load_sig
            observe = observer and sup_a + sup_b > 0.0 and pr[OBSERVE] > 0.0
            st = state[j]
            x, sig, t_last, c, p_hold, p_filt = st[X], st[SIG], st[T_LAST], st[CMD], st[P_HOLD], st[P_FILT]
            d_slow, d_peak, t_move, at_stop, q_last = st[D_SLOW], st[D_PEAK], st[T_MOVE], st[AT_STOP], st[Q_LAST]
            have_t, have_hold, t_below = st[HAVE_T], st[HAVE_HOLD], st[T_BELOW]
            cmd_raw, t_change = st[CMD_RAW], st[T_CHANGE]
            load, t_snap, n_hold = st[LOAD], st[T_SNAP], st[N_HOLD]
            p_fast, n_fast, hold_var, drift = st[P_FAST], st[N_FAST], st[HOLD_VAR], pr[HOLD_DRIFT]
            if observe and st[LOAD_VAR] == 0.0:  # never observed: the prior
                st[LOAD_VAR] = var0
                st[VAR_EXT] = st[VAR_RET] = 1.0  # the relation's errors, in standard errors
                st[KH] = 1.0
            s_move, d_level, d_lvl, t_unsteady = st[S_MOVE], st[D_LEVEL], st[D_LVL], st[T_UNSTEADY]
            pw_inv, pw_p = st[POW_INV], st[POW_P]
            run_dir, run_v, run_d, run_tau, run_gap = st[RUN_DIR], st[RUN_V], st[RUN_D], st[RUN_TAU], st[RUN_GAP]
            llr = st[STOP_LLR]
            inv_var = 1.0 / max(hold_var, 1.0)  # the samples' scatter at rest before the move (1 Pa² at least)
            for i in range(m):
                t = time[i]
                flag = 0
                dt = steps[i]
                t_last = t
                have_t = 1.0
                # the valve acts on a command after its response time (per direction); a reversal
                # is a close then an open, both timed from the one command
                raw = cmd[j, i]
                if raw != cmd_raw and (st[PULSE] == 0.0 or raw != 0.0):  # (a pulse's end is seen once)
                    if raw == 0.0 and c == 0.0 and cmd_raw != 0.0:  # a pulse: its opening stays pending
                        st[PULSE], st[T_PULSE] = 1.0, t_change
                    else:
                        cmd_raw = raw
                        st[PULSE] = 0.0
                    t_change = t
                    st[REVERSAL] = 1.0 if c != 0.0 and raw == -c else 0.0
                    run_dir = c if raw == 0.0 and at_stop == 0.0 and st[STALL] == 0.0 else 0.0  # a valve-off: the run-on begins
                    run_d = run_gap = 0.0
                c_new = c
                if cmd_raw != c:  # (the command, or a pulse's pending opening)
                    # the delays drift with the supply pressure (the hold level before the move), the
                    # stop delays with the load (the estimated one) too: one pushing the rod in stops
                    # an extension sooner and carries a retraction on as the hoses unload into the
                    # closed valve. Not at a reversal, where the old side opens to the return at once:
                    # there the old flow ends as soon under a load as without (the simulator's
                    # retraction -> extension at 5.5 and 31.5 MPa, 0 and 20 kN: within 2 ms)
                    dp_ref = p_hold - p_ref if have_hold > 0.0 else 0.0
                    load_at_rest = load if raw == 0.0 else 0.0
                    # an extension after a retraction from mid-stroke starts later: the rod-less
                    # chamber rests drained below 0 gauge, its air expanded. At the retracted stop it
                    # is no longer than its dead volume, whether the stop was detected or the estimate
                    # only ran into it (a valve-off as the piston arrives: the arrival's ringing hides
                    # the stop from the detector); after an extension it is locked full
                    drained = st[LAST_DIR] < 0.0 and st[REVERSAL] == 0.0 and x > 0.0
                    on_e = max((on_e0 if drained else on_eu0) + s_on_e * dp_ref, 0.0)
                    off_e = max(off_e0 + s_off_e * dp_ref + g_off_e * load_at_rest, 0.0)
                    # a retraction from the extended stop starts apart: the valve held on against the
                    # stop filled the rod-less chamber to the supply pressure, and the check valve
                    # locked it there (so only a detected stop: one the estimate ran into may have
                    # been left as the piston arrived, the chamber at its moving pressure)
                    on_r = max((on_rs0 if at_stop > 0.0 and x >= stroke else on_r0) + s_on_r * dp_ref, 0.0)
                    off_r = max(off_r0 + s_off_r * dp_ref + g_off_r * load_at_rest, 0.0)
                    if raw == 0.0:  # the run-on's shape: full speed to run_hold, then slowing
                        run_tau = max((off_e if c > 0.0 else off_r) - run_hold, 1e-3)
                    if c == 0.0 and st[PULSE] > 0.0:  # a pulse's opening
                        if t - st[T_PULSE] >= (on_e if cmd_raw > 0.0 else on_r):
                            # its flow ends off delay after its end, and may end before it starts; its
                            # port opens the pulse's share of the valve's travel
                            # (a command given again before the flow came: the move goes on as one)
                            left = t_change + (off_e if cmd_raw > 0.0 else off_r) - t
                            if raw != 0.0 or left > 0.0:
                                c_new = cmd_raw
                            if raw == 0.0 and left > 0.0:
                                share = min((t_change - st[T_PULSE]) / max(run_hold, 1e-3), 1.0)
                                q_pulse, pw_inv, pw_p = _flow(k_e, f_e + load, n_e, ain_e, aout_e, p_in[j, i], p_out[j, i], pw_inv, pw_p) \
                                    if cmd_raw > 0.0 else _flow(k_r, f_r - load, n_r, ain_r, aout_r, p_in[j, i], p_out[j, i], pw_inv, pw_p)
                                st[PULSE_CUT] = (1.0 - share) * q_pulse * (inv_ain_e if cmd_raw > 0.0 else inv_ain_r) * left
                            cmd_raw = raw
                            st[PULSE] = 0.0
                    elif c == 0.0:
                        if t - t_change >= (on_e if raw > 0.0 else on_r):
                            c_new = raw
                    elif t - t_change >= (off_e if c > 0.0 else off_r):
                        c_new = 0.0
                        if raw != 0.0 and t - t_change >= (on_e if raw > 0.0 else on_r):
                            c_new = raw
                pi = p_in[j, i]
                po = p_out[j, i]
                # in range (a NaN compares false)
                good = (pi >= -0.5e6) & (pi <= p_max) & (po >= -0.5e6) & (po <= p_max)
                if c_new != c:  # a new effective command: a new move (or a hold)
                    if c_new != 0.0 and c == 0.0 and have_hold == 0.0:
                        flag |= NO_HOLD_REFERENCE
                    if observe and c != 0.0 and raw == 0.0:  # the flow ended with a run-on that changes with the load
                        s_move += q_last * inv_ain_e * g_off_e if c > 0.0 else -q_last * inv_ain_r * g_off_r
                    if observe and st[ACC_N] > 0.0:  # a move ends: what it showed becomes the prior
                        post = _posterior(st, st[ACC_N], st[ACC_S], st[ACC_SS], dt, var0, True)
                        st[LOAD_VAR] += load_step * load_step
                        if at_stop == 0.0:  # the move integrated with the old load (a stop has re-zeroed it)
                            x = min(max(x + s_move * (post - load), 0.0), stroke)
                        load = post
                        for col in range(ACC_N, OK_SS + 1):
                            st[col] = 0.0
                    if observe and c_new != 0.0:
                        # a move starts from the hold level as it is now: the part of it that is the
                        # level the last move started from (weight w) keeps that error, the rest is
                        # new samples, independent: b -> w·b, P_Lb -> w·P_Lb, and P_bb takes the new
                        # level's variance less what it shares with the old
                        w_old = st[HOLD_W]
                        _carry(st, 1, w_old, max(w_old * w_old * (st[P_BB] - st[HOLD_SE2_0]) + st[HOLD_SE2], 0.0))
                        st[HOLD_SE2_0] = st[HOLD_SE2]
                        st[HOLD_W] = 1.0
                        # the supply relation's errors hold at the supply pressure they were learnt at,
                        # and are forgotten over RELATION_SPAN of a change of it
                        rho = math.exp(-abs(p_hold - st[HOLD_AT_MOVE]) / RELATION_SPAN) if st[HOLD_AT_MOVE] > 0.0 else 1.0
                        for e in (E_EXT - KM, E_RET - KM):
                            _carry(st, e, rho, rho * rho * st[KP + (N_KF + 1) * e] + (1.0 - rho * rho))
                        st[HOLD_AT_MOVE] = p_hold
                    if modulus > 0.0 and st[REVERSAL] == 0.0:  # (a reversal: both chambers stay pressurised)
                        # the filling chamber's fluid is compressed from its rest pressure to the moving
                        # one before the piston follows; after the valve closes part of it expands
                        # into the run-on (_compression). The estimate follows both as the piston
                        # does: the move's first flow fills the compression (FILL) before x moves,
                        # and the expansion comes over RUN_ON_TAU after the valve-off, not at once
                        p_h = p_hold if have_hold > 0.0 else 0.0
                        if c != 0.0 and at_stop == 0.0 and st[STALL] == 0.0:  # (a stalled piston runs on no further)
                            filled = _compression(c, x, stroke, p_h, load, air, modulus, share_e, share_r, ain_e) - st[FILL]
                            st[RUN_ON] = c * release * max(filled, 0.0)
                        if c_new != 0.0:
                            x = min(max(x + st[RUN_ON], 0.0), stroke)  # what is left of the last run-on, at once
                            st[RUN_ON] = 0.0
                            st[FILL] = _compression(c_new, x, stroke, p_h, load, air, modulus, share_e, share_r, ain_e)
                    else:
                        st[RUN_ON] = 0.0
                    if c_new == 0.0 or st[REVERSAL] > 0.0 or modulus <= 0.0:
                        st[FILL] = 0.0
                    st[FILL] += st[PULSE_CUT]  # (a pulse's part-open port: what it does not pass)
                    st[PULSE_CUT] = 0.0
                    c = c_new
                    t_move = 0.0
                    s_move = 0.0
                    d_level = 0.0
                    d_lvl = 0.0
                    t_unsteady = 0.0
                    t_snap = 0.0
                    d_slow = 0.0
                    d_peak = 0.0
                    t_below = 0.0
                    llr = 0.0
                    st[STALL] = 0.0
                    if c != 0.0:
                        inv_var = 1.0 / max(hold_var, 1.0)
                        st[X_START] = x
                        st[MOVE_FROM_STOP] = at_stop
                        st[LAST_DIR] = c
                        at_stop = 0.0
                        if have_hold > 0.0:
                            p_filt = p_hold
                q = 0.0
                if c == 0.0 and st[RUN_ON] != 0.0:
                    step = st[RUN_ON] * min(dt / RUN_ON_TAU, 1.0)
                    x = min(max(x + step, 0.0), stroke)
                    st[RUN_ON] -= step
                if c == 0.0:
                    # the supply pressure at rest, once the closing transient has passed: the
                    # reference of the stop detector and of the supply relation
                    if good and raw == 0.0 and (have_hold == 0.0 or t - t_change >= hold_settle):
                        # two means of the samples at rest: over tau_hold, and over hold_memory
                        # as long as the supply stays where the short one says (their difference
                        # within hold_drift times the root of their variances' sum, a bound on
                        # the difference's own); the long one is the level. The samples' variance
                        # gives their standard errors: the level's is a bias every drop of the
                        # next move shares (the load observer's error model)
                        delta = pi - p_fast
                        p_fast, n_fast, w, f_fast = _mean_step(pi, p_fast, n_fast, gain_h[i], fvar_h[i])
                        hold_var = (1.0 - w) * (hold_var + w * delta * delta)
                        p_hold, n_hold, w_slow, f_slow = _mean_step(pi, p_hold, n_hold, gain_s[i], fvar_s[i])
                        restart = (p_hold - p_fast) ** 2 > drift * drift * hold_var * (f_fast + f_slow)
                        if restart:
                            p_hold, n_hold, f_slow = p_fast, min(n_fast, 1.0 / f_fast), f_fast  # it moved
                        have_hold = 1.0
                        if observe:
                            st[HOLD_SE2] = hold_var * f_slow
                            st[HOLD_W] = 0.0 if restart else st[HOLD_W] * (1.0 - w_slow)
                elif at_stop > 0.0:
                    flag |= AT_A_STOP
                else:
                    t_move += dt
                    if good:
                        # the load (+ pushes the rod in) opposes extension and helps retraction
                        if c > 0.0:
                            q, pw_inv, pw_p = _flow(k_e, f_e + load, n_e, ain_e, aout_e, pi, po, pw_inv, pw_p)
                        else:
                            q, pw_inv, pw_p = _flow(k_r, f_r - load, n_r, ain_r, aout_r, pi, po, pw_inv, pw_p)
                        q_last = q
                        # stop detector: the drop along the supply line (hold level - p_in) vanishes
                        p_filt += gain_f[i] * (pi - p_filt)
                        if have_hold > 0.0:
                            d = p_hold - p_filt
                            d_slow += gain_d[i] * (d - d_slow)
                            if t_move > min_time:
                                d_peak = max(d_peak, d_slow)
                            d_lvl += gain_l[i] * (d - d_lvl)
                            if t_move > LEVEL_FROM:
                                d_level = max(d_level, d_lvl)
                            late = t_move > 2.0 * min_time
                            below = late & (d < frac * d_peak)
                            if late:
                                # and the evidence that the drop has gone: per sample the log-likelihood
                                # ratio of "no drop" against "the drop at its level" (the samples' noise
                                # Gaussian, white, with the scatter at rest), summed while it grows
                                # (Page's CUSUM). A drop large against the noise gives it at once; a
                                # small one (DN10 at 5 MPa: 35 kPa against 0.1 MPa) only over many
                                # samples, where the filtered drop's brief dips would pass for a stop
                                llr = max(llr + d_level * inv_var * (0.5 * d_level - (p_hold - pi)), 0.0)
                            # the load observer learns where the move is steady: no command pending,
                            # past the opening's ringing, the drop near its level (so not reaching a
                            # stop). The level is the peak of a slow filter of the drop after the
                            # ringing (the peak of a noisy one sits 3-4 sigma above it: on a small
                            # drop, above the drop itself). A sample below the level is left out;
                            # what was learnt is taken back only once the drop stays below for
                            # stop_hold (not at the noise's brief dips on a small drop)
                            steady = keep = False
                            load_t0 = 0.0  # (typed for the loop compiled without the observer)
                            if observe:
                                load_t0 = load_t0_e if c > 0.0 else load_t0_r
                                if st[MOVE_FROM_STOP] == 0.0:  # from mid-stroke the chamber fills for longer
                                    load_t0 = max(load_t0, pr[LOAD_MIN_TIME_MID])
                                ready = (raw == c) & (t_move > load_t0)
                                keep = ready & (d >= load_frac * d_level) & (d_slow >= load_frac * d_level)
                                t_unsteady = 0.0 if keep else t_unsteady + dt
                                steady = ready & (t_unsteady < stop_hold)
                            if observe and not steady and st[ACC_N] > st[OK_N]:
                                # what was learnt in the last 0.1-0.2 s may have seen a stop coming
                                # (the drop falls only after the pressures surge): take it back
                                new = _take_back(st, dt, var0)
                                t_snap = 0.0
                                x += s_move * (new - load)
                                load = new
                            if observe and q > 0.0 and keep:
                                t_snap += dt
                                if t_snap >= SNAPSHOT:  # keep with a lag of one to two snapshots
                                    st[OK_N], st[OK_S], st[OK_SS] = st[SNAP_N], st[SNAP_S], st[SNAP_SS]
                                    st[SNAP_N], st[SNAP_S], st[SNAP_SS] = st[ACC_N], st[ACC_S], st[ACC_SS]
                                    t_snap = 0.0
                                # the filtered drop: the relation is concave, so noise on an
                                # instantaneous drop would bias its flow low (0.5 % at 0.1 MPa)
                                q_line = 2.0 * d_slow / (sup_a + math.sqrt(sup_a * sup_a + 4.0 * sup_b * max(d_slow, 0.0)))
                                # the line carries the fluid denser than the chamber: its flow per
                                # piston flow is 1 + g·p_in (calibration/supply.py)
                                line = 1.0 + (sup_g_e if c > 0.0 else sup_g_r) * pi
                                q_s = q_line / line
                                if c > 0.0:
                                    gain = (ain_e * pi - aout_e * po - f_e - load) / (n_e * q)
                                else:
                                    gain = -(ain_r * pi - aout_r * po - f_r + load) / (n_r * q)
                                # the load at which the model's flow equals the supply relation's
                                # (Newton from the current one)
                                implied = min(max(load + gain * (q - q_s), -load_max), load_max)
                                # the supply line still rings after the opening: its evidence counts
                                # in by w = 1 - exp(-(t - t0)/load_ramp) from where the move's evidence
                                # starts (the weights sum to the samples' effective number)
                                w = 1.0 - math.exp(-(t_move - load_t0) / ramp) if ramp > 0.0 else 1.0
                                st[ACC_N] += w
                                st[ACC_S] += w * implied
                                st[ACC_SS] += w * implied * implied
                                # how this sample's load moves with the filter's states (H): with the
                                # hold level's error, -gain·dq_s/dd, dq_s/dd = 1/(a + 2bQ); with the
                                # relation's error in this direction (in its standard errors: a relative
                                # error err of q_s moves the load by -gain·q_s·err, err² = rel² + abs²/d²,
                                # much more at 30 than at 5 MPa, where a load matters less to the flow)
                                err = math.sqrt(sup_err * sup_err + drop_err * drop_err / max(d_slow, drop_err) ** 2)
                                st[S_SENS] = -gain / ((sup_a + 2.0 * sup_b * q_line) * line)
                                st[KH + 2] = -gain * q_s * err if c > 0.0 else 0.0
                                st[KH + 3] = 0.0 if c > 0.0 else -gain * q_s * err
                                new = _posterior(st, st[ACC_N], st[ACC_S], st[ACC_SS], dt, var0, False)
                                # what the move has integrated so far was with the old load: correct
                                # it to the new one, to first order (s_move = dx/dload over the move)
                                x += s_move * (new - load)
                                load = new
                                # the flow at this sample, with the new load
                                if c > 0.0:
                                    q, pw_inv, pw_p = _flow(k_e, f_e + load, n_e, ain_e, aout_e, pi, po, pw_inv, pw_p)
                                else:
                                    q, pw_inv, pw_p = _flow(k_r, f_r - load, n_r, ain_r, aout_r, pi, po, pw_inv, pw_p)
                            stall = st[STALL]
                            if stall > 0.0:
                                t_below += dt  # (the stall's duration)
                                # the flow goes on where the drop's 0.2 s means rise again past where they
                                # were when the stall was called (2 sigma of their noise more), or stand at
                                # half of that STALL_SETTLE after it: where the flow stopped they fall to 0
                                # (e^-2 of it by then). Never below STOP_FRAC of the drop's level: a blocked
                                # ram's water hammer swings the drop about 0, its means far less
                                decide = stall == 1.0 and t_below >= STALL_SETTLE
                                if d_lvl >= max(st[D_LVL0] * (0.5 if decide else 1.0), frac * d_level) + \
                                        2.0 * _level_sigma(hold_var, dt):
                                    if stall == 1.0:  # a dip, not a stall: the piston moved on meanwhile
                                        x = min(max(x + c * st[HELD], 0.0), stroke)
                                        sig += sig_rel * st[HELD]
                                    stall = st[STALL] = llr = t_below = st[HELD] = 0.0
                                else:  # the piston stands: the model's flow is held aside
                                    if decide:
                                        st[STALL] = 2.0  # a stall: what was held is dropped, and stays so
                                    flag |= STALLED
                                    st[HELD] += q * (inv_ain_e if c > 0.0 else inv_ain_r) * dt
                                    q = q_last = 0.0
                            else:
                                t_below = t_below + dt if below else 0.0
                            # armed by a level the noise alone would not give the 0.2 s means'
                            # peak (LEVEL_Z of their sigma, ``_level_sigma``)
                            if stall == 0.0 and t_below >= stop_hold and llr >= evidence and d_level > max(
                                    min_drop, LEVEL_Z * _level_sigma(hold_var, dt)):
                                target = stroke if c > 0.0 else 0.0
                                # within the estimate's own 4 sigma (or 5 % of the stroke) of the stop,
                                # or where a load it does not know could have carried the piston ahead
                                # (not while the valve closes on a command: that ends the drop too; nor
                                # without the noise at rest, which the evidence is weighed by: 0.2 s of it)
                                known = knows_rest(n_fast, dt)
                                if abs(x - target) <= _reach(pr, st, c, x, sig, t_move, raw == c and known):
                                    x = target
                                    st[FILL] = 0.0
                                    sig = stop_sig
                                    at_stop = 1.0
                                    flag |= STOP_DETECTED
                                    q = 0.0
                                    if observe and st[ACC_N] > st[OK_N]:  # the detector saw the stop first
                                        load = _take_back(st, dt, var0)
                                        t_snap = 0.0
                                elif raw != c:  # the valve closing on a command ends the drop, not the flow
                                    t_below = 0.0
                                elif not known:  # no scatter at rest to weigh the evidence by: flagged,
                                    flag |= STALLED  # the estimate runs on
                                    t_below = 0.0
                                else:  # far from the stop: a stall (a blocked ram), or a dip in the drop: the
                                    # estimate holds until the drop is back; say so
                                    flag |= STALLED
                                    st[STALL] = 1.0
                                    llr = t_below = st[HELD] = 0.0
                                    st[D_LVL0] = d_lvl
                                    q = q_last = 0.0
                    else:
                        q = q_last  # hold the last good flow through a dropout
                    if q > 0.0:
                        dx = q * (inv_ain_e if c > 0.0 else inv_ain_r) * dt
                        if st[FILL] > 0.0:  # the flow still compresses the chamber's fluid
                            taken = min(st[FILL], dx)
                            st[FILL] -= taken
                            dx -= taken
                        if observe and good:  # the move's sensitivity of x to the load, dx/dload
                            if c > 0.0:
                                drive = ain_e * pi - aout_e * po - f_e - load
                                s_move -= n_e * dx / drive
                            else:
                                drive = ain_r * pi - aout_r * po - f_r + load
                                s_move -= n_r * dx / drive
                        x += dx if c > 0.0 else -dx
                        if run_dir != 0.0:
                            if t - t_change < run_hold:
                                run_v = dx / dt
                            else:
                                run_d += dx
                        # a bias in the flow model accumulates: the uncertainty grows with |dx|,
                        # at the model's own rate, or at 100 % through a dropout
                        sig += (sig_rel if good else 1.0) * dx
                        x = min(max(x, 0.0), stroke)
                if not good:
                    flag |= BAD_SAMPLE
                x_o = x
                if run_dir != 0.0:
                    # after a valve-off the estimate runs on at the model's flow to the stop delay and
                    # stops, the piston slows from run_hold on: the output follows a speed decaying from
                    # the one at run_hold over tau (the same distance at that speed), the integrated
                    # distance beyond it held back and let go at the same pace (the end unchanged)
                    s = t - t_change
                    if at_stop > 0.0:
                        run_dir = run_gap = 0.0
                    elif s >= run_hold:
                        ahead = max(run_d - run_v * run_tau * (1.0 - math.exp(-(s - run_hold) / run_tau)), 0.0)
                        run_gap = ahead if c != 0.0 else min(ahead, run_gap * math.exp(-dt / run_tau))
                        if c == 0.0 and run_gap < 1e-7:
                            run_dir = run_gap = 0.0
                        x_o = min(max(x - run_dir * run_gap, 0.0), stroke)
                ia = np.uint64(at + i)  # unsigned: no wraparound test per store
                x_out[j, ia] = x_o
                sig_out[j, ia] = min(sig, stroke)
                q_out[j, ia] = q
                load_out[j, ia] = load
                flags_out[j, ia] = flag
            st[X], st[SIG], st[T_LAST], st[CMD], st[P_HOLD], st[P_FILT] = x, sig, t_last, c, p_hold, p_filt
            st[D_SLOW], st[D_PEAK], st[T_MOVE], st[AT_STOP], st[Q_LAST] = d_slow, d_peak, t_move, at_stop, q_last
            st[HAVE_T], st[HAVE_HOLD], st[T_BELOW] = have_t, have_hold, t_below
            st[CMD_RAW], st[T_CHANGE] = cmd_raw, t_change
            st[LOAD], st[T_SNAP], st[N_HOLD] = load, t_snap, n_hold
            st[P_FAST], st[N_FAST], st[HOLD_VAR] = p_fast, n_fast, hold_var
            st[S_MOVE], st[D_LEVEL], st[D_LVL], st[T_UNSTEADY] = s_move, d_level, d_lvl, t_unsteady
            st[POW_INV], st[POW_P] = pw_inv, pw_p
            st[RUN_DIR], st[RUN_V], st[RUN_D], st[RUN_TAU], st[RUN_GAP] = run_dir, run_v, run_d, run_tau, run_gap
            st[STOP_LLR] = llr
        return -1

    return run


# samples of time-major readings (M, N) the loop takes at a time, reading them in place through
# their transpose: a stretch's rows of 3 readings (3 x 1024 cache lines, each holding 8 cylinders'
# sample) stay in the 1 MB L2 cache while the next 7 cylinders read them. On benchmarks/estimation.py's
# synthetic face (1500 x 20 000, one run, medians of 5) stretches of 256-4096 all gave 3.1-3.6e7
# samples/s (update_by_cylinder 4.0e7); copying stretches into the cylinder-major layout first, as
# before, 2.0e7 in another run beside 3.2e7 for this
TIME_CHUNK = 1024
# ``update`` reads a stretch of time-major readings once in memory order (``pre_read``) before the
# loop reads each cylinder's column, where those reads are far apart and the stretch fits in the
# cache: a column's samples lie a row apart (12 kB for 1500 cylinders), across pages, where the
# processor's prefetchers do not follow, so the first cylinder of every eight waits on memory at
# each sample; read in order first, the stretch comes at the memory's full pace and sits in the
# cache for the loop. Measured through ``update`` (fresh estimators, medians of 5 alternated with
# the pre-read off in one process, this VM: 1 MB L2 per core, 32 MB L3; % of one core at 2 kHz):
# benchmarks/estimation.py's two faces of 1500 cylinders in 10 ms chunks 4.5 / 5.0 against 5.5 /
# 6.0 (the estimates the same to the bit); 300 and 150 cylinders 1.7 against 1.9 and 0.81
# against 0.97; chunks of 5 and 2 samples 11.3 / 19.2 against 13.2 / 20.7. Where it does not
# pay: stretches past a few MB (the compiled loop alone, 1500 cylinders: 200 and 400 samples,
# 7 and 14 MB, 4.6 / 4.5 % against 4.4 / 4.3; a batch's 1024-sample stretches, 36 MB, 7.0
# against 7.2e7 samples/s), rows under 1 kB (12 cylinders in batch 3.2 against 3.5e7 samples/s,
# where the prefetchers follow the column) and one sample per call (a row, read in order anyway)
PRE_READ_BYTES = 4 << 20  # the three readings' stretch at most
PRE_READ_ROW = 1024  # bytes from one sample of a cylinder to its next at least


@njit(cache=True, inline="always")
def _read_lines(a):
    """The sum of one value per 64-byte cache line of a C-ordered array (and its last)."""
    flat = a.ravel()
    s = 0.0
    for i in range(0, flat.size, 8):
        s += flat[i]
    return s + flat[flat.size - 1] if flat.size else s


@njit(cache=True)
def _pre_read(cmd, p_in, p_out):
    return _read_lines(cmd) + _read_lines(p_in) + _read_lines(p_out)


def pre_read(cmd, p_in, p_out) -> float:
    """Read a stretch of time-major readings (M, N), C-ordered, once in memory order, a value
    of each cache line: the loop then finds them in the cache (``PRE_READ_BYTES``). Returns
    their sum, so that the compiler keeps the reads. Read through read-only views, so that it
    is compiled once, on first use, for one signature (not at import, which an explicit one
    costs every process 0.3 s; nor once per combination of writable and read-only readings)."""
    views = []
    for a in (cmd, p_in, p_out):
        v = a.view()
        v.flags.writeable = False
        views.append(v)
    return _pre_read(*views)


@njit(cache=True)
def _observes(prm):
    """Whether any cylinder has the load observer on (a supply relation and ``OBSERVE``): a
    compiled loop, since the closed loop asks at every sample (numpy's test took 8 µs of a
    37 µs ``update`` there)."""
    for j in range(prm.shape[0]):
        if prm[j, OBSERVE] > 0.0 and prm[j, SUP_A] + prm[j, SUP_B] > 0.0:
            return True
    return False


def run(time, cmd, p_in, p_out, prm, state, x_out, sig_out, q_out, load_out, flags_out, at=0):
    """Advance every cylinder through the samples; returns -1, or the first sample index whose
    time does not increase. Arrays (float64; the flags uint8; ``RUN_SIGNATURES``) are indexed
    [cylinder, sample], (N, M): cylinder-major rows,
    or the transpose of a stretch of time-major readings (``update``); the outputs are written
    from their column ``at`` on (a stretch of a longer record). Each cylinder runs through its
    samples with its state in locals; the loop with the observer's code only where a
    cylinder has the observer on (a supply relation and ``OBSERVE``)."""
    return _kernel(bool(_observes(prm)))(time, cmd, p_in, p_out, prm, state, x_out, sig_out, q_out, load_out,
                                          flags_out, at)

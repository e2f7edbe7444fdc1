"""The compiled loop of the stroke estimator: N cylinders, samples in time order.

Per sample and cylinder: the flow model of the commanded direction (Eqs. 15 and 27 as
calibrated), the stroke by integrating flow over area (Eq. 18), clamped to [0, stroke];
an uncertainty that grows with the integrated flow; a stop detector on the inlet pressure;
fault flags. The state is carried between calls, so a log can be fed in chunks.
"""

from __future__ import annotations

import math

from numba import njit

# parameter columns
(K_E, F_E, N_E, AIN_E, AOUT_E, K_R, F_R, N_R, AIN_R, AOUT_R, STROKE, SIG_REL, P_MAX, TAU_F, TAU_D,
 STOP_FRAC, STOP_MIN_DROP, STOP_MIN_TIME, STOP_SIGMA, STOP_HOLD, DELAY_ON_E, DELAY_OFF_E, DELAY_ON_R,
 DELAY_OFF_R) = range(24)
N_PARAM = 24
# state columns
(X, SIG, T_LAST, CMD, P_HOLD, P_FILT, D_SLOW, D_PEAK, T_MOVE, AT_STOP, Q_LAST, HAVE_T, HAVE_HOLD, T_BELOW,
 CMD_RAW, T_CHANGE) = range(16)
N_STATE = 16
# flag bits
BAD_SAMPLE = 1  # a pressure is NaN or out of range: the flow is held, the uncertainty grows
STOP_DETECTED = 2  # the pressure signature of a stop: re-zeroed to the stop
AT_A_STOP = 4  # resting at a stop since it was detected
STALLED = 8  # flow stopped far from any stop (a stall or a load): not re-zeroed
NO_HOLD_REFERENCE = 16  # a move began without a hold before it: no stop detection


@njit(cache=True, inline="always")
def _flow(k, force, n, a_in, a_out, p_in, p_out):
    drive = a_in * p_in - a_out * p_out - force
    if drive <= 0.0:
        return 0.0
    return k * (math.sqrt(drive) if n == 0.5 else math.exp(n * math.log(drive)))


@njit(cache=True, error_model="numpy")
def run(time, cmd, p_in, p_out, prm, state, x_out, sig_out, q_out, flags_out):
    """Advance every cylinder through the samples; returns -1, or the first sample index whose
    time does not increase."""
    m, n = cmd.shape
    for i in range(m):
        t = time[i]
        for j in range(n):
            s = state[j]
            pr = prm[j]
            flag = 0
            if s[HAVE_T] > 0.0 and not t > s[T_LAST]:
                return i
            dt = t - s[T_LAST] if s[HAVE_T] > 0.0 else 0.0
            s[T_LAST] = t
            s[HAVE_T] = 1.0
            # the valve acts on a command after its response time (per direction): the flow starts delay_on
            # after an open command and ends delay_off after a close (or a reversal)
            raw = cmd[i, j]
            if raw != s[CMD_RAW]:
                s[CMD_RAW] = raw
                s[T_CHANGE] = t
            c = s[CMD]
            if raw != c:
                # a reversal is a close then an open, both timed from the one command
                if c == 0.0:
                    if t - s[T_CHANGE] >= (pr[DELAY_ON_E] if raw > 0.0 else pr[DELAY_ON_R]):
                        c = raw
                elif t - s[T_CHANGE] >= (pr[DELAY_OFF_E] if c > 0.0 else pr[DELAY_OFF_R]):
                    c = 0.0
                    if raw != 0.0 and t - s[T_CHANGE] >= (pr[DELAY_ON_E] if raw > 0.0 else pr[DELAY_ON_R]):
                        c = raw
            pi = p_in[i, j]
            po = p_out[i, j]
            good = math.isfinite(pi) and math.isfinite(po) and -0.5e6 <= pi <= pr[P_MAX] and -0.5e6 <= po <= pr[P_MAX]
            if c != s[CMD]:  # a new command: a new move (or a hold)
                if c != 0 and s[CMD] == 0 and s[HAVE_HOLD] == 0.0:
                    flag |= NO_HOLD_REFERENCE
                s[CMD] = c
                s[T_MOVE] = 0.0
                s[D_SLOW] = 0.0
                s[D_PEAK] = 0.0
                s[T_BELOW] = 0.0
                if c != 0:
                    s[AT_STOP] = 0.0
                    if s[HAVE_HOLD] > 0.0:
                        s[P_FILT] = s[P_HOLD]
            if c == 0:
                q = 0.0
                if good and raw == 0.0:  # the supply pressure at rest: the stop detector's reference
                    w = dt / (pr[TAU_D] + dt) if s[HAVE_HOLD] > 0.0 else 1.0
                    s[P_HOLD] += w * (pi - s[P_HOLD])
                    s[HAVE_HOLD] = 1.0
            elif s[AT_STOP] > 0.0:
                q = 0.0
                flag |= AT_A_STOP
            else:
                s[T_MOVE] += dt
                if good:
                    if c > 0:
                        q = _flow(pr[K_E], pr[F_E], pr[N_E], pr[AIN_E], pr[AOUT_E], pi, po)
                    else:
                        q = _flow(pr[K_R], pr[F_R], pr[N_R], pr[AIN_R], pr[AOUT_R], pi, po)
                    s[Q_LAST] = q
                    # stop detector: the drop along the supply line (hold level - p_in) vanishes
                    wf = dt / (pr[TAU_F] + dt)
                    s[P_FILT] += wf * (pi - s[P_FILT])
                    if s[HAVE_HOLD] > 0.0:
                        d = s[P_HOLD] - s[P_FILT]
                        wd = dt / (pr[TAU_D] + dt)
                        s[D_SLOW] += wd * (d - s[D_SLOW])
                        if s[T_MOVE] > pr[STOP_MIN_TIME] and s[D_SLOW] > s[D_PEAK]:
                            s[D_PEAK] = s[D_SLOW]
                        below = s[T_MOVE] > 2.0 * pr[STOP_MIN_TIME] and d < pr[STOP_FRAC] * s[D_PEAK]
                        s[T_BELOW] = s[T_BELOW] + dt if below else 0.0
                        if s[D_PEAK] > pr[STOP_MIN_DROP] and s[T_BELOW] >= pr[STOP_HOLD]:
                            target = pr[STROKE] if c > 0 else 0.0
                            if abs(s[X] - target) <= max(4.0 * s[SIG], 0.05 * pr[STROKE]):
                                s[X] = target
                                s[SIG] = pr[STOP_SIGMA]
                                s[AT_STOP] = 1.0
                                flag |= STOP_DETECTED
                                q = 0.0
                            else:  # far from the stop: a stall, or a false alarm; say so, keep going
                                flag |= STALLED
                                s[T_BELOW] = 0.0
                else:
                    q = s[Q_LAST]  # hold the last good flow through a dropout
                    flag |= BAD_SAMPLE
                if q > 0.0:
                    a_in = pr[AIN_E] if c > 0 else pr[AIN_R]
                    dx = q / a_in * dt * (1.0 if c > 0 else -1.0)
                    s[X] += dx
                    # a bias in the flow model accumulates: the uncertainty grows with |dx|,
                    # at the model's own rate, or at 100 % through a dropout
                    s[SIG] += (pr[SIG_REL] if good else 1.0) * abs(dx)
                    if s[X] > pr[STROKE]:
                        s[X] = pr[STROKE]
                    elif s[X] < 0.0:
                        s[X] = 0.0
            if not good:
                flag |= BAD_SAMPLE
            x_out[i, j] = s[X]
            sig_out[i, j] = min(s[SIG], pr[STROKE])
            q_out[i, j] = q
            flags_out[i, j] = flag
    return -1

"""The compiled kernel of the time-domain plant (numba, no per-step Python).

Method: backward (implicit) Euler on the 16 states of :mod:`hydrapos.sim.layout`, each
step solved by a modified Newton method: the exact analytic Jacobian, factorised by a
sparse-aware LU with partial pivoting and kept across steps while it converges fast. Why: the circuit is stiff — small valve galleries between large
hose volumes, orifices whose conductance grows without bound near zero drop, end stops
and friction near zero speed — and backward Euler is L-stable, so a 0.5 ms step (the
2 kHz sample period) stays stable whatever the volumes, where an explicit method would
need microsecond steps. The node equations are written for the *fluid content* of each
volume (its volume at atmospheric pressure), so the discrete scheme conserves fluid
exactly: what flows in minus what flows out equals the change of content, to the Newton
tolerance. See ``docs/simulator.md``.

Return codes (``err[i, 0]``): 0 ok, 1 a state became NaN or infinite, 2 Newton did not
converge, not even as full Newton on quarter steps; ``err[i, 1]`` names the state,
``err_t[i]`` the time.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from hydrapos.sim.layout import (
    N_OUT,
    N_STATE,
    P_A1,
    P_A2,
    P_A_PILOT,
    P_A_SEAT,
    P_AIR,
    P_AIR_MIN,
    P_C_STOP,
    P_DP_TR,
    P_E_LIQ,
    P_F_COULOMB,
    P_F_STATIC,
    P_K_CV,
    P_K_FILTER,
    P_K_PORT,
    P_K_RB,
    P_K_STOP,
    P_K_VALVE,
    P_MASS,
    P_OVERRIDE,
    P_P_ATM,
    P_P_CRACK_CV,
    P_P_CRACK_RB,
    P_P_SET,
    P_PILOT_SPAN,
    P_Q_PUMP,
    P_RAMP_T,
    P_STROKE,
    P_T_CLOSE,
    P_T_DEAD,
    P_T_OPEN,
    P_V0A,
    P_V0B,
    P_V_CV,
    P_V_GAL,
    P_V_PUMP,
    P_V_REG,
    P_V_STRIBECK,
    PIPE_BASE,
    PIPE_CF,
    PIPE_CL,
    PIPE_ED,
    PIPE_EWALL,
    PIPE_INERT,
    PIPE_REF,
    PIPE_STRIDE,
    PIPE_VOL,
)

MAX_NEWTON = 20
CONTENT_TOL = 1e-11  # m³: a node's fluid balance may miss this much per step
LINE_SEARCH_AFTER = 4  # Newton iterations before the line search is switched on
STOP_TOL = 5e-5  # m: "at the stop" for steps that run until a stop
STOP_SPEED = 1e-3  # m/s


@njit(cache=True, error_model="numpy", inline="always")
def _orifice(dp, k, dptr):
    """Regularised orifice, Eq. (3): Q = k·Δp/(Δp² + δ²)^¼ → k·sign(Δp)·√|Δp| for |Δp| ≫ δ.

    The transition pressure δ keeps dQ/dΔp finite at zero drop (laminar-like there).
    Returns (Q, dQ/dΔp)."""
    u = dp * dp + dptr * dptr
    r = 1.0 / math.sqrt(math.sqrt(u))
    return k * dp * r, k * r * (1.0 - dp * dp / (2.0 * u))


@njit(cache=True, error_model="numpy", inline="always")
def _smoothstep(t):
    """h(t) = 3t² − 2t³ on [0, 1] (0 below, 1 above) and h'(t): a C¹ switch, so Newton's
    method does not cycle on a valve that opens."""
    if t <= 0.0:
        return 0.0, 0.0
    if t >= 1.0:
        return 1.0, 0.0
    return t * t * (3.0 - 2.0 * t), 6.0 * t * (1.0 - t)


CRACK_SPAN = 5.0e4  # Pa: a spring-loaded poppet goes from shut to its open law over 0.05 MPa


@njit(cache=True, error_model="numpy", inline="always")
def _cracking(dp, crack, k, dptr):
    """A spring-loaded valve, forward only: Q = k·√(Δp − p_crack) once open (as
    ``physics.orifice.restriction_dp``), switched on with a C¹ step over the first
    ``CRACK_SPAN`` above the cracking pressure. Returns (Q, dQ/dΔp)."""
    x = dp - crack
    if x <= 0.0:
        return 0.0, 0.0
    q, g = _orifice(x, k, dptr)
    h, dh = _smoothstep(x / CRACK_SPAN)
    return q * h, g * h + q * dh / CRACK_SPAN


@njit(cache=True, error_model="numpy", inline="always")
def _relief(p0, prm):
    """Relief valve at the pump: a linear characteristic that opens at p_set − override and
    passes the pump's nominal flow at p_set; the first tenth of the override is rounded (C¹)
    so that Newton does not cycle on it. Returns (Q, dQ/dp)."""
    g_rel = prm[P_Q_PUMP] / prm[P_OVERRIDE]
    over = p0 - (prm[P_P_SET] - prm[P_OVERRIDE])
    w_rel = 0.1 * prm[P_OVERRIDE]
    if over <= 0.0:
        return 0.0, 0.0
    if over < w_rel:
        return g_rel * over * over / (2.0 * w_rel), g_rel * over / w_rel
    return g_rel * (over - 0.5 * w_rel), g_rel


@njit(cache=True, error_model="numpy", inline="always")
def _series(k1, k2):
    return 1.0 / math.sqrt(1.0 / (k1 * k1) + 1.0 / (k2 * k2))


@njit(cache=True, error_model="numpy")
def _pipe_r(q, cf, cl, ref, ed):
    """Pipe drop Δp(Q) of Eqs. (19)–(21) and dΔp/dQ: λ laminar < Re 2300 (64/Re),
    Altshul (Eq. 20) > Re 4000, linear in Re between (as physics.pipes)."""
    aq = abs(q)
    re = ref * aq
    if re < 2300.0:
        lin = cf * 64.0 / ref
        return lin * q + cl * q * aq, lin + 2.0 * cl * aq
    if re > 4000.0:
        b = ed + 68.0 / re
        b4 = math.sqrt(math.sqrt(b))
        lam = 0.11 * b4
        dlam = 0.11 * 0.25 / (b4 * b4 * b4) * (-68.0 / (re * aq))
    else:
        lam_lo = 64.0 / 2300.0
        lam_hi = 0.11 * math.sqrt(math.sqrt(ed + 68.0 / 4000.0))
        lam = lam_lo + (re - 2300.0) / 1700.0 * (lam_hi - lam_lo)
        dlam = (lam_hi - lam_lo) / 1700.0 * ref
    c = cf * lam + cl
    return c * q * aq, 2.0 * aq * c + cf * dlam * aq * aq


@njit(cache=True, error_model="numpy", inline="always")
def _content(p, v_rigid, v_hose, ewall, e_liq, alpha, p_atm):
    """Fluid content of a volume (its volume at atmospheric pressure) and d/dp.

    The emulsion is liquid with constant bulk modulus plus entrained air compressed
    isothermally (relative specific volume v(p) = (1−α)·e^(−p/E) + α·p_atm/(p + p_atm)), so
    the effective bulk modulus is about E above ~10 MPa and much softer near zero; a hose
    wall expands the volume as V·(1 + p/E_wall)."""
    pa = max(p + p_atm, 1.0)
    el = math.exp(-p / e_liq)
    vs = (1.0 - alpha) * el + alpha * p_atm / pa
    dvs = -(1.0 - alpha) * el / e_liq - alpha * p_atm / (pa * pa)
    vol = v_rigid + v_hose * (1.0 + p / ewall)
    return vol / vs, (v_hose / ewall) / vs - vol * dvs / (vs * vs), vs


@njit(cache=True, error_model="numpy")
def _lu_factor(a, n, perm, cols):
    """LU factorisation in place with partial pivoting (multipliers below the diagonal,
    row order in ``perm``), touching only the non-zero columns of each pivot row: the
    Jacobian has 45 non-zeros of 256, and each row is dominated by its diagonal, so there
    is little fill-in and rarely a swap. Returns False if the matrix is singular."""
    for i in range(n):
        perm[i] = i
    for c in range(n):
        piv = c
        big = abs(a[c, c])
        for r in range(c + 1, n):
            if abs(a[r, c]) > big:
                big = abs(a[r, c])
                piv = r
        if big == 0.0 or not math.isfinite(big):
            return False
        if piv != c:
            for j in range(n):
                tmp = a[c, j]
                a[c, j] = a[piv, j]
                a[piv, j] = tmp
            t = perm[c]
            perm[c] = perm[piv]
            perm[piv] = t
        m = 0
        for j in range(c + 1, n):
            if a[c, j] != 0.0:
                cols[m] = j
                m += 1
        inv = 1.0 / a[c, c]
        for r in range(c + 1, n):
            if a[r, c] != 0.0:
                f = a[r, c] * inv
                a[r, c] = f
                for q in range(m):
                    j = cols[q]
                    a[r, j] -= f * a[c, j]
    return True


@njit(cache=True, error_model="numpy")
def _lu_substitute(a, perm, b, x, n):
    """Solve with the factors of :func:`_lu_factor`: x = A⁻¹·b. The factors keep the
    Jacobian's sparsity (about 80 of 256 entries), so zero entries are skipped."""
    for i in range(n):
        x[i] = b[perm[i]]
    for i in range(1, n):
        s = x[i]
        for j in range(i):
            aij = a[i, j]
            if aij != 0.0:
                s -= aij * x[j]
        x[i] = s
    for i in range(n - 1, -1, -1):
        s = x[i]
        for j in range(i + 1, n):
            aij = a[i, j]
            if aij != 0.0:
                s -= aij * x[j]
        x[i] = s / a[i, i]


@njit(cache=True, error_model="numpy", inline="always")
def _link(f, jac, a, b, q, g, dt, want_jac):
    """Flow q from node a to node b, dq/d(p_a − p_b) = g: into the node balances f and,
    with ``want_jac``, the Jacobian of the content residuals (a node < 0 is a boundary)."""
    if a >= 0:
        f[a] -= q
    if b >= 0:
        f[b] += q
    if want_jac:
        dg = dt * g
        if a >= 0:
            jac[a, a] += dg
            if b >= 0:
                jac[a, b] -= dg
        if b >= 0:
            jac[b, b] += dg
            if a >= 0:
                jac[b, a] -= dg


@njit(cache=True, error_model="numpy")
def _volumes(prm, x, vr, vh, ew):
    """Rigid and hose parts of the ten node volumes at piston position x."""
    half0 = 0.5 * prm[PIPE_BASE + 0 * PIPE_STRIDE + PIPE_VOL]
    half1 = 0.5 * prm[PIPE_BASE + 1 * PIPE_STRIDE + PIPE_VOL]
    half2 = 0.5 * prm[PIPE_BASE + 2 * PIPE_STRIDE + PIPE_VOL]
    half3 = 0.5 * prm[PIPE_BASE + 3 * PIPE_STRIDE + PIPE_VOL]
    ew0 = prm[PIPE_BASE + 0 * PIPE_STRIDE + PIPE_EWALL]
    ew1 = prm[PIPE_BASE + 1 * PIPE_STRIDE + PIPE_EWALL]
    ew2 = prm[PIPE_BASE + 2 * PIPE_STRIDE + PIPE_EWALL]
    ew3 = prm[PIPE_BASE + 3 * PIPE_STRIDE + PIPE_EWALL]
    gal = prm[P_V_GAL]
    vr[0], vh[0], ew[0] = prm[P_V_PUMP], half0, ew0
    vr[1], vh[1], ew[1] = gal, half0, ew0
    vr[2], vh[2], ew[2] = gal, half1, ew1
    vr[3], vh[3], ew[3] = prm[P_V_CV], half1, ew1
    vr[4], vh[4], ew[4] = prm[P_V0A] + prm[P_A2] * x, 0.0, 1.0
    vr[5], vh[5], ew[5] = prm[P_V0B] + prm[P_A1] * (prm[P_STROKE] - x), 0.0, 1.0
    vr[6], vh[6], ew[6] = gal, half2, ew2
    vr[7], vh[7], ew[7] = gal, half2, ew2
    vr[8], vh[8], ew[8] = gal, 0.0, 1.0
    vr[9], vh[9], ew[9] = gal, half3, ew3


@njit(cache=True, error_model="numpy")
def _evaluate(prm, y, yn, m_old, dt, t1, s1, s2, f_ext, r, jac, flows, vr, vh, ew, f, want_jac):
    """Residual r(y) of one backward-Euler step, with ``want_jac`` its Jacobian too;
    branch flows into ``flows``."""
    dptr = prm[P_DP_TR]
    alpha = prm[P_AIR] + prm[P_AIR_MIN]
    e_liq = prm[P_E_LIQ]
    p_atm = prm[P_P_ATM]
    for i in range(N_STATE):
        r[i] = 0.0
    if want_jac:
        for i in range(N_STATE):
            for j in range(N_STATE):
                jac[i, j] = 0.0
    for i in range(10):
        f[i] = 0.0
    p = y
    # pump (a flow source, optionally ramped) and its relief valve to tank
    ramp = prm[P_RAMP_T]
    q_pump = prm[P_Q_PUMP] * (min(t1 / ramp, 1.0) if ramp > 0.0 else 1.0)
    f[0] += q_pump
    q_rel, dq_rel = _relief(p[0], prm)
    _link(f, jac, 0, -1, q_rel, dq_rel, dt, want_jac)
    # directional valve: C2 section (extend) and C1 section (retract), filter on P
    kv = prm[P_K_VALVE]
    kf = prm[P_K_FILTER]
    q_pc2 = 0.0
    if s2 > 0.0:
        q_pc2, g = _orifice(p[1] - p[2], _series(kf, s2 * kv), dptr)
        _link(f, jac, 1, 2, q_pc2, g, dt, want_jac)
    q_c2t = 0.0
    if s2 < 1.0:
        q_c2t, g = _orifice(p[2] - p[8], (1.0 - s2) * kv, dptr)
        _link(f, jac, 2, 8, q_c2t, g, dt, want_jac)
    q_pc1 = 0.0
    if s1 > 0.0:
        q_pc1, g = _orifice(p[1] - p[7], _series(kf, s1 * kv), dptr)
        _link(f, jac, 1, 7, q_pc1, g, dt, want_jac)
    q_c1t = 0.0
    if s1 < 1.0:
        q_c1t, g = _orifice(p[7] - p[8], (1.0 - s1) * kv, dptr)
        _link(f, jac, 7, 8, q_c1t, g, dt, want_jac)
    # pilot-operated check valve with the rod-less port in series: node 3 -> node 4
    kport = prm[P_K_PORT]
    kcv = prm[P_K_CV]
    crack = prm[P_P_CRACK_CV]
    a_pil = prm[P_A_PILOT]
    a_seat = prm[P_A_SEAT]
    span = prm[P_PILOT_SPAN]
    # pilot force balance on pilot piston and poppet (the ejector-rod area cancels):
    # lift = 0 closed ... 1 fully open, over pilot_span of pilot pressure
    lift = (p[7] * a_pil - p[4] * a_seat + p[3] * (a_seat - a_pil) - crack * a_seat) / (span * a_pil)
    dp_cv = p[3] - p[4]
    # forward, as a check valve with cracking pressure
    q_chk, g_chk = _cracking(dp_cv, crack, _series(kcv, kport), dptr)
    _link(f, jac, 3, 4, q_chk, g_chk, dt, want_jac)
    q_cv = q_chk
    # held open by the pilot: either way, with the poppet's opening
    yl, dyl = _smoothstep(lift)
    if yl > 0.0:
        kk = _series(yl * kcv, kport)
        q_pil, g_pil = _orifice(dp_cv, kk, dptr)
        _link(f, jac, 3, 4, q_pil, g_pil, dt, want_jac)
        q_cv += q_pil
        if want_jac and dyl != 0.0:
            dq_dlift = q_pil / kk * (kk * kk * kk / (yl * yl * yl * kcv * kcv)) * dyl
            d7 = dq_dlift / span
            d4 = -dq_dlift * a_seat / (span * a_pil)
            d3 = dq_dlift * (a_seat - a_pil) / (span * a_pil)
            jac[3, 7] += dt * d7
            jac[3, 4] += dt * d4
            jac[3, 3] += dt * d3
            jac[4, 7] -= dt * d7
            jac[4, 4] -= dt * d4
            jac[4, 3] -= dt * d3
    # rod port: node 6 -> node 5
    q_port, g = _orifice(p[6] - p[5], kport, dptr)
    _link(f, jac, 6, 5, q_port, g, dt, want_jac)
    # return circuit breaker (a check valve): node 8 -> node 9, forward only
    q_rb, g = _cracking(p[8] - p[9], prm[P_P_CRACK_RB], prm[P_K_RB], dptr)
    _link(f, jac, 8, 9, q_rb, g, dt, want_jac)
    # pipe flows are states: supply 0->1, C2 2->3, C1 7->6, return 9->tank
    ups = (0, 2, 7, 9)
    downs = (1, 3, 6, -1)
    for k in range(4):
        qi = 10 + k
        up = ups[k]
        dn = downs[k]
        base = PIPE_BASE + k * PIPE_STRIDE
        q = y[qi]
        f[up] -= q
        if dn >= 0:
            f[dn] += q
        rr, drr = _pipe_r(q, prm[base + PIPE_CF], prm[base + PIPE_CL], prm[base + PIPE_REF], prm[base + PIPE_ED])
        inert = prm[base + PIPE_INERT]
        p_dn = p[dn] if dn >= 0 else 0.0
        r[qi] = inert * (q - yn[qi]) - dt * (p[up] - p_dn - rr)
        if want_jac:
            jac[up, qi] += dt
            jac[qi, qi] = inert + dt * drr
            jac[qi, up] = -dt
            if dn >= 0:
                jac[dn, qi] -= dt
                jac[qi, dn] = dt
    # node content equations
    x = y[14]
    _volumes(prm, x, vr, vh, ew)
    for i in range(10):
        m, dm, vs = _content(p[i], vr[i], vh[i], ew[i], e_liq, alpha, p_atm)
        r[i] = m - m_old[i] - dt * f[i]
        if want_jac:
            jac[i, i] += dm
            if i == 4:
                jac[i, 14] += prm[P_A2] / vs
            elif i == 5:
                jac[i, 14] -= prm[P_A1] / vs
    # piston: x' = v, m v' = p_A A2 − p_B A1 − F_ext − friction + end stops
    v = y[15]
    a2 = prm[P_A2]
    a1 = prm[P_A1]
    fs = prm[P_F_STATIC]
    fc = prm[P_F_COULOMB]
    vst = prm[P_V_STRIBECK]
    vreg = prm[P_V_REG]
    e = math.exp(-(v / vst) ** 2)
    th = math.tanh(v / vreg)
    level = fc + (fs - fc) * e
    ffric = level * th
    dffric = (fs - fc) * e * (-2.0 * v / (vst * vst)) * th + level * (1.0 - th * th) / vreg
    # end stops: a stiff spring-damper once the piston passes 0 or the stroke; spring and
    # damper engage over the first 10 µm (C¹), so Newton does not cycle at contact
    kst = prm[P_K_STOP]
    cst = prm[P_C_STOP]
    stroke = prm[P_STROKE]
    fstop = 0.0
    dfs_dx = 0.0
    dfs_dv = 0.0
    pen = x - stroke if x > stroke else (-x if x < 0.0 else 0.0)
    if pen > 0.0:
        side = -1.0 if x > stroke else 1.0  # the force pushes back into the stroke
        wc = 1e-5
        if pen < wc:
            fs_spring, dfs_spring = kst * pen * pen / (2.0 * wc), kst * pen / wc
        else:
            fs_spring, dfs_spring = kst * (pen - 0.5 * wc), kst
        h, dh = _smoothstep(pen / wc)
        fstop = side * fs_spring - cst * v * h
        # d(pen)/dx = -side
        dfs_dx = -dfs_spring - cst * v * dh / wc * (-side)
        dfs_dv = -cst * h
    mass = prm[P_MASS]
    force = p[4] * a2 - p[5] * a1 - f_ext - ffric + fstop
    r[14] = x - yn[14] - dt * v
    r[15] = mass * (v - yn[15]) - dt * force
    if want_jac:
        jac[14, 14] = 1.0
        jac[14, 15] = -dt
        jac[15, 4] = -dt * a2
        jac[15, 5] = dt * a1
        jac[15, 14] = -dt * dfs_dx
        jac[15, 15] = mass - dt * (-dffric + dfs_dv)
    flows[0] = q_rel
    flows[1] = q_cv
    flows[2] = q_port
    flows[3] = q_rb
    flows[4] = q_pc2
    flows[5] = q_c2t
    flows[6] = q_pc1
    flows[7] = q_c1t
    flows[8] = q_pump


@njit(cache=True, error_model="numpy", inline="always")
def _limited_update(prm, y, dx, d, rat, scale):
    """The Newton update d = −dx with the safeguards of the state's physics; ``rat`` gets
    each |d| over its tolerance. Returns the largest ratio and the index of that state."""
    p_atm = prm[P_P_ATM]
    vreg = prm[P_V_REG]
    stroke = prm[P_STROKE]
    worst = 0
    worst_ratio = 0.0
    for i in range(N_STATE):
        di = -dx[i]
        if i < 10:
            # in fluid content, not pressure: what the node's balance may miss per step
            # (``scale`` is 1/dr/dp of its content residual)
            tol = min(CONTENT_TOL * scale[i], 10.0 + 1e-8 * abs(y[i]))
            floor = -p_atm + 0.5 * (y[i] + p_atm)  # never step below half the absolute pressure
            if y[i] + di < floor:
                di = floor - y[i]
        elif i < 14:
            tol = 1e-9 + 1e-7 * abs(y[i])
        elif i == 14:
            tol = 1e-9
            # the end stops are a kink on the scale of one step's travel: a step that would
            # leave a stop it is pressed into ends on the stop's face first, or Newton cycles
            if y[i] > stroke and y[i] + di < stroke:
                di = stroke - y[i]
            elif y[i] < 0.0 and y[i] + di > 0.0:
                di = -y[i]
        else:
            tol = 1e-6
            # friction is a steep tanh near v = 0, on which plain Newton overshoots and
            # cycles: a step that would reverse the speed stops at v = 0 first, where the
            # Jacobian sees the whole slope
            if y[i] * (y[i] + di) < 0.0 and abs(y[i] + di) > vreg:
                di = -y[i]
        d[i] = di
        ratio = abs(di) / tol
        rat[i] = ratio
        if ratio > worst_ratio:
            worst_ratio = ratio
            worst = i
    return worst_ratio, worst


@njit(cache=True, error_model="numpy", inline="always")
def _scaled_norm(r, scale):
    s = 0.0
    for i in range(N_STATE):
        v = r[i] * scale[i]
        s += v * v
    return math.sqrt(s)


@njit(cache=True, error_model="numpy")
def _step(prm, y, dt, t1, s1, s2, f_ext, flows, w1, w2, lu, perm, cols, slope, stats, lu_dt, scale, full):
    """One backward-Euler step of length dt ending at t1; y is updated in place.

    Modified Newton with a backtracking line search: the LU factors of the Jacobian
    (``lu``, ``perm``; ``lu_dt[0]`` the step they were made for, 0 when stale) are kept
    across steps while they converge fast and refreshed when the iteration slows; a step
    that does not reduce the residual (scaled by the Jacobian's diagonal) is halved, which
    keeps Newton from cycling on a valve that cracks open. The first guess is the last
    step's rate ``slope`` extrapolated. With ``full`` the factors are made anew at every
    iteration (Newton's method proper, for retries). ``w1`` (12, 16) and ``w2`` (16, 16) are
    work space.
    Returns 0, or 1 + the index of the state that kept Newton from converging.
    """
    yn, m_old, r, dx, f, vr, vh, ew = w1[0], w1[1], w1[2], w1[3], w1[4], w1[5], w1[6], w1[7]
    d, yt, rat, prev = w1[8], w1[9], w1[10], w1[11]
    jac = w2
    for i in range(N_STATE):
        yn[i] = y[i]
        y[i] += slope[i] * dt
    if y[15] * yn[15] < 0.0:  # never predict a reversal: friction changes sign there
        y[15] = 0.0
    alpha = prm[P_AIR] + prm[P_AIR_MIN]
    _volumes(prm, yn[14], vr, vh, ew)
    for i in range(10):
        m_old[i], _, _ = _content(yn[i], vr[i], vh[i], ew[i], prm[P_E_LIQ], alpha, prm[P_P_ATM])
    stats[1] += 1
    last = 1e300
    worst = 0
    have_r = False
    stepped_back = False
    for it in range(MAX_NEWTON):
        stats[0] += 1
        refresh = lu_dt[0] != dt
        if refresh or not have_r:
            _evaluate(prm, y, yn, m_old, dt, t1, s1, s2, f_ext, r, jac, flows, vr, vh, ew, f, refresh)
        if refresh:
            for i in range(N_STATE):
                scale[i] = 1.0 / max(abs(jac[i, i]), 1e-300)
                for j in range(N_STATE):
                    lu[i, j] = jac[i, j]
            if not _lu_factor(lu, N_STATE, perm, cols):
                lu_dt[0] = 0.0
                break
            lu_dt[0] = dt
            stats[2] += 1
        _lu_substitute(lu, perm, r, dx, N_STATE)
        worst_ratio, worst = _limited_update(prm, y, dx, d, rat, scale)
        # when is the error (not the update) inside the tolerance? With factors made at
        # this iterate, Newton converges quadratically and the update is the error. With
        # stale factors the iteration is linear, at a rate rho per state (the ratio of its
        # successive updates), and the error left is rho/(1 - rho) times the update; on the
        # first iteration rho is unknown (stale factors can shrink an update a hundredfold),
        # so only a tiny update counts.
        if refresh:
            accept = worst_ratio <= 1.0
        elif it > 0 and not stepped_back:
            accept = True
            for i in range(N_STATE):
                if rat[i] > 0.01:
                    rho = rat[i] / max(prev[i], 1e-12)
                    if rho >= 0.5 or rat[i] * rho / (1.0 - rho) > 1.0:
                        accept = False
                        break
        else:
            accept = worst_ratio <= 0.01
        for i in range(N_STATE):
            prev[i] = rat[i]
        if accept:
            for i in range(N_STATE):
                y[i] += d[i]
                slope[i] = (y[i] - yn[i]) / dt
            return 0
        # after a few plain iterations, backtracking: accept the first fraction of the
        # step that reduces the residual (plain Newton is faster while it works)
        norm0 = _scaled_norm(r, scale)
        lam = 1.0
        found = False
        for _ls in range(6 if it >= LINE_SEARCH_AFTER else 0):
            for i in range(N_STATE):
                yt[i] = y[i] + lam * d[i]
            _evaluate(prm, yt, yn, m_old, dt, t1, s1, s2, f_ext, r, jac, flows, vr, vh, ew, f, False)
            if _scaled_norm(r, scale) < (1.0 - 1e-4 * lam) * norm0:
                found = True
                break
            lam *= 0.5
        if not found:  # no line search yet, or none found: take the (safeguarded) full step
            lam = 1.0
            for i in range(N_STATE):
                yt[i] = y[i] + d[i]
            _evaluate(prm, yt, yn, m_old, dt, t1, s1, s2, f_ext, r, jac, flows, vr, vh, ew, f, False)
        for i in range(N_STATE):
            y[i] = yt[i]
        have_r = True
        stepped_back = lam < 1.0
        # stale factors converge linearly: refresh them whenever the error shrinks slowly
        # or the full step was refused (so near a switching event this is Newton proper)
        if full or lam < 1.0 or worst_ratio > 0.2 * last:
            lu_dt[0] = 0.0
        last = worst_ratio * lam
    for i in range(N_STATE):  # leave the state as it was, for a retry with shorter steps
        y[i] = yn[i]
        slope[i] = 0.0
    lu_dt[0] = 0.0
    return worst + 1


@njit(cache=True, error_model="numpy")
def run(prm_all, state, slope, lu_all, perm_all, lu_dt_all, scale_all, spool, ring, ring_pos, clock, sched_cmd, sched_dur,
        sched_until, sched_fext, n_sched, sample_dt, substeps, out, n_out, err, err_t, stats):
    """Run N circuits through their schedules of valve steps.

    Parameters
    ----------
    prm_all : (N, N_PARAM) float64
        Packed parameters per circuit (``sim.model.pack``).
    state : (N, 16) float64
        States, updated in place.
    slope : (N, 16) float64
        Each state's rate over the last step (Newton's predictor), updated in place.
    lu_all, perm_all, lu_dt_all, scale_all : (N, 16, 16), (N, 16) int64, (N,), (N, 16)
        Each circuit's Jacobian factors, the step they were made for (0: none) and the
        inverse of the Jacobian's diagonal, kept
        between calls so that stepping sample by sample follows the same Newton path as
        one long run.
    spool : (N, 2) float64
        Spool openings of the C1 and C2 sections in [0, 1], updated in place.
    ring : (N, R) int8
        Command history for the valve dead time, updated in place; ``ring_pos`` (N,) int64.
    clock : (N,) float64
        Time of each circuit [s], updated in place.
    sched_cmd, sched_dur, sched_until, sched_fext : (N, K)
        Per step: valve command (−1 retract, 0 hold, +1 extend), duration [s] (the longest,
        with ``until``), 1 to end the step at the stop it drives to, external force [N].
    n_sched : (N,) int64
        Number of steps per circuit.
    sample_dt : float
        Sample period [s]; each sample is ``substeps`` backward-Euler steps.
    out : (N, S, N_OUT) float64
        Recorded samples; ``n_out`` (N,) their count per circuit.
    err, err_t : (N, 2) int64 and (N,) float64
        Error code, state index and time per circuit.
    stats : (N, 3) int64
        Newton iterations, steps and Jacobian factorisations, accumulated.
    """
    n = prm_all.shape[0]
    dt = sample_dt / substeps
    rlen = ring.shape[1]
    flows = np.zeros(9)
    w1 = np.zeros((12, N_STATE))
    w2 = np.zeros((N_STATE, N_STATE))
    cols = np.zeros(N_STATE, dtype=np.int64)
    for i in range(n):
        prm = prm_all[i]
        y = state[i]
        lu = lu_all[i]
        perm = perm_all[i]
        lu_dt = lu_dt_all[i:i + 1]
        scale = scale_all[i]
        n_dead = int(round(prm[P_T_DEAD] / sample_dt))
        n_dead = min(n_dead, rlen - 1)
        cap = out.shape[1]
        row = 0
        for k in range(n_sched[i]):
            cmd = sched_cmd[i, k]
            f_ext = sched_fext[i, k]
            n_samples = int(round(sched_dur[i, k] / sample_dt))
            for _ in range(n_samples):
                if row >= cap:
                    break
                pos = ring_pos[i]
                ring[i, pos] = cmd
                delayed = ring[i, (pos - n_dead) % rlen]
                ring_pos[i] = (pos + 1) % rlen
                for _sub in range(substeps):
                    t1 = clock[i] + dt
                    # spools move toward their targets after the dead time
                    for j in range(2):
                        energised = (delayed == -1) if j == 0 else (delayed == 1)
                        if energised:
                            spool[i, j] = min(1.0, spool[i, j] + dt / prm[P_T_OPEN])
                        else:
                            spool[i, j] = max(0.0, spool[i, j] - dt / prm[P_T_CLOSE])
                    code = _step(prm, y, dt, t1, spool[i, 0], spool[i, 1], f_ext, flows,
                                 w1, w2, lu, perm, cols, slope[i], stats[i], lu_dt, scale, False)
                    if code != 0:  # retry as Newton's method proper, without the predictor ...
                        code = _step(prm, y, dt, t1, spool[i, 0], spool[i, 1], f_ext, flows,
                                     w1, w2, lu, perm, cols, slope[i], stats[i], lu_dt, scale, True)
                    if code != 0:  # ... then as four quarter steps before giving up
                        t0 = clock[i]
                        for q in range(4):
                            code = _step(prm, y, 0.25 * dt, t0 + 0.25 * dt * (q + 1), spool[i, 0], spool[i, 1],
                                         f_ext, flows, w1, w2, lu, perm, cols, slope[i], stats[i], lu_dt, scale, True)
                            if code != 0:
                                break
                        lu_dt[0] = 0.0
                    clock[i] = t1
                    if code != 0:
                        err[i, 0] = 2
                        err[i, 1] = code - 1
                        err_t[i] = t1
                        break
                    for j in range(N_STATE):
                        if not math.isfinite(y[j]):
                            err[i, 0] = 1
                            err[i, 1] = j
                            err_t[i] = t1
                            break
                    if err[i, 0] != 0:
                        break
                if err[i, 0] != 0:
                    break
                o = out[i, row]
                for j in range(N_STATE):
                    o[j] = y[j]
                for j in range(8):
                    o[N_STATE + j] = flows[j]
                # the relief flow at the accepted state, so that the boundary flows of the
                # log balance the fluid content exactly (the others are states or exact)
                o[N_STATE], _ = _relief(y[0], prm)
                o[N_STATE + 8] = spool[i, 0]
                o[N_STATE + 9] = spool[i, 1]
                o[N_STATE + 10] = cmd
                o[N_STATE + 11] = f_ext
                o[N_STATE + 12] = flows[8]
                row += 1
                if sched_until[i, k] == 1 and abs(y[15]) < STOP_SPEED:
                    stroke = prm[P_STROKE]
                    if (cmd == 1 and y[14] >= stroke - STOP_TOL) or (cmd == -1 and y[14] <= STOP_TOL):
                        break
            if err[i, 0] != 0:
                break
        n_out[i] = row
    return 0


assert N_OUT == N_STATE + 13

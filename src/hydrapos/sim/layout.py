"""State, parameter and output layout of the time-domain plant.

The plant of Figs. 1–3 as ten hydraulic nodes, four pipe flows and the piston:

====  ==========  ==========================================================
 idx  state       what
====  ==========  ==========================================================
  0   p_pump      pump outlet and manifold (relief valve here)
  1   p_in        main inlet, directional valve P port (sensor p_in)
  2   p_c2        valve port C2 (sensor p_c2)
  3   p_cv        check-valve inlet, cylinder end of pipe C2
  4   p_rodless   rod-less chamber (sensor p_rodless)
  5   p_rod       rod chamber (sensor p_rod)
  6   p_c1b       cylinder end of pipe C1
  7   p_c1        valve port C1 (sensor p_c1), also the check valve's pilot
  8   p_t         valve T gallery, upstream of the return breaker
  9   p_out       main return (sensor p_out)
 10   q_supply    supply line flow, pump → P port
 11   q_c2        pipe C2 flow, valve → cylinder
 12   q_c1        pipe C1 flow, valve → cylinder
 13   q_return    return line flow, main return → tank
 14   x           piston position, 0 = fully retracted
 15   v           piston speed, + extending
====  ==========  ==========================================================

All SI. Parameters are packed per circuit into a float vector (``P_*`` indices) so that
the compiled kernel can run N different circuits in one call.
"""

from __future__ import annotations

N_STATE = 16
STATE_NAMES = (
    "p_pump", "p_in", "p_c2", "p_cv", "p_rodless", "p_rod", "p_c1b", "p_c1", "p_t", "p_out",
    "q_supply", "q_c2", "q_c1", "q_return", "x", "v",
)
STATE_UNITS = ("Pa",) * 10 + ("m3/s",) * 4 + ("m", "m/s")
S_P0, S_PIN, S_PC2, S_PCV, S_PA, S_PB, S_PC1B, S_PC1, S_PT, S_POUT = range(10)
S_QSUP, S_QC2, S_QC1, S_QRET, S_X, S_V = range(10, 16)

# ---- parameter vector ----
_P_NAMES = [
    # fluid
    "E_LIQ", "AIR", "P_ATM",
    # cylinder
    "A2", "A1", "STROKE", "V0A", "V0B", "K_PORT",
    # valve
    "K_FILTER", "K_VALVE", "T_DEAD", "T_OPEN", "T_CLOSE", "V_GAL",
    # check valve
    "K_CV", "P_CRACK_CV", "A_PILOT", "A_SEAT", "PILOT_SPAN", "V_CV",
    # return breaker
    "K_RB", "P_CRACK_RB",
    # pump and relief
    "Q_PUMP", "RAMP_T", "P_SET", "OVERRIDE", "V_PUMP",
    # load
    "MASS", "F_STATIC", "F_COULOMB", "V_STRIBECK",
    # numerics
    "DP_TR", "V_REG", "K_STOP", "C_STOP", "AIR_MIN",
]
# four pipes: supply (0), c2 (1), c1 (2), return (3); per pipe
_PIPE_FIELDS = ["CF", "CL", "REF", "ED", "INERT", "VOL", "EWALL"]
for _i in range(4):
    _P_NAMES += [f"PIPE{_i}_{f}" for f in _PIPE_FIELDS]

P_INDEX = {name: i for i, name in enumerate(_P_NAMES)}
N_PARAM = len(_P_NAMES)
(
    P_E_LIQ, P_AIR, P_P_ATM,
    P_A2, P_A1, P_STROKE, P_V0A, P_V0B, P_K_PORT,
    P_K_FILTER, P_K_VALVE, P_T_DEAD, P_T_OPEN, P_T_CLOSE, P_V_GAL,
    P_K_CV, P_P_CRACK_CV, P_A_PILOT, P_A_SEAT, P_PILOT_SPAN, P_V_CV,
    P_K_RB, P_P_CRACK_RB,
    P_Q_PUMP, P_RAMP_T, P_P_SET, P_OVERRIDE, P_V_PUMP,
    P_MASS, P_F_STATIC, P_F_COULOMB, P_V_STRIBECK,
    P_DP_TR, P_V_REG, P_K_STOP, P_C_STOP, P_AIR_MIN,
) = range(P_INDEX["PIPE0_CF"])
PIPE_BASE = P_INDEX["PIPE0_CF"]
PIPE_STRIDE = len(_PIPE_FIELDS)
PIPE_CF, PIPE_CL, PIPE_REF, PIPE_ED, PIPE_INERT, PIPE_VOL, PIPE_EWALL = range(PIPE_STRIDE)

# ---- outputs recorded at every sample ----
OUT_NAMES = (
    "p_pump", "p_in", "p_c2", "p_cv", "p_rodless", "p_rod", "p_c1b", "p_c1", "p_t", "p_out",
    "q_supply", "q_c2", "q_c1", "q_return", "x", "v",
    "q_relief", "q_check", "q_rod_port", "q_breaker", "q_p_c2", "q_c2_t", "q_p_c1", "q_c1_t",
    "spool_c1", "spool_c2", "cmd", "f_ext", "q_pump",
)
OUT_UNITS = STATE_UNITS + ("m3/s",) * 9 + ("1", "1", "1", "N", "m3/s")
N_OUT = len(OUT_NAMES)
O_INDEX = {name: i for i, name in enumerate(OUT_NAMES)}

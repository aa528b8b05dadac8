"""Compiled fly loop (numba): :meth:`TurbulenceState.sample_neu` then :meth:`VehicleTruth.step`, step after step,
until a stop condition, the campaign's hot path (``sim_bridge.experiments.fast_mission``'s ``fly``).

:func:`fly` is the loop form of::

    while True:
        s = veh.step(cmd, turb.sample_neu(s.n_m, s.e_m, s.alt_m, s.t_s + dt, s.airspeed_m_s, dt), dt)
        states.append(s)
        if s.crashed or stop(s) or s.t_s >= t_end:
            break

with the same arithmetic in the same order (the same floats: ``tests/sim_bridge/vehicle/test_flight_kernel.py``
holds every state of seeded flights equal to the Python loop's, and the campaign's rows are unchanged). The
kernel holds the vehicle, battery and turbulence state in one float vector packed from the Python objects at the
start of a call and written back at its end, and runs only what is pure arithmetic: every random draw stays in
Python on the same Generators in the same order (the kernel returns, at the start of the step that needs it,
for a block of normals, the first gust wait or a gust's draws, and resumes), and the rare steps it does not
compile (on the ground or crashed: :meth:`VehicleTruth._ground_step`) are run by the Python methods themselves.
The log-law profile is not compiled (its ``numpy.log`` need not be libm's): such a field flies the Python loop.

Stop conditions (:data:`UNTIL_ALT`, ...) are data, not callables, so the kernel can evaluate them:
``(kind, a, b, c)``; :func:`stop_of` gives the Python predicate of the same condition.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim_bridge.vehicle.physics import HOLD, Command, VehicleState, VehicleTruth
from sim_bridge.wind.field import ZONE_CUTOFF, TurbulenceState

_new = tuple.__new__

# stop conditions: (kind, a, b, c)
UNTIL_NONE, UNTIL_ALT, UNTIL_TIME, UNTIL_NEAR, UNTIL_LANDED = range(5)
"""``UNTIL_ALT``: alt_m >= a; ``UNTIL_TIME``: t_s >= a; ``UNTIL_NEAR``: (n_m - a) ** 2 + (e_m - b) ** 2 <= c
(c the squared radius); ``UNTIL_LANDED``: not airborne; ``UNTIL_NONE``: only a crash or the time limit."""


def stop_of(until: tuple):
    """The Python predicate of a stop condition (the fly loop's ``done(state)``)."""
    kind, a, b, c = until
    if kind == UNTIL_ALT:
        return lambda s: s.alt_m >= a
    if kind == UNTIL_TIME:
        return lambda s: s.t_s >= a
    if kind == UNTIL_NEAR:
        return lambda s: (s.n_m - a) ** 2 + (s.e_m - b) ** 2 <= c
    if kind == UNTIL_LANDED:
        return lambda s: not s.airborne
    if kind == UNTIL_NONE:
        return lambda s: False
    raise ValueError(f"stop condition kind {kind!r} unknown")


# ---- the state vector X (mutable) ------------------------------------------------------------------------------
(X_T, X_N, X_E, X_ALT, X_VN, X_VE, X_VU, X_ROLL, X_PITCH, X_YAW, X_WLN, X_WLE, X_AIRBORNE, X_ARMED, X_CRASHED,
 X_REASON, X_MAH, X_ESTJ, X_SOCEST, X_SOC, X_VRC, X_VOLT, X_CUR, X_EUSED, X_AIRSPEED,
 X_XU, X_XV1, X_XV2, X_XW1, X_XW2, X_J, X_NEXT_GUST, X_GUST_ON, X_G0, X_G1, X_G2, X_G3,
 X_SU, X_SW, X_TU, X_TV, X_TW, X_ALT_CACHE, X_DEN_U, X_LU, X_LW, X_FI, X_PROF_ALT, X_PROF_VAL,
 X_PD_READY, X_PD_U1, X_PD_U2, X_PD_DUR, X_PD_WAIT, X_PD_NEED_AMP, X_PEND_T, N_X) = range(57)

# ---- the constants vector C ------------------------------------------------------------------------------------
(C_VA, C_VA_MAX, C_CANCEL, C_FRAC, C_DECEL2, C_KPOS, C_ACC_R, C_ALT_ACC, C_CLIMB, C_DESCENT, C_LAND_V, C_LAND_ALT,
 C_KALT, C_NAV_ALT, C_MCOEF, C_BQ, C_FMAX, C_HOVER_THR, C_KV, C_KZ, C_KW, C_BODY_KG, C_PAYLOAD_KG, C_G_LIU, C_C4,
 C_C5COS2, C_C12, C_PSCALE, C_INV_ETA, C_RECOV, C_MIN_FRAC, C_AVIONICS_W, C_R0, C_R1, C_Q_AS, C_SCALE, C_CUTOFF_V,
 C_KRC, C_GAIN, C_OFFSET, C_Q_NOM_AS, C_SOC_BOUND,
 C_TN, C_TE, C_HAS_TGT, C_TALT, C_HAS_TALT, C_LAND, C_HOLD_ALT,
 C_T_OFF, C_SPEEDUP, C_WRAP, C_SPAN, C_T_FIRST, C_PROF_MINH, C_PROF_ZR, C_PROF_EXP, C_SPATIAL, C_SHEAR, C_SHEAR_N,
 C_SHEAR_E, C_VORTEX_ON, C_VX_N, C_VX_E, C_VX_RC, C_VX_INV_RC2, C_VX_K,
 C_W20_K, C_K_GUST, C_TURB_ON, C_LOG_GUSTS, C_TSCALE, C_V_MIN, C_VERTICAL, C_GUSTS_ON, C_GUST_AMP, C_GUST_SPREAD,
 C_GUST_DIR, C_GUST_ONLY_NO_LOG,
 C_STOP_KIND, C_STOP_A, C_STOP_B, C_STOP_C, C_T_END, C_POW2, C_P075, C_PM04, C_P12, C_DT, N_C) = range(90)

# kernel return codes
R_STOP, R_FULL, R_NEED_ROWS, R_NEED_WAIT, R_NEED_GUST, R_PY_STEP = range(6)
REASONS = ("", "power_unavailable", "battery_exhausted", "voltage_cutoff", "impact")
_REASON_CODE = {r: i for i, r in enumerate(REASONS)}
G = 9.80665
SQRT3 = math.sqrt(3.0)
INV_SQRT2 = 1.0 / math.sqrt(2.0)
FT_M = 0.3048
# out row: VehicleState's 35 float fields, then the flags (armed | airborne << 1 | crashed << 2 | arrived << 3 |
# reason << 4) and dist_to_target_m
N_OUT = 37
_TAILS = tuple((bool(c & 1), bool(c & 2), bool(c & 4), REASONS[c >> 4], bool(c & 8)) for c in range(16 * len(REASONS)))
BUFFER_ROWS = 1024


@njit(cache=True, inline="always")
def _lateral(a):
    """:func:`sim_bridge.wind.field.lateral_discretization`, the same arithmetic."""
    if a <= 0.0:
        return 1.0, 0.0, 0.0, 0.0
    e1 = math.exp(-a)
    if a < 1e-3:
        a2 = a * a
        q11 = -math.expm1(-2.0 * a)
        q12 = a2 * (1.0 - 4.0 / 3.0 * a + a2 - 8.0 / 15.0 * a2 * a)
        schur = a2 * a * (1.0 / 6.0 - a / 6.0 + 7.0 / 90.0 * a2)
    else:
        e2 = e1 * e1
        q11 = 1.0 - e2
        q12 = 0.5 * (1.0 - e2 * (1.0 + 2.0 * a))
        q22 = 0.5 * (1.0 - e2 * (1.0 + 2.0 * a + 2.0 * a * a))
        schur = q22 - q12 * q12 / q11
    l11 = math.sqrt(q11)
    l21 = q12 / l11
    l22 = math.sqrt(schur) if schur > 0.0 else 0.0
    return e1, l11, l21, l22


@njit(cache=True)
def fly_kernel(X, C, LT, LW, ZONES, OCV, EB, ROWS, OUT, k0):
    """Steps from the state ``X`` until the stop condition, a crash or ``C[C_T_END]``; rows of the states from
    ``OUT[k0]`` on. Returns ``(code, k)``: ``R_STOP`` done, ``R_FULL`` the buffer is full, ``R_NEED_*`` / ``R_PY_STEP``
    the next step needs Python first (X is then at the start of that step, nothing of it done); k rows written.

    ``LT`` the log's times, ``LW`` its (wn, we, speed, gust excess) rows, ``ZONES`` (zn, ze, 1/r^2, G_m - 1,
    G_t - 1), ``OCV`` / ``EB`` the battery's OCV and energy tables, ``ROWS`` the current block of normals."""
    k = k0
    nrow_out = OUT.shape[0]
    dt = C[C_DT]
    nlog = LT.shape[0]
    nzones = ZONES.shape[0]
    nrows = ROWS.shape[0]
    scale = C[C_SCALE]
    iscale = int(scale)
    while True:
        if k >= nrow_out:
            return R_FULL, k
        # ---- the ground (or crashed) step is Python's ----
        land = C[C_LAND] != 0.0
        if X[X_CRASHED] != 0.0 or X[X_AIRBORNE] == 0.0:
            if X[X_CRASHED] != 0.0 or land or C[C_HAS_TALT] == 0.0 or C[C_TALT] <= 0.0:
                return R_PY_STEP, k
        t = X[X_T] + dt
        n_m = X[X_N]
        e_m = X[X_E]
        alt_m = X[X_ALT]
        # ==== TurbulenceState.sample_neu(n_m, e_m, alt_m, t, airspeed, dt) ====
        tl = C[C_T_OFF] + C[C_SPEEDUP] * t
        i = int(X[X_FI])
        edge = -1                   # the log's first or last row (clamped), else interpolate in segment i
        if not (nlog > 1 and LT[i] <= tl <= LT[i + 1]):     # not the same log segment as last time
            if C[C_WRAP] != 0.0 and C[C_SPAN] > 0.0 and tl > LT[nlog - 1]:
                tl = C[C_T_FIRST] + np.fmod(tl - C[C_T_FIRST], C[C_SPAN])   # exact, as math.fmod
            if nlog == 1 or tl <= LT[0]:
                edge = 0
            elif tl >= LT[nlog - 1]:
                edge = nlog - 1
            elif not (LT[i] <= tl <= LT[i + 1]):
                i = np.searchsorted(LT, tl, side="right") - 1
                if i > nlog - 2:
                    i = nlog - 2
                X[X_FI] = i
        if edge >= 0:
            wn10, we10, s10, gex = LW[edge, 0], LW[edge, 1], LW[edge, 2], LW[edge, 3]
        else:
            t0 = LT[i]
            f = (tl - t0) / (LT[i + 1] - t0)
            g = 1.0 - f
            wn10 = g * LW[i, 0] + f * LW[i + 1, 0]
            we10 = g * LW[i, 1] + f * LW[i + 1, 1]
            s10 = g * LW[i, 2] + f * LW[i + 1, 2]
            gex = LW[i, 3] if f < 0.5 else LW[i + 1, 3]
        # ---- random draws first (Python's), in the order sample_neu makes them ----
        if C[C_TURB_ON] != 0.0 and dt > 0.0 and X[X_J] >= nrows:
            return R_NEED_ROWS, k
        if C[C_GUSTS_ON] != 0.0:
            if X[X_NEXT_GUST] != X[X_NEXT_GUST]:
                X[X_PEND_T] = t
                return R_NEED_WAIT, k
            if t >= X[X_NEXT_GUST] and X[X_PD_READY] == 0.0:
                X[X_PEND_T] = t
                X[X_PD_NEED_AMP] = 0.0 if (C[C_GUST_ONLY_NO_LOG] != 0.0 and gex == gex) else 1.0
                return R_NEED_GUST, k
        # ---- profile, spatial structure (TrueWindField._profile, _spatial_ne) ----
        if alt_m == X[X_PROF_ALT]:
            fz = X[X_PROF_VAL]
        else:
            z = alt_m if not alt_m < C[C_PROF_MINH] else C[C_PROF_MINH]
            fz = (z / C[C_PROF_ZR]) ** C[C_PROF_EXP]
            X[X_PROF_VAL] = fz
            X[X_PROF_ALT] = alt_m
        wn = wn10 * fz
        we = we10 * fz
        gt = 1.0
        if C[C_SPATIAL] != 0.0:
            gm = 1.0
            for q in range(nzones):
                dn = n_m - ZONES[q, 0]
                de = e_m - ZONES[q, 1]
                x = (dn * dn + de * de) * ZONES[q, 2]
                if x < ZONE_CUTOFF:
                    b = math.exp(-x)
                    gm += ZONES[q, 3] * b
                    gt += ZONES[q, 4] * b
            mag = math.sqrt(wn * wn + we * we)
            if mag > 1e-9:
                speed = mag * gm + C[C_SHEAR] * (n_m * C[C_SHEAR_N] + e_m * C[C_SHEAR_E])
                kk = (speed if speed > 0.0 else 0.0) / mag
                wn *= kk
                we *= kk
            if C[C_VORTEX_ON] != 0.0:
                dn = n_m - C[C_VX_N]
                de = e_m - C[C_VX_E]
                r2 = dn * dn + de * de
                if r2 > 1e-12:
                    r = math.sqrt(r2)
                    vt = C[C_VX_K] * C[C_VX_RC] / r * (-math.expm1(-r2 * C[C_VX_INV_RC2])) / r
                    wn += de * vt
                    we -= dn * vt
        # ---- Dryden ----
        if alt_m != X[X_ALT_CACHE]:
            h = min(max(alt_m / FT_M, 10.0), 1000.0)
            den = 0.177 + 0.000823 * h
            X[X_DEN_U] = den ** C[C_PM04]
            X[X_LU] = h / den ** C[C_P12] * FT_M
            X[X_LW] = h * FT_M
            X[X_ALT_CACHE] = alt_m
        sw = C[C_W20_K] * s10
        if C[C_LOG_GUSTS] != 0.0 and gex == gex:
            sg = gex * C[C_K_GUST]
            if sg > sw:
                sw = sg
        sw *= gt * C[C_TSCALE]
        su = sw * X[X_DEN_U]
        if C[C_TURB_ON] != 0.0:
            if dt > 0.0:
                airspeed = X[X_AIRSPEED]
                v = airspeed if airspeed > C[C_V_MIN] else C[C_V_MIN]
                vdt = v * dt
                j = int(X[X_J])
                n1 = ROWS[j, 0]
                n2 = ROWS[j, 1]
                n3 = ROWS[j, 2]
                n4 = ROWS[j, 3]
                n5 = ROWS[j, 4]
                X[X_J] = j + 1
                a = vdt / X[X_LU]
                phi = math.exp(-a)
                X[X_XU] = phi * X[X_XU] + math.sqrt(1.0 - phi * phi) * n1
                if a >= 1e-3:
                    e2 = phi * phi
                    q11 = 1.0 - e2
                    q12 = 0.5 * (1.0 - e2 * (1.0 + 2.0 * a))
                    schur = 0.5 * (1.0 - e2 * (1.0 + 2.0 * a + 2.0 * a * a)) - q12 * q12 / q11
                    l11 = math.sqrt(q11)
                    l21 = q12 / l11
                    l22 = math.sqrt(schur) if schur > 0.0 else 0.0
                    e1 = phi
                else:
                    e1, l11, l21, l22 = _lateral(a)
                x1 = X[X_XV1]
                X[X_XV1] = e1 * x1 + l11 * n2
                X[X_XV2] = e1 * (a * x1 + X[X_XV2]) + l21 * n2 + l22 * n3
                if C[C_VERTICAL] != 0.0:
                    aw = vdt / X[X_LW]
                    if aw >= 1e-3:
                        e1 = math.exp(-aw)
                        e2 = e1 * e1
                        q11 = 1.0 - e2
                        q12 = 0.5 * (1.0 - e2 * (1.0 + 2.0 * aw))
                        schur = 0.5 * (1.0 - e2 * (1.0 + 2.0 * aw + 2.0 * aw * aw)) - q12 * q12 / q11
                        l11 = math.sqrt(q11)
                        l21 = q12 / l11
                        l22 = math.sqrt(schur) if schur > 0.0 else 0.0
                    else:
                        e1, l11, l21, l22 = _lateral(aw)
                    x1 = X[X_XW1]
                    X[X_XW1] = e1 * x1 + l11 * n4
                    X[X_XW2] = e1 * (aw * x1 + X[X_XW2]) + l21 * n4 + l22 * n5
            tu = su * X[X_XU]
            tv = su * INV_SQRT2 * (SQRT3 * X[X_XV1] + (1.0 - SQRT3) * X[X_XV2])
            tw = sw * INV_SQRT2 * (SQRT3 * X[X_XW1] + (1.0 - SQRT3) * X[X_XW2]) if C[C_VERTICAL] != 0.0 else 0.0
        else:
            tu = 0.0
            tv = 0.0
            tw = 0.0
        X[X_SU] = su
        X[X_SW] = sw
        X[X_TU] = tu
        X[X_TV] = tv
        X[X_TW] = tw
        mag = math.sqrt(wn * wn + we * we)
        if mag > 0.1:
            cn = wn / mag
            ce = we / mag
        else:
            cn = 1.0
            ce = 0.0
        wind_n = wn + tu * cn - tv * ce
        wind_e = we + tu * ce + tv * cn
        if C[C_GUSTS_ON] != 0.0:
            if t >= X[X_NEXT_GUST]:       # X_PD_READY: Python drew this gust's numbers (R_NEED_GUST)
                if X[X_PD_NEED_AMP] != 0.0:
                    amp = C[C_GUST_AMP] * su * (1.0 + C[C_GUST_SPREAD] * (2.0 * X[X_PD_U1] - 1.0))
                    ang = math.atan2(ce, cn) + C[C_GUST_DIR] * (2.0 * X[X_PD_U2] - 1.0)
                    X[X_GUST_ON] = 1.0
                    X[X_G0] = t
                    X[X_G1] = X[X_PD_DUR]
                    X[X_G2] = amp * math.cos(ang)
                    X[X_G3] = amp * math.sin(ang)
                X[X_NEXT_GUST] = t + X[X_PD_WAIT]
                X[X_PD_READY] = 0.0
            if X[X_GUST_ON] != 0.0:
                x = (t - X[X_G0]) / X[X_G1]
                if x >= 1.0:
                    X[X_GUST_ON] = 0.0
                elif x >= 0.0:
                    kg = 0.5 * (1.0 - math.cos(2.0 * math.pi * x))
                    wind_n += kg * X[X_G2]
                    wind_e += kg * X[X_G3]
        wu = tw
        wn = wind_n
        we = wind_e
        # ==== VehicleTruth.step(cmd, (wn, we, wu), dt) ====
        X[X_T] = t
        wln = X[X_WLN]
        if wln != wln:
            wln = wn
            wle = we
        else:
            kw = C[C_KW]
            wln += (wn - wln) * kw
            wle = X[X_WLE] + (we - X[X_WLE]) * kw
        X[X_WLN] = wln
        X[X_WLE] = wle
        n = n_m
        e = e_m
        alt = alt_m
        vn = X[X_VN]
        ve = X[X_VE]
        vu = X[X_VU]
        tn = C[C_TN]
        te = C[C_TE]
        dn = tn - n
        de = te - e
        d = math.sqrt(dn * dn + de * de)
        has_talt = C[C_HAS_TALT] != 0.0
        target_alt = C[C_TALT]
        if X[X_CRASHED] != 0.0 or X[X_AIRBORNE] == 0.0:
            X[X_AIRBORNE] = 1.0      # takeoff (the ground cases returned R_PY_STEP above)
            X[X_ARMED] = 1.0
        acc_r = C[C_ACC_R]
        if land and not (C[C_HAS_TGT] != 0.0 and d > acc_r):
            vu_cmd = -C[C_DESCENT] if alt > C[C_LAND_ALT] else -C[C_LAND_V]
        else:
            alt_t = target_alt if (has_talt and not land) else C[C_HOLD_ALT]
            vu_cmd = C[C_KALT] * (alt_t - alt)
            if vu_cmd > C[C_CLIMB]:
                vu_cmd = C[C_CLIMB]
            elif vu_cmd < -C[C_DESCENT]:
                vu_cmd = -C[C_DESCENT]
        vcn = 0.0
        vce = 0.0
        va_max = C[C_VA_MAX]
        if alt >= C[C_NAV_ALT] and d > 1e-3:
            un = dn / d
            ue = de / d
            wpar = wln * un + wle * ue
            wperp = -wln * ue + wle * un
            va = C[C_VA]
            cancel_max = va * C[C_CANCEL]
            if -cancel_max <= wperp <= cancel_max:
                air_perp = -wperp
                air_par = math.sqrt(va * va - wperp * wperp)
            else:
                air_perp = -cancel_max if wperp > 0.0 else cancel_max
                air_par = C[C_FRAC] * va
            gs = air_par + wpar
            gs_lim = math.sqrt(C[C_DECEL2] * d)
            k_lim = C[C_KPOS] * d
            if k_lim < gs_lim:
                gs_lim = k_lim
            if gs > gs_lim:
                gs = gs_lim
            gc = wperp + air_perp
            vcn = un * gs - ue * gc
            vce = ue * gs + un * gc
            cn = vcn - wln
            ce = vce - wle
            ca = cn * cn + ce * ce
            if ca > va_max * va_max:
                kk = va_max / math.sqrt(ca)
                vcn = wln + cn * kk
                vce = wle + ce * kk
        kv = C[C_KV]
        mcoef = C[C_MCOEF]
        bq = C[C_BQ]
        fmax = C[C_FMAX]
        xn = vn - wln
        xe = ve - wle
        kd = mcoef + bq * math.sqrt(xn * xn + xe * xe) if bq != 0.0 else mcoef
        fn = (vcn - vn) * kv + kd * xn
        fe = (vce - ve) * kv + kd * xe
        fm = math.sqrt(fn * fn + fe * fe)
        if fm > fmax:
            kk = fmax / fm
            fn *= kk
            fe *= kk
            fm = fmax
        xn = vn - wn
        xe = ve - we
        kd = mcoef + bq * math.sqrt(xn * xn + xe * xe) if bq != 0.0 else mcoef
        an = fn - kd * xn
        ae = fe - kd * xe
        vn2 = vn + an * dt
        ve2 = ve + ae * dt
        vu2 = vu + (vu_cmd - vu) * C[C_KZ]
        n += 0.5 * (vn + vn2) * dt
        e += 0.5 * (ve + ve2) * dt
        alt += 0.5 * (vu + vu2) * dt
        yn = vn2 - wln
        ye = ve2 - wle
        yaw = math.atan2(ye, yn) if yn * yn + ye * ye > 0.25 else X[X_YAW]
        cy = math.cos(yaw)
        sy = math.sin(yaw)
        pitch = -math.atan((fn * cy + fe * sy) / G)
        roll = math.atan((fe * cy - fn * sy) * math.cos(pitch) / G)
        fg = fm / G
        tilt = math.atan(fg)
        air_n = vn2 - wn
        air_e = ve2 - we
        air_u = vu2 - wu
        v2 = air_n * air_n + air_e * air_e
        vh = math.sqrt(v2)
        m = C[C_BODY_KG] + C[C_PAYLOAD_KG]
        c4 = C[C_C4]
        th = m * C[C_G_LIU] - C[C_C5COS2] * v2
        p_lvl = C[C_PSCALE] * (C[C_C12] * (th * th + c4 * c4 * v2 * v2) ** C[C_P075] + c4 * v2 * vh)
        p_clb = m * G * air_u * C[C_INV_ETA]
        if air_u < 0.0:
            p_clb *= C[C_RECOV]
        power = p_lvl + p_clb
        floor = C[C_MIN_FRAC] * p_lvl
        if power < floor:
            power = floor
        power += C[C_AVIONICS_W]
        thrust_g = math.sqrt(1.0 + fg * fg) * (1.0 + (vu2 - vu) / (dt * G))
        throttle = C[C_HOVER_THR] * math.sqrt(thrust_g) if thrust_g > 0.0 else 0.0
        if throttle > 1.0:
            throttle = 1.0
        # ---- battery and the coulomb counter ----
        soc = X[X_SOC]
        x = (0.0 if soc < 0.0 else 1.0 if soc > 1.0 else soc) * scale
        jj = int(x)
        u = OCV[iscale] if jj >= scale else OCV[jj] + (x - jj) * (OCV[jj + 1] - OCV[jj])
        r0 = C[C_R0]
        eb = u - X[X_VRC]
        disc = eb * eb - 4.0 * r0 * power
        if disc < 0.0:
            volt = 0.5 * eb
            cur = volt / r0
            ok = False
        else:
            cur = (eb - math.sqrt(disc)) / (2.0 * r0)
            volt = eb - cur * r0
            ok = True
        krc = C[C_KRC]
        X[X_VRC] = X[X_VRC] * krc + cur * C[C_R1] * (1.0 - krc)
        soc = soc - cur * dt / C[C_Q_AS]
        X[X_SOC] = soc
        X[X_VOLT] = volt
        X[X_CUR] = cur
        X[X_EUSED] += volt * cur * dt / 3600.0
        x = (0.0 if soc < 0.0 else soc) * scale
        jj = int(x)
        ebat = EB[iscale] if jj >= scale else EB[jj] + (x - jj) * (EB[jj + 1] - EB[jj])
        im = cur * C[C_GAIN] + C[C_OFFSET]
        X[X_MAH] += im * dt / 3.6
        X[X_ESTJ] += volt * im * dt
        est = X[X_SOCEST] - im * dt / C[C_Q_NOM_AS]
        bound = C[C_SOC_BOUND]
        if est < soc - bound:
            est = soc - bound
        elif est > soc + bound:
            est = soc + bound
        est = 0.0 if est < 0.0 else 1.0 if est > 1.0 else est
        X[X_SOCEST] = est
        reason = 0
        if not ok:
            reason = 1
        elif soc <= 0.0:
            reason = 2
        elif volt < C[C_CUTOFF_V]:
            reason = 3
        if alt <= 0.0:
            alt = 0.0
            if vu2 < -3.0 and reason == 0:
                reason = 4
            if reason == 0:
                X[X_AIRBORNE] = 0.0
                X[X_ARMED] = 0.0
                vn2 = 0.0
                ve2 = 0.0
                vu2 = 0.0
                an = 0.0
                ae = 0.0
        if reason != 0:
            X[X_CRASHED] = 1.0
            X[X_REASON] = reason
            X[X_AIRBORNE] = 0.0
            X[X_ARMED] = 0.0
        rate_r = (roll - X[X_ROLL]) / dt
        rate_p = (pitch - X[X_PITCH]) / dt
        dyaw = yaw - X[X_YAW]
        if dyaw > math.pi:
            dyaw -= 2.0 * math.pi
        elif dyaw < -math.pi:
            dyaw += 2.0 * math.pi
        X[X_N] = n
        X[X_E] = e
        X[X_ALT] = alt
        X[X_VN] = vn2
        X[X_VE] = ve2
        X[X_VU] = vu2
        X[X_ROLL] = roll
        X[X_PITCH] = pitch
        X[X_YAW] = yaw
        X[X_AIRSPEED] = vh
        dn = tn - n
        de = te - e
        d = math.sqrt(dn * dn + de * de)
        if land:
            arrived = X[X_AIRBORNE] == 0.0 and X[X_CRASHED] == 0.0
        else:
            alt_t = target_alt if has_talt else C[C_HOLD_ALT]
            arrived = d <= acc_r and -C[C_ALT_ACC] <= alt - alt_t <= C[C_ALT_ACC]
        o = OUT[k]
        o[0] = t
        o[1] = n
        o[2] = e
        o[3] = alt
        o[4] = vn2
        o[5] = ve2
        o[6] = vu2
        o[7] = an
        o[8] = ae
        o[9] = air_n
        o[10] = air_e
        o[11] = air_u
        o[12] = vh
        o[13] = wn
        o[14] = we
        o[15] = wu
        o[16] = roll
        o[17] = pitch
        o[18] = yaw
        o[19] = rate_r
        o[20] = rate_p
        o[21] = dyaw / dt
        o[22] = tilt
        o[23] = throttle
        o[24] = power
        o[25] = volt
        o[26] = cur
        o[27] = soc
        o[28] = est
        o[29] = ebat
        o[30] = X[X_EUSED]
        o[31] = X[X_MAH]
        o[32] = X[X_ESTJ]
        o[33] = m
        o[34] = C[C_PAYLOAD_KG]
        o[35] = ((1.0 if X[X_ARMED] != 0.0 else 0.0) + (2.0 if X[X_AIRBORNE] != 0.0 else 0.0)
                 + (4.0 if X[X_CRASHED] != 0.0 else 0.0) + (8.0 if arrived else 0.0) + 16.0 * X[X_REASON])
        o[36] = d
        k += 1
        # ---- the fly loop's stop test ----
        if X[X_CRASHED] != 0.0:
            return R_STOP, k
        kind = C[C_STOP_KIND]
        if kind == 1.0:
            if alt >= C[C_STOP_A]:
                return R_STOP, k
        elif kind == 2.0:
            if t >= C[C_STOP_A]:
                return R_STOP, k
        elif kind == 3.0:
            if (n - C[C_STOP_A]) ** C[C_POW2] + (e - C[C_STOP_B]) ** C[C_POW2] <= C[C_STOP_C]:
                return R_STOP, k
        elif kind == 4.0:
            if X[X_AIRBORNE] == 0.0:
                return R_STOP, k
        if t >= C[C_T_END]:
            return R_STOP, k


# ---- the Python side: pack, run, unpack ------------------------------------------------------------------------
def supported(field) -> bool:
    """Whether :func:`fly` compiles the flights in ``field`` (a TrueWindField; the log-law profile is not compiled)."""
    return field.params.profile.law == "power"


def _field_arrays(fld) -> tuple:
    """The log and the gust zones as the kernel reads them (built once per field)."""
    arr = fld._kernel_arrays
    if arr is None:
        lw = np.ascontiguousarray(np.column_stack([fld._wn, fld._we, fld._s, fld._g]), dtype=float).reshape(-1, 4)
        zones = np.array(fld._zones, dtype=float).reshape(-1, 5)
        arr = fld._kernel_arrays = (np.asarray(fld._t, dtype=float), lw, zones)
    return arr


def _vehicle_arrays(veh: VehicleTruth) -> tuple:
    b = veh.battery
    arr = b._kernel_tables
    if arr is None:
        arr = b._kernel_tables = (np.asarray(b._ocv, dtype=float), np.asarray(b._e, dtype=float))
    return arr


def _pack(veh: VehicleTruth, turb: TurbulenceState, X: np.ndarray) -> np.ndarray:
    """The mutable state of ``veh`` (and its battery), ``turb`` and its field into ``X``; returns the block of normals."""
    b = veh.battery
    fld = turb.field
    s = veh.state
    X[X_T] = veh._t
    X[X_N] = veh._n
    X[X_E] = veh._e
    X[X_ALT] = veh._alt
    X[X_VN] = veh._vn
    X[X_VE] = veh._ve
    X[X_VU] = veh._vu
    X[X_ROLL] = veh._roll
    X[X_PITCH] = veh._pitch
    X[X_YAW] = veh._yaw
    X[X_WLN] = veh._wln
    X[X_WLE] = veh._wle
    X[X_AIRBORNE] = veh._airborne
    X[X_ARMED] = veh._armed
    X[X_CRASHED] = veh._crashed
    X[X_REASON] = _REASON_CODE[veh._crash_reason]
    X[X_MAH] = veh._mah
    X[X_ESTJ] = veh._est_j
    X[X_SOCEST] = veh._soc_est
    X[X_SOC] = b.soc
    X[X_VRC] = b.v_rc
    X[X_VOLT] = b.voltage_v
    X[X_CUR] = b.current_a
    X[X_EUSED] = b.energy_used_wh
    X[X_AIRSPEED] = s.airspeed_m_s
    X[X_XU] = turb._xu
    X[X_XV1] = turb._xv1
    X[X_XV2] = turb._xv2
    X[X_XW1] = turb._xw1
    X[X_XW2] = turb._xw2
    X[X_J] = turb._j
    X[X_NEXT_GUST] = turb._next_gust_t
    g = turb._gust
    X[X_GUST_ON] = g is not None
    if g is not None:
        X[X_G0], X[X_G1], X[X_G2], X[X_G3] = g
    X[X_SU] = turb._su
    X[X_SW] = turb._sw
    X[X_TU] = turb._tu
    X[X_TV] = turb._tv
    X[X_TW] = turb._tw
    X[X_ALT_CACHE] = turb._alt_cache
    X[X_DEN_U] = turb._den_u
    X[X_LU] = turb._lu
    X[X_LW] = turb._lw
    X[X_FI] = fld._i
    X[X_PROF_ALT] = fld._prof_alt
    X[X_PROF_VAL] = fld._prof_val
    X[X_PD_READY] = 0.0
    rows = turb._rows
    return np.array(rows, dtype=float) if rows else np.empty((0, 5))


def _unpack(X: np.ndarray, veh: VehicleTruth, turb: TurbulenceState, rows: np.ndarray, rows_new: bool,
            last: VehicleState) -> None:
    b = veh.battery
    fld = turb.field
    X = X.tolist()     # Python floats, as the Python methods keep them
    veh._t = X[X_T]
    veh._n = X[X_N]
    veh._e = X[X_E]
    veh._alt = X[X_ALT]
    veh._vn = X[X_VN]
    veh._ve = X[X_VE]
    veh._vu = X[X_VU]
    veh._roll = X[X_ROLL]
    veh._pitch = X[X_PITCH]
    veh._yaw = X[X_YAW]
    veh._wln = X[X_WLN]
    veh._wle = X[X_WLE]
    veh._airborne = X[X_AIRBORNE] != 0.0
    veh._armed = X[X_ARMED] != 0.0
    veh._crashed = X[X_CRASHED] != 0.0
    veh._crash_reason = REASONS[int(X[X_REASON])]
    veh._mah = X[X_MAH]
    veh._est_j = X[X_ESTJ]
    veh._soc_est = X[X_SOCEST]
    b.soc = X[X_SOC]
    b.v_rc = X[X_VRC]
    b.voltage_v = X[X_VOLT]
    b.current_a = X[X_CUR]
    b.energy_used_wh = X[X_EUSED]
    veh.state = last
    turb._xu = X[X_XU]
    turb._xv1 = X[X_XV1]
    turb._xv2 = X[X_XV2]
    turb._xw1 = X[X_XW1]
    turb._xw2 = X[X_XW2]
    turb._j = int(X[X_J])
    if rows_new:
        turb._rows = rows.tolist()
    turb._next_gust_t = X[X_NEXT_GUST]
    turb._gust = (X[X_G0], X[X_G1], X[X_G2], X[X_G3]) if X[X_GUST_ON] != 0.0 else None
    turb._su = X[X_SU]
    turb._sw = X[X_SW]
    turb._tu = X[X_TU]
    turb._tv = X[X_TV]
    turb._tw = X[X_TW]
    turb._alt_cache = X[X_ALT_CACHE]
    turb._den_u = X[X_DEN_U]
    turb._lu = X[X_LU]
    turb._lw = X[X_LW]
    fld._i = int(X[X_FI])
    fld._prof_alt = X[X_PROF_ALT]
    fld._prof_val = X[X_PROF_VAL]


def _constants(veh: VehicleTruth, turb: TurbulenceState, cmd: Command, dt: float, until: tuple,
               t_end: float) -> np.ndarray:
    """The constants of one fly call: the vehicle's, the command's (target, airspeed), the field's, the stop."""
    b = veh.battery
    fld = turb.field
    (va_def, va_max, cancel_frac, frac, decel2, kpos, acc_r, alt_acc, climb, descent, land_v, land_alt,
     kalt, nav_alt, mcoef, bq, fmax, hover_thr) = veh._consts
    tgt = cmd.target_ne_m
    tn, te = tgt if tgt is not None else veh._hold_ne
    va = cmd.airspeed_m_s
    if va is None:
        va = va_def
    elif va > va_max:
        va = va_max
    talt = cmd.target_alt_m
    p = fld.params
    pp = p.profile
    gp = p.gusts
    vx = fld._vortex
    kind, a, bb, c = until
    C = np.empty(N_C)
    C[[C_VA, C_VA_MAX, C_CANCEL, C_FRAC, C_DECEL2, C_KPOS, C_ACC_R, C_ALT_ACC, C_CLIMB, C_DESCENT, C_LAND_V,
       C_LAND_ALT, C_KALT, C_NAV_ALT, C_MCOEF, C_BQ, C_FMAX, C_HOVER_THR]] = (
        va, va_max, cancel_frac, frac, decel2, kpos, acc_r, alt_acc, climb, descent, land_v, land_alt, kalt,
        nav_alt, mcoef, bq, fmax, hover_thr)
    C[C_KV], C[C_KZ], C[C_KW] = veh._kv, veh._kz, veh._kw
    C[C_BODY_KG] = veh._body_kg
    C[C_PAYLOAD_KG] = veh.payload_kg
    C[C_G_LIU], C[C_C4], C[C_C5COS2], C[C_C12], C[C_PSCALE] = veh._g_liu, veh._c4, veh._c5cos2, veh._c12, veh.power_scale
    C[C_INV_ETA], C[C_RECOV], C[C_MIN_FRAC], C[C_AVIONICS_W] = veh._inv_eta, veh._recov, veh._min_frac, veh._avionics_w
    C[C_R0], C[C_R1], C[C_Q_AS], C[C_SCALE], C[C_CUTOFF_V], C[C_KRC] = (
        veh._r0, veh._r1, b._q_as, b._scale, b.cutoff_v, b._krc)
    C[C_GAIN], C[C_OFFSET], C[C_Q_NOM_AS], C[C_SOC_BOUND] = veh._gain, veh.current_offset_a, veh._q_nom_as, veh._soc_bound
    C[C_TN], C[C_TE], C[C_HAS_TGT] = tn, te, tgt is not None
    C[C_TALT], C[C_HAS_TALT] = (talt if talt is not None else math.nan), talt is not None
    C[C_LAND], C[C_HOLD_ALT] = cmd.land, veh._hold_alt
    C[C_T_OFF], C[C_SPEEDUP], C[C_WRAP], C[C_SPAN], C[C_T_FIRST] = (
        fld._t_off, fld.speedup, p.replay.wrap, fld._span, fld.t_first_s)
    C[C_PROF_MINH], C[C_PROF_ZR], C[C_PROF_EXP] = (
        pp.min_height_m, max(fld.ref_height_m, pp.min_height_m), pp.power_exponent)
    C[C_SPATIAL], C[C_SHEAR], C[C_SHEAR_N], C[C_SHEAR_E] = (fld._spatial, fld._shear) + tuple(fld.shear_axis_ne)
    C[C_VORTEX_ON] = fld._vortex_on
    C[C_VX_N], C[C_VX_E], C[C_VX_RC], C[C_VX_INV_RC2], C[C_VX_K] = vx
    C[C_W20_K], C[C_K_GUST], C[C_TURB_ON], C[C_LOG_GUSTS], C[C_TSCALE], C[C_V_MIN], C[C_VERTICAL] = (
        turb._w20_k, turb._k_gust, turb._enabled, turb._log_gusts, turb._scale, turb._v_min, turb._vertical)
    C[C_GUSTS_ON], C[C_GUST_AMP], C[C_GUST_SPREAD] = turb._gusts_on, gp.amplitude_sigma, gp.amplitude_spread_frac
    C[C_GUST_DIR], C[C_GUST_ONLY_NO_LOG] = math.radians(gp.direction_spread_deg), gp.only_without_log_gust
    C[C_STOP_KIND], C[C_STOP_A], C[C_STOP_B], C[C_STOP_C], C[C_T_END] = kind, a, bb, c, t_end
    C[C_POW2], C[C_P075], C[C_PM04], C[C_P12] = 2.0, 0.75, -0.4, 1.2
    C[C_DT] = dt
    return C


def _state(r: list) -> VehicleState:
    """A VehicleState from one kernel row (a list)."""
    r[35:36] = _TAILS[int(r[35])]
    return _new(VehicleState, r)


def _row(s: VehicleState) -> tuple:
    """A kernel row from a VehicleState (its float fields; the flags as the kernel codes them)."""
    code = (s.armed + 2 * s.airborne + 4 * s.crashed + 8 * s.arrived + 16 * _REASON_CODE[s.crash_reason])
    return s[:35] + (float(code), s.dist_to_target_m)


def fly(veh: VehicleTruth, turb: TurbulenceState, cmd: Command | None, dt: float, until: tuple,
        t_end: float) -> list[VehicleState]:
    """Step ``veh`` under ``turb`` with ``cmd`` until the stop condition ``until``, a crash or ``t_end``
    (the module docstring's loop, compiled); the states of every step, in order (the last is ``veh.state``)."""
    out: list[VehicleState] = []
    segs = _segments(veh, turb, cmd, dt, until, t_end)
    for seg in segs:
        if isinstance(seg, list):
            out += seg
        else:
            out += map(_state, seg.tolist())
    if not isinstance(segs[-1], list):
        out[-1] = veh.state         # the same state, the same object
    return out


def fly_rows(veh: VehicleTruth, turb: TurbulenceState, cmd: Command | None, dt: float, until: tuple,
             t_end: float) -> np.ndarray:
    """:func:`fly`'s states as rows (n, N_OUT): VehicleState's 35 float fields, the flags' code, the distance to
    the target; the last state is ``veh.state`` (the campaign's telemetry reads the rows, see
    :mod:`sim_bridge.vehicle.telemetry_kernel`)."""
    segs = _segments(veh, turb, cmd, dt, until, t_end)
    parts = [np.array([_row(s) for s in seg], dtype=float).reshape(-1, N_OUT) if isinstance(seg, list) else seg
             for seg in segs]
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _segments(veh: VehicleTruth, turb: TurbulenceState, cmd: Command | None, dt: float, until: tuple,
              t_end: float) -> list:
    """The steps of one fly call, in order, as segments: arrays of kernel rows, or lists of VehicleStates (the
    steps the Python methods made); ``veh.state`` is the last state."""
    if not dt > 0.0:
        raise ValueError(f"dt_s {dt!r} must be > 0")
    if not supported(turb.field):
        return [fly_python(veh, turb, cmd, dt, until, t_end)]
    if cmd is None:
        cmd = HOLD
    if cmd is not veh._cmd and cmd != veh._cmd:     # VehicleTruth.step's new-command rule, before the first step
        veh._cmd = cmd
        veh._hold_ne = (veh._n, veh._e)
        veh._hold_alt = veh._alt
    if dt != veh._dt:                                # its per-dt constants, as its first step computes them
        vp = veh.vp
        veh._kv = -math.expm1(-dt / vp.velocity_time_constant_s) / dt
        veh._kz = -math.expm1(-dt / vp.vertical_time_constant_s)
        veh._kw = -math.expm1(-dt / vp.wind_adapt_time_constant_s)
        veh._dt = dt
    b = veh.battery
    if dt != b._dt:
        b._krc = math.exp(-dt / b.params.rc_time_constant_s)
        b._dt = dt
    C = _constants(veh, turb, cmd, dt, until, t_end)
    LT, LW, ZONES = _field_arrays(turb.field)
    OCV, EB = _vehicle_arrays(veh)
    X = np.empty(N_X)
    rows = _pack(veh, turb, X)
    rows_new = False
    OUT = np.empty((BUFFER_ROWS, N_OUT))
    segs: list = []
    k = 0
    rng = turb.rng
    while True:
        code, k = fly_kernel(X, C, LT, LW, ZONES, OCV, EB, rows, OUT, k)
        if code == R_NEED_ROWS:
            rows = rng.standard_normal((64, 5))
            rows_new = True
            X[X_J] = 0.0
            continue
        if code == R_NEED_WAIT:
            X[X_NEXT_GUST] = X[X_PEND_T] + turb._exp_wait()
            continue
        if code == R_NEED_GUST:
            if X[X_PD_NEED_AMP] != 0.0:
                gp = turb._gp
                X[X_PD_U1] = rng.random()
                X[X_PD_U2] = rng.random()
                X[X_PD_DUR] = rng.uniform(gp.duration_min_s, gp.duration_max_s)
            X[X_PD_WAIT] = turb._exp_wait()
            X[X_PD_READY] = 1.0
            continue
        if k:
            segs.append(OUT[:k].copy())
            k = 0
        if code == R_FULL:
            continue
        _unpack(X, veh, turb, rows, rows_new, _state(segs[-1][-1].tolist()) if segs else veh.state)
        if code == R_STOP:
            return segs
        # R_PY_STEP: on the ground (or crashed) under a command that keeps it there (a ground step never takes
        # off): the rest of the call is ground steps, by the Python methods themselves
        stop = stop_of(until)
        sample, step = turb.sample_neu, veh.step
        s = veh.state
        py: list[VehicleState] = []
        segs.append(py)
        while True:
            s = step(cmd, sample(s.n_m, s.e_m, s.alt_m, s.t_s + dt, s.airspeed_m_s, dt), dt)
            py.append(s)
            if s.crashed or stop(s) or s.t_s >= t_end:
                return segs


def fly_python(veh: VehicleTruth, turb: TurbulenceState, cmd: Command | None, dt: float, until: tuple,
               t_end: float) -> list[VehicleState]:
    """The reference: :func:`fly`'s loop in Python (the module docstring's loop)."""
    stop = stop_of(until)
    sample, step = turb.sample_neu, veh.step
    s = veh.state
    states = []
    push = states.append
    while True:
        s = step(cmd, sample(s.n_m, s.e_m, s.alt_m, s.t_s + dt, s.airspeed_m_s, dt), dt)
        push(s)
        if s.crashed or stop(s) or s.t_s >= t_end:
            return states


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the kernels: one short seeded flight and its telemetry."""
    from sim_bridge.wind.series import WindSeries
    from sim_bridge.wind.field import TrueWindField

    series = WindSeries("warm-up", "warm-up", np.array([0.0, 3600.0]), np.array([3.2, 4.5]),
                        np.array([200.0, 220.0]), np.array([np.nan, 7.0]), np.array([False, False]))
    fld = TrueWindField(series, rng=np.random.default_rng(0))
    turb = fld.turbulence(np.random.default_rng(1))
    veh = VehicleTruth(np.random.default_rng(2))
    rows = fly_rows(veh, turb, Command(target_alt_m=30.0), 0.5, (UNTIL_ALT, 29.0, 0.0, 0.0), 60.0)
    from sim_bridge.vehicle.telemetry_kernel import CompiledTelemetry

    CompiledTelemetry(None, np.random.default_rng(3)).run(rows)

"""Compiled telemetry scheduler (numba): :meth:`TelemetrySynth.step` over the rows of one fly call, for the campaign.

:class:`CompiledTelemetry` is a :class:`~sim_bridge.vehicle.telemetry.TelemetrySynth` (built the same way, the same
constructor draws) whose :meth:`CompiledTelemetry.run` takes the states of a fly call as the rows
:mod:`sim_bridge.vehicle.flight_kernel` writes (VehicleState's 35 float fields first) and returns the records
``[r for s in states for r in synth.step(s)]`` would: the same records, in the same order, with the same noise
(the blocks of each stream are drawn in Python from the same Generator in the same order: the kernel returns at
the record that needs one and resumes). The kernel does the schedule, the autopilot's wind lag and each record's
float arithmetic; Python builds the record objects, with the integer fields (rounding) and the WIND record's
direction and speed (``math.hypot``) computed by the same expressions as the ``make_*`` functions. A test holds
it equal to the Python scheduler (``tests/sim_bridge/vehicle/test_telemetry_kernel.py``). Use one path per
TelemetrySynth: this one keeps its schedule in its own arrays.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim_bridge.vehicle.telemetry import (DEG, Attitude, BatteryStatus, GlobalPositionInt, TelemetrySynth, VfrHud, Wind,
                                          WindCov, wind_from_deg)

_new = tuple.__new__
POS, ATT, VFR, BAT, WIND, WCOV = range(6)
# ST columns (per stream)
S_ACTIVE, S_PERIOD, S_DELAY, S_K, S_T0, S_NEXT_DUE, S_NEXT_EVENT, S_J, S_NROWS, S_HEAD, S_COUNT, N_S = range(12)
# TS (the autopilot's wind estimate and where a resumed call stands)
T_WN, T_WE, T_PREV, T_LAG_DT, T_LAG_K, T_LAG_DONE, N_T = range(7)
# C
C_LAT0, C_LON0, C_ALT0, C_DPN, C_DPE, C_BN, C_BE, C_TAU, C_COV_SIGMA, N_C = range(10)
PEND_CAP = 256
N_REC = 13          # stream, t_s, available_t_s, up to 10 fields
R_DONE, R_NEED_NOISE, R_FULL, R_PENDING_FULL = range(4)
# the state row's columns (flight_kernel's OUT / VehicleState order)
_T, _N, _E, _ALT, _VN, _VE, _VU = 0, 1, 2, 3, 4, 5, 6
_WN, _WE = 13, 14
_ROLL, _PITCH, _YAW, _RR, _PR, _YR = 16, 17, 18, 19, 20, 21
_THR, _VOLT, _CUR, _SOCEST, _MAH, _ESTJ = 23, 25, 26, 28, 31, 32


@njit(cache=True)
def telemetry_kernel(S, i0, TS, ST, PEND, NOISE, C, OUT, k0):
    """The scheduler over the state rows ``S[i0:]``; record rows into ``OUT[k0:]``. Returns ``(code, i, q, k)``:
    ``R_DONE``; ``R_NEED_NOISE`` stream ``q`` needs a block of noise at state ``i``; ``R_FULL`` OUT is full;
    ``R_PENDING_FULL`` a stream's delay queue is full. A call resumes at ``i`` (the state's lag is done once)."""
    k = k0
    nout = OUT.shape[0]
    for i in range(i0, S.shape[0]):
        s = S[i]
        t = s[_T]
        if TS[T_LAG_DONE] != i:
            tp = TS[T_PREV]
            if tp != tp:
                TS[T_WN] = s[_WN]
                TS[T_WE] = s[_WE]
                for q in range(6):
                    if ST[q, S_ACTIVE] != 0.0:
                        ST[q, S_T0] = t
                        ST[q, S_NEXT_DUE] = t
            elif t != tp:
                dt = t - tp
                if dt != TS[T_LAG_DT]:
                    tau = C[C_TAU]
                    TS[T_LAG_K] = -math.expm1(-dt / tau) if tau > 0.0 else 1.0
                    TS[T_LAG_DT] = dt
                kl = TS[T_LAG_K]
                TS[T_WN] += (s[_WN] - TS[T_WN]) * kl
                TS[T_WE] += (s[_WE] - TS[T_WE]) * kl
            TS[T_PREV] = t
            TS[T_LAG_DONE] = i
        tol = t + 1e-9
        for q in range(6):
            st = ST[q]
            if st[S_ACTIVE] == 0.0 or st[S_NEXT_EVENT] > tol:
                continue
            # deliver what is due (idempotent on a resumed call: what was delivered is gone)
            while st[S_COUNT] > 0 and PEND[q, int(st[S_HEAD]), 2] <= tol:
                if k >= nout:
                    return R_FULL, i, q, k
                h = int(st[S_HEAD])
                OUT[k, :] = PEND[q, h, :]
                k += 1
                st[S_HEAD] = (h + 1) % PEND_CAP
                st[S_COUNT] -= 1
            nd = st[S_NEXT_DUE]
            if nd <= tol:
                delay = st[S_DELAY]
                period = st[S_PERIOD]
                t0 = st[S_T0]
                kk = st[S_K]
                j = int(st[S_J])
                while nd <= tol:
                    if j >= st[S_NROWS]:
                        st[S_K] = kk
                        st[S_J] = j
                        st[S_NEXT_DUE] = nd
                        return R_NEED_NOISE, i, q, k
                    if k >= nout:
                        st[S_K] = kk
                        st[S_J] = j
                        st[S_NEXT_DUE] = nd
                        return R_FULL, i, q, k
                    z = NOISE[q, j]
                    avail = nd + delay
                    if st[S_COUNT] > 0 or avail > tol:
                        if st[S_COUNT] >= PEND_CAP:
                            return R_PENDING_FULL, i, q, k
                        r = PEND[q, int((st[S_HEAD] + st[S_COUNT]) % PEND_CAP)]
                        st[S_COUNT] += 1
                    else:
                        r = OUT[k]
                        k += 1
                    r[0] = q
                    r[1] = nd
                    r[2] = avail
                    if q == 0:          # GLOBAL_POSITION_INT (telemetry._position_maker)
                        alt = s[_ALT] + z[2]
                        r[3] = C[C_LAT0] + (s[_N] + z[0]) * C[C_DPN]
                        r[4] = C[C_LON0] + (s[_E] + z[1]) * C[C_DPE]
                        r[5] = C[C_ALT0] + alt
                        r[6] = alt
                        r[7] = s[_VN] + z[4]
                        r[8] = s[_VE] + z[5]
                        r[9] = z[6] - s[_VU]
                        r[10] = (s[_YAW] / DEG + z[3]) % 360.0
                    elif q == 1:        # ATTITUDE (make_attitude)
                        yaw = s[_YAW] + z[2]
                        if yaw > math.pi:
                            yaw -= 2.0 * math.pi
                        elif yaw < -math.pi:
                            yaw += 2.0 * math.pi
                        r[3] = s[_ROLL] + z[0]
                        r[4] = s[_PITCH] + z[1]
                        r[5] = yaw
                        r[6] = s[_RR] + z[3]
                        r[7] = s[_PR] + z[4]
                        r[8] = s[_YR] + z[5]
                    elif q == 2:        # VFR_HUD (make_vfr_hud; heading and throttle rounded in Python)
                        vn = s[_VN] + z[0]
                        ve = s[_VE] + z[1]
                        an = vn - (TS[T_WN] + C[C_BN] + z[4])
                        ae = ve - (TS[T_WE] + C[C_BE] + z[5])
                        r[3] = math.sqrt(an * an + ae * ae)
                        r[4] = math.sqrt(vn * vn + ve * ve)
                        r[5] = s[_YAW] / DEG
                        r[6] = 100.0 * s[_THR]
                        r[7] = C[C_ALT0] + s[_ALT] + z[2]
                        r[8] = s[_VU] + z[3]
                    elif q == 3:        # BATTERY_STATUS (telemetry._battery_maker; integers in Python)
                        r[3] = s[_VOLT] + z[0]
                        r[4] = s[_CUR] + z[1]
                        r[5] = s[_MAH]
                        r[6] = s[_ESTJ]
                        r[7] = 100.0 * s[_SOCEST]
                    elif q == 4:        # WIND: the estimate (direction and speed in Python)
                        r[3] = TS[T_WN] + C[C_BN] + z[0]
                        r[4] = TS[T_WE] + C[C_BE] + z[1]
                    else:               # WIND_COV (make_wind_cov)
                        r[3] = TS[T_WN] + C[C_BN] + z[0]
                        r[4] = TS[T_WE] + C[C_BE] + z[1]
                        r[5] = 2.0 * C[C_COV_SIGMA] * C[C_COV_SIGMA]
                        r[6] = C[C_ALT0] + s[_ALT]
                    j += 1
                    kk += 1
                    nd = t0 + kk * period
                st[S_K] = kk
                st[S_J] = j
                st[S_NEXT_DUE] = nd
            if st[S_COUNT] > 0:
                a = PEND[q, int(st[S_HEAD]), 2]
                st[S_NEXT_EVENT] = a if a < nd else nd
            else:
                st[S_NEXT_EVENT] = nd
    return R_DONE, S.shape[0], 0, k


class CompiledTelemetry:
    """A TelemetrySynth whose schedule runs compiled over a fly call's state rows (module docstring)."""

    def __init__(self, params, rng: np.random.Generator, *, cells: int = 4):
        self.synth = sy = TelemetrySynth(params, rng, cells=cells)
        p = sy.params
        o = sy.origin
        self.cells = sy.cells
        self._signed = sy._signed
        self.C = np.array([o.lat_deg, o.lon_deg, o.alt_msl_m, o.deg_per_m_north, o.deg_per_m_east,
                           sy.wind_bias_ne_m_s[0], sy.wind_bias_ne_m_s[1], p.wind_estimate_time_constant_s,
                           sy._cov_sigma], dtype=float)
        self.TS = np.array([math.nan, math.nan, math.nan, math.nan, 1.0, -1.0])
        self.ST = np.zeros((6, N_S))
        for q, st in enumerate(sy._streams):
            self.ST[q, S_ACTIVE] = st.period > 0.0
            self.ST[q, S_PERIOD] = st.period
            self.ST[q, S_DELAY] = st.delay
            self.ST[q, S_T0] = self.ST[q, S_NEXT_DUE] = math.nan
            self.ST[q, S_NEXT_EVENT] = -math.inf
        self.PEND = np.zeros((6, PEND_CAP, N_REC))
        self.NOISE = np.zeros((6, sy._streams[0].noise.block_rows, 7))
        self._delays = [st.delay for st in sy._streams]
        self._out = np.empty((256, N_REC))
        self._i_run = 0

    def run(self, S: np.ndarray) -> list:
        """The records of the state rows ``S`` (n, >= 33), as ``TelemetrySynth.step`` of each state in turn."""
        recs: list = []
        push = recs.append
        sy = self.synth
        TS, ST, PEND, NOISE, C = self.TS, self.ST, self.PEND, self.NOISE, self.C
        out = self._out
        TS[T_LAG_DONE] = -1.0
        i = 0
        cells, signed = self.cells, self._signed
        while True:
            code, i, q, k = telemetry_kernel(S, i, TS, ST, PEND, NOISE, C, out, 0)
            for r in out[:k].tolist():
                kind = r[0]
                if kind == 0.0:
                    push(_new(GlobalPositionInt, r[1:11]))
                elif kind == 1.0:
                    push(_new(Attitude, r[1:9]))
                elif kind == 3.0:
                    pct = int(round(r[7]))
                    pct = 0 if pct < 0 else 100 if pct > 100 else pct
                    push(_new(BatteryStatus, (r[1], r[2], r[3], r[4], max(int(r[5]), 0), max(int(r[6] / 100.0), 0),
                                              pct, cells, 0)))
                elif kind == 4.0:
                    push(_new(Wind, (r[1], r[2], wind_from_deg(r[3], r[4], signed), math.hypot(r[3], r[4]), 0.0)))
                elif kind == 5.0:
                    push(_new(WindCov, (r[1], r[2], r[3], r[4], 0.0, r[5], 0.0, r[6], 0.0, 0.0)))
                else:
                    push(_new(VfrHud, (r[1], r[2], r[3], r[4], int(round(r[5])) % 360, int(round(r[6])), r[7], r[8])))
            if code == R_DONE:
                return recs
            if code == R_NEED_NOISE:
                nz = sy._streams[q].noise
                block = nz.rng.standard_normal((nz.block_rows, len(nz.sigmas))) * nz.sigmas   # RowNoise.block's
                NOISE[q, :, :block.shape[1]] = block
                ST[q, S_J] = 0.0
                ST[q, S_NROWS] = block.shape[0]
            elif code == R_PENDING_FULL:
                raise RuntimeError(f"telemetry stream {sy._streams[q].make.__name__}: more than {PEND_CAP} records "
                                   f"wait for their delay; raise telemetry_kernel.PEND_CAP")
            # R_FULL: the rows so far are out; go on

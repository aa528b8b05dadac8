"""True wind field W(x, y, z, t) of the simulation: what the vehicles fly in and the planner never sees.

Model (``configs/sim.toml`` documents every parameter):

1. **Log mean and time compression.** A :class:`~sim_bridge.wind.series.WindSeries` (10 m anemometer
   means, hourly or 5-minute) gives the mean vector, interpolated component-wise in time (a vector
   interpolation: a wind veering through calm passes through zero instead of spinning at full speed).
   Simulated time maps to log time as ``t_log = t_first + start_offset_s + speedup * t_sim``
   (``window_s`` > 0 picks the speedup that fits the rest of the log into the window); past the end the
   last row holds (or the log wraps). Only the mean is compressed: turbulence time scales stay physical.
2. **Profile law** from the anemometer height z_ref (10 m) to the flight altitude z:
   power law ``U(z) = U(z_ref) (z / z_ref)^alpha`` (alpha = 1/7, neutral stability, open terrain) or
   log law ``U(z) = U(z_ref) ln(z / z0) / ln(z_ref / z0)`` (z0 the roughness length); heights below
   ``min_height_m`` use that height. The factor is exactly 1 at z_ref and grows with height.
3. **Spatial structure** drawn once from a seeded Generator over the delivery area (a disc around the
   local origin): Gaussian gust zones ``g(r) = 1 + (G - 1) exp(-r^2 / R^2)`` amplifying the mean speed
   (gain G) and the turbulence (its own gain); a linear horizontal shear of the mean speed along a random
   axis (``shear_m_s_per_km``, the speed floored at 0, direction unchanged); one Lamb-Oseen vortex
   ``v_theta(r) = V_max / 0.6382 (r_c / r) (1 - exp(-r^2 / r_c^2))`` (peak V_max at r = 1.12 r_c).
4. **Dryden turbulence**, MIL-F-8785C / MIL-HDBK-1797 low-altitude model (h < 1000 ft, h clamped to
   [10, 1000] ft), axes aligned with the local mean wind (u along it, v across it, w vertical):
   ``L_u = L_v = h / (0.177 + 0.000823 h)^1.2``, ``L_w = h`` (ft);
   ``sigma_w = 0.1 W20`` (W20 the mean speed at 20 ft from the profile law),
   ``sigma_u = sigma_v = sigma_w / (0.177 + 0.000823 h)^0.4``. Where the log reports a gust, the
   10 m gust excess (gust - mean) sets a floor ``sigma_u(10 m) >= (gust - mean) / gust_peak_factor``
   (carried to other heights through the same sigma_u / sigma_w law). Gust-zone gains multiply all sigmas.
   Spectra (Omega spatial frequency): ``Phi_u = sigma_u^2 (2 L_u / pi) / (1 + (L_u Omega)^2)``,
   ``Phi_v = sigma_v^2 (L_v / pi) (1 + 3 (L_v Omega)^2) / (1 + (L_v Omega)^2)^2``, w like v with L_w.
   Forming filters along the vehicle's airspeed V (frozen turbulence, Taylor): ``H_u(s) ~ 1 / (1 + T s)``,
   ``H_v(s) ~ (1 + sqrt(3) T s) / (1 + T s)^2`` with T = L / V. Both are discretized EXACTLY for any dt
   and any V (no Euler step): u is the Gauss-Markov process ``x' = e^-a x + sqrt(1 - e^-2a) n``
   (a = V dt / L, autocorrelation e^(-V tau / L)); v and w are the cascade x1 = 1/(1+Ts) eta,
   x2 = 1/(1+Ts) x1, output (sqrt(3) x1 + (1 - sqrt(3)) x2) / sqrt(2), whose transition
   ``e^-a [[1, 0], [a, 1]]`` and process-noise covariance (closed form below, a series for a < 1e-3) are
   exact; their states are normalized to unit variance so the intensity can change every step.
   The lateral autocorrelation is ``(1 - xi / (2 L)) e^(-xi / L)``.
5. **Discrete gusts** (where the log gives no gust): 1-cosine gusts (MIL-F-8785C shape)
   ``v(t) = A/2 (1 - cos(2 pi (t - t0) / d))`` for 0 <= t - t0 <= d, arriving as a seeded Poisson
   process per vehicle, peak A = amplitude_sigma * sigma_u (+- spread), direction the mean wind +- spread.

API: :class:`TrueWindField` (one per scenario; fixed after construction, bar lookup caches) gives the cheap,
vectorized, turbulence-free :meth:`TrueWindField.mean_ne_m_s` (maps, per-edge truth) and hands out one
stateful :class:`TurbulenceState` per vehicle, whose :meth:`TurbulenceState.sample` (numpy, (2,)) or
:meth:`TurbulenceState.sample_neu` (three floats, the hot path: scalar ``math`` only) returns the wind
felt by that vehicle. Wind vectors are (north, east) the wind blows TOWARD, m/s; vertical is up-positive.
Deterministic for a seed: the structure comes from the Generator given to the field, the turbulence and
gusts from the Generator given to each state.

References: MIL-F-8785C (1980) sec. 3.7; MIL-HDBK-1797 (1997) sec. 4.9 and appendix; Hoblit,
*Gust Loads on Aircraft* (1988) ch. 2; Beal, "Digital simulation of atmospheric turbulence for
Dryden and von Karman models", J. Guidance 16(1), 1993 (exact discretization); Van Loan,
"Computing integrals involving the matrix exponential", IEEE TAC 23(3), 1978 (the test's reference).
Use it for simulation truth only: nothing in ``agent/`` may import it.
"""

from __future__ import annotations

import bisect
import math

import numpy as np

from sim_bridge.params import WindFieldParams, WindProfileParams
from sim_bridge.wind.series import WindSeries

FT_M = 0.3048
H20_M = 20.0 * FT_M
SQRT3 = math.sqrt(3.0)
INV_SQRT2 = 1.0 / math.sqrt(2.0)
LAMB_OSEEN_PEAK = 0.638161      # max over x of (1 - exp(-x^2)) / x, reached at x = 1.1209
ZONE_CUTOFF = 9.0               # Gaussian bumps are 0 beyond 3 radii (exp(-9) = 1.2e-4)


def profile_factor(height_m, ref_height_m: float, p: WindProfileParams):
    """U(z) / U(z_ref) of the configured profile law (scalar or array); 1 at z_ref, increasing in z."""
    z = np.maximum(np.asarray(height_m, dtype=float), p.min_height_m)
    zr = max(ref_height_m, p.min_height_m)
    if p.law == "power":
        out = (z / zr) ** p.power_exponent
    else:
        out = np.log(z / p.roughness_length_m) / math.log(zr / p.roughness_length_m)
    return float(out) if out.ndim == 0 else out


def dryden_low_altitude(alt_m: float, w20_m_s: float) -> tuple[float, float, float, float, float, float]:
    """MIL-F-8785C low-altitude Dryden parameters at ``alt_m`` for a 20 ft wind ``w20_m_s``.

    Returns ``(sigma_u, sigma_v, sigma_w, L_u, L_v, L_w)`` in m/s and m, with h clamped to [10, 1000] ft.
    """
    h = min(max(alt_m / FT_M, 10.0), 1000.0)
    den = 0.177 + 0.000823 * h
    lu = h / den ** 1.2 * FT_M
    sw = 0.1 * w20_m_s
    su = sw / den ** 0.4
    return su, su, sw, lu, lu, h * FT_M


def lateral_discretization(a: float) -> tuple[float, float, float, float]:
    """Exact discretization of the normalized lateral Dryden cascade over one step, a = V dt / L.

    State x = (x1, x2) with x1 = 1/(1+Ts) eta, x2 = 1/(1+Ts) x1, stationary covariance
    [[1, 1/2], [1/2, 1/2]]. Over a step: x_k+1 = Phi x_k + L n_k, n_k ~ N(0, I), with
    Phi = e^-a [[1, 0], [a, 1]] and L the Cholesky factor of
    Qd = [[1 - e, (1 - e (1 + 2a)) / 2], [same, (1 - e (1 + 2a + 2a^2)) / 2]], e = e^-2a.
    Returns ``(e^-a, L11, L21, L22)``.
    """
    if a <= 0.0:
        return 1.0, 0.0, 0.0, 0.0
    e1 = math.exp(-a)
    if a < 1e-3:  # series: the closed forms lose digits to cancellation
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


class TrueWindField:
    """The simulation's true wind: log mean x profile law x spatial structure, plus per-vehicle turbulence.

    ``rng`` seeds the spatial structure only (drawn once here); each :meth:`turbulence` state takes its own.
    """

    __slots__ = (
        '_g', '_g_arr', '_i', '_k_gust', '_kernel_arrays', '_n', '_p20', '_prof_alt', '_prof_val', '_s', '_s_arr', '_shear',
        '_span', '_spatial', '_t', '_t_arr', '_t_off', '_vortex', '_vortex_on', '_w_arr', '_we', '_wn',
        '_zone_arr', '_zones', 'params', 'ref_height_m', 'series', 'shear_axis_ne', 'speedup', 't_first_s',
        't_last_s', 'vortex', 'zones',
    )

    def __init__(self, series: WindSeries, params: WindFieldParams | None = None, *,
                 rng: np.random.Generator):
        if len(series) == 0:
            raise ValueError(f"TrueWindField: wind series {series.source} is empty")
        self.series = series
        self.params = p = params or WindFieldParams()
        t = np.asarray(series.t_s, dtype=float)
        w = series.wind_ne_m_s
        gust = np.asarray(series.gust_m_s, dtype=float)
        speed = np.asarray(series.speed_m_s, dtype=float)
        with np.errstate(invalid="ignore"):
            gex = np.where(np.isfinite(gust), np.maximum(gust - speed, 0.0), np.nan)
        self._t_arr, self._w_arr, self._s_arr, self._g_arr = t, w, speed, gex
        self._t = t.tolist()
        self._wn = w[:, 0].tolist()
        self._we = w[:, 1].tolist()
        self._s = speed.tolist()
        self._g = gex.tolist()
        self._n = len(self._t)
        self._i = 0
        self.t_first_s = self._t[0]
        self.t_last_s = self._t[-1]
        span = self.t_last_s - self.t_first_s
        rp = p.replay
        self.speedup = (max(span - rp.start_offset_s, 0.0) / rp.window_s) if rp.window_s > 0 else rp.speedup
        self._span = span
        self._t_off = self.t_first_s + rp.start_offset_s
        self.ref_height_m = float(series.height_m)
        pp = p.profile
        self._p20 = profile_factor(H20_M, self.ref_height_m, pp)   # U(20 ft) / U(z_ref)
        h10 = min(max(self.ref_height_m / FT_M, 10.0), 1000.0)
        self._k_gust = (0.177 + 0.000823 * h10) ** 0.4 / p.turbulence.gust_peak_factor  # sigma_w per m/s of excess
        self._prof_alt = math.nan
        self._prof_val = 1.0

        # Spatial structure: always drawn in the same order so a seed means the same map.
        sp = p.spatial
        R = sp.area_radius_m
        zones = []
        for _ in range(sp.gust_zones):
            r = R * math.sqrt(rng.random())
            th = 2.0 * math.pi * rng.random()
            rad = rng.uniform(sp.zone_radius_min_m, sp.zone_radius_max_m)
            gm = rng.uniform(sp.zone_mean_gain_min, sp.zone_mean_gain_max)
            gt = rng.uniform(sp.zone_turbulence_gain_min, sp.zone_turbulence_gain_max)
            zones.append((r * math.cos(th), r * math.sin(th), rad, gm, gt))
        r = R * math.sqrt(rng.random())
        th = 2.0 * math.pi * rng.random()
        vortex_sign = 1.0 if rng.random() < 0.5 else -1.0
        shear_th = 2.0 * math.pi * rng.random()
        self.zones = tuple(zones)                      # (center_n, center_e, radius, mean_gain, turb_gain)
        self.vortex = (r * math.cos(th), r * math.sin(th), sp.vortex_core_radius_m,
                       vortex_sign * sp.vortex_max_speed_m_s)   # (n, e, core radius, signed peak speed)
        self.shear_axis_ne = (math.cos(shear_th), math.sin(shear_th))
        self._spatial = sp.enabled
        self._zones = tuple((zn, ze, 1.0 / (zr * zr), gm - 1.0, gt - 1.0) for zn, ze, zr, gm, gt in zones) \
            if sp.enabled else ()
        self._vortex_on = sp.enabled and sp.vortex and sp.vortex_max_speed_m_s > 0.0
        vr = sp.vortex_core_radius_m
        self._vortex = (self.vortex[0], self.vortex[1], vr, 1.0 / (vr * vr), self.vortex[3] / LAMB_OSEEN_PEAK)
        self._shear = (sp.shear_m_s_per_km / 1000.0) if sp.enabled else 0.0
        self._zone_arr = np.array(zones if sp.enabled else [], dtype=float).reshape(-1, 5)  # raw zones
        self._kernel_arrays = None      # the log and zones as sim_bridge.vehicle.flight_kernel reads them

    # ---- time -------------------------------------------------------------------------------------
    def log_time_s(self, t_s: float) -> float:
        """Log time (UTC s) replayed at simulated time ``t_s``."""
        tl = self.t_first_s + self.params.replay.start_offset_s + self.speedup * t_s
        if self.params.replay.wrap and self._span > 0.0 and tl > self.t_last_s:
            tl = self.t_first_s + math.fmod(tl - self.t_first_s, self._span)
        return tl

    def _interp(self, tl: float) -> tuple[float, float, float, float]:
        """(wn10, we10, speed10, gust_excess10) at log time ``tl``; the gust is the nearest row's (NaN: none)."""
        t = self._t
        if self._n == 1 or tl <= t[0]:
            return self._wn[0], self._we[0], self._s[0], self._g[0]
        if tl >= t[-1]:
            return self._wn[-1], self._we[-1], self._s[-1], self._g[-1]
        i = self._i
        if not (t[i] <= tl <= t[i + 1]):
            i = bisect.bisect_right(t, tl) - 1
            if i > self._n - 2:
                i = self._n - 2
            self._i = i
        t0 = t[i]
        f = (tl - t0) / (t[i + 1] - t0)
        g = 1.0 - f
        wn, we, s = self._wn, self._we, self._s
        return (g * wn[i] + f * wn[i + 1], g * we[i] + f * we[i + 1], g * s[i] + f * s[i + 1],
                self._g[i] if f < 0.5 else self._g[i + 1])

    def _profile(self, alt_m: float) -> float:
        """:func:`profile_factor` at one altitude, cached. The power law in ``math``: the same floats, since
        numpy raises a float64 scalar to a power with the C library's ``pow``, as Python does (a test checks)."""
        if alt_m != self._prof_alt:
            pp = self.params.profile
            if pp.law == "power":
                z = alt_m if not alt_m < pp.min_height_m else pp.min_height_m    # np.maximum: NaN stays NaN
                self._prof_val = (z / max(self.ref_height_m, pp.min_height_m)) ** pp.power_exponent
            else:
                self._prof_val = profile_factor(alt_m, self.ref_height_m, pp)
            self._prof_alt = alt_m
        return self._prof_val

    # ---- mean -------------------------------------------------------------------------------------
    def local(self, n_m: float, e_m: float, alt_m: float, t_s: float) -> tuple[float, float, float, float, float]:
        """Scalar local mean: ``(wind_n, wind_e, speed10, gust_excess10, turbulence_gain)`` (hot path)."""
        tl = self._t_off + self.speedup * t_s
        i = self._i
        t = self._t
        if self._n > 1 and t[i] <= tl <= t[i + 1]:     # fast path: same log segment as last time
            t0 = t[i]
            f = (tl - t0) / (t[i + 1] - t0)
            g = 1.0 - f
            wn10 = g * self._wn[i] + f * self._wn[i + 1]
            we10 = g * self._we[i] + f * self._we[i + 1]
            s10 = g * self._s[i] + f * self._s[i + 1]
            gex = self._g[i] if f < 0.5 else self._g[i + 1]
        else:
            wn10, we10, s10, gex = self._interp(self.log_time_s(t_s))
        fz = self._prof_val if alt_m == self._prof_alt else self._profile(alt_m)
        wn, we, gt = self._spatial_ne(wn10 * fz, we10 * fz, n_m, e_m)
        return wn, we, s10, gex, gt

    def _spatial_ne(self, wn: float, we: float, n_m: float, e_m: float) -> tuple[float, float, float]:
        """The spatial structure on the log's mean (wn, we) at (n_m, e_m): gust zones (mean and turbulence
        gains), the along-axis shear and the vortex; (wn, we, turbulence gain). The one copy of it for
        :meth:`local` and the per-step :meth:`TurbulenceState.sample_neu`."""
        gt = 1.0
        if self._spatial:
            gm = 1.0
            for zn, ze, inv_r2, dgm, dgt in self._zones:
                dn = n_m - zn
                de = e_m - ze
                x = (dn * dn + de * de) * inv_r2
                if x < ZONE_CUTOFF:
                    b = math.exp(-x)
                    gm += dgm * b
                    gt += dgt * b
            mag = math.sqrt(wn * wn + we * we)
            if mag > 1e-9:
                sn, se = self.shear_axis_ne
                speed = mag * gm + self._shear * (n_m * sn + e_m * se)
                k = (speed if speed > 0.0 else 0.0) / mag
                wn *= k
                we *= k
            if self._vortex_on:
                vn, ve, rc, inv_rc2, vk = self._vortex
                dn = n_m - vn
                de = e_m - ve
                r2 = dn * dn + de * de
                if r2 > 1e-12:
                    r = math.sqrt(r2)
                    vt = vk * rc / r * (-math.expm1(-r2 * inv_rc2)) / r
                    wn += de * vt
                    we -= dn * vt
        return wn, we, gt

    def mean_at(self, n_m: float, e_m: float, alt_m: float, t_s: float) -> tuple[float, float]:
        """Mean wind (north, east) TOWARD, m/s, at one point (no turbulence, no gusts)."""
        wn, we, _, _, _ = self.local(n_m, e_m, alt_m, t_s)
        return wn, we

    def mean_ne_m_s(self, ne_m, t_s: float, alt_m) -> np.ndarray:
        """Vectorized mean wind (k, 2) at points ``ne_m`` (k, 2), time ``t_s``, altitude ``alt_m`` (scalar or (k,)).

        No turbulence, no gusts: for wind maps and per-edge truth. ``alt_m``: the flight altitude (the
        agent's configs/agent.toml [flight] cruise_alt_m; the truth has no altitude of its own). Same arithmetic as :meth:`local` (a test checks the equality).
        """
        ne = np.asarray(ne_m, dtype=float)
        shape = ne.shape
        ne = ne.reshape(-1, 2)
        n, e = ne[:, 0], ne[:, 1]
        alt = alt_m
        wn10, we10, _, _ = self._interp(self.log_time_s(float(t_s)))
        fz = np.broadcast_to(profile_factor(alt, self.ref_height_m, self.params.profile), n.shape)
        wn = wn10 * fz
        we = we10 * fz
        if self._spatial:
            gm = np.ones_like(n)
            if len(self._zones):
                z = self._zone_arr
                x = ((n[:, None] - z[:, 0]) ** 2 + (e[:, None] - z[:, 1]) ** 2) / z[:, 2] ** 2
                b = np.where(x < ZONE_CUTOFF, np.exp(-np.minimum(x, ZONE_CUTOFF)), 0.0)
                gm = gm + b @ (z[:, 3] - 1.0)
            mag = np.hypot(wn, we)
            sn, se = self.shear_axis_ne
            speed = mag * gm + self._shear * (n * sn + e * se)
            with np.errstate(invalid="ignore", divide="ignore"):
                k = np.where(mag > 1e-9, np.maximum(speed, 0.0) / np.where(mag > 1e-9, mag, 1.0), 1.0)
            wn = wn * k
            we = we * k
            if self._vortex_on:
                vn, ve, rc, inv_rc2, vk = self._vortex
                dn = n - vn
                de = e - ve
                r2 = dn * dn + de * de
                ok = r2 > 1e-12
                r2s = np.where(ok, r2, 1.0)
                vt = np.where(ok, vk * rc * (-np.expm1(-r2s * inv_rc2)) / r2s, 0.0)
                wn = wn + de * vt
                we = we - dn * vt
        return np.stack([wn, we], axis=-1).reshape(shape)

    # ---- turbulence -------------------------------------------------------------------------------
    def turbulence(self, rng: np.random.Generator) -> "TurbulenceState":
        """A new per-vehicle turbulence and gust state driven by ``rng``."""
        return TurbulenceState(self, rng)


class TurbulenceState:
    """Per-vehicle Dryden forming filters and discrete-gust process over a :class:`TrueWindField`.

    Call :meth:`sample_neu` (or :meth:`sample`) once per physics step with the vehicle's position,
    altitude above ground, simulated time, airspeed and the step since the previous call (0 on the
    first). After a call, ``sigma_uvw_m_s``, ``length_uvw_m`` and ``turb_uvw_m_s`` (the turbulence in
    mean-wind axes, without mean and gusts) describe it.
    """

    __slots__ = (
        '_alt_cache', '_den_u', '_enabled', '_gp', '_gust', '_gusts_on', '_j', '_k_gust', '_log_gusts', '_lu', '_lw',
        '_next_gust_t', '_rows', '_scale', '_seg', '_su', '_sw', '_tp', '_tu', '_tv', '_tw', '_v_min', '_vertical',
        '_w20_k', '_xu', '_xv1', '_xv2', '_xw1', '_xw2', 'field', 'rng',
    )

    def __init__(self, field: TrueWindField, rng: np.random.Generator):
        self.field = field
        self.rng = rng
        self._w20_k = 0.1 * field._p20      # sigma_w = 0.1 W20, W20 = p20 * speed10
        self._k_gust = field._k_gust
        p = field.params
        self._tp = p.turbulence
        self._gp = p.gusts
        tp = p.turbulence      # the flags and constants of the hot path, read once (frozen parameters)
        self._enabled = tp.enabled
        self._log_gusts = tp.use_log_gusts
        self._scale = tp.intensity_scale
        self._v_min = tp.min_airspeed_m_s
        self._vertical = tp.vertical
        self._gusts_on = p.gusts.enabled
        self._seg: tuple | None = None   # the log segment of the last sample (TrueWindField.local's fast path)
        # stationary initial state: x_u ~ N(0, 1); (x1, x2) ~ N(0, [[1, 1/2], [1/2, 1/2]])
        n = rng.standard_normal(5).tolist()
        self._rows: list[list[float]] = []     # blocks of 5 standard normals per step
        self._j = 0
        self._xu = n[0]
        self._xv1 = n[1]
        self._xv2 = 0.5 * n[1] + 0.5 * n[2]
        self._xw1 = n[3]
        self._xw2 = 0.5 * n[3] + 0.5 * n[4]
        self._alt_cache = math.nan
        self._den_u = 1.0   # sigma_u / sigma_w
        self._lu = 1.0
        self._lw = 1.0
        self._next_gust_t = math.nan
        self._gust = None   # (t0, duration, amp_n, amp_e)
        self._su = self._sw = self._tu = self._tv = self._tw = 0.0

    @property
    def sigma_uvw_m_s(self) -> tuple[float, float, float]:
        """Dryden intensities (sigma_u, sigma_v, sigma_w) at the last sample."""
        return (self._su, self._su, self._sw)

    @property
    def length_uvw_m(self) -> tuple[float, float, float]:
        """Dryden scale lengths (L_u, L_v, L_w) at the last sample."""
        return (self._lu, self._lu, self._lw)

    @property
    def turb_uvw_m_s(self) -> tuple[float, float, float]:
        """Turbulence of the last sample in mean-wind axes (along, across, up), without mean and gusts."""
        return (self._tu, self._tv, self._tw)

    def _exp_wait(self) -> float:
        rate = self._gp.rate_per_min / 60.0
        return -math.log(1.0 - self.rng.random()) / rate if rate > 0 else math.inf

    def sample(self, ne_m, alt_m: float, t_s: float, airspeed_m_s: float, dt_s: float) -> np.ndarray:
        """Horizontal wind (north, east) TOWARD, m/s, felt at ``ne_m``: mean + turbulence + gusts, shape (2,)."""
        wn, we, _ = self.sample_neu(float(ne_m[0]), float(ne_m[1]), alt_m, t_s, airspeed_m_s, dt_s)
        return np.array((wn, we))

    def sample_neu(self, n_m: float, e_m: float, alt_m: float, t_s: float, airspeed_m_s: float,
                   dt_s: float) -> tuple[float, float, float]:
        """``(wind_n, wind_e, wind_up)`` m/s felt by the vehicle; advances the filters by ``dt_s`` first.

        The local mean is :meth:`TrueWindField.local`'s arithmetic, inlined (the hot path; a test checks the
        equality), with the per-segment log values and the configuration flags read once.
        """
        fld = self.field
        # ---- the local mean (TrueWindField.local, inlined) ----
        tl = fld._t_off + fld.speedup * t_s
        seg = self._seg
        if seg is not None and seg[0] <= tl <= seg[1] and fld._i == seg[9]:
            t0, _, dts, wn0, wn1, we0, we1, s0, s1, _, g0, g1 = seg
            f = (tl - t0) / dts
            g = 1.0 - f
            wn10 = g * wn0 + f * wn1
            we10 = g * we0 + f * we1
            s10 = g * s0 + f * s1
            gex = g0 if f < 0.5 else g1
        else:
            i = fld._i
            t = fld._t
            if fld._n > 1 and t[i] <= tl <= t[i + 1]:
                t0 = t[i]
                f = (tl - t0) / (t[i + 1] - t0)
                g = 1.0 - f
                wn10 = g * fld._wn[i] + f * fld._wn[i + 1]
                we10 = g * fld._we[i] + f * fld._we[i + 1]
                s10 = g * fld._s[i] + f * fld._s[i + 1]
                gex = fld._g[i] if f < 0.5 else fld._g[i + 1]
                self._seg = (t0, t[i + 1], t[i + 1] - t0, fld._wn[i], fld._wn[i + 1], fld._we[i], fld._we[i + 1],
                             fld._s[i], fld._s[i + 1], i, fld._g[i], fld._g[i + 1])
            else:
                wn10, we10, s10, gex = fld._interp(fld.log_time_s(t_s))
                self._seg = None
        fz = fld._prof_val if alt_m == fld._prof_alt else fld._profile(alt_m)
        wn, we, gt = fld._spatial_ne(wn10 * fz, we10 * fz, n_m, e_m)
        # Dryden parameters (cached per altitude)
        if alt_m != self._alt_cache:
            h = min(max(alt_m / FT_M, 10.0), 1000.0)
            den = 0.177 + 0.000823 * h
            self._den_u = den ** -0.4
            self._lu = h / den ** 1.2 * FT_M
            self._lw = h * FT_M
            self._alt_cache = alt_m
        sw = self._w20_k * s10
        if self._log_gusts and gex == gex:          # gex == gex: not NaN
            sg = gex * self._k_gust
            if sg > sw:
                sw = sg
        sw *= gt * self._scale
        su = sw * self._den_u
        if self._enabled:
            # advance the forming filters (exact discretization over dt along V / L)
            if dt_s > 0.0:
                v = airspeed_m_s if airspeed_m_s > self._v_min else self._v_min
                vdt = v * dt_s
                j = self._j
                rows = self._rows
                if j >= len(rows):
                    self._rows = rows = self.rng.standard_normal((64, 5)).tolist()
                    j = 0
                n1, n2, n3, n4, n5 = rows[j]
                self._j = j + 1
                a = vdt / self._lu
                phi = math.exp(-a)
                self._xu = phi * self._xu + math.sqrt(1.0 - phi * phi) * n1
                if a >= 1e-3:    # lateral_discretization(a), inlined
                    e2 = phi * phi
                    q11 = 1.0 - e2
                    q12 = 0.5 * (1.0 - e2 * (1.0 + 2.0 * a))
                    schur = 0.5 * (1.0 - e2 * (1.0 + 2.0 * a + 2.0 * a * a)) - q12 * q12 / q11
                    l11 = math.sqrt(q11)
                    l21 = q12 / l11
                    l22 = math.sqrt(schur) if schur > 0.0 else 0.0
                    e1 = phi
                else:
                    e1, l11, l21, l22 = lateral_discretization(a)
                x1 = self._xv1
                self._xv1 = e1 * x1 + l11 * n2
                self._xv2 = e1 * (a * x1 + self._xv2) + l21 * n2 + l22 * n3
                if self._vertical:
                    aw = vdt / self._lw
                    if aw >= 1e-3:    # lateral_discretization(aw), inlined
                        e1 = math.exp(-aw)
                        e2 = e1 * e1
                        q11 = 1.0 - e2
                        q12 = 0.5 * (1.0 - e2 * (1.0 + 2.0 * aw))
                        schur = 0.5 * (1.0 - e2 * (1.0 + 2.0 * aw + 2.0 * aw * aw)) - q12 * q12 / q11
                        l11 = math.sqrt(q11)
                        l21 = q12 / l11
                        l22 = math.sqrt(schur) if schur > 0.0 else 0.0
                    else:
                        e1, l11, l21, l22 = lateral_discretization(aw)
                    x1 = self._xw1
                    self._xw1 = e1 * x1 + l11 * n4
                    self._xw2 = e1 * (aw * x1 + self._xw2) + l21 * n4 + l22 * n5
            tu = su * self._xu
            tv = su * INV_SQRT2 * (SQRT3 * self._xv1 + (1.0 - SQRT3) * self._xv2)
            tw = sw * INV_SQRT2 * (SQRT3 * self._xw1 + (1.0 - SQRT3) * self._xw2) if self._vertical else 0.0
        else:
            tu = tv = tw = 0.0
        self._su = su
        self._sw = sw
        self._tu = tu
        self._tv = tv
        self._tw = tw
        mag = math.sqrt(wn * wn + we * we)
        if mag > 0.1:
            cn = wn / mag
            ce = we / mag
        else:
            cn, ce = 1.0, 0.0
        out_n = wn + tu * cn - tv * ce
        out_e = we + tu * ce + tv * cn
        # discrete 1-cosine gusts
        if self._gusts_on:
            if self._next_gust_t != self._next_gust_t:        # first call
                self._next_gust_t = t_s + self._exp_wait()
            if t_s >= self._next_gust_t:
                gp = self._gp
                if not (gp.only_without_log_gust and gex == gex):
                    rng = self.rng
                    amp = gp.amplitude_sigma * su * (1.0 + gp.amplitude_spread_frac * (2.0 * rng.random() - 1.0))
                    ang = math.atan2(ce, cn) + math.radians(gp.direction_spread_deg) * (2.0 * rng.random() - 1.0)
                    dur = rng.uniform(gp.duration_min_s, gp.duration_max_s)
                    self._gust = (t_s, dur, amp * math.cos(ang), amp * math.sin(ang))
                self._next_gust_t = t_s + self._exp_wait()
            g = self._gust
            if g is not None:
                x = (t_s - g[0]) / g[1]
                if x >= 1.0:
                    self._gust = None
                elif x >= 0.0:
                    k = 0.5 * (1.0 - math.cos(2.0 * math.pi * x))
                    out_n += k * g[2]
                    out_e += k * g[3]
        return out_n, out_e, tw

"""The battery as the autopilot reports it: E_rem and its error bound from BATTERY_STATUS (pure).

E_rem (Wh) is the pack's energy, ``E_pack = C_pack V_nom`` (C_pack: BATT_CAPACITY on ArduPilot,
BAT1_CAPACITY on PX4, mAh; V_nom = cells x ``cell_nominal_v``, the cell count from ``[battery] cells`` or
the pack voltage in ``voltages[]`` / SYS_STATUS), minus what the autopilot counted as used, best first:

1. ``energy_consumed`` (hJ; -1 = unknown): used = hJ / 36; resolution 1 hJ = 0.028 Wh;
2. ``current_consumed`` (mAh; -1 = unknown): used = mAh V_nom / 1000; resolution 1 mAh, and the nominal
   voltage differs from the one the charge was drawn at by up to ``voltage_error_frac``;
3. only without a pack capacity or either counter: ``battery_remaining`` (%) x the model's E_max.

E_rem = E_pack pct_0 / 100 - (used - used_0): the counters start from an :class:`Anchor` (``battery_remaining``
pct_0 and the counter used_0, re-taken while disarmed), so a pack that was not full at boot is not taken
as full. The energy counter is what the terminals delivered; the cells also lost R0 I^2 (2 % at 12 A
in sim_bridge's pack), inside the nominal voltage's own conservatism (3.7 V against a 3.86 V mean OCV).

The error bound (UavObservation ``energy_err_wh``, the paper's dE_soc inside E_safe) is the model's
``soc_error_frac`` x E_max (the autopilot's coulomb counter) plus the reading's own resolution / error
above; the 1 % step of ``battery_remaining`` is already ``margin.reading_resolution_frac`` of E_safe.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Iterable

UINT16_MAX = 65535
HJ_PER_WH = 36.0                     # 1 Wh = 3600 J = 36 hJ
CELL_V_RANGE = (3.5, 4.35)           # a charged-enough LiPo/Li-ion cell, for the cell count from the voltage


@dataclasses.dataclass(frozen=True)
class BatteryReading:
    """The latest BATTERY_STATUS fields (MAVLink's 'unknown' markers kept: -1, NaN)."""

    pct: float = math.nan                   # battery_remaining, %, NaN = unknown (-1 on the wire)
    energy_consumed_hj: int = -1
    current_consumed_mah: int = -1
    voltage_v: float = math.nan             # pack voltage: voltages[] (sum of the valid cells) or SYS_STATUS
    current_sensor: bool | None = None      # current_battery measured (False: -1, the counters count nothing)


@dataclasses.dataclass(frozen=True)
class EnergyEstimate:
    e_rem_wh: float
    err_wh: float
    source: str                            # "energy_consumed" | "current_consumed" | "percent" | "none"
    pack_wh: float | None                  # E_pack, None when the capacity or the voltage is unknown
    disagree_wh: float = 0.0               # |counter E_rem - percent x E_pack| beyond both errors (cross-check)


def pack_voltage_v(voltages_mv: Iterable[int] | None, sys_status_mv: int | None = None) -> float:
    """The pack voltage from BATTERY_STATUS.voltages[] (mV; UINT16_MAX = no cell; a single value = the
    whole pack, as ArduPilot sends it; several = per cell, summed), else SYS_STATUS.voltage_battery."""
    vals = [int(x) for x in (voltages_mv or ()) if 0 < int(x) < UINT16_MAX]
    if vals:
        return sum(vals) / 1000.0
    if sys_status_mv is not None and 0 < int(sys_status_mv) < UINT16_MAX:
        return int(sys_status_mv) / 1000.0
    return math.nan


def cells_from_voltage(voltage_v: float) -> int | None:
    """The series cell count whose per-cell voltage is in CELL_V_RANGE (the smallest such count when two
    fit: fewer cells, lower nominal voltage, the smaller energy); None when unknown or none fits."""
    if not math.isfinite(voltage_v) or voltage_v <= 0:
        return None
    lo, hi = CELL_V_RANGE
    fits = [n for n in range(1, 25) if lo <= voltage_v / n <= hi]
    return fits[0] if fits else None


def pack_energy_wh(capacity_mah: float | None, cells: int | None, cell_nominal_v: float) -> float | None:
    """E_pack = C_pack x cells x V_cell,nom (Wh); None when the capacity (<= 0: unset) or the cells are unknown."""
    if capacity_mah is None or not math.isfinite(capacity_mah) or capacity_mah <= 0 or not cells:
        return None
    return capacity_mah / 1000.0 * cells * cell_nominal_v


@dataclasses.dataclass(frozen=True)
class Anchor:
    """The charge the counters start from: ``battery_remaining`` and the counter's reading at that moment
    (taken while disarmed; a counter that goes back, i.e. an autopilot reboot, takes a new one)."""

    pct: float                             # NaN = unknown: a full pack assumed, as ArduPilot does at boot
    used_wh: float
    source: str


def counter_used_wh(r: BatteryReading, nominal_v: float | None) -> tuple[float, str] | None:
    """Energy the autopilot counted as used, Wh, and which counter; None without either, or without a current
    sensor (PX4 without one sends current_consumed 0 for the whole flight: a counter that counts nothing)."""
    if r.current_sensor is False:
        return None
    if r.energy_consumed_hj >= 0:
        return r.energy_consumed_hj / HJ_PER_WH, "energy_consumed"
    if nominal_v and r.current_consumed_mah >= 0:
        return r.current_consumed_mah / 1000.0 * nominal_v, "current_consumed"
    return None


def next_anchor(prev: Anchor | None, r: BatteryReading, nominal_v: float | None, armed: bool) -> Anchor | None:
    """The anchor after reading ``r``: re-taken while disarmed (a fresh pack, a charge reported on the ground),
    when the counter changes or goes back (a reset); kept while armed."""
    u = counter_used_wh(r, nominal_v)
    if u is None:
        return None
    used, src = u
    if prev is None or not armed or prev.source != src or used < prev.used_wh:
        return Anchor(r.pct, used, src)
    return prev


def energy_estimate(r: BatteryReading, pack_wh: float | None, nominal_v: float | None, e_max_wh: float,
                    soc_error_frac: float, voltage_error_frac: float, anchor: Anchor | None = None,
                    percent_error_frac: float | None = None) -> EnergyEstimate:
    """E_rem and its error bound from one reading: E_pack x pct_0 / 100 minus what the counter counted since
    the anchor (pct_0: ``battery_remaining`` at the anchor, so a pack that was not full is not taken as
    full); without a pack capacity or a counter, percent x E_max. See the module docstring.

    ``percent_error_frac`` (None: ``soc_error_frac``): the percent's own error when no current sensor backs it
    (``r.current_sensor`` False: a voltage estimate). With a counter and a percent both, they are cross-checked:
    when E_pack x pct / 100 differs from the counter's E_rem by more than both errors, the lower of the two is
    E_rem and the difference is added to the error (``disagree_wh``)."""
    base = soc_error_frac * e_max_wh
    pct_err = base if percent_error_frac is None or r.current_sensor is not False else percent_error_frac * e_max_wh
    u = counter_used_wh(r, nominal_v)
    if pack_wh is not None and u is not None:
        used, src = u
        a = anchor if anchor is not None and anchor.source == src and anchor.used_wh <= used else Anchor(r.pct, used, src)
        frac0 = a.pct / 100.0 if math.isfinite(a.pct) else 1.0
        since = used - a.used_wh
        if src == "energy_consumed":
            e, err = pack_wh * frac0 - since, base + 1.0 / HJ_PER_WH
        else:
            assert nominal_v is not None  # counter_used_wh reads current_consumed only with a nominal voltage
            e, err = pack_wh * frac0 - since, base + nominal_v / 1000.0 + voltage_error_frac * since
        if math.isfinite(r.pct):
            e_pct = r.pct / 100.0 * pack_wh
            gap = abs(e - e_pct) - err - base - 0.01 * pack_wh     # beyond both errors and the 1 % step
            if gap > 0:
                return EnergyEstimate(min(e, e_pct), err + abs(e - e_pct), src, pack_wh, gap)
        return EnergyEstimate(e, err, src, pack_wh)
    if math.isfinite(r.pct):
        return EnergyEstimate(r.pct / 100.0 * e_max_wh, pct_err, "percent", pack_wh)
    return EnergyEstimate(0.0, pct_err, "none", pack_wh)


def capacity_mismatch_frac(pack_wh: float, e_max_wh: float) -> float:
    """|E_pack - E_max| / E_max (the preflight compares it with ``capacity_tolerance_frac``)."""
    return abs(pack_wh - e_max_wh) / e_max_wh


def e_rem(r: BatteryReading, anchor: Anchor | None, armed: bool, pack_wh: float | None, nominal_v: float | None,
          e_max_wh: float, soc_error_frac: float, voltage_error_frac: float,
          percent_error_frac: float | None = None) -> tuple[EnergyEstimate, Anchor | None]:
    """E_rem of one BATTERY_STATUS reading and the anchor to keep: the one path the agent and the campaign
    both take (:func:`next_anchor`, then :func:`energy_estimate`)."""
    a = next_anchor(anchor, r, nominal_v, armed)
    return energy_estimate(r, pack_wh, nominal_v, e_max_wh, soc_error_frac, voltage_error_frac, a,
                           percent_error_frac), a

"""The tlog adapter on the recorded ArduCopter SITL sessions (real autopilot output) and on broken files."""

from __future__ import annotations

import math

import pytest

from agent.adapters.tlog import TlogError, TlogReader, read_tlog
from tests.paths import SHARED_DATA

SITL = SHARED_DATA / "ardupilot-sitl"
needs_sitl = pytest.mark.skipif(not (SITL / "companion-delivery-wind5.tlog").exists(),
                                reason=f"recorded ArduCopter tlogs not found in {SITL}")


@needs_sitl
def test_delivery_records_vehicle_time_and_ground_wind():
    r = TlogReader(SITL / "companion-delivery-wind5.tlog")
    recs = list(r)
    by = {}
    for x in recs:
        by.setdefault(x.NAME, []).append(x)
    assert len(by["GLOBAL_POSITION_INT"]) == 9300 and len(by["ATTITUDE"]) == 9299 and len(by["WIND"]) == 1799
    assert r.boots == 0 and r.skipped["other_sender"] > 0            # the companion's own frames are not records
    for name in ("GLOBAL_POSITION_INT", "ATTITUDE"):
        t = [x.t_s for x in by[name]]
        assert all(b >= a for a, b in zip(t, t[1:]))                  # time_boot_ms, one boot
    # vehicle time runs 5x the tlog's wall time (SITL speedup 5)
    p = by["GLOBAL_POSITION_INT"]
    rate = (p[-1].t_s - p[0].t_s) / (p[-1].wall_s - p[0].wall_s)
    assert 4.5 <= rate <= 5.5
    # on the ground ArduCopter streams WIND speed 0 from -180: no estimate; in flight 4.5-6 m/s
    ground = [w for w in by["WIND"] if w.t_s < 80.0]
    assert ground and all(w.speed_m_s == 0.0 and w.direction_deg == -180.0 for w in ground)
    alt = {x.t_s: x.alt_rel_m for x in p}
    flying = [w for w in by["WIND"] if alt.get(w.t_s, 0.0) > 20.0]
    assert flying and all(4.5 <= w.speed_m_s <= 6.0 for w in flying)
    assert all(math.isfinite(x.vn_m_s) and abs(x.alt_rel_m) < 40.0 for x in p)


@needs_sitl
def test_reboot_starts_a_new_time_base():
    recs = list(read_tlog(SITL / "companion-reboot-midflight.tlog", types=("GLOBAL_POSITION_INT",)))
    boots = sorted({x.boot for x in recs})
    assert boots == [0, 1]
    last0 = max(x.t_s for x in recs if x.boot == 0)
    first1 = min(x.t_s for x in recs if x.boot == 1)
    assert last0 > 80.0 and first1 < last0                             # time_boot_ms restarted
    assert all(x.NAME == "GLOBAL_POSITION_INT" for x in recs)


@needs_sitl
def test_truth_streams_and_landed_state():
    recs = list(read_tlog(SITL / "companion-turbulent-wind8.tlog", types=("SIM_STATE", "EXTENDED_SYS_STATE")))
    sim = [x for x in recs if x.NAME == "SIM_STATE"]
    landed = {x.landed_state for x in recs if x.NAME == "EXTENDED_SYS_STATE"}
    assert len(sim) > 4000 and max(math.hypot(x.vn_m_s, x.ve_m_s) for x in sim) > 5.0
    assert {1, 2} <= landed                                            # on the ground, in the air


@needs_sitl
def test_truncated_tlog_reads_to_the_break(tmp_path):
    data = (SITL / "companion-flight-wind5.tlog").read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(data[: len(data) // 2 + 7])                       # mid-frame
    r = TlogReader(cut)
    n = sum(1 for _ in r)
    assert 1000 < n
    full = sum(1 for _ in TlogReader(SITL / "companion-flight-wind5.tlog"))
    assert n < full


def test_missing_and_garbage_files(tmp_path):
    with pytest.raises(TlogError, match=r"nope\.tlog: tlog not found"):
        TlogReader(tmp_path / "nope.tlog")
    with pytest.raises(TlogError, match="cannot read message types"):
        TlogReader(__file__, types=("RAW_IMU",))
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(bytes(range(256)) * 64)
    r = TlogReader(junk)
    assert list(r) == []                                              # nothing decodable, no exception
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    assert list(read_tlog(empty)) == []

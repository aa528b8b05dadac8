"""PX4's EVENT names (agent.adapters.mavlink_events, issue 22): every id is PX4's events::ID of its name, and
every EVENT of the six recorded PX4 v1.15.4 sessions (../shared/data/px4-sitl) has a name and a text."""

from __future__ import annotations

import collections
import os

import pytest

from agent.adapters import mavlink_events as ev
from tests.paths import SHARED_DATA

TLOG_DIR = SHARED_DATA / "px4-sitl"


def test_every_id_is_px4s_hash_of_its_name_on_the_autopilot_component():
    for i, (name, text) in ev.PX4_EVENTS.items():
        assert ev.px4_event_id(name) == i, (name, i)
        assert i >> 24 == 1 and text, name
    # the ids the issue lists (sub ids as seen on SITL), by name
    subs = {"commander_arming_check_summary": 11047904, "commander_health_summary": 1914663,
            "check_modes_global_pos": 10011251, "check_modes_local_pos": 13835193, "check_modes_mission": 377561,
            "check_modes_offboard_signal": 3087815, "check_modes_manual_control": 453929,
            "check_rc_dl_no_dllink": 6801787, "check_estimator_yaw_est_err": 9581033,
            "commander_gcs_lost": 10794072, "commander_landing_current_pos": 3322590}
    for name, sub in subs.items():
        assert ev.describe(1 << 24 | sub)[0] == name


def test_texts_with_arguments_are_decoded():
    import struct

    assert ev.describe(ev.EV_DISARMED_BY, [6])[1] == "Disarmed by landing"
    assert ev.describe(ev.EV_DEFAULT_TAKEOFF_ALT, list(struct.pack("<f", 2.5)))[1] == \
        "Using default takeoff altitude: 2.50 m"
    assert ev.describe(22161044, list(struct.pack("<ii", 63, 30)))[1] == "RTL: start return at 63 m (30 m above destination)"
    assert ev.describe(1 << 24 | 123)[0] == "px4_event_1_123"            # unknown: named by its parts


@pytest.mark.skipif(not TLOG_DIR.is_dir(), reason=f"recorded PX4 sessions not found in {TLOG_DIR}")
def test_every_event_of_the_recorded_sessions_has_a_name():
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    seen: collections.Counter = collections.Counter()
    for path in sorted(TLOG_DIR.glob("*.tlog")):
        conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
        try:
            while (m := conn.recv_match(type="EVENT")) is not None:
                assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 1), path.name   # the autopilot's own
                seen[m.id] += 1
        finally:
            conn.close()
    assert len(seen) >= 25 and sum(seen.values()) > 300, seen
    unnamed = {i: n for i, n in seen.items() if i not in ev.PX4_EVENTS}
    assert not unnamed, {f"{i >> 24}/{i & 0xFFFFFF}": n for i, n in unnamed.items()}
    for i in seen:
        name, text = ev.describe(i, [0] * 40)
        if i in ev.PX4_PROTOCOL_EVENTS:     # the summaries: logged by name, never shown as a reason
            assert not text and name.endswith("_summary"), name
        else:
            assert text and "{" not in text, (name, text)

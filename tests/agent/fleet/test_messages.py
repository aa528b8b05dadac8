"""Message schemas: round trips, strict rejection with a reason, key expressions, pure helpers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agent.fleet.coordinator import decode_uav
from agent.fleet.messages import (MAX_PAYLOAD_BYTES, MESSAGE_TYPES, SCHEMA_VERSION, AssignedDelivery, Assignments,
                              DeliveryAck, DeliveryEvent, FleetKeys, FleetWind, LedgerPage, MessageError,
                              RejectReason, ScenarioRef, TruckPlan, TruckState, TruckStop, UavPlan, UavStatus,
                              WindEstimateMsg, WindObservationMsg, decode, decode_any, encode, truck_state_at)

WALL = 1.7e9


def _plan() -> TruckPlan:
    stops = (TruckStop(5, (100.0, 0.0), 10.0, 20.0), TruckStop(6, (100.0, 100.0), 30.0, 45.0))
    return TruckPlan(mission_id="m-1", epoch=2, revision=0, depot_node=0, depot_ne_m=(0.0, 0.0), stops=stops,
                     return_s=60.0, scenario=ScenarioRef(10, 3, 0), sent_wall_s=WALL)


def examples() -> list:
    d = AssignedDelivery("m-1:c7", 1, 7, 0, "in_flight", 3, "")
    return [
        _plan(),
        TruckState("m-1", 2, 5, 12.5, (100.0, 0.0), "dwelling", 0, 1, WALL),
        Assignments("m-1", 2, 9, 3, (d, AssignedDelivery("m-1:c8", 2, 8, 0, "assigned", 0, "")), WALL),
        UavStatus(1, 4, 3.0, (1.0, -2.0), 30.0, 80.5, 6.25, "outbound_loaded", 12, "m-1:c7", WALL),
        UavStatus(1, 4, 3.0, (1.0, -2.0), 30.0, 80.5, -1.0, "idle", None, None, WALL),
        WindEstimateMsg(1, 2, 3.0, (1.0, 2.0), (4.5, -1.25), 0.4, 1.1, 0.3, True, WALL),
        UavPlan(1, 3, 3.0, "m-1:c7", (0, 4, 7), None, False, "", WALL),
        UavPlan(1, 3, 3.0, None, (7, 4, 0), 0, True, "no admissible edge", WALL),
        DeliveryEvent("m-1:c7", 1, 17, "delivered", 99.0, "", WALL),
        DeliveryAck("m-1:c7", 1, 17, True, "delivered", 17, 2, WALL),
        FleetWind("m-1", 2, 1, (4.0, -1.0), 0.3, (WindObservationMsg(1, (1.0, 2.0), (4.5, -1.25), 0.4, 0.2, 0.5, 3.0),), WALL),
        LedgerPage("m-1", 2, 40, 41, (d,), WALL),
    ]


@pytest.mark.parametrize("msg", examples(), ids=lambda m: m.TYPE)
def test_round_trip(msg):
    data = encode(msg)
    obj = json.loads(data)
    assert obj["schema_version"] == SCHEMA_VERSION and obj["type"] == msg.TYPE
    assert decode(data, type(msg)) == msg
    assert decode_any(data) == msg


def test_every_message_type_has_an_example():
    assert {m.TYPE for m in examples()} == set(MESSAGE_TYPES)


def test_construction_normalizes_numpy_and_lists():
    m = UavStatus(np.int64(2), np.int32(1), np.float32(1.5), [np.float64(1), 2], 3, 4, 5, "idle", np.int64(3),
                  None, WALL)
    assert type(m.uav_id) is int and type(m.ne_m) is tuple and type(m.ne_m[0]) is float and m.next_node == 3
    assert decode(encode(m), UavStatus) == m


def _status_obj() -> dict:
    return json.loads(encode(examples()[3]))


def _mut(**changes) -> bytes:
    obj = _status_obj()
    for k, v in changes.items():
        if v is _DROP:
            del obj[k]
        else:
            obj[k] = v
    return json.dumps(obj).encode()


_DROP = object()


@pytest.mark.parametrize("payload, reason", [
    (b"", RejectReason.NOT_JSON),
    (b"\xff\xfe{}", RejectReason.NOT_JSON),
    (b"{", RejectReason.NOT_JSON),
    (b'{"a": NaN}', RejectReason.NOT_JSON),
    (b"[" * 50_000 + b"]" * 50_000, RejectReason.NOT_JSON),
    (b"[1, 2]", RejectReason.NOT_OBJECT),
    (b'"status"', RejectReason.NOT_OBJECT),
    (b" " * (MAX_PAYLOAD_BYTES + 1), RejectReason.TOO_LARGE),
    (_mut(schema_version=SCHEMA_VERSION + 1), RejectReason.WRONG_VERSION),
    (_mut(schema_version=_DROP), RejectReason.WRONG_VERSION),
    (_mut(schema_version=True), RejectReason.WRONG_VERSION),
    (_mut(type="uav_plan"), RejectReason.WRONG_TYPE),
    (_mut(seq=_DROP), RejectReason.MISSING_FIELD),
    (_mut(extra=1), RejectReason.UNKNOWN_FIELD),
    (_mut(uav_id=True), RejectReason.BAD_VALUE),
    (_mut(uav_id=-1), RejectReason.BAD_VALUE),
    (_mut(uav_id=1.5), RejectReason.BAD_VALUE),
    (_mut(seq=2 ** 70), RejectReason.BAD_VALUE),
    (_mut(t_s="3"), RejectReason.BAD_VALUE),
    (_mut(t_s=1e300), RejectReason.BAD_VALUE),
    (_mut(ne_m=[1.0]), RejectReason.BAD_VALUE),
    (_mut(ne_m={"n": 1}), RejectReason.BAD_VALUE),
    (_mut(phase="Not An Ident"), RejectReason.BAD_VALUE),
    (_mut(phase="x" * 300), RejectReason.BAD_VALUE),
    (_mut(delivery_id="bad id with spaces"), RejectReason.BAD_VALUE),
    (_mut(next_node=None, energy_rem_wh=None), RejectReason.BAD_VALUE),
])
def test_strict_decode_rejects_with_reason(payload, reason):
    with pytest.raises(MessageError) as ei:
        decode(payload, UavStatus)
    assert ei.value.reject is reason
    assert str(ei.value)  # says what is wrong


def test_error_names_the_field():
    with pytest.raises(MessageError, match=r"uav_status\.energy_rem_wh: 'x' is not a number"):
        decode(_mut(energy_rem_wh="x"), UavStatus)
    with pytest.raises(MessageError, match=r"schema_version 3: this peer speaks 2"):
        decode(_mut(schema_version=3), UavStatus)


def test_nested_and_cross_field_rules():
    obj = json.loads(encode(examples()[2]))
    obj["deliveries"][0]["state"] = "lost"
    with pytest.raises(MessageError, match=r"deliveries\[0\]\.state"):
        decode(json.dumps(obj), Assignments)
    obj = json.loads(encode(examples()[2]))
    obj["deliveries"][1] = dict(obj["deliveries"][0])
    with pytest.raises(MessageError, match="duplicate"):
        decode(json.dumps(obj), Assignments)
    obj = json.loads(encode(examples()[2]))
    obj["deliveries"][0]["uav_id"] = 3
    with pytest.raises(MessageError, match="n_uavs"):
        decode(json.dumps(obj), Assignments)
    with pytest.raises(MessageError, match="depart_s"):
        TruckStop(1, (0.0, 0.0), 10.0, 5.0)
    with pytest.raises(MessageError, match="return_s"):
        TruckPlan("m", 0, 0, 0, (0.0, 0.0), (TruckStop(1, (0.0, 0.0), 10.0, 50.0),), 40.0, None, WALL)
    with pytest.raises(MessageError, match="event_seq"):
        DeliveryEvent("d", 0, 0, "in_flight", 0.0, "", WALL)
    with pytest.raises(MessageError, match="not finite"):
        UavStatus(0, 0, math.nan, (0, 0), 0, 0, 0, "idle", None, None, WALL)
    with pytest.raises(MessageError, match="not one of"):
        DeliveryEvent("d", 0, 1, "assigned", 0.0, "", WALL)  # 'assigned' is a ledger state, not an event


def test_encode_refuses_nested_records_and_oversize():
    with pytest.raises(TypeError):
        encode(TruckStop(1, (0.0, 0.0), 1.0, 2.0))
    big = tuple(AssignedDelivery(f"m:c{i}" + "x" * 100, 0, i, 0, "assigned", 0, "r" * 200) for i in range(900))
    with pytest.raises(MessageError) as ei:
        encode(Assignments("m", 0, 0, 1, big, WALL))
    assert ei.value.reject is RejectReason.TOO_LARGE


def test_keys():
    k = FleetKeys("demo")
    assert k.truck_state == "ewr/demo/truck/state"
    assert k.truck_plan == "ewr/demo/truck/plan"
    assert k.uav(2, "assignments") == "ewr/demo/uav/2/assignments"
    assert k.fleet_wind == "ewr/demo/fleet_wind"
    assert k.uav(3, "status") == "ewr/demo/uav/3/status"
    assert k.uav(3, "delivery") == "ewr/demo/uav/3/delivery"
    assert k.uav_any("wind") == "ewr/demo/uav/*/wind"
    assert k.alive_uav(2) == "ewr/demo/alive/uav/2"
    assert k.alive_coordinator == "ewr/demo/alive/coordinator"
    assert k.uav_id_of("ewr/demo/uav/12/plan") == 12
    assert k.uav_id_of("ewr/demo/alive/uav/7") == 7
    for bad in ("ewr/other/uav/1/status", "ewr/demo/uav/x/status", "ewr/demo/uav/-1/status",
                "ewr/demo/uav/1", "ewr/demo/uav/99999999/status", "ewr/demo/alive/uav/١"):
        with pytest.raises(MessageError) as ei:
            k.uav_id_of(bad)
        assert ei.value.reject is RejectReason.KEY_MISMATCH
    for bad in ("", "a/b", "has space", "*"):
        with pytest.raises(MessageError):
            FleetKeys(bad)
    with pytest.raises(MessageError):
        k.uav(1, "telemetry")


def test_decode_uav_checks_the_key():
    k = FleetKeys("demo")
    data = encode(examples()[3])  # uav_id 1
    assert decode_uav(k, "ewr/demo/uav/1/status", data, UavStatus).uav_id == 1
    with pytest.raises(MessageError) as ei:
        decode_uav(k, "ewr/demo/uav/2/status", data, UavStatus)
    assert ei.value.reject is RejectReason.KEY_MISMATCH


def test_truck_state_at_follows_the_schedule():
    p = _plan()
    assert truck_state_at(p, -1.0) == ((0.0, 0.0), "at_depot", 0)
    assert truck_state_at(p, 5.0) == ((50.0, 0.0), "driving", 0)
    assert truck_state_at(p, 15.0) == ((100.0, 0.0), "dwelling", 0)
    assert truck_state_at(p, 25.0) == ((100.0, 50.0), "driving", 1)
    assert truck_state_at(p, 45.0) == ((100.0, 100.0), "dwelling", 1)
    ne, status, nxt = truck_state_at(p, 52.5)
    assert status == "driving" and nxt == -1 and ne == pytest.approx((50.0, 50.0))
    assert truck_state_at(p, 61.0) == ((0.0, 0.0), "returned", -1)
    # continuous in time: no jump larger than the fastest leg allows
    ts = np.linspace(0.0, 61.0, 2000)
    pts = np.array([truck_state_at(p, float(t))[0] for t in ts])
    assert np.hypot(*np.diff(pts, axis=0).T).max() <= 100.0 / 10.0 * (ts[1] - ts[0]) * 1.5 + 1e-9


# -------------------------------------------------------------------------------- properties

_json = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=12),
    lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=4), max_leaves=12)


@settings(max_examples=400, derandomize=True, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=200))
def test_random_bytes_only_raise_message_error(data):
    for cls in MESSAGE_TYPES.values():
        try:
            decode(data, cls)
        except MessageError:
            pass


@settings(max_examples=400, derandomize=True, database=None)
@given(st.sampled_from(examples()), st.data())
def test_mutated_messages_are_valid_or_rejected(msg, data):
    obj = json.loads(encode(msg))
    key = data.draw(st.sampled_from(sorted(obj)))
    op = data.draw(st.sampled_from(["replace", "drop", "add"]))
    if op == "replace":
        obj[key] = data.draw(_json)
    elif op == "drop":
        del obj[key]
    else:
        obj[data.draw(st.text(min_size=1, max_size=8))] = data.draw(_json)
    payload = json.dumps(obj).encode()
    try:
        out = decode(payload, type(msg))
    except MessageError as exc:
        assert isinstance(exc.reject, RejectReason)
        return
    assert decode(encode(out), type(msg)) == out  # whatever is accepted is a well-formed message


@settings(max_examples=200, derandomize=True, database=None)
@given(st.floats(-1e5, 1e5), st.floats(-1e6, 1e6), st.floats(-1e6, 1e6), st.integers(0, 2 ** 62))
def test_status_round_trip_is_exact(t, n, e, seq):
    m = UavStatus(0, seq, t, (n, e), 10.0, 50.0, 1.0, "delivery", None, None, WALL)
    assert decode(encode(m), UavStatus) == m


# -------------------------------------------------------------------------------- config and mission


def test_shipped_fleet_config_is_the_defaults_and_bad_keys_are_named(tmp_path):
    from agent.core.errors import ConfigError
    from agent.fleet.config import FleetConfig, load_fleet_config

    assert load_fleet_config() == FleetConfig()
    bad = tmp_path / "fleet.toml"
    bad.write_text('[network]\nagent_conect = ["tcp/127.0.0.1:1"]\n')
    with pytest.raises(ConfigError, match=r"\[network\]: unknown key 'agent_conect' \(did you mean 'agent_connect'"):
        load_fleet_config(bad)
    bad.write_text('[network]\ncoordinator_listen = ["127.0.0.1:7447"]\n')
    with pytest.raises(ConfigError, match="coordinator_listen.*not a Zenoh endpoint"):
        load_fleet_config(bad)
    bad.write_text('[network]\nagent_mode = "client"\nagent_connect = []\n')
    with pytest.raises(ConfigError, match="agent_connect"):
        load_fleet_config(bad)


def test_session_spec_builds_the_documented_zenoh_config():
    from agent.adapters.zenoh_link import SessionSpec
    from agent.fleet.config import loopback_config, router_config

    cfg = loopback_config(7999, fleet="x")
    co = SessionSpec.for_role(cfg.network, "coordinator").to_zenoh_config()
    ag = SessionSpec.for_role(cfg.network, "agent").to_zenoh_config()
    assert json.loads(co.get_json("mode")) == "peer" and json.loads(co.get_json("scouting/multicast/enabled")) is False
    assert json.loads(co.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(ag.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7999"]
    assert json.loads(ag.get_json("listen/endpoints")) == []
    rc = router_config(7999, fleet="x")
    assert json.loads(SessionSpec.for_role(rc.network, "coordinator").to_zenoh_config().get_json("mode")) == "router"
    assert json.loads(SessionSpec.for_role(rc.network, "agent").to_zenoh_config().get_json("mode")) == "client"


def test_load_mission_from_config_and_file(tmp_path):
    from agent.fleet.coordinator import delivery_id_for, load_mission
    from agent.core.scenario import generate_scenario
    from agent.core.errors import ConfigError, ScenarioError
    from agent.fleet.config import FleetConfig

    m = load_mission(FleetConfig())
    sc = generate_scenario(10, 3, seed=0)
    assert m.mission_id == "s0-c10-u3" and m.n_uavs == 3 and m.scenario == ScenarioRef(10, 3, 0)
    assert [[c for _, u, c, _ in m.deliveries if u == k] for k in range(3)] == [list(a) for a in sc.assignment]
    assert m.deliveries[0][0] == delivery_id_for("s0-c10-u3", sc.assignment[0][0])
    assert [s.node for s in m.stops] == sc.truck_stops.tolist() and m.return_s == sc.truck_return_s
    # a file with an explicit assignment (all UAV customers on UAV 1)
    f = tmp_path / "sc.json"
    flat = [c for a in sc.assignment for c in a]
    f.write_text(json.dumps({"customers": 10, "uavs": 3, "seed": 0, "mission_id": "demo-7",
                             "assignment": [[], flat, []]}))
    m2 = load_mission(FleetConfig(), f)
    assert m2.mission_id == "demo-7" and {u for _, u, _, _ in m2.deliveries} == {1}
    f.write_text(json.dumps({"customers": 10, "uavs": 3, "seed": 0, "assignment": [[], [0], []]}))
    with pytest.raises(ScenarioError, match="not a UAV-served customer"):
        load_mission(FleetConfig(), f)
    f.write_text(json.dumps({"customers": 10, "uav": 3}))
    with pytest.raises(ConfigError, match="unknown key 'uav'"):
        load_mission(FleetConfig(), f)
    f.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_mission(FleetConfig(), f)

"""The ground station's Monitor, in simulated time (no I/O, no clock)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flockctl.gcs.monitor import CommandRecord, Monitor, MonitorParams
from flockctl.transport import AgentState, Command, CommandKind, Lifecycle, MemberJoined, MemberLeft

T0 = 1_800_000_000.0


def state(i, t, pos, life=Lifecycle.FLOCKING, seq=0):
    return AgentState(agent_id=i, seq=seq, t_s=t, pos_enu_m=tuple(pos), lifecycle=life)


def fly(m: Monitor, n: int, t_from: float, t_to: float, vel=(1.0, 0.0), rate_hz=20.0, spacing=3.0,
        skip=()):
    """n agents in a row moving at vel, publishing at rate_hz; the monitor ticks at 10 Hz."""
    k = 0
    t = t_from
    while t < t_to:
        for i in range(n):
            if i in skip:
                continue
            p = (spacing * i + vel[0] * (t - T0), vel[1] * (t - T0), 10.0)
            m.on_event(state(i, t, p, seq=k), t + 0.002)
        if k % 2 == 0:
            m.tick(t + 0.003)
        k += 1
        t += 1.0 / rate_hz
    return t


def test_heading_speed_from_positions_and_metrics():
    m = Monitor(MonitorParams(radius_m=8.0))
    fly(m, 4, T0, T0 + 3.0, vel=(0.0, 2.0))
    snap = m.snapshot()
    assert [a["id"] for a in snap["agents"]] == [0, 1, 2, 3]
    for a in snap["agents"]:
        assert a["lifecycle"] == "FLOCKING"
        assert a["speed_m_s"] == pytest.approx(2.0, abs=1e-3)
        assert a["heading_deg"] == pytest.approx(0.0, abs=0.1)  # north
        assert not a["stale"] and not a["left"]
    # 3 m apart in a row, radius 8 m: neighbours within 6 m
    assert snap["agents"][1]["neighbors"] == [0, 2, 3]
    assert snap["agents"][0]["neighbors"] == [1, 2]
    mt = snap["metrics"]
    assert mt["gamma"] == pytest.approx(1.0, abs=1e-6)
    assert mt["min_separation_m"] == pytest.approx(3.0, abs=1e-4)
    assert mt["velocity_dispersion_m_s"] == pytest.approx(0.0, abs=1e-6)
    json.dumps(snap, allow_nan=False)  # strict JSON: a browser parses it


def test_stale_then_left_within_expiry_and_alerts_stay_until_acknowledged():
    p = MonitorParams(stale_s=0.5, expiry_s=1.5)
    m = Monitor(p)
    t = fly(m, 3, T0, T0 + 2.0)
    m.on_event(MemberJoined(1), t)
    # agent 1 goes silent; the others go on
    t_silent = t
    stale_at = left_at = None
    while t < t_silent + 3.0:
        t = fly(m, 3, t, t + 0.1, skip=(1,))
        a = next(x for x in m.snapshot()["agents"] if x["id"] == 1)
        if a["stale"] and stale_at is None:
            stale_at = t - t_silent
        if a["left"] and left_at is None:
            left_at = t - t_silent
    assert stale_at is not None and left_at is not None
    assert 0.5 <= stale_at <= 0.8 and stale_at < left_at <= 1.5 + 0.2
    snap = m.snapshot()
    a1 = next(x for x in snap["agents"] if x["id"] == 1)
    assert a1["left"] and a1["left_ago_s"] > 0 and a1["lifecycle"] == "FLOCKING"  # last known
    kinds = {al["kind"] for al in snap["alerts"]}
    assert {"stale", "left"} <= kinds
    n = m.acknowledge([al["id"] for al in snap["alerts"] if al["kind"] == "left"])
    assert n == 1
    assert "left" not in {al["kind"] for al in m.snapshot()["alerts"]}
    assert m.snapshot()["alerts_acknowledged"] == 1


def test_liveliness_lost_is_stale_at_once_then_left_at_expiry():
    m = Monitor(MonitorParams(stale_s=0.5, expiry_s=1.5))
    t = fly(m, 2, T0, T0 + 1.0)
    m.on_event(MemberJoined(0), t)
    m.on_event(MemberLeft(0), t + 0.01)
    a0 = m.snapshot()["agents"][0]
    assert a0["stale"] and not a0["left"]
    t = fly(m, 2, t, t + 1.7, skip=(0,))
    assert m.snapshot()["agents"][0]["left"]


def test_separation_geofence_failsafe_alerts():
    m = Monitor(MonitorParams(guard_distance_m=1.2, geofence_radius_m=50.0))
    fly(m, 3, T0, T0 + 1.0, spacing=1.0)  # 1 m apart: under the guard distance
    kinds = [al["kind"] for al in m.snapshot()["alerts"]]
    assert "separation" in kinds
    m.on_event(state(7, T0 + 1.0, (60.0, 0.0, 10.0)), T0 + 1.0)
    m.tick(T0 + 1.01)
    assert any(al["kind"] == "geofence" and al["agent"] == 7 for al in m.snapshot()["alerts"])
    m.on_event(state(7, T0 + 1.1, (60.0, 0.0, 10.0), Lifecycle.HOLD), T0 + 1.1)
    assert any(al["kind"] == "failsafe" and "without an operator command" in al["text"]
               for al in m.snapshot()["alerts"])


def test_command_acknowledgements_from_lifecycle():
    m = Monitor()
    t = fly(m, 3, T0, T0 + 1.0)
    wire = [Command(kind=CommandKind.HOLD, command_id=11, target=None)]
    rec = CommandRecord("c1", CommandKind.HOLD, None, None, t, wire)
    m.add_command(rec)
    assert {a["state"] for a in rec.acks.values()} == {"pending"}
    m.on_event(state(0, t + 0.1, (0.0, 0.0, 10.0), Lifecycle.HOLD), t + 0.1)
    m.on_event(state(2, t + 0.2, (6.0, 0.0, 10.0), Lifecycle.HOLD), t + 0.3)
    d = m.snapshot()["commands"][0]
    assert d["id"] == "c1" and d["kind"] == "hold" and d["wire_ids"] == [11]
    assert d["acks"]["0"]["state"] == "acked" and d["acks"]["0"]["latency_s"] == pytest.approx(0.1, abs=1e-3)
    assert d["acks"]["1"]["state"] == "pending"
    assert d["acks"]["2"]["latency_s"] == pytest.approx(0.3, abs=1e-3)
    # a commanded HOLD is no failsafe alert
    assert not [al for al in m.snapshot()["alerts"] if al["kind"] == "failsafe"]
    m.tick(t + 20.0)
    assert m.snapshot()["commands"][0]["acks"]["1"]["state"] == "no ack"


def test_bad_payloads_counted_into_one_alert():
    m = Monitor()
    m.on_bad_payload({"STATE": 2, "COMMAND": 0})
    m.on_bad_payload({"STATE": 3, "COMMAND": 1})
    snap = m.snapshot()
    assert snap["bad_payloads"]["total"] == 4
    bad = [al for al in snap["alerts"] if al["kind"] == "bad_payload"]
    assert len(bad) == 1 and "4 bad payload" in bad[0]["text"]


def test_refused_payloads_counted_per_reason_into_one_alert():
    m = Monitor()
    m.on_refused({})
    assert m.snapshot()["refused"] == {"total": 0, "by_reason": {}}
    assert not [al for al in m.snapshot()["alerts"] if al["kind"] == "refused"]
    m.on_refused({"auth": 3})
    m.on_refused({"auth": 729, "speed": 1})
    snap = m.snapshot()
    assert snap["refused"] == {"total": 730, "by_reason": {"auth": 729, "speed": 1}}
    al = [al for al in snap["alerts"] if al["kind"] == "refused"]
    assert len(al) == 1 and "730 payload(s) refused (auth 729, speed 1)" in al[0]["text"]


def test_clock_jump_and_nan_never_reach_the_json():
    m = Monitor()
    m.on_event(state(0, T0, (0.0, 0.0, 10.0)), T0)
    m.on_event(state(0, T0 - 100.0, (1.0, 0.0, 10.0)), T0 + 0.05)  # publisher clock jumped back
    m.on_event(MemberJoined(9), T0 + 0.06)  # a member never heard: no state yet
    m.tick(T0 + 0.1)
    snap = m.snapshot(history=True)
    text = json.dumps(snap, allow_nan=False)
    assert all(math.isfinite(x) for x in snap["agents"][0]["vel_est_enu_m_s"])
    assert "history" in snap and text


def test_reset_keeps_parameters_and_info():
    m = Monitor(MonitorParams(radius_m=5.0))
    m.info["x"] = 1
    fly(m, 2, T0, T0 + 0.5)
    m.reset()
    assert m.agents == {} and m.p.radius_m == 5.0 and m.info == {"x": 1}
    assert np.isfinite(m.version)


def test_timeline_marks_commands_lifecycle_changes_and_alerts_in_time_order():
    m = Monitor()
    t = fly(m, 3, T0, T0 + 1.0)
    assert m.timeline_since(0) == []  # first states are no change
    goto = CommandRecord("c2", CommandKind.GOTO, None, None, t,
                         [Command(kind=CommandKind.GOTO, command_id=12, goal_enu_m=(30.0, 20.0, 0.0))],
                         goal=(30.0, 20.0))
    m.add_command(goto)
    m.add_command(CommandRecord("c3", CommandKind.MIGRATE, [1], (0.0, 0.0), t + 0.1,
                                [Command(kind=CommandKind.MIGRATE, command_id=13, target=1,
                                         vel_enu_m_s=(0.0, 0.0, 0.0))]))
    m.on_event(state(1, t + 0.2, (3.0, 0.0, 10.0), Lifecycle.HOLD), t + 0.2)  # not commanded
    m.mark(t + 0.3, "run", "agent 2 killed with signal 9")
    marks = m.timeline_since(0)
    assert [(mk["kind"], mk["text"]) for mk in marks] == [
        ("command", "GOTO [30.0, 20.0] -> all"),
        ("command", "STATION -> agents 1"),
        ("lifecycle", "agent 1 FLOCKING -> HOLD"),
        ("alert", "agent 1 entered HOLD without an operator command"),
        ("run", "agent 2 killed with signal 9")]
    assert [mk["t_unix_s"] for mk in marks] == sorted(mk["t_unix_s"] for mk in marks)
    assert marks[2]["agent"] == 1 and marks[0]["agent"] is None
    assert [mk["id"] for mk in m.timeline_since(marks[2]["id"])] == [marks[3]["id"], marks[4]["id"]]
    # the state carries the newest 40; the rest is GET /api/timeline's
    for k in range(60):
        m.mark(t + 1 + k, "run", f"event {k}")
    snap = m.snapshot()["timeline"]
    assert len(snap) == 40 and snap[-1]["text"] == "event 59" and snap[0]["text"] == "event 20"
    assert len(m.timeline_since(0)) == 65
    json.dumps(m.snapshot())  # JSON-able

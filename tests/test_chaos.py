"""The chaos scenarios' fault-file forms, the bus fault wrapper and the chaos report's
computation (flockctl/swarm_events.py, flockctl/transport/faults.py, flockctl/chaos.py).
Fast: synthetic ground-truth traces, an in-memory bus; no real time."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest

from flockctl.chaos import Trace, chaos_report, fault_episodes, read_bus_counters, write_report
from flockctl.errors import ConfigError
from flockctl.frames import Datum
from flockctl.swarm_events import FaultFileError, load_fault_plan, parse_fault_plan
from flockctl.transport import AgentState, Codec, Command, CommandKind, Lifecycle, MemoryBus, MemoryHub
from flockctl.transport.faults import BusFaults, FaultyInbox, load_bus_faults

DATUM = Datum(47.397742, 8.545594, 488.0)

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = ("lossy", "churn", "attrition", "partition", "gps", "hostile")


# ---------------------------------------------------------------------- fault files


@pytest.mark.parametrize("name", SCENARIOS)
def test_shipped_scenarios_load(name):
    plan = load_fault_plan(REPO / "configs" / "faults" / f"{name}.toml", 6)
    assert fault_episodes(plan), name  # every scenario injects something


def test_soak_file_loads():
    plan = load_fault_plan(REPO / "configs" / "faults" / "soak.toml", 6)
    assert plan.hostile and plan.bus_faults and plan.vehicle_events


def test_new_forms_parse():
    plan = parse_fault_plan({
        "agent_event": [
            {"t_flock": 5, "action": "zenoh", "agents": [0, 1], "zenoh_loss": 0.3, "zenoh_delay_s": 0.2},
            {"t_flock": 9, "action": "partition", "groups": [[0, 1], [2, 3]]},
            {"t_flock": 12, "action": "heal"},
        ],
        "hostile": [{"t_flock": 3, "duration_s": 4, "attacks": ["nan", "forged_command"], "near": 2}],
    }, 4)
    z, p, h = plan.agent_events
    assert (z.zenoh_loss, z.zenoh_delay_s, z.agents) == (0.3, 0.2, (0, 1))
    assert p.groups == ((0, 1), (2, 3)) and h.action == "heal"
    assert plan.bus_faults
    (host,) = plan.hostile
    assert (host.t_flock_s, host.duration_s, host.attacks, host.near) == (3.0, 4.0, ("nan", "forged_command"), 2)


@pytest.mark.parametrize("data, words", [
    ({"agent_event": [{"t_flock": 1, "action": "zenoh"}]}, ["agent_event[0]", "zenoh_loss"]),
    ({"agent_event": [{"t_flock": 1, "action": "zenoh", "zenoh_loss": 1.5}]}, ["agent_event[0]", "zenoh_loss"]),
    ({"agent_event": [{"t_flock": 1, "action": "zenoh", "zenoh_delay_s": -1}]}, ["zenoh_delay_s"]),
    ({"agent_event": [{"t_flock": 1, "action": "kill", "zenoh_loss": 0.1}]}, ["unknown keys", "zenoh_loss"]),
    ({"agent_event": [{"t_flock": 1, "action": "partition", "groups": [[0, 1]]}]}, ["groups"]),
    ({"agent_event": [{"t_flock": 1, "action": "partition", "groups": [[0, 1], [1, 2]]}]}, ["overlap"]),
    ({"agent_event": [{"t_flock": 1, "action": "partition", "groups": [[0, 1], [2, 9]]}]}, ["groups", "9"]),
    ({"hostile": [{"t_flock": 1}]}, ["hostile[0]", "duration_s"]),
    ({"hostile": [{"t_flock": 1, "duration_s": 2, "attacks": ["laser"]}]}, ["hostile[0]", "attacks"]),
    ({"hostile": [{"t_flock": 1, "duration_s": 2, "near": 7}]}, ["hostile[0]", "near"]),
    ({"hostile": [{"t_flock": 1, "duration_s": 2, "colour": "red"}]}, ["hostile[0]", "colour"]),
    ({"hostile": {"t_flock": 1}}, ["hostile", "list"]),
])
def test_bad_forms_name_the_file_and_key(tmp_path, data, words):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(data))
    with pytest.raises(FaultFileError) as err:
        load_fault_plan(p, 4)
    msg = str(err.value)
    assert str(p) in msg
    for w in words:
        assert w in msg, msg


# ---------------------------------------------------------------------- the bus fault wrapper


def test_bus_faults_file(tmp_path):
    p = tmp_path / "f.json"
    assert load_bus_faults(p).healthy  # no file: healthy
    p.write_text(json.dumps({"loss": 0.3, "delay_s": 0.2, "blocked": [3, 4]}))
    f = load_bus_faults(p)
    assert (f.loss, f.delay_s, f.blocked) == (0.3, 0.2, frozenset({3, 4}))
    for bad in ({"loss": 2}, {"delay_s": "x"}, {"blocked": [-1]}, {"color": 1}):
        p.write_text(json.dumps(bad))
        with pytest.raises(ConfigError):
            load_bus_faults(p)


class _Msg:
    def __init__(self, agent_id):
        self.agent_id = agent_id


def test_faulty_inbox_loss_is_seeded_and_near_its_rate():
    got, later = [], []
    box = FaultyInbox(lambda *a: got.append(a), lambda k, r: None, lambda d, fn, *a: later.append((d, a)), seed=1)
    box.faults = BusFaults(loss=0.3)
    for k in range(2000):
        box(f"k{k}", None, None)
    assert 0.26 < box.dropped / 2000 < 0.34 and len(got) == 2000 - box.dropped
    box.faults = BusFaults(delay_s=0.2)
    box("late", None, None)
    assert later == [(0.2, ("late", None, None))]
    box.faults = BusFaults()
    box("now", None, None)
    assert got[-1] == ("now", None, None)


class _Timers:
    """A hand-driven clock and its timers: what FaultyInbox's ``call_later`` and ``now`` need."""

    def __init__(self):
        self.t, self.timers = 0.0, []

    def call_later(self, d, fn, *a):
        item = [self.t + d, fn, a, False]
        self.timers.append(item)

        class _H:
            def cancel(_self):
                item[3] = True
        return _H()

    def advance(self, to):
        while True:
            due = sorted((x for x in self.timers if not x[3] and x[0] <= to), key=lambda x: x[0])
            if not due:
                break
            x = due[0]
            self.timers.remove(x)
            self.t = max(self.t, x[0])
            x[1](*x[2])
        self.t = to


def test_faulty_inbox_jitter_and_stalls():
    """Jitter: each payload a further uniform(0, jitter) late. A stall every 4 s for 0.5-1.5 s:
    what arrives meanwhile waits until the stall ends, then all of it is delivered at once."""
    clk = _Timers()
    got: list[tuple[float, float]] = []  # (sent, delivered)
    box = FaultyInbox(lambda key, kind, sent: got.append((sent, clk.t)), lambda k, r: None,
                      clk.call_later, seed=2, now=lambda: clk.t)
    box.faults = BusFaults(delay_s=0.1, jitter_s=0.2)
    for k in range(500):
        box("k", None, float(k))  # one instant, 500 payloads
    clk.advance(1.0)
    late = np.array([d for _, d in got])
    assert len(got) == 500 and 0.1 <= late.min() < 0.11 and 0.29 < late.max() <= 0.3
    assert (np.diff(late) >= 0).all()  # delivered in time order
    got.clear()
    clk.t = 10.0
    box.faults = BusFaults(delay_s=0.1, burst_every_s=4.0, burst_min_s=0.5, burst_max_s=1.5)
    for k in range(1200):  # 12 s at 100 payloads/s
        clk.advance(10.0 + k * 0.01)
        box("k", None, clk.t)
    clk.advance(30.0)
    assert len(got) == 1200 and box.pending == 0
    sent, due = np.array(got).T
    held = due - sent > 0.1 + 1e-9
    assert 100 < int(held.sum()) <= box.withheld < 500  # 2-3 stalls of 0.5-1.5 s in 12 s
    for start in (14.0, 18.0):  # each stall: everything held is delivered at the same instant
        in_stall = held & (sent >= start) & (sent < start + 2.0)
        assert len(set(np.round(due[in_stall], 9))) == 1 and 0.5 <= due[in_stall][0] - start <= 1.5


def test_faulty_inbox_delivers_one_instant_in_an_order_of_its_own():
    """Payloads due at one instant (a stall's end) are delivered in the order of (key, digest),
    whatever order they arrived in: a lockstep run does not fix the order of same-instant
    events across processes, and a bus's handling of a batch may depend on its order."""
    def run(order):
        clk, got = _Timers(), []
        box = FaultyInbox(lambda key, kind, r: got.append(key), lambda k, r: None, clk.call_later,
                          seed=3, now=lambda: clk.t)
        box.faults = BusFaults(delay_s=0.5)
        for key in order:
            box(key, None, None)
        clk.advance(1.0)
        return got
    keys = [f"flock/demo/state/{i}" for i in range(8)]
    first = run(keys)
    assert sorted(first) == sorted(keys)
    assert run(keys[::-1]) == first and run(keys[3:] + keys[:3]) == first


async def test_partition_blocks_the_other_group_on_a_real_bus():
    codec = Codec("alpha", DATUM.tag, 3)
    hub = MemoryHub()
    async with MemoryBus(hub, "alpha", 1, DATUM) as a, MemoryBus(hub, "alpha", None, DATUM) as gcs:
        a.set_faults(BusFaults(blocked=frozenset({2})))

        def state(i, seq):
            return AgentState(agent_id=i, seq=seq, t_s=100.0 + 0.05 * seq, pos_enu_m=(1.0, 2.0, 10.0),
                              lifecycle=Lifecycle.FLOCKING)

        for k in range(5):
            hub.put("flock/alpha/state/2", codec.encode(state(2, k)))
            hub.put("flock/alpha/state/3", codec.encode(state(3, k)))
        gcs.publish_command(Command(kind=CommandKind.HOLD, command_id=77))
        for _ in range(5):
            await asyncio.sleep(0)
        evs = a.poll_events()
        ids = [e.agent_id for e in evs if isinstance(e, AgentState)]
        assert ids == [3] * 5  # agent 2 is across the partition
        assert any(isinstance(e, Command) for e in evs)  # the ground station reaches both halves
        assert a._faulty.blocked == 5
        a.set_faults(BusFaults())  # heal
        hub.put("flock/alpha/state/2", codec.encode(state(2, 9)))
        for _ in range(5):
            await asyncio.sleep(0)
        assert [e.agent_id for e in a.poll_events() if isinstance(e, AgentState)] == [2]


# ---------------------------------------------------------------------- the report


def synthetic_trace(n=4, dur=60.0, dt=0.1, v=(0.5, 0.0), jitter_from=None, jitter_to=None, close=None,
                    fail=None, unlanded=()):
    """A flock migrating at ``v`` on a 3 m grid, landed at the end; ``jitter_*``: a burst of
    velocity dispersion; ``close``: (t, i, j) two vehicles 0.3 m apart at t; ``fail``: (t, i)."""
    t = np.arange(-5.0, dur + 5.0, dt)
    S = len(t)
    base = np.array([[3.0 * (k % 2), 3.0 * (k // 2), 10.0] for k in range(n)])
    vel = np.zeros((S, n, 3))
    vel[:, :, :2] = v
    rng = np.random.default_rng(0)
    if jitter_from is not None:
        sel = (t >= jitter_from) & (t < jitter_to)
        vel[sel, :, :2] += rng.normal(0.0, 0.6, (sel.sum(), n, 2))
    pos = base[None] + np.cumsum(vel * dt, axis=0)
    pos[:, :, 2] = 10.0
    if close is not None:
        tc, i, j = close
        k = int(np.argmin(np.abs(t - tc)))
        pos[k, j] = pos[k, i] + (0.3, 0.0, 0.0)
    armed = np.ones((S, n), bool)
    landed = np.full((S, n), 2)
    failed = np.zeros((S, n), bool)
    modes = [["OFFBOARD"] * n for _ in range(S)]
    if fail is not None:
        tf, i = fail
        failed[t >= tf, i] = True
    end = t > dur + 2.0
    landed[end] = 1
    armed[end] = False
    for i in unlanded:
        landed[end, i], armed[end, i] = 2, True
    return Trace(t, pos, vel, armed, landed, failed, modes)


def _plan(d, n=4):
    return parse_fault_plan(d, n)


def test_report_recovery_separation_landing(tmp_path):
    plan = _plan({"event": [{"t_flock": 20, "vehicles": "all", "api_loss": 0.3},
                            {"t_flock": 30, "vehicles": "all", "api_loss": 0.0}]})
    tr = synthetic_trace(jitter_from=20.0, jitter_to=34.0)
    rep = chaos_report(tr, plan, duration_s=60.0, radius_m=7.5)
    (f,) = rep["faults"]
    assert (f["fault"], f["onset_s"], f["clear_s"]) == ("api_loss", 20.0, 30.0)
    assert 3.8 <= f["recover_s"] <= 4.3  # the jitter lasts 4 s past the clearing
    assert f["worst_dispersion_m_s"] > 0.3
    assert rep["alignment"]["baseline"] == pytest.approx(1.0)
    assert rep["pairs_under_0_5_m"] == 0 and 0.5 < rep["min_separation_m"] <= 3.0  # the jitter moved them
    assert rep["must_hold"]["zero pairs under 0.5 m"] == "PASS"
    assert rep["must_hold"]["every surviving vehicle landed"] == "PASS"
    assert rep["must_hold"]["a restarted agent rejoins within 5 s"] == "n/a"
    assert rep["must_hold"]["a forged command changes nothing"] == "n/a"
    assert rep["must_hold"]["no non-finite or over-bound setpoint received"] == "n/a"
    write_report(tmp_path, rep)
    assert json.loads((tmp_path / "report.json").read_text())["ok"] is True
    assert "PASS: zero pairs under 0.5 m" in (tmp_path / "report.md").read_text()


def test_report_a_late_effect_counts_until_the_next_fault():
    """A dip 4 s after a permanent fault's onset (the flock reacting late) delays its recovery;
    a dip after the next fault's onset belongs to that fault."""
    plan = _plan({"event": [{"t_flock": 20, "vehicles": [2], "motor_failure": True},
                            {"t_flock": 40, "vehicles": [3], "motor_failure": True}]})
    rep = chaos_report(synthetic_trace(jitter_from=24.0, jitter_to=26.0), plan, duration_s=60.0, radius_m=7.5)
    first, second = rep["faults"]
    assert 5.8 <= first["recover_s"] <= 6.2 and second["recover_s"] == 0.0
    rep = chaos_report(synthetic_trace(jitter_from=38.5, jitter_to=99.0), plan, duration_s=60.0, radius_m=7.5)
    first, second = rep["faults"]
    assert first["recover_s"] is None and second["recover_s"] is None  # 1.5 s of health: too short


def test_episodes_per_vehicle_and_value():
    """GPS degraded on 1 and 4, lost on 4, back on 1: each vehicle's episode ends on its own."""
    plan = load_fault_plan(REPO / "configs" / "faults" / "gps.toml", 6)
    eps = [(e.label, e.targets, e.onset_s, e.clear_s) for e in fault_episodes(plan)]
    assert eps == [("gps=degraded", (4,), 20.0, 35.0), ("gps=degraded", (1,), 20.0, 50.0),
                   ("gps=lost", (4,), 35.0, None)]
    plan = load_fault_plan(REPO / "configs" / "faults" / "lossy.toml", 6)
    assert [(e.label, e.targets, e.clear_s) for e in fault_episodes(plan)] == [
        ("api_delay_s", None, 45.0), ("api_loss", None, 45.0),
        ("zenoh_delay_s", None, 45.0), ("zenoh_loss", None, 45.0)]


def test_report_never_recovered_is_none():
    plan = _plan({"agent_event": [{"t_flock": 20, "action": "partition", "groups": [[0, 1], [2, 3]]}]})
    rep = chaos_report(synthetic_trace(jitter_from=20.0, jitter_to=99.0), plan, duration_s=60.0, radius_m=7.5)
    (f,) = rep["faults"]
    assert f["fault"] == "partition" and f["clear_s"] is None and f["recover_s"] is None


def test_report_close_pair_and_unlanded_fail():
    rep = chaos_report(synthetic_trace(close=(30.0, 0, 3), unlanded=(2,)), _plan({}), duration_s=60.0, radius_m=7.5)
    assert rep["pairs_under_0_5_m"] == 1 and rep["close_pairs"] == [[0, 3]]
    assert rep["min_separation_m"] == pytest.approx(0.3, abs=1e-6)
    assert rep["must_hold"]["zero pairs under 0.5 m"] == "FAIL"
    assert rep["must_hold"]["every surviving vehicle landed"] == "FAIL"
    assert rep["landing"]["landed"] == [0, 1, 3] and not rep["ok"]


def test_report_a_failed_vehicle_is_not_a_survivor():
    plan = _plan({"event": [{"t_flock": 25, "vehicles": [2], "motor_failure": True}]})
    rep = chaos_report(synthetic_trace(fail=(25.0, 2), unlanded=(2,)), plan, duration_s=60.0, radius_m=7.5)
    assert rep["landing"]["motor_failed"] == [2] and rep["landing"]["survivors"] == [0, 1, 3]
    assert rep["must_hold"]["every surviving vehicle landed"] == "PASS"
    (f,) = rep["faults"]
    assert f["clear_s"] is None and f["recover_s"] == 0.0  # permanent: from its onset, never unhealthy


def test_report_setpoints_rejoin_and_counters(tmp_path):
    plan = _plan({"agent_event": [{"t_flock": 20, "agents": [1], "action": "kill"},
                                  {"t_flock": 30, "agents": [1], "action": "restart"}]})
    sp = [{"id": i, "received": 1000, "nonfinite": 0, "over_bound": 0, "max_h_m_s": 0.9,
           "max_gap_s": 0.06, "max_gap_offboard_s": 0.06, "gaps_over_0_5_s": 0} for i in range(4)]
    sp[1].update(max_gap_s=10.5, max_gap_offboard_s=10.5, gaps_over_0_5_s=1)
    (tmp_path / "agent_0_bus.jsonl").write_text(
        json.dumps({"agent": 0, "invalid": {"STATE": 7}, "rejected": {"auth": 3}}) + "\n"
        + json.dumps({"agent": 0, "invalid": {}, "rejected": {"auth": 2, "sequence": 1}}) + "\nnot json\n")
    life = [(5.0, 1, "FLOCKING"), (31.2, 1, "JOINING"), (33.1, 1, "FLOCKING")]
    rep = chaos_report(synthetic_trace(), plan, duration_s=60.0, radius_m=7.5, setpoint_stats=sp,
                       bus_counters=read_bus_counters(tmp_path), lifecycle_log=life, restarts=[(30.0, 1)])
    assert rep["setpoints"]["max_gap_s"] == 10.5 and rep["setpoints"]["per_vehicle"]["1"]["gaps_over_0_5_s"] == 1
    assert rep["must_hold"]["no non-finite or over-bound setpoint received"] == "PASS"
    assert rep["rejoins"] == [{"agent": 1, "restart_s": 30.0, "flocking_s": 33.1, "rejoin_s": 3.1}]
    assert rep["must_hold"]["a restarted agent rejoins within 5 s"] == "PASS"
    assert rep["bad_inputs"]["invalid"] == {"STATE": 7}
    assert rep["bad_inputs"]["rejected"] == {"auth": 5, "sequence": 1} and rep["bad_inputs"]["total"] == 13
    (f,) = rep["faults"]
    assert (f["fault"], f["targets"], f["onset_s"], f["clear_s"]) == ("kill", [1], 20.0, 30.0)
    sp[2]["nonfinite"] = 1
    slow = [(5.0, 1, "FLOCKING"), (36.0, 1, "FLOCKING")]
    rep = chaos_report(synthetic_trace(), plan, duration_s=60.0, radius_m=7.5, setpoint_stats=sp,
                       lifecycle_log=slow, restarts=[(30.0, 1)])
    assert rep["must_hold"]["no non-finite or over-bound setpoint received"] == "FAIL"
    assert rep["must_hold"]["a restarted agent rejoins within 5 s"] == "FAIL"


def test_report_forged_command():
    plan = _plan({"hostile": [{"t_flock": 20, "duration_s": 10}]})
    counters = {0: [{"agent": 0, "rejected": {"auth": 500}}]}
    tr = synthetic_trace()
    rep = chaos_report(tr, plan, duration_s=60.0, radius_m=7.5, bus_counters=counters)
    assert rep["must_hold"]["a forged command changes nothing"] == "PASS"
    k = int(np.searchsorted(tr.t_s, 24.0))
    for s in range(k, len(tr.t_s)):
        tr.modes[s][3] = "AUTO_LOITER"  # a forged HOLD obeyed
    rep = chaos_report(tr, plan, duration_s=60.0, radius_m=7.5, bus_counters=counters)
    assert rep["must_hold"]["a forged command changes nothing"] == "FAIL"
    assert rep["forged"][0]["vehicles_changed"][0]["vehicle"] == 3
    rep = chaos_report(synthetic_trace(), plan, duration_s=60.0, radius_m=7.5,
                       lifecycle_log=[(22.0, 2, "HOLDING")], bus_counters=counters)
    assert rep["must_hold"]["a forged command changes nothing"] == "FAIL"


async def test_agent_hooks_apply_the_fault_file_and_write_the_counters(tmp_path, caplog):
    """flockctl agent --bus-faults: the file applied (SIGHUP re-reads it), a bad file logged and
    ignored; at exit the bus's counters appended to RECORD_DIR/agent_<id>_bus.jsonl."""
    from flockctl.cli_fleet import _apply_bus_faults, _write_bus_counters

    hub = MemoryHub()
    path = tmp_path / "bus_faults_1.json"
    async with MemoryBus(hub, "alpha", 1, DATUM) as bus:
        path.write_text(json.dumps({"loss": 0.0, "delay_s": 0.0, "blocked": [2]}))
        _apply_bus_faults(bus, path)
        assert bus._faulty.faults.blocked == frozenset({2})
        path.write_text("{not json")
        _apply_bus_faults(bus, path)  # logged, the faults unchanged
        assert bus._faulty.faults.blocked == frozenset({2})
        assert "bus faults not applied" in caplog.text and str(path) in caplog.text
        hub.put("flock/alpha/cmd", b"\x00garbage")
        for _ in range(3):
            await asyncio.sleep(0)
        _write_bus_counters(bus, 1, str(tmp_path))
        _write_bus_counters(bus, 1, str(tmp_path))
    rows = read_bus_counters(tmp_path)[1]
    assert len(rows) == 2 and rows[0]["invalid"] == {"COMMAND": 1}


def test_report_from_run_recomputes_from_the_saved_inputs(tmp_path, monkeypatch):
    """report_from_run: the saved inputs and the recording's truth give the same report."""
    import flockctl.chaos as chaos

    tr = synthetic_trace(jitter_from=20.0, jitter_to=24.0)
    faults = tmp_path / "f.toml"
    faults.write_text("[[agent_event]]\nt_flock = 20.0\nagents = [1]\naction = \"restart\"\n")
    (tmp_path / "records").mkdir()
    life = [(float("nan"), 1, "IDLE"), (23.0, 1, "FLOCKING")]
    inputs = {"faults": str(faults), "vehicles": 4, "duration_s": 60.0, "radius_m": 7.5,
              "lifecycle_log": life, "restarts": [(20.0, 1)], "setpoint_stats": None,
              "hostile_sent": [], "flock_ids": [0, 1, 2, 3], "extra": {"seed": 0}}
    (tmp_path / "chaos_inputs.json").write_text(json.dumps(inputs))
    monkeypatch.setattr(chaos, "trace_from_recording", lambda path, t0=None: tr)
    rep = chaos.report_from_run(tmp_path)
    direct = chaos_report(tr, load_fault_plan(faults, 4), duration_s=60.0, radius_m=7.5,
                          lifecycle_log=life, restarts=[(20.0, 1)], flock_ids=(0, 1, 2, 3),
                          bus_counters={}, extra={"seed": 0})
    assert rep == direct and rep["rejoins"][0]["rejoin_s"] == 3.0

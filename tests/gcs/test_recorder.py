"""MCAP recording: every payload with its receive time, readable by mcap's own reader, after a
crash too; replay of a recording without ground truth (the agents' published positions)."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np

from flockctl.frames import Datum
from flockctl.gcs.recorder import RAW_ENCODING, Recorder, read_recording
from flockctl.gcs.replay import Recording, replay_outputs
from flockctl.errors import PayloadError
from flockctl.transport import AgentState, Codec, Lifecycle, MemoryBus, MemoryHub, StartEpoch, StateDigest

DATUM = Datum(47.397742, 8.545594, 488.0)


async def test_bus_tap_records_everything_with_receive_times(tmp_path):
    hub = MemoryHub()
    path = tmp_path / "r.mcap"
    rec = Recorder(path, "demo", DATUM, info={"source": "test"})
    observer = MemoryBus(hub, "demo", None, DATUM)
    observer.add_tap(rec.tap)
    async with rec, observer, MemoryBus(hub, "demo", 3, DATUM) as agent:
        t0 = time.time()
        observer.publish_start(StartEpoch(epoch_id=1, t0_unix_s=t0))  # sent: recorded too
        for k in range(20):
            agent.publish_state(AgentState(agent_id=3, seq=k, t_s=t0 + 0.05 * k,
                                           pos_enu_m=(1.0 * k, 2.0, 10.0), lifecycle=Lifecycle.FLOCKING))
            await asyncio.sleep(0.005)
        hub.put("flock/demo/state/3", b"garbage")
        await asyncio.sleep(0.2)
    meta, msgs = read_recording(path)
    msgs = list(msgs)
    assert meta["swarm"] == "demo" and meta["source"] == "test"
    raw = [m for m in msgs if m.topic == "flock/demo/state/3"]
    assert len(raw) == 21 and all(m.encoding == RAW_ENCODING for m in raw)
    assert raw[-1].data == b"garbage"  # invalid payloads are kept, byte for byte
    codec = Codec("demo", DATUM.tag, 3)
    st = codec.decode(raw[5].data)
    assert st.seq == 5 and raw[5].publish_time_ns == int(st.t_s * 1e9)
    assert all(a.log_time_ns <= b.log_time_ns for a, b in zip(raw, raw[1:]))
    assert abs(raw[0].log_time_ns * 1e-9 - t0) < 1.0
    assert [m.topic for m in msgs if m.topic == "flock/demo/epoch"]
    fixes = [json.loads(m.data) for m in msgs if m.topic == "/agents/3/fix"]
    # 20 states 0.05 s apart (their t_s): a fix every 0.2 s of the agent's clock
    assert len(fixes) == 5 and abs(fixes[0]["latitude"] - DATUM.lat_deg - 2.0 / 111_200) < 1e-6
    # the mcap library's own reader sees the same file (finished: summary and footer)
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        schemas = {s.name for s in reader.get_summary().schemas.values()}
        assert "foxglove.LocationFix" in schemas
        assert sum(1 for _ in reader.iter_messages()) == len(msgs)


async def test_the_bus_hands_the_recorder_its_decoded_state(tmp_path):
    """A received state reaches the tap decoded once, by the bus (the recorder does not decode it
    again); an invalid payload and a sent one come without a message."""
    hub = MemoryHub()
    taps = []
    observer = MemoryBus(hub, "demo", None, DATUM)
    observer.add_tap(lambda key, data, sent, msg: taps.append((key, data, sent, msg)))
    st = AgentState(agent_id=3, seq=7, t_s=time.time(), pos_enu_m=(1.1, 2.2, 10.3),
                    lifecycle=Lifecycle.FLOCKING, ref_enu_m=(1.0, 2.0, 10.0))
    async with observer, MemoryBus(hub, "demo", 3, DATUM) as agent:
        agent.publish_state(st)
        hub.put("flock/demo/state/3", b"garbage")
        observer.publish_start(StartEpoch(epoch_id=1, t0_unix_s=time.time()))
        for _ in range(100):
            if len(taps) == 3:
                break
            await asyncio.sleep(0.01)
    codec = Codec("demo", DATUM.tag, 3)
    received = [(key, data, msg) for key, data, sent, msg in taps if not sent]
    sent = [(key, msg) for key, _, sent, msg in taps if sent]
    assert len(received) == 2 and sent == [("flock/demo/epoch", None)]
    (k0, d0, m0), (k1, _, m1) = received
    assert k0 == "flock/demo/state/3" and m0 == codec.decode(d0)
    assert m0.seq == 7 and m0.pos_enu_m != st.pos_enu_m  # what the wire holds: float32
    assert (k1, m1) == ("flock/demo/state/3", None)


def test_a_decoded_tap_records_the_same_bytes_as_a_raw_one(tmp_path):
    """The recorder fed the bus's decoded messages writes the file it writes when it decodes the
    payloads itself, byte for byte (fixes, publish times, invalid payloads, digests); and an
    agent's fix is the JSON of the foxglove.LocationFix dict."""
    codec = Codec("demo", DATUM.tag, 3)
    rng = np.random.default_rng(5)
    t0 = 1_800_000_000.0
    items = [("flock/demo/epoch", codec.encode(StartEpoch(epoch_id=1, t0_unix_s=t0)))]
    for k in range(50):
        sts = [AgentState(agent_id=i, seq=k, t_s=t0 + 0.05 * k, lifecycle=Lifecycle.FLOCKING,
                          pos_enu_m=tuple(rng.normal(0.0, 80.0, 3).tolist()),
                          ref_enu_m=None if i % 2 else tuple(rng.normal(0.0, 80.0, 3).tolist()))
               for i in range(4)]
        items += [(f"flock/demo/state/{s.agent_id}", codec.encode(s)) for s in sts]
        items.append(("flock/demo/digest", codec.encode(StateDigest(seq=k, states=tuple(sts)))))
    items += [("flock/demo/state/1", b"garbage"), ("flock/demo/state/2", items[1][1])]  # wrong key
    files = []
    for how in ("raw", "decoded"):
        path = tmp_path / f"{how}.mcap"
        rec = Recorder(path, "demo", DATUM)
        for n, (key, data) in enumerate(items):
            t_ns = int((t0 + 0.001 * n) * 1e9)
            if how == "raw":
                rec._queue.append(("raw", key, data, t_ns))
            else:
                try:
                    msg = codec.decode(data)
                except PayloadError:
                    msg = None
                if key == "flock/demo/state/2" and msg.agent_id != 2:
                    msg = None  # what the bus makes of a state on another agent's key
                rec._queue.append(("decoded", key, (data, msg), t_ns))
        rec.close()
        files.append(path.read_bytes())
    assert files[0] == files[1]
    _, msgs = read_recording(tmp_path / "decoded.mcap")
    fixes = [m for m in msgs if m.topic == "/agents/0/fix"]
    assert len(fixes) == 13  # 50 states 0.05 s apart: one fix each 0.2 s of the agent's clock
    body = json.loads(fixes[0].data)
    assert fixes[0].data == json.dumps(body).encode()  # json.dumps of the same dict, key order too
    assert body["frame_id"] == "agent_0" and body["position_covariance"] == [0.0] * 9


def test_a_crash_loses_at_most_the_last_flush(tmp_path):
    """A recorder process killed with SIGKILL: the file reads up to the last complete record."""
    path = tmp_path / "crash.mcap"
    script = textwrap.dedent(f"""
        import asyncio, sys, time
        from flockctl.frames import Datum
        from flockctl.gcs.recorder import Recorder
        from flockctl.transport import AgentState, Codec
        d = Datum(47.397742, 8.545594, 488.0)
        c = Codec("demo", d.tag, 3)
        async def main():
            async with Recorder({str(path)!r}, "demo", d) as rec:
                k = 0
                while True:
                    k += 1
                    rec.tap("flock/demo/state/1", c.encode(AgentState(agent_id=1, seq=k, t_s=time.time(),
                                                                      pos_enu_m=(0.0, 0.0, 1.0))))
                    if k == 200:
                        print("ready", flush=True)
                    await asyncio.sleep(0.001)
        asyncio.run(main())
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
    finally:
        t_kill = time.time()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    meta, msgs = read_recording(path)
    raw = [m for m in msgs if m.topic == "flock/demo/state/1"]
    assert meta["swarm"] == "demo" and len(raw) >= 200
    seqs = [Codec("demo", DATUM.tag, 3).decode(m.data).seq for m in raw]
    assert seqs == list(range(1, len(seqs) + 1))  # nothing lost in the middle
    assert t_kill - raw[-1].log_time_ns * 1e-9 < 0.5  # the loss is the last fraction of a second


def test_replay_from_published_positions(tmp_path):
    """No ground truth: a rigid row translating at 1 m/s east -> gamma 1, no dispersion."""
    path = tmp_path / "field.mcap"
    rec = Recorder(path, "demo", DATUM)
    codec = Codec("demo", DATUM.tag, 3)
    t0 = 1_800_000_000.0
    rec._queue.append(("raw", "flock/demo/epoch", codec.encode(StartEpoch(epoch_id=1, t0_unix_s=t0)),
                       int((t0 - 1) * 1e9)))
    for k in range(int(40 / 0.05)):
        t = t0 + 0.05 * k
        for i in range(5):
            st = AgentState(agent_id=i, seq=k, t_s=t, pos_enu_m=(3.0 * i + 1.0 * (t - t0), 0.5 * i, 10.0),
                            lifecycle=Lifecycle.FLOCKING)
            rec._queue.append(("raw", f"flock/demo/state/{i}", codec.encode(st), int((t + 0.01) * 1e9)))
    rec.close()
    r = Recording(path)
    assert r.epoch.t0_unix_s == t0 and sorted(r.states) == list(range(5)) and not r.truth
    summary = replay_outputs(path, tmp_path / "out", plots=False)
    assert summary["extra"]["source"] == "agents' published positions"
    res = summary["results"]
    assert res["gamma_mean_after_30s"] > 0.999
    assert res["velocity_dispersion_after_30s_m_s"] < 1e-6
    assert abs(res["min_separation_m"] - np.hypot(3.0, 0.5)) < 1e-3
    assert (tmp_path / "out" / "metrics.csv").exists() and (tmp_path / "out" / "summary.json").exists()


def _field_recording(path, seconds=40.0):
    rec = Recorder(path, "demo", DATUM)
    codec = Codec("demo", DATUM.tag, 3)
    t0 = 1_800_000_000.0
    rec._queue.append(("raw", "flock/demo/epoch", codec.encode(StartEpoch(epoch_id=1, t0_unix_s=t0)),
                       int(t0 * 1e9)))
    for k in range(int(seconds / 0.05)):
        t = t0 + 0.05 * k
        for i in range(3):
            st = AgentState(agent_id=i, seq=k, t_s=t, pos_enu_m=(3.0 * i + (t - t0), 0.0, 10.0),
                            lifecycle=Lifecycle.FLOCKING)
            rec._queue.append(("raw", f"flock/demo/state/{i}", codec.encode(st), int((t + 0.01) * 1e9)))
    rec.close()
    return t0


async def test_replay_served_into_the_monitor_with_seek(tmp_path):
    import aiohttp

    from flockctl.gcs.monitor import Monitor, MonitorParams
    from flockctl.gcs.replay import Player
    from flockctl.gcs.server import WebServer
    from flockctl.gcs.station import GroundStation

    path = tmp_path / "f.mcap"
    _field_recording(path)
    monitor = Monitor(MonitorParams(swarm="demo"))
    player = Player(Recording(path), monitor, speed=10.0)
    station = GroundStation(None, monitor, own_pump=False)
    station.replay = player
    async with WebServer(station, "127.0.0.1", 0) as web, aiohttp.ClientSession() as http:
        base = f"http://127.0.0.1:{web.port}"
        async with http.post(base + "/api/replay", json={"seek_s": 20.0, "paused": True}) as r:
            st = await r.json()
        assert st["t_s"] == 20.0 and st["paused"] and st["duration_s"] >= 39.9
        async with http.get(base + "/api/state") as r:
            snap = await r.json()
        assert [a["id"] for a in snap["agents"]] == [0, 1, 2]
        assert abs(snap["agents"][0]["pos_enu_m"][0] - 20.0) < 0.1
        assert abs(snap["agents"][0]["speed_m_s"] - 1.0) < 0.01
        async with http.post(base + "/api/replay", json={"seek_s": 5.0}) as r:  # backwards
            assert (await r.json())["t_s"] == 5.0
        async with http.get(base + "/api/state") as r:
            assert abs((await r.json())["agents"][0]["pos_enu_m"][0] - 5.0) < 0.1
        async with http.post(base + "/api/command", json={"kind": "hold"}) as r:
            assert r.status == 400 and "replay" in (await r.json())["error"]
        async with http.post(base + "/api/replay", json={"speed": 1e6}) as r:
            assert r.status == 400
        task = asyncio.create_task(player.run())
        async with http.post(base + "/api/replay", json={"paused": False}) as r:
            pass
        await asyncio.sleep(0.6)
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)
        assert 8.0 <= player.status()["t_s"] <= 12.0  # 10x for ~0.6 s from 5 s


def test_replay_believes_only_epochs_the_ground_station_signed(tmp_path):
    """A recording of a secure swarm under attack holds the real, signed epoch and strangers'
    later ones (unsigned, wrongly signed, higher ids): replay takes the real one, counts the
    others as bad; without the key in the metadata (an open swarm) the highest id still wins."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

    from flockctl.security import Authenticator

    gcs, stranger = Ed25519PrivateKey.generate(), Ed25519PrivateKey.generate()
    pub = gcs.public_key().public_bytes(Encoding.Raw, PublicFormat.Raw).hex()
    codec = Codec("demo", DATUM.tag, 3)
    t0 = 1_800_000_000.0
    real = Authenticator(gcs_private=gcs, required=False).seal(
        codec.encode(StartEpoch(epoch_id=7, t0_unix_s=t0)))
    forged = [codec.encode(StartEpoch(epoch_id=343, t0_unix_s=t0 + 20.0)),  # unsigned
              Authenticator(gcs_private=stranger, required=False).seal(
                  codec.encode(StartEpoch(epoch_id=0xFFFFFFFF, t0_unix_s=t0 + 25.0))),
              real[:-20] + bytes([real[-20] ^ 1]) + real[-19:]]  # the real one, one bit of its tag flipped
    for name, info in (("secure", {"gcs_public_key": pub}), ("open", {})):
        path = tmp_path / f"{name}.mcap"
        rec = Recorder(path, "demo", DATUM, info=info)
        rec._queue.append(("raw", "flock/demo/epoch", real, int(t0 * 1e9)))
        for k, data in enumerate(forged):
            rec._queue.append(("raw", "flock/demo/epoch", data, int((t0 + 20.0 + k) * 1e9)))
        st = AgentState(agent_id=1, seq=1, t_s=t0 + 1, pos_enu_m=(0.0, 0.0, 10.0),
                        lifecycle=Lifecycle.FLOCKING)
        rec._queue.append(("raw", "flock/demo/state/1", codec.encode(st), int((t0 + 1) * 1e9)))
        rec.close()
        r = Recording(path)
        if name == "secure":
            assert r.epoch.epoch_id == 7 and r.epoch.t0_unix_s == t0
            assert r.forged_epochs == 3
            assert sum(1 for _, e in r.events if e == ("bad", "EPOCH")) >= 3
        else:
            assert r.epoch.epoch_id == 0xFFFFFFFF and r.forged_epochs == 0


async def test_the_timeline_of_a_recording_is_the_live_one(tmp_path):
    """A ground station's commands, an agent's lifecycle change and the alert it raises, and a
    run's note: the live monitor's timeline, then a replay's, mark the same things."""
    from flockctl.gcs.monitor import Monitor, MonitorParams
    from flockctl.gcs.replay import Player
    from flockctl.gcs.station import GroundStation
    from flockctl.transport import CommandKind

    hub = MemoryHub()
    path = tmp_path / "r.mcap"
    rec = Recorder(path, "demo", DATUM)
    observer = MemoryBus(hub, "demo", None, DATUM)
    observer.add_tap(rec.tap)
    live = Monitor(MonitorParams(swarm="demo"))
    async with rec, observer, MemoryBus(hub, "demo", 1, DATUM) as agent:
        station = GroundStation(observer, live, recorder=rec)
        async with station:
            t0 = time.time()
            for k in range(30):
                life = Lifecycle.FLOCKING if k < 20 else Lifecycle.HOLD  # HOLD uncommanded at 20
                agent.publish_state(AgentState(agent_id=1, seq=k, t_s=t0 + 0.05 * k,
                                               pos_enu_m=(0.05 * k, 0.0, 10.0), lifecycle=life))
                if k == 5:
                    station.command(CommandKind.GOTO, goal=(30.0, 20.0))
                if k == 10:
                    station.command(CommandKind.MIGRATE, targets=[1], velocity=(0.0, 0.0))
                if k == 25:
                    live.mark(time.time(), "run", "agent 2 killed with signal 9")
                    rec.log_event("agent 2 killed with signal 9", name="swarm")
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.3)
    said = [(m["kind"], m["text"]) for m in live.timeline_since(0)]
    assert said == [("command", "GOTO [30.0, 20.0] -> all"), ("command", "STATION -> agents 1"),
                    ("lifecycle", "agent 1 FLOCKING -> HOLD"),
                    ("alert", "agent 1 entered HOLD without an operator command"),
                    ("run", "agent 2 killed with signal 9")], said
    replayed = Monitor(MonitorParams(swarm="demo"))
    player = Player(Recording(path), replayed)
    player.seek(player.t_end - player.t_start)
    again = [(m["kind"], m["text"]) for m in replayed.timeline_since(0)]
    assert again == said
    t_live = [m["t_unix_s"] for m in live.timeline_since(0)]
    t_again = [m["t_unix_s"] for m in replayed.timeline_since(0)]
    assert all(abs(a - b) < 0.1 for a, b in zip(t_live, t_again)), (t_live, t_again)

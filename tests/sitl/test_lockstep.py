"""Lockstep (flockctl/sitl/lockstep.py): the virtual clock, the in-process datagrams, and whole
runs that are the same run twice for a seed."""

from __future__ import annotations

import asyncio
import hashlib
import signal
import subprocess
import sys

import pytest

from flockctl.errors import ConfigError
from flockctl.sitl import lockstep
from flockctl.sitl.lockstep import T0_UNIX_S, LockstepLoop, LockstepSwarm, VirtualClock
from flockctl.swarm import SwarmOptions, make_swarm, run_flight, run_swarm

pytestmark = pytest.mark.timeout(300)


class Sink(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.got: list[tuple[bytes, tuple]] = []
        self.lost = False

    def datagram_received(self, data, addr) -> None:
        self.got.append((data, addr))

    def connection_lost(self, exc) -> None:
        self.lost = True


def test_the_clock_jumps_to_the_next_timer_and_a_wait_below_its_tick_still_ends():
    async def main():
        loop = asyncio.get_running_loop()
        clock = VirtualClock()
        assert clock.monotonic() == 0.0 and clock.time() == T0_UNIX_S
        await asyncio.sleep(3600.0)  # an hour of virtual time, no wall time spent waiting
        assert loop.time() == pytest.approx(3600.0)
        t = loop.time()
        await asyncio.sleep(1e-16)  # below the clock's 1 us tick: must not spin at one instant
        assert loop.time() > t
        async with asyncio.timeout(5.0):  # timeouts are on the same clock
            await asyncio.sleep(4.0)
        with pytest.raises(TimeoutError):
            async with asyncio.timeout(5.0):
                await asyncio.sleep(6.0)
        return clock.time()

    assert lockstep.run(main()) == pytest.approx(T0_UNIX_S + 3600.0 + 4.0 + 5.0, abs=1e-3)


def test_datagrams_arrive_in_order_from_the_senders_port_and_connected_ends_hear_their_peer():
    async def main():
        loop = asyncio.get_running_loop()
        a, pa = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", 0))
        port_a = a.get_extra_info("sockname")[1]
        b, pb = await loop.create_datagram_endpoint(Sink, remote_addr=("127.0.0.1", port_a))
        c, _ = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", 0))
        port_b = b.get_extra_info("sockname")[1]
        for k in range(5):
            b.sendto(b"%d" % k)
        c.sendto(b"from c", ("127.0.0.1", port_b))  # b is connected to a: c is not heard
        a.sendto(b"reply", ("127.0.0.1", port_b))
        a.sendto(b"nobody", ("127.0.0.1", 9))  # nothing bound there: dropped, as UDP
        await asyncio.sleep(0)
        await asyncio.sleep(0)
        assert [d for d, _ in pa.got] == [b"0", b"1", b"2", b"3", b"4"]
        assert {addr for _, addr in pa.got} == {("127.0.0.1", port_b)}
        assert [d for d, _ in pb.got] == [b"reply"]
        assert loop.datagram_net.dropped == 1
        with pytest.raises(OSError):  # one port, one endpoint
            await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", port_a))
        a.close()
        b.sendto(b"after close")
        await asyncio.sleep(0)
        assert pa.lost and len(pa.got) == 5
        c.close()
        b.close()

    lockstep.run(main())


def test_a_lockstep_swarm_refuses_what_it_cannot_fly():
    async def make(**kw):
        return LockstepSwarm(SwarmOptions(vehicles=2, lockstep=True, **kw))

    for kw, word in (({"autopilot": "px4"}, "px4"), ({"monitor": "8470"}, "monitor"),
                     ({"link": "mavsdk"}, "MAVSDK")):
        with pytest.raises(ConfigError, match=word):
            lockstep.run(make(**kw))
    with pytest.raises(RuntimeError, match="LockstepLoop"):  # asyncio's own loop: refused
        asyncio.run(make())


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_same_seed_flies_the_same_run_byte_for_byte(tmp_path):
    """Two lockstep runs of one seed (agent kill and restart included): identical trajectory and
    metrics files; another seed: another run."""
    faults = tmp_path / "faults.toml"
    faults.write_text('[[agent_event]]\nt_flock = 4.0\nagents = [1]\naction = "kill"\n'
                      '[[agent_event]]\nt_flock = 7.0\nagents = [1]\naction = "restart"\n')
    digests = []
    for k, seed in enumerate((3, 3, 4)):
        out = tmp_path / f"run{k}"
        opts = SwarmOptions(vehicles=3, duration_s=15.0, out_dir=out, plots=False, seed=seed,
                            faults=str(faults), lockstep=True)
        summary = run_flight(opts, run_swarm(opts))
        assert summary["extra"]["agent_exit_codes"]["1"] == [-signal.SIGKILL, 0], summary["extra"]
        digests.append((_digest(out / "trajectory.npz"), _digest(out / "metrics.csv")))
    assert digests[0] == digests[1]
    assert digests[2][0] != digests[0][0] and digests[2][1] != digests[0][1]


def test_late_jittered_and_stalled_states_fly_the_same_run_in_two_processes(tmp_path):
    """Every state late, jittered and stalled (a burst), in two processes whose string hashing
    differs (PYTHONHASHSEED: what orders same-instant events differently from one process to
    the next): byte-identical outputs. The faults reach the agents whole (jitter and stalls
    too, not only the delay)."""
    import json
    import os

    faults = tmp_path / "faults.toml"
    faults.write_text('[[agent_event]]\nt_flock = 0.0\nagents = "all"\naction = "zenoh"\n'
                      "zenoh_delay_s = 0.1\nzenoh_jitter_s = 0.2\nzenoh_burst_every_s = 4.0\n"
                      "zenoh_burst_min_s = 0.5\nzenoh_burst_max_s = 1.5\n")
    digests = []
    for hash_seed in ("1", "2"):
        out = tmp_path / f"run{hash_seed}"
        proc = subprocess.run([sys.executable, "-m", "flockctl", "swarm", "--lockstep", "--vehicles", "8",
                               "--duration", "6", "--no-plots", "--no-record", "--faults", str(faults), "--out", str(out)],
                              capture_output=True, text=True, timeout=240, check=False,
                              env={**os.environ, "PYTHONHASHSEED": hash_seed})
        assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]
        applied = json.loads((out / "state" / "bus_faults_0.json").read_text())
        assert applied["jitter_s"] == 0.2 and applied["burst_every_s"] == 4.0 and applied["delay_s"] == 0.1
        digests.append((_digest(out / "trajectory.npz"), _digest(out / "metrics.csv")))
    assert digests[0] == digests[1]


def test_agent_logs_are_theirs_and_stamped_on_the_virtual_clock(tmp_path):
    opts = SwarmOptions(vehicles=2, duration_s=5.0, out_dir=tmp_path, plots=False, lockstep=True)

    async def main():
        async with make_swarm(opts) as sw:
            assert await sw.start()
            await sw.fly(2.0)
            assert await sw.land()
            return sw

    sw = run_flight(opts, main())
    import json

    for i in range(2):
        lines = [json.loads(x) for x in (tmp_path / "logs" / f"agent_{i}.jsonl").read_text().splitlines()]
        assert all(T0_UNIX_S <= e["t"] <= sw.clock.time() + 1.0 for e in lines)
        mine = [e["msg"] for e in lines if e["msg"].startswith("agent ")]
        assert mine and all(m.startswith(f"agent {i}") for m in mine), mine[:5]
    assert isinstance(sw, LockstepSwarm)


def test_the_cli_flies_a_lockstep_run(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "flockctl", "swarm", "--lockstep", "--vehicles", "2",
                           "--duration", "5", "--no-plots", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=240, check=False)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-2000:]
    assert proc.stdout.splitlines()[0] == "hosting: lockstep, one virtual clock"
    assert "result: OK" in proc.stdout
    assert (tmp_path / "trajectory.npz").exists() and (tmp_path / "recording.mcap").exists()


def test_the_loop_class_is_what_run_uses():
    async def main():
        return type(asyncio.get_running_loop())

    assert lockstep.run(main()) is LockstepLoop

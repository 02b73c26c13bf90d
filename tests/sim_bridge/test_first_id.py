"""Several bridges, one swarm: ``--first-id`` gives each bridge a range of the swarm's vehicle
ids (sysids, ports, ground-truth ids, spawn points), over real UDP on loopback."""

from __future__ import annotations

import asyncio
import json
import socket

import numpy as np
import pytest
from sbtools import M

from sim_bridge import BridgeConfig, BridgeProcess, ConfigError, spawn_positions_enu

pytestmark = pytest.mark.timeout(120)


def truth_snapshot(control_port: int) -> dict:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(3.0)
    try:
        s.sendto(json.dumps({"cmd": "truth"}).encode(), ("127.0.0.1", control_port))
        return json.loads(s.recv(65536))
    finally:
        s.close()


async def test_two_bridges_serve_one_swarm_of_four(ports, raw_client_factory):
    base = ports(4)
    common = ["--vehicles", "2", "--swarm-vehicles", "4", "--base-port", str(base),
              "--gcs-port", "0", "--api-bind-base", "0", "--spawn", "random", "--seed", "3"]
    async with BridgeProcess(common + ["--first-id", "0"]) as a, \
            BridgeProcess(common + ["--first-id", "2"]) as b:
        assert a.ready["first_id"] == 0 and b.ready["first_id"] == 2
        assert a.ready["api_remote"] == [base, base + 1] and b.ready["api_remote"] == [base + 2, base + 3]
        # vehicle g of the swarm talks on base + g with sysid g + 1, whichever bridge hosts it
        for g in range(4):
            cl = raw_client_factory(base + g)
            hb = await cl.heartbeat_of(g + 1, timeout_s=10)
            assert hb.get_srcSystem() == g + 1
            cl.send(M.MAVLink_param_request_read_message(g + 1, 1, b"MAV_SYS_ID", -1))
            pv = (await cl.wait_type("PARAM_VALUE")).param_value  # an INT32 in a float's bytes (PX4)
            assert int(np.array(pv, dtype=np.float32).view(np.int32)) == g + 1
        # ground truth: the swarm's ids and the spawn points of one bridge of four
        want = spawn_positions_enu(BridgeConfig(vehicles=4, spawn="random", seed=3))
        for proc, ids in ((a, [0, 1]), (b, [2, 3])):
            snap = await asyncio.to_thread(truth_snapshot, proc.ready["truth"]["control"])
            got = {v["id"]: v for v in snap["truth"]}
            assert sorted(got) == ids and [got[i]["sysid"] for i in ids] == [i + 1 for i in ids]
            for i in ids:
                np.testing.assert_allclose(got[i]["pos_enu_m"][:2], want[i, :2], atol=0.3)


@pytest.mark.parametrize("spawn", ["grid", "random"])
def test_split_spawn_layout_is_the_single_bridge_one(spawn):
    whole = spawn_positions_enu(BridgeConfig(vehicles=7, spawn=spawn, seed=5))
    parts = [spawn_positions_enu(BridgeConfig(vehicles=n, first_id=k, swarm_vehicles=7, spawn=spawn, seed=5))
             for k, n in ((0, 3), (3, 4))]
    np.testing.assert_array_equal(np.concatenate(parts), whole)


@pytest.mark.parametrize("kw,key", [
    (dict(vehicles=10, first_id=250), "first_id"),
    (dict(vehicles=2, first_id=-1), "first_id"),
    (dict(vehicles=2, first_id=3, swarm_vehicles=4), "swarm_vehicles"),
    (dict(vehicles=2, first_id=1, base_port=65534), "base_port"),
])
def test_first_id_validation_names_the_key(kw, key):
    with pytest.raises(ConfigError) as exc:
        BridgeConfig(**kw)
    assert str(exc.value).startswith(key)

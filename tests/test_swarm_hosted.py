"""Several agents hosted in one process (``flockctl agent --id A --mavlink U --id B ...``,
``flockctl swarm --agents-per-process K``): each its own autopilot link over real MAVLink/UDP and
its own Zenoh session, in one event loop; the SITL swarm's way to fly more vehicles on few cores."""

import asyncio
import json

import pytest

from flockctl.cli import main
from flockctl.swarm import Swarm, SwarmOptions, run_swarm
from flockctl.swarm_events import load_fault_plan

pytestmark = pytest.mark.timeout(240)


@pytest.mark.realtime
def test_hosted_agents_fly_and_land(tmp_path):
    opts = SwarmOptions(vehicles=4, agents_per_process=3, duration_s=15.0, out_dir=tmp_path,
                        plots=False, record=False)
    summary = asyncio.run(run_swarm(opts))
    x = summary["extra"]
    assert summary["ok"], x
    assert x["all_landed"] and summary["results"]["min_separation_m"] >= 0.5
    assert x["agent_exit_codes"] == {str(i): [0] for i in range(4)}
    # two processes: agents 0-2 in one, agent 3 alone (a lone agent's command line as ever)
    assert sorted(p.name for p in (tmp_path / "logs").iterdir()) == ["agent_3.jsonl",
                                                                       "agents_0-2.jsonl"]
    lines = [json.loads(s) for s in (tmp_path / "logs" / "agents_0-2.jsonl").read_text().splitlines()]
    msgs = [e["msg"] for e in lines]
    assert any(m.startswith("hosting 3 agents: 0, 1, 2") for m in msgs)
    for i in range(3):  # each hosted agent ran its own lifecycle to the end
        assert any(m.startswith(f"agent {i}: ") and "READY -> FLOCKING" in m for m in msgs), i
        assert any(m == f"agent {i}: exit LANDED" for m in msgs), i
    assert not any("agent 3: " in m for m in msgs)
    assert len(list((tmp_path / "records").glob("agent_*.csv"))) == 4  # a record each


def test_fault_targets_get_a_process_of_their_own(tmp_path):
    faults = tmp_path / "f.toml"
    faults.write_text('[[agent_event]]\nt_flock = 5.0\nagents = [2]\naction = "kill"\n'
                      '[[agent_event]]\nt_flock = 6.0\nagents = [6]\naction = "land"\n'
                      '[[agent_event]]\nt_flock = 7.0\naction = "partition"\n'
                      'groups = [[4], [5]]\n')
    sw = Swarm(SwarmOptions(vehicles=8, agents_per_process=3, faults=str(faults), out_dir=tmp_path))
    sw.plan = load_fault_plan(str(faults), sw.n)
    # a kill is SIGKILL to its process, a partition SIGHUP: alone; a land is a bus command
    assert sw.host_groups() == [(2,), (4,), (5,), (0, 1, 3), (6, 7)]
    sw.opts = SwarmOptions(vehicles=8, agents_per_process=1, out_dir=tmp_path)
    assert sw.host_groups() == [(i,) for i in range(8)]
    with pytest.raises(ValueError):
        SwarmOptions(vehicles=2, agents_per_process=0)


@pytest.mark.parametrize("argv, key", [
    (["--id", "1", "--id", "2", "--mavlink", "udpin:127.0.0.1:14540"], "--mavlink"),
    (["--id", "1", "--id", "1", "--mavlink", "udpin:127.0.0.1:1", "--mavlink", "udpin:127.0.0.1:2"],
     "--id"),
    (["--id", "1", "--id", "2", "--mavlink", "udpin:127.0.0.1:1", "--mavlink", "udpin:127.0.0.1:1"],
     "--mavlink"),
    (["--id", "70000"], "--id"),
    (["--id", "1", "--id", "2", "--mavlink", "udpin:127.0.0.1:1", "--mavlink", "udpin:127.0.0.1:2",
      "--bus-faults", "f.json"], "--bus-faults"),
])
def test_hosting_command_line_checked(argv, key, capsys):
    assert main(["agent", *argv]) == 2  # a configuration error, before any link or bus opens
    assert f"key '{key}'" in capsys.readouterr().err

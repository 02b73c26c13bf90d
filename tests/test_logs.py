"""Structured (JSON lines) logging used by the CLIs (`--log-format json`)."""

from __future__ import annotations

import json
import logging
import signal
import subprocess
import sys

import numpy as np
import pytest

from flockctl.logs import JsonLinesFormatter


def test_json_lines_carry_message_extra_fields_and_traceback():
    fmt = JsonLinesFormatter()
    rec = logging.LogRecord("flockctl.agent.runner", logging.WARNING, __file__, 1,
                            "agent %d: safety %s", (3, "hold"), None)
    rec.agent_id = 3
    rec.pos_enu_m = np.array([1.0, np.nan])
    out = json.loads(fmt.format(rec))
    assert out["msg"] == "agent 3: safety hold" and out["level"] == "WARNING"
    assert out["logger"] == "flockctl.agent.runner" and out["agent_id"] == 3
    assert out["pos_enu_m"] == [1.0, "nan"]  # valid JSON: no bare NaN
    try:
        raise ValueError("boom")
    except ValueError:
        import sys as _s
        rec = logging.LogRecord("x", logging.ERROR, __file__, 1, "fault", (), _s.exc_info())
    out = json.loads(fmt.format(rec))
    assert "ValueError: boom" in out["exc"] and "\n" not in fmt.format(rec)


@pytest.mark.realtime  # a real agent process, its connect timeout and a signal
def test_agent_cli_json_logs_and_clean_stop_on_signal(tmp_path):
    """`flockctl --log-format json agent` waiting for its vehicle: SIGTERM stops it with exit
    130 and a log line, no traceback; every stderr line is a JSON object."""
    from flockctl.ports import free_tcp_port, free_udp_ports

    udp, tcp = free_udp_ports(1), free_tcp_port()
    p = subprocess.Popen([sys.executable, "-m", "flockctl", "-v", "--log-format", "json", "agent",
                          "--id", "0", "--mavlink", f"udpin:127.0.0.1:{udp}", "--no-multicast",
                          "--zenoh-mode", "peer", "--zenoh-listen", f"tcp/127.0.0.1:{tcp}",
                          "--state-dir", str(tmp_path)],
                         stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    try:
        # until the bus is open (the agent is then waiting for its link); other lines may come
        # first (the memory monitor's, on a busy host), each a JSON object. The agent's own
        # connect timeout bounds the wait: it exits, and readline returns "".
        before = []
        while not (line := p.stderr.readline()) or not json.loads(line)["msg"].startswith("bus open"):
            assert line and len(before) < 50, before
            before.append(json.loads(line))
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, err
    assert "Traceback" not in err, err
    entries = [json.loads(ln) for ln in err.splitlines() if ln.strip()]
    assert any("stopped by signal" in e["msg"] for e in entries), entries

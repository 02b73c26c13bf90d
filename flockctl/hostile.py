"""A hostile node for chaos runs (``[[hostile]]`` in a ``flockctl swarm --faults`` file).

A plain Zenoh client of the swarm's router, holding no keys, that for ``duration_s`` sends at
``rate_hz`` rounds a second one payload of each of its attacks:

- ``garbage``: random bytes on state, p(0), command and epoch keys;
- ``nan``: a well-formed state whose position is NaN (the encoder refuses NaN, so the floats are
  patched in after encoding), for the impersonated id and for a stranger's id;
- ``impersonate``: states under a real agent's id (``impersonate``) with a far-ahead sequence
  number, 0.3 m from agent ``near`` (whose last position the runner's bus saw);
- ``forged_command``: unsigned KILL, HOLD and LAND to every agent;
- ``wrong_key``: the same commands, and a state, sealed with keys of its own (an Ed25519 key
  that is not the ground station's, a swarm key that is not the swarm's);
- ``forged_epoch``: a later start epoch (t0 = now), unsigned and wrongly signed.

On a swarm with security on (``flockctl swarm --secure``) all of it must change nothing; without
security an unsigned KILL is obeyed - the chaos report's "a forged command changes nothing" then
fails, as it should. Owned by the runner (a task of ``Swarm``); it has its own Zenoh session.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import random
import struct
import time
from collections.abc import Callable

from flockctl.swarm_events import HostileSpec
from flockctl.transport import AgentState, Codec, Command, CommandKind, Lifecycle, StartEpoch

log = logging.getLogger(__name__)

__all__ = ["run_hostile", "nan_state"]

STRANGER_ID = 9000  # an id no agent of a test swarm has


def nan_state(codec: Codec, agent_id: int, seq: int) -> bytes:
    """A well-formed 3D state of ``agent_id`` whose position reads NaN (no reference)."""
    data = codec.encode(AgentState(agent_id=agent_id, seq=seq, t_s=time.time(),
                                   pos_enu_m=(0.0, 0.0, 10.0), lifecycle=Lifecycle.FLOCKING))
    return data[:-12] + struct.pack("<3f", math.nan, math.nan, math.nan)


def _wrong_keys():
    import os

    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from flockctl.security.auth import Authenticator

    return Authenticator(swarm_key=os.urandom(32), gcs_private=Ed25519PrivateKey.generate(),
                         required=False)


async def run_hostile(spec: HostileSpec, endpoint: str, swarm: str, datum_tag: int,
                      near_pos: Callable[[], tuple[float, ...] | None], seed: int = 0) -> dict[str, int]:
    """Run one hostile node until ``spec.duration_s`` has passed; returns payloads sent per attack."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    codec = Codec(swarm, datum_tag, 3)
    wrong = _wrong_keys() if "wrong_key" in spec.attacks else None
    rng = random.Random(seed)
    sent = {a: 0 for a in spec.attacks}
    base = f"flock/{swarm}"
    session = await asyncio.to_thread(zenoh.open, conf)
    log.warning("hostile node up (%s): %s", endpoint, ", ".join(spec.attacks))
    end = time.monotonic() + spec.duration_s
    k = 0
    try:
        while time.monotonic() < end:
            k += 1
            out: list[tuple[str, str, bytes]] = []
            if "garbage" in spec.attacks:
                for key in (f"state/{spec.impersonate}", f"state/{rng.randrange(1, 60000)}",
                            f"init/{spec.near}", "cmd", "epoch"):
                    out.append(("garbage", f"{base}/{key}", rng.randbytes(rng.randrange(1, 120))))
            if "nan" in spec.attacks:
                out.append(("nan", f"{base}/state/{spec.impersonate}",
                            nan_state(codec, spec.impersonate, 0x7FFF0000 + k)))
                out.append(("nan", f"{base}/state/{STRANGER_ID}", nan_state(codec, STRANGER_ID, k)))
            fake = None
            pos = near_pos()
            if pos is not None:
                p = (float(pos[0]) + 0.3, float(pos[1]), float(pos[2]) if len(pos) > 2 else 10.0)
                fake = codec.encode(AgentState(agent_id=spec.impersonate, seq=0x7FFF0000 + k,
                                               t_s=time.time(), pos_enu_m=p,
                                               lifecycle=Lifecycle.FLOCKING, ref_enu_m=p))
                if "impersonate" in spec.attacks:
                    out.append(("impersonate", f"{base}/state/{spec.impersonate}", fake))
            cmds = [codec.encode(Command(kind=kind, command_id=rng.randrange(1, 1 << 31)))
                    for kind in (CommandKind.KILL, CommandKind.HOLD, CommandKind.LAND)]
            epoch = codec.encode(StartEpoch(epoch_id=100 + k, t0_unix_s=time.time()))
            if "forged_command" in spec.attacks:
                out += [("forged_command", f"{base}/cmd", c) for c in cmds]
            if "forged_epoch" in spec.attacks:
                out.append(("forged_epoch", f"{base}/epoch", epoch))
            if wrong is not None:
                out += [("wrong_key", f"{base}/cmd", wrong.seal(c)) for c in cmds]
                if "forged_epoch" in spec.attacks:
                    out.append(("wrong_key", f"{base}/epoch", wrong.seal(epoch)))
                if fake is not None:
                    out.append(("wrong_key", f"{base}/state/{spec.impersonate}", wrong.seal(fake)))
            for attack, key, data in out:
                try:
                    session.put(key, data)
                    sent[attack] += 1
                except Exception as exc:  # noqa: BLE001 - a hostile node never stops the run
                    log.debug("hostile put failed: %s", exc)
            await asyncio.sleep(1.0 / spec.rate_hz)
    finally:
        await asyncio.to_thread(session.close)
    log.warning("hostile node done: sent %s", sent)
    return sent

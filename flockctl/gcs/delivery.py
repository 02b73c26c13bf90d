"""Commands delivered: sent, and sent again until every target has acknowledged.

A command is a reliable put, but reliable only hop by hop: a router restarting, a radio link
dropping for a second or a flood crowding the receive path can lose it, and before this the
ground station sent each command three times, 0.2 s apart, and hoped. Each agent's bus now
answers every command addressed to it with a :class:`~flockctl.transport.CommandAck` (the new
command, and each later transmission of it: not a peer's repeat or a replay), and
:func:`deliver` re-sends every ``period_s`` until each target has answered or ``timeout_s`` has
passed. The same for the three senders: the ground station (page and API), ``flockctl gcs
<command>`` and the SITL swarm runner.

Who must answer: the target of a targeted command; for one to all, the agents ``expected()``
names when each round is checked (the live agents the sender knows), so an agent that left is
not waited for, and one that joined is.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable, Iterable, Sequence

from flockctl.transport import Command

__all__ = ["ACK_WAIT_S", "MIN_SENDS", "RESEND_PERIOD_S", "deliver", "missing"]

log = logging.getLogger(__name__)

#: Sent again this often while a target has not acknowledged.
RESEND_PERIOD_S = 0.2
#: A command to all is sent at least this many times (agents the sender has not heard yet).
MIN_SENDS = 3
#: Given up after this long (each missing target is logged).
ACK_WAIT_S = 10.0


def missing(bus, command: Command, expected: Callable[[], Iterable[int]]) -> set[int]:
    """The targets of ``command`` that have not acknowledged it on ``bus``."""
    want = {command.target} if command.target is not None else set(expected())
    return want - bus.acked_by(command.command_id)


async def deliver(bus, commands: Sequence[Command], expected: Callable[[], Iterable[int]], *,
                  period_s: float = RESEND_PERIOD_S, timeout_s: float = ACK_WAIT_S,
                  min_sends: int = MIN_SENDS, on_send: Callable[[Command], None] | None = None,
                  sent: bool = False) -> dict[int, set[int]]:
    """Publish ``commands`` on ``bus`` now and again every ``period_s`` until every target has
    acknowledged each (a command to all: at least ``min_sends`` times), or ``timeout_s``.
    ``sent``: the caller has just published them (the first round is not sent again).

    Returns, per command id, the targets that never acknowledged (empty: delivered). A bus
    that closes meanwhile ends the delivery (what was not acknowledged is returned)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    sends = 1 if sent else 0
    pending = [] if sent else list(commands)
    while True:
        for c in pending:
            try:
                bus.publish_command(c)
            except Exception as exc:  # noqa: BLE001 - the bus closed under us
                log.warning("command %d not sent: %s", c.command_id, exc)
                return {c.command_id: missing(bus, c, expected) for c in commands}
            if on_send is not None:
                on_send(c)
        if pending:
            sends += 1
        await asyncio.sleep(period_s)
        pending = [c for c in commands
                   if missing(bus, c, expected) or (c.target is None and sends < min_sends)]
        if not pending or loop.time() >= end:
            break
    out = {c.command_id: missing(bus, c, expected) for c in commands}
    for cid, who in out.items():
        if who:
            log.warning("command %d: no acknowledgement from agent(s) %s after %d sends in %.0f s",
                        cid, sorted(who), sends, timeout_s)
    return out

"""pymavlink adapter specifics against sim_bridge: udpout, serial (a pty relayed to UDP), signing,
and SET_MESSAGE_INTERVAL actually lowering the vehicle's output."""

from __future__ import annotations

import asyncio
import os

import pytest
from test_contract import FAST_PX4, LINK_OPTS, free_udp_ports

from flockctl.autopilot import FlightMode, open_link
from flockctl.errors import LinkError
from sim_bridge.bridge import SimBridge
from sim_bridge.config import BridgeConfig

pytestmark = [pytest.mark.timeout(60), pytest.mark.lockstep]


def _cfg(base: int, **kw) -> BridgeConfig:
    return BridgeConfig(
        vehicles=1, base_port=base, api_bind_base=0, gcs_port=0, params=FAST_PX4, **kw
    )


async def test_udpout_to_the_vehicle_port():
    async with (
        SimBridge(_cfg(free_udp_ports(1))) as bridge,
        open_link(f"udpout:127.0.0.1:{bridge.api_port(0)}", "pymavlink", **LINK_OPTS) as link,
    ):
        await link.connect(timeout_s=5.0)  # the vehicle latched us from our first HEARTBEAT
        await link.arm()
        assert bridge.truth().armed[0]
        await link.disarm()


async def test_serial_link_through_a_pty_relayed_to_udp():
    base = free_udp_ports(1)
    master, slave = os.openpty()
    os.set_blocking(master, False)
    loop = asyncio.get_running_loop()

    class Relay(asyncio.DatagramProtocol):  # the "radio": pty bytes <-> vehicle datagrams
        def datagram_received(self, data, addr):
            self.vehicle = addr
            os.write(master, data)

    relay = Relay()
    relay.vehicle = None
    udp, _ = await loop.create_datagram_endpoint(lambda: relay, local_addr=("127.0.0.1", base))

    def from_pty():
        try:
            data = os.read(master, 4096)
        except OSError:
            return
        if relay.vehicle is not None:
            udp.sendto(data, relay.vehicle)

    loop.add_reader(master, from_pty)
    try:
        async with (
            SimBridge(_cfg(base)) as bridge,
            open_link(f"serial:{os.ttyname(slave)}:921600", "pymavlink", **LINK_OPTS) as link,
        ):
            await link.connect(timeout_s=5.0)
            t = await link.wait_for(lambda t: t.has_position and t.home is not None, 5.0)
            assert t.system_id == 1 and t.mode is FlightMode.HOLD
            await link.arm()
            assert bridge.truth().armed[0]
            assert await link.set_param("COM_OBL_RC_ACT", 5) == 5
            await link.disarm()
    finally:
        loop.remove_reader(master)
        udp.close()
        os.close(master)
        os.close(slave)


async def test_signed_link_to_a_signing_vehicle():
    key = bytes(range(32))
    async with SimBridge(_cfg(free_udp_ports(1), signing_key=key, signing_required=True)) as bridge:
        base = bridge.cfg.base_port
        async with open_link(
            f"udpin:127.0.0.1:{base}", "pymavlink", signing_key=key, **LINK_OPTS
        ) as link:
            await link.connect(timeout_s=5.0)
            await link.arm()
            assert bridge.truth().armed[0]
            await link.disarm()
            assert link._mav.signing.goodsig_count > 10 and link._mav.signing.badsig_count == 0


async def test_unsigned_commands_are_refused_by_a_signing_vehicle():
    key = bytes(range(32))
    async with SimBridge(_cfg(free_udp_ports(1), signing_key=key, signing_required=True)) as bridge:
        base = bridge.cfg.base_port
        async with open_link(
            f"udpin:127.0.0.1:{base}",
            "pymavlink",
            command_timeout_s=0.2,
            command_retries=1,
            **{k: v for k, v in LINK_OPTS.items()},
        ) as link:
            await link.connect(
                timeout_s=5.0
            )  # telemetry still decodes (signature not checked without a key)
            with pytest.raises(LinkError, match="no COMMAND_ACK"):
                await link.arm()
            assert not bridge.truth().armed[0]


async def test_message_intervals_lower_the_vehicle_output():
    async with SimBridge(_cfg(free_udp_ports(1))) as bridge:
        base = bridge.cfg.base_port
        async with open_link(f"udpin:127.0.0.1:{base}", "pymavlink", **LINK_OPTS) as link:
            await link.connect(timeout_s=5.0)
            await link.wait_for(lambda t: t.has_position, 5.0)
            await asyncio.sleep(2.0)  # stream setup done
            assert link.message_intervals_acked >= 10
            n0, p0 = link.rx_messages, link.telemetry().position_seq
            await asyncio.sleep(2.0)
            rate = (link.rx_messages - n0) / 2.0
            pos_rate = (link.telemetry().position_seq - p0) / 2.0
            assert (
                12 <= pos_rate <= 25
            )  # GLOBAL_POSITION_INT at the requested 20 Hz (PX4 default 50)
            assert rate < 80  # PX4's ONBOARD defaults are ~450 msg/s (sim_bridge's here ~250)

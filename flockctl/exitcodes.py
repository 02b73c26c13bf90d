"""Exit codes of ``flockctl agent`` (and ``flockctl preflight``), for a supervisor (systemd).

    code  name              meaning                                             restart?
    0     LANDED            landed after LAND / RTL, or ended on the ground      no
    1     CRASH             an unexpected exception (a bug): traceback logged    yes
    2     CONFIG            bad configuration or command line                    no: fix the file
    3     KILLED            operator KILL (the vehicle's motors were stopped)    no
    4     LINK_LOST         autopilot unreachable at start-up or lost in flight  yes
    5     FAULT             the flight ended on a fault (PX4 refused to arm /    no: PX4 or the agent
                            take off, disarmed in flight by a PX4 failsafe, an   ended it; a restart
                            internal fault after commanding Hold)                would rejoin the flock
    6     HELD              left the vehicle holding (operator hold, failsafe)   no: the operator decides
    7     BUS_UNREACHABLE   the Zenoh session did not open (router down, no      yes
                            network yet)
    8     PREFLIGHT         preflight FAILed: the agent did not take off         yes: GNSS fix, a
                                                                                 clock, a stale id
                                                                                 can come right
    130   STOPPED           SIGINT / SIGTERM (systemctl stop)                    no

``deploy/systemd/flockctl-agent.service`` encodes the "no" column as
``RestartPreventExitStatus=2 3 5 6 130`` (0 is never restarted with ``Restart=on-failure``).
"""

from __future__ import annotations

import enum

from flockctl.errors import BusError, ConfigError, FlockctlError, LinkError, ParameterError

__all__ = ["EXIT", "NO_RESTART", "exit_code_for"]


class EXIT(enum.IntEnum):
    LANDED = 0
    CRASH = 1
    CONFIG = 2
    KILLED = 3
    LINK_LOST = 4
    FAULT = 5
    HELD = 6
    BUS_UNREACHABLE = 7
    PREFLIGHT = 8
    STOPPED = 130


#: Codes a supervisor must not restart (with ``Restart=on-failure``, 0 is not restarted either).
NO_RESTART = (EXIT.CONFIG, EXIT.KILLED, EXIT.FAULT, EXIT.HELD, EXIT.STOPPED)


def exit_code_for(exc: FlockctlError) -> EXIT:
    """The exit code of an error that ends a command."""
    if isinstance(exc, (ConfigError, ParameterError)):
        return EXIT.CONFIG
    if isinstance(exc, BusError):
        return EXIT.BUS_UNREACHABLE
    if isinstance(exc, LinkError):
        return EXIT.LINK_LOST
    return EXIT.CONFIG  # PayloadError / FrameError at the edge: bad input

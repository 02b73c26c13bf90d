"""Steering on board: the operator's current command and the commanded frame it flies.

The field law moves each agent's reference with the commanded frame (velocity ``V``) and pins it
to its anchor ``p_i(0) + X`` (``flockctl.model.navigation``, docs/model.md section 3.5). Every
agent must fly the *same* frame, so the frame is a pure function of what all of them know: the
command, the model step, every agent's ``p(0)`` (a goto's start centroid). This module keeps,
per agent:

- the **current command** (station keeping until told otherwise; the epoch's or the config's
  migration at ``t0``; then MIGRATE / GOTO commands from the bus). Commands are ordered by their
  id (``new_command_id``: milliseconds of UNIX time, compared modulo 2^32): an older one never
  replaces a newer one, the same one is applied once.
- the **frame state** ``(X, V)``, stepped with the law's model steps.
- **late join / restart**: a command is learnt from the others: the restarted agent's bus asks
  them for it when it connects (``query_command``: each bus serves the running command as the
  ground station signed it), and every agent re-publishes those same signed bytes every
  ``REPEAT_S`` while flocking (``repeat_command``: no agent seals a command); the frame's displacement is estimated from the
  others' references and ``p(0)`` (``estimate_disp``), its velocity set to what the command asks
  there.

Pure logic, no I/O: the runner feeds it commands and the law steps it.
"""

from __future__ import annotations

import logging
import math

import numpy as np

from flockctl.model.navigation import (
    FrameState,
    NavParams,
    SteerCommand,
    anchor_centroid,
    desired_velocity,
    estimate_disp,
    frame_step,
)
from flockctl.transport import Command, CommandKind
from flockctl.transport.guard import command_newer as newer

log = logging.getLogger(__name__)

#: While flocking, an agent re-publishes the current steering command this often (s), so that a
#: late joiner or a restarted agent learns it (the ground station's signed bytes, as received).
REPEAT_S = 2.0

STEER_KINDS = (CommandKind.MIGRATE, CommandKind.GOTO)


def steer_of(cmd: Command, dim: int) -> SteerCommand:
    """A MIGRATE / GOTO bus command as the model's SteerCommand (first ``dim`` components)."""
    if cmd.kind is CommandKind.GOTO:
        return SteerCommand.goto(tuple(cmd.goal_enu_m or ())[:dim])
    return SteerCommand.migrate(tuple(cmd.vel_enu_m_s or (0.0,) * dim)[:dim])


class Steering:
    """One agent's current command and commanded frame (see the module docstring)."""

    def __init__(self, nav: NavParams, dim: int, initial: SteerCommand | None = None):
        self.nav = nav
        self.dim = dim
        self.command = initial or SteerCommand()
        self.command_id: int | None = None
        self.bus_command: Command | None = None
        self.frame = FrameState.rest(dim)
        self.joining = False
        self.fresh = False
        #: subtracted from X for this agent's anchor: a joiner whose p(0) is its position at the
        #: join (not at t0) is anchored where it joined (0 otherwise)
        self.anchor_shift = np.zeros(dim)
        self._last_repeat = -math.inf

    # ---------------------------------------------------------------- commands
    def set_initial(self, cmd: SteerCommand) -> None:
        """The epoch's (or config's) command at t0, unless a bus command came already."""
        if self.command_id is None:
            self.command = cmd

    def on_command(self, cmd: Command) -> bool:
        """A MIGRATE / GOTO from the bus. Returns True if it became the current command."""
        if cmd.kind not in STEER_KINDS or not newer(cmd.command_id, self.command_id):
            return False
        try:
            steer = steer_of(cmd, self.dim)
        except Exception as exc:  # noqa: BLE001 - a bad argument never reaches the law
            log.warning("steering: command %s (id %d) ignored: %s", cmd.kind.name, cmd.command_id, exc)
            return False
        self.command, self.command_id, self.bus_command = steer, cmd.command_id, cmd
        log.info("steering: %s %s (id %d)", steer.kind, steer.vector, cmd.command_id)
        return True

    def repeat(self, now_s: float) -> Command | None:
        """The current bus command, when it is due for re-publication (every REPEAT_S)."""
        if self.bus_command is None or now_s - self._last_repeat < REPEAT_S:
            return None
        self._last_repeat = now_s
        return self.bus_command

    # ---------------------------------------------------------------- the frame
    def start(self, late: bool, fresh_pos0: bool = False) -> None:
        """Flocking starts: at t0 the frame is at rest at X = 0 (every agent alike); a late joiner
        or restarted agent estimates it from the others at its first step (``join``).
        ``fresh_pos0``: a late joiner whose p(0) was taken now (no p(0) of this epoch kept)."""
        self.frame = FrameState.rest(self.dim)
        self.anchor_shift = np.zeros(self.dim)
        self.joining = late
        self.fresh = late and fresh_pos0

    def join(self, nbr_ref_pos_m: np.ndarray, nbr_pos0_m: np.ndarray, center0_m: np.ndarray | None,
             dt_s: float) -> None:
        """Estimate the frame from the others (late join / restart): X from their references
        and p(0); V what the current command asks there (the others' ramps are long done)."""
        x = estimate_disp(nbr_ref_pos_m, nbr_pos0_m)
        if x is None:
            return  # nobody to learn from yet: keep trying
        x = np.asarray(x, dtype=float)[: self.dim]
        probe = FrameState(x, np.zeros(self.dim))
        v = desired_velocity(probe, self.command, center0_m, self.nav, dt_s)
        self.frame = FrameState(x, v)
        if self.fresh:
            self.anchor_shift = x.copy()
        self.joining = False
        log.info("steering: joined the frame at X = %s, V = %s", np.round(x, 2), np.round(v, 2))

    def step(self, center0_m: np.ndarray | None, dt_s: float) -> tuple[np.ndarray | None, np.ndarray]:
        """Advance the frame one model step. Returns ``(X at the step's start, V over the step)``:
        what ``field_agent_step`` takes as ``frame_disp_m`` and ``migrate_m_s`` (X less this
        agent's ``anchor_shift``). While joining without anyone to learn from, X is unknown:
        ``None`` (the law then anchors the reference where it is) and V ramps to the command's
        velocity if that needs no X (a migration), else to 0."""
        if self.joining:
            cmd = self.command if self.command.kind == "migrate" else SteerCommand()
            self.frame = frame_step(self.frame, cmd, None, self.nav, dt_s)
            return None, self.frame.vel_m_s
        x0 = self.frame.disp_m - self.anchor_shift
        self.frame = frame_step(self.frame, self.command, center0_m, self.nav, dt_s)
        return x0, self.frame.vel_m_s

    @staticmethod
    def center0(pos0_by_id: dict) -> np.ndarray | None:
        """Centroid of every known p(0) (own included): the goto's reference point."""
        if not pos0_by_id:
            return None
        rows = [np.asarray(p, dtype=float) for p in pos0_by_id.values()]
        m = min(r.size for r in rows)
        return anchor_centroid(np.array([r[:m] for r in rows]))

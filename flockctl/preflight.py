"""Preflight: the checklist run on the companion computer before a flight (and by the agent at
start-up). One line per item, PASS / WARN / FAIL; any FAIL means "do not take off".

    flockctl preflight [--config FILE] --mavlink URL [--id ID]

Items (``docs/field.md`` says why each matters):

    autopilot        reachable, PX4, its version
    param <NAME>     the PX4 parameters the agent relies on: the value found, the value the agent
                     will set (COM_OBL_RC_ACT, when ``agent.set_px4_params``) or the one it needs
    gnss fix / gnss satellites
    ekf              estimator flags and position accuracy (ESTIMATOR_STATUS; SYS_STATUS health)
    datum            the vehicle's distance from the swarm datum (kilometres = a wrong datum)
    clock            this computer's clock against the neighbours' time stamps, chrony, PX4's GNSS time
    zenoh            the session opens, a router or peers answer, this agent's id is not taken
    battery

The judges (``judge_*``) are pure functions of what was gathered; ``run_preflight`` gathers over
the two ports (an open, connected :class:`~flockctl.autopilot.AutopilotLink` and an observer
:class:`~flockctl.transport.NeighborBus`) and judges.
"""

from __future__ import annotations

import asyncio
import contextlib
import enum
import logging
import math
import re
import shutil
import statistics
import subprocess
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from flockctl import clock as _clock
from flockctl.errors import FlockctlError, ParameterError

log = logging.getLogger(__name__)

__all__ = [
    "Check",
    "Level",
    "PreflightParams",
    "Report",
    "judge_autopilot",
    "judge_battery",
    "judge_clock",
    "judge_datum",
    "judge_ekf",
    "judge_gnss",
    "judge_params",
    "judge_zenoh",
    "run_preflight",
]


class Level(enum.IntEnum):
    PASS = 0
    WARN = 1
    FAIL = 2


@dataclass(frozen=True)
class Check:
    """One checklist line: ``item`` (e.g. ``"param COM_OBL_RC_ACT"``), verdict and the reason."""

    item: str
    level: Level
    detail: str
    exit_code: int | None = None  # a FAIL with its own exit code (flockctl/exitcodes.py)

    def line(self) -> str:
        return f"{self.level.name:4s}  {self.item:22s} {self.detail}"


@dataclass(frozen=True)
class Report:
    checks: tuple[Check, ...]

    @property
    def ok(self) -> bool:
        """No FAIL (WARNs do not stop a flight)."""
        return all(c.level is not Level.FAIL for c in self.checks)

    @property
    def failures(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if c.level is Level.FAIL)

    @property
    def warnings(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if c.level is Level.WARN)

    def exit_code(self) -> int:
        """0 without FAIL; else the first failure's own code (autopilot unreachable 4, Zenoh
        unreachable 7), else 8 (PREFLIGHT)."""
        from flockctl.exitcodes import EXIT

        for c in self.failures:
            if c.exit_code is not None:
                return c.exit_code
        return int(EXIT.PREFLIGHT) if self.failures else 0

    def lines(self) -> list[str]:
        return [c.line() for c in self.checks]

    def summary(self) -> str:
        nf, nw = len(self.failures), len(self.warnings)
        if nf:
            return f"preflight: FAIL ({nf} failed, {nw} warnings): do not fly"
        return f"preflight: PASS ({nw} warnings)" if nw else "preflight: PASS"


@dataclass(frozen=True)
class PreflightParams:
    """Thresholds of the checklist (TOML section ``[preflight]``)."""

    at_startup: bool = True  # the agent runs the checklist before it flies (refuses on FAIL)
    require_rtk: bool = False  # FAIL below an RTK float fix (field swarms: true)
    min_satellites: int = 6  # FAIL below
    warn_satellites: int = 10  # WARN below
    max_pos_accuracy_m: float = 2.0  # EKF horizontal position accuracy: FAIL above
    warn_pos_accuracy_m: float = 0.5  # ... WARN above
    min_battery_frac: float = 0.3  # FAIL below
    warn_battery_frac: float = 0.6  # WARN below
    max_clock_offset_s: float = 0.5  # |our clock - the swarm's|: FAIL above
    warn_clock_offset_s: float = 0.05  # ... WARN above
    max_datum_alt_diff_m: float = 100.0  # |home altitude - datum altitude|: WARN above
    listen_s: float = 2.0  # how long to listen to the swarm (members, neighbours' clocks)
    telemetry_timeout_s: float = 5.0  # wait this long for position, GNSS, EKF, battery

    def __post_init__(self) -> None:
        for name in ("max_pos_accuracy_m", "warn_pos_accuracy_m", "max_clock_offset_s",
                     "warn_clock_offset_s", "max_datum_alt_diff_m", "listen_s", "telemetry_timeout_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ParameterError(name, f"must be a number > 0, got {v!r}")
        for name in ("min_battery_frac", "warn_battery_frac"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v <= 1:
                raise ParameterError(name, f"must be within 0..1, got {v!r}")
        for name in ("min_satellites", "warn_satellites"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 64:
                raise ParameterError(name, f"must be an integer 0..64, got {v!r}")
        if self.warn_pos_accuracy_m > self.max_pos_accuracy_m:
            raise ParameterError("warn_pos_accuracy_m", "must not exceed max_pos_accuracy_m")
        if self.warn_clock_offset_s > self.max_clock_offset_s:
            raise ParameterError("warn_clock_offset_s", "must not exceed max_clock_offset_s")


# ---------------------------------------------------------------------------------- judges

MAV_AUTOPILOT_PX4 = 12
_FIX_NAMES = {0: "no GPS", 1: "no fix", 2: "2D fix", 3: "3D fix", 4: "DGPS", 5: "RTK float",
              6: "RTK fixed", 7: "static", 8: "PPP"}
# ESTIMATOR_STATUS_FLAGS, as PX4 v1.16's EKF2 fills them (docs/field.md, "The EKF check")
EKF_ATTITUDE, EKF_VEL_HORIZ, EKF_VEL_VERT, EKF_POS_REL, EKF_POS_ABS, EKF_POS_VERT = 1, 2, 4, 8, 16, 32
EKF_CONST_POS, EKF_PRED_POS_REL, EKF_PRED_POS_ABS = 128, 256, 512
EKF_GPS_GLITCH, EKF_ACCEL_ERROR = 1024, 2048
_EKF_NEEDED = {EKF_ATTITUDE: "attitude", EKF_VEL_HORIZ: "horizontal velocity",
               EKF_VEL_VERT: "vertical velocity", EKF_POS_REL: "relative position",
               EKF_POS_ABS: "absolute position", EKF_POS_VERT: "altitude"}
_EKF_BAD = {EKF_GPS_GLITCH: "GPS glitch", EKF_ACCEL_ERROR: "accelerometer error"}
# EKF2 sets CONST_POS at rest on the ground (the land detector's zero-motion aiding) whether or
# not GNSS is fused; PRED_POS_HORIZ_ABS says an absolute horizontal source (GNSS) is fused now.
_EKF_AIDED = EKF_PRED_POS_ABS
_SYS_AHRS, _SYS_GPS = 0x200000, 0x20
PARAMS = ("COM_OBL_RC_ACT", "COM_OF_LOSS_T", "NAV_DLL_ACT", "GF_ACTION", "GF_MAX_HOR_DIST",
          "GF_MAX_VER_DIST", "MIS_TAKEOFF_ALT", "COM_DISARM_LAND")


def judge_autopilot(autopilot_type: int | None, version: str | None) -> Check:
    if autopilot_type is None:  # the link does not report it (MAVSDK hides HEARTBEAT.autopilot)
        return Check("autopilot", Level.WARN,
                     "autopilot type not reported by this link (MAVSDK): PX4 assumed, not verified")
    if autopilot_type != MAV_AUTOPILOT_PX4:
        return Check("autopilot", Level.FAIL,
                     f"HEARTBEAT says MAV_AUTOPILOT {autopilot_type}, not PX4 (12): the agent speaks "
                     "PX4's modes and rules only")
    if version is None:
        return Check("autopilot", Level.WARN, "PX4, version unknown (no AUTOPILOT_VERSION answer)")
    m = re.search(r"v(\d+)\.(\d+)", version)
    if m and (int(m.group(1)), int(m.group(2))) < (1, 14):
        return Check("autopilot", Level.WARN,
                     f"{version}: older than the v1.14-v1.16 the agent was flown against")
    return Check("autopilot", Level.PASS, version)


def judge_params(values: Mapping[str, float | None], cfg: Any, home_alt_amsl_m: float,
                 home_from_datum_m: float) -> list[Check]:
    """The PX4 parameters the agent relies on, against the swarm's config ``cfg`` (AgentConfig).

    ``values``: name -> value read from the vehicle (None: not readable). ``home_from_datum_m``:
    horizontal distance of this vehicle's home from the swarm datum (NaN unknown).
    """
    a, sf = cfg.agent, cfg.safety
    out: list[Check] = []

    def unknown(name: str) -> bool:
        if values.get(name) is None:
            out.append(Check(f"param {name}", Level.WARN, "not readable from the vehicle"))
            return True
        return False

    name = "COM_OBL_RC_ACT"
    if not unknown(name):
        v = int(values[name])
        why = "offboard loss -> Hold (PX4's default 0 = Position, which descends without RC)"
        if v == 5:
            out.append(Check(f"param {name}", Level.PASS, f"5: {why}"))
        elif a.set_px4_params:
            out.append(Check(f"param {name}", Level.WARN,
                             f"{v}: the agent will set 5 on the vehicle (kept after the flight): {why}"))
        else:
            out.append(Check(f"param {name}", Level.FAIL,
                             f"{v}, needs 5 ({why}); agent.set_px4_params = false, so the agent may "
                             f"not set it: set it in QGC or `param set {name} 5`"))
    name = "COM_OF_LOSS_T"
    if not unknown(name):
        v = float(values[name])
        if v > 5.0:
            out.append(Check(f"param {name}", Level.FAIL,
                             f"{v:g} s: a dead agent's last velocity would run for {v:g} s; needs 0.5-1 s"))
        elif v > 2.0 or v < 0.2:
            out.append(Check(f"param {name}", Level.WARN,
                             f"{v:g} s: recommended 0.5-1 s (short: a stream hiccup ends OFFBOARD; "
                             "long: a dead agent's velocity keeps running)"))
        else:
            out.append(Check(f"param {name}", Level.PASS, f"{v:g} s: offboard loss detected within {v:g} s"))
    name = "NAV_DLL_ACT"
    if not unknown(name):
        v = int(values[name])
        label = {0: "disabled", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Lockdown"}.get(v, str(v))
        if v in (0, 1):
            out.append(Check(f"param {name}", Level.PASS,
                             f"{v} ({label}): a lost GCS link does not end the flight of the flock"))
        else:
            out.append(Check(f"param {name}", Level.WARN,
                             f"{v} ({label}): PX4 counts the agent's heartbeat as its GCS link; "
                             f"a lost link makes this vehicle leave the flock ({label}); 0 or 1 recommended"))
    # Geofence: PX4's (about each vehicle's home) must not be inside the swarm's (about the datum).
    need_h = sf.geofence_radius_m + (home_from_datum_m if math.isfinite(home_from_datum_m) else 0.0)
    climb = a.altitude_m + cfg.swarm.datum_alt_m - home_alt_amsl_m if math.isfinite(home_alt_amsl_m) \
        else a.altitude_m
    need_v = sf.max_altitude_m + cfg.swarm.datum_alt_m - (home_alt_amsl_m if math.isfinite(home_alt_amsl_m)
                                                          else cfg.swarm.datum_alt_m)
    name = "GF_MAX_HOR_DIST"
    if not unknown(name):
        v = float(values[name])
        if v <= 0:
            out.append(Check(f"param {name}", Level.PASS,
                             f"{v:g}: off (the agent's fence of {sf.geofence_radius_m:g} m about the datum applies;"
                             f" a PX4 backstop would be >= {need_h:.0f} m)"))
        elif v < need_h:
            out.append(Check(f"param {name}", Level.WARN,
                             f"{v:g} m from home is inside the swarm's fence ({sf.geofence_radius_m:g} m about "
                             f"the datum): PX4 would stop this vehicle first; set >= {need_h:.0f} m or 0"))
        else:
            out.append(Check(f"param {name}", Level.PASS, f"{v:g} m: outside the swarm's fence (>= {need_h:.0f} m)"))
    name = "GF_MAX_VER_DIST"
    if not unknown(name):
        v = float(values[name])
        if v <= 0:
            out.append(Check(f"param {name}", Level.PASS, f"{v:g}: off (the agent's ceiling "
                             f"{sf.max_altitude_m:g} m above the datum applies)"))
        elif v < climb:
            out.append(Check(f"param {name}", Level.FAIL,
                             f"{v:g} m above home is below the flocking altitude ({climb:.1f} m above this "
                             f"home): PX4 would stop the flight on arrival; set >= {need_v:.0f} m or 0"))
        elif v < need_v:
            out.append(Check(f"param {name}", Level.WARN,
                             f"{v:g} m above home is below the swarm's ceiling ({need_v:.0f} m above this home)"))
        else:
            out.append(Check(f"param {name}", Level.PASS, f"{v:g} m: above the swarm's ceiling"))
    name = "MIS_TAKEOFF_ALT"
    if not unknown(name):
        v = float(values[name])
        if climb < 1.0:
            out.append(Check(f"param {name}", Level.FAIL,
                             f"the flocking altitude is {climb:.1f} m above this vehicle's home (datum "
                             f"altitude {cfg.swarm.datum_alt_m:g} m, home {home_alt_amsl_m:.1f} m): wrong datum?"))
        elif v > climb:
            out.append(Check(f"param {name}", Level.WARN,
                             f"{v:g} m: PX4 climbs to at least this, above the flocking altitude "
                             f"({climb:.1f} m above home); the agent then descends"))
        else:
            out.append(Check(f"param {name}", Level.PASS,
                             f"{v:g} m <= the take-off the agent asks for ({climb:.1f} m above home)"))
    name = "COM_DISARM_LAND"
    if not unknown(name):
        v = float(values[name])
        if v <= 0:
            out.append(Check(f"param {name}", Level.FAIL,
                             f"{v:g}: auto-disarm after landing is off; the agent ends a flight when PX4 "
                             "disarms after touchdown and would wait for ever; set 2 s (the agent does not set it)"))
        else:
            out.append(Check(f"param {name}", Level.PASS, f"{v:g} s: PX4 disarms after touchdown, the flight ends"))
    return out


def judge_gnss(fix_type: int, satellites: int, h_acc_m: float, p: PreflightParams) -> list[Check]:
    name = _FIX_NAMES.get(fix_type, f"type {fix_type}")
    acc = f", receiver accuracy {h_acc_m:.2f} m" if math.isfinite(h_acc_m) else ""
    why = ("the law sees only positions: at the paper's ~2 m spacing a neighbour's 0.5-2 m GNSS "
           "wander looks like motion; RTK float/fixed gives centimetres (docs/field.md)")
    if fix_type < 3:
        fix = Check("gnss fix", Level.FAIL, f"{name}{acc}: no 3D position, no flight")
    elif fix_type in (5, 6):
        fix = Check("gnss fix", Level.PASS, f"{name}{acc}")
    elif p.require_rtk:
        fix = Check("gnss fix", Level.FAIL, f"{name}{acc}: preflight.require_rtk and {why}")
    else:
        fix = Check("gnss fix", Level.WARN, f"{name}{acc}: fine for one vehicle; for flocking: {why}")
    if satellites < p.min_satellites:
        sats = Check("gnss satellites", Level.FAIL, f"{satellites} (< {p.min_satellites})")
    elif satellites < p.warn_satellites:
        sats = Check("gnss satellites", Level.WARN, f"{satellites} (< {p.warn_satellites}: a weak fix)")
    else:
        sats = Check("gnss satellites", Level.PASS, str(satellites))
    return [fix, sats]


def judge_ekf(flags: int | None, accuracy_m: float, sensors_health: int | None, has_position: bool,
              p: PreflightParams) -> Check:
    if not has_position:
        return Check("ekf", Level.FAIL, "no global position from the autopilot (GLOBAL_POSITION_INT)")
    if flags is None:
        if sensors_health is None:
            return Check("ekf", Level.WARN, "no ESTIMATOR_STATUS or SYS_STATUS: estimator health unknown")
        bad = [n for bit, n in ((_SYS_AHRS, "AHRS"), (_SYS_GPS, "GPS")) if not sensors_health & bit]
        if bad:
            return Check("ekf", Level.FAIL, f"SYS_STATUS: {', '.join(bad)} unhealthy")
        return Check("ekf", Level.WARN, "no ESTIMATOR_STATUS (SYS_STATUS: AHRS and GPS healthy)")
    missing = [n for bit, n in _EKF_NEEDED.items() if not flags & bit]
    bad = [n for bit, n in _EKF_BAD.items() if flags & bit]
    if not flags & _EKF_AIDED:  # no GNSS fused: constant position (at rest) or dead reckoning
        bad.insert(0, "constant-position mode, no horizontal aiding (GNSS not fused)"
                   if flags & EKF_CONST_POS else "no horizontal aiding (GNSS not fused: dead reckoning)")
    if missing or bad:
        what = "; ".join(x for x in (("no " + ", ".join(missing)) if missing else "", ", ".join(bad)) if x)
        return Check("ekf", Level.FAIL, f"estimator: {what} (flags 0x{flags:x})")
    rest = ", at rest (constant-position bit set with GNSS fused)" if flags & EKF_CONST_POS else ""
    if not math.isfinite(accuracy_m) or accuracy_m > p.max_pos_accuracy_m:
        return Check("ekf", Level.FAIL, f"horizontal position accuracy {accuracy_m:.2f} m "
                     f"(> {p.max_pos_accuracy_m:g} m)")
    if accuracy_m > p.warn_pos_accuracy_m:
        return Check("ekf", Level.WARN, f"healthy, horizontal position accuracy {accuracy_m:.2f} m "
                     f"(> {p.warn_pos_accuracy_m:g} m){rest}")
    return Check("ekf", Level.PASS, f"healthy, horizontal position accuracy {accuracy_m:.2f} m{rest}")


def judge_datum(distance_m: float, alt_diff_m: float, cfg: Any, p: PreflightParams) -> Check:
    """``distance_m``: horizontal distance of the vehicle from the datum; ``alt_diff_m``: its
    altitude (AMSL) minus the datum's."""
    sf, sw = cfg.safety, cfg.swarm
    where = f"datum {sw.datum_lat_deg:.6f}, {sw.datum_lon_deg:.6f}"
    if not math.isfinite(distance_m):
        return Check("datum", Level.FAIL, "no position: distance from the swarm datum unknown")
    dist = f"{distance_m / 1000:.2f} km" if distance_m >= 1000 else f"{distance_m:.1f} m"
    if distance_m > sf.geofence_radius_m:
        return Check("datum", Level.FAIL,
                     f"{dist} from the swarm {where}, outside the swarm's fence ({sf.geofence_radius_m:g} m):"
                     " a wrong datum in the config, or this vehicle is on another field")
    if distance_m > sf.geofence_radius_m - sf.geofence_margin_m:
        return Check("datum", Level.WARN, f"{dist} from the {where}: in the fence's soft zone")
    if math.isfinite(alt_diff_m) and abs(alt_diff_m) > p.max_datum_alt_diff_m:
        return Check("datum", Level.WARN, f"{dist} from the {where}, but {alt_diff_m:+.0f} m in altitude: "
                     "is swarm.datum_alt_m right? (altitudes are above it)")
    return Check("datum", Level.PASS, f"{dist} from the {where}")


def judge_clock(neighbour_offsets_s: Mapping[int, float], chrony: Mapping[str, Any] | None,
                vehicle_offset_s: float, p: PreflightParams) -> Check:
    """``neighbour_offsets_s``: per neighbour, our clock minus its time stamps (smallest over the
    samples: transport delay only adds); ``chrony``: parsed ``chronyc tracking`` (or None);
    ``vehicle_offset_s``: our clock minus PX4's SYSTEM_TIME (NaN unknown)."""
    parts: list[str] = []
    level = Level.PASS
    verified = False
    if neighbour_offsets_s:
        off = statistics.median(neighbour_offsets_s.values())
        worst_id, worst = max(neighbour_offsets_s.items(), key=lambda kv: abs(kv[1]))
        parts.append(f"{off * 1000:+.0f} ms against {len(neighbour_offsets_s)} neighbours "
                     f"(worst: agent {worst_id} {worst * 1000:+.0f} ms)")
        verified = True
        if abs(off) > p.max_clock_offset_s:
            level = Level.FAIL
            parts[-1] += f": beyond {p.max_clock_offset_s:g} s, the law's delay compensation would be wrong"
        elif abs(off) > p.warn_clock_offset_s:
            level = Level.WARN
    else:
        parts.append("no neighbour heard (first up?)")
    if chrony is not None:
        synced = chrony.get("synchronised", False)
        parts.append(f"chrony {'synchronised' if synced else 'NOT synchronised'}"
                     + (f", offset {chrony['offset_s'] * 1000:+.1f} ms" if "offset_s" in chrony else ""))
        if synced:
            verified = True
        else:
            level = max(level, Level.WARN)
    if math.isfinite(vehicle_offset_s):
        parts.append(f"PX4's time {vehicle_offset_s:+.2f} s")
        verified = True
        if abs(vehicle_offset_s) > 1.0:
            level = max(level, Level.WARN)
            parts[-1] += " (not synchronised with the autopilot's GNSS time: chrony?)"
    if not verified:
        level = max(level, Level.WARN)
        parts.append("clock not verified")
    return Check("clock", level, "; ".join(parts))


def judge_zenoh(opened: str | None, mode: str, peers: int, routers: int, agent_id: int | None,
                members: Iterable[int], own_id_states: int) -> list[Check]:
    """``opened``: None if the session opened, else the error text."""
    if opened is not None:
        return [Check("zenoh", Level.FAIL, f"session did not open ({mode}): {opened}", exit_code=7)]
    out = []
    if routers or peers:
        out.append(Check("zenoh", Level.PASS, f"{mode}: {routers} routers, {peers} peers connected"))
    else:
        out.append(Check("zenoh", Level.WARN, f"{mode}: no router or peer connected yet (first up, or "
                         "multicast blocked: give zenoh.connect endpoints, docs/zenoh.md)"))
    members = sorted(set(members))
    if agent_id is not None:
        if agent_id in members or own_id_states:
            out.append(Check("zenoh id", Level.FAIL,
                             f"agent id {agent_id} is taken by a live member of the swarm "
                             f"({'liveliness token' if agent_id in members else 'its states'} heard): two "
                             "agents on one id would fly one slot twice"))
        else:
            listed = ": " + ", ".join(map(str, members[:12])) + (" ..." if len(members) > 12 else "") \
                if members else ""
            out.append(Check("zenoh id", Level.PASS,
                             f"agent id {agent_id} free ({len(members)} live members{listed})"))
    return out


def judge_battery(frac: float, p: PreflightParams) -> Check:
    if not math.isfinite(frac):
        return Check("battery", Level.WARN, "remaining charge unknown")
    pct = f"{frac * 100:.0f} %"
    if frac < p.min_battery_frac:
        return Check("battery", Level.FAIL, f"{pct} (< {p.min_battery_frac * 100:.0f} %)")
    if frac < p.warn_battery_frac:
        return Check("battery", Level.WARN, f"{pct} (< {p.warn_battery_frac * 100:.0f} %)")
    return Check("battery", Level.PASS, pct)


# ---------------------------------------------------------------------------------- gathering

def chrony_tracking(run: Callable[..., Any] = subprocess.run) -> dict[str, Any] | None:
    """``chronyc -c tracking`` parsed (None where chrony does not run)."""
    if shutil.which("chronyc") is None:
        return None
    try:
        r = run(["chronyc", "-c", "tracking"], capture_output=True, text=True, timeout=2.0)
    except (OSError, subprocess.SubprocessError):
        return None
    fields = r.stdout.strip().split(",")
    if r.returncode != 0 or len(fields) < 14:
        return None
    try:
        offset = float(fields[4])
    except ValueError:
        return None
    return {"synchronised": fields[-1].strip() != "Not synchronised" and fields[1] != "",
            "offset_s": offset, "reference": fields[1]}


async def _vehicle_checks(cfg: Any, link: Any, p: PreflightParams) -> tuple[list[Check], dict]:
    from flockctl.frames import fix_to_enu

    checks: list[Check] = []
    tel = link.telemetry()
    with contextlib.suppress(TimeoutError):  # position, GNSS, estimator, battery, home
        tel = await link.wait_for(
            lambda t: t.has_position and t.gps_fix_type > 0 and t.home is not None
            and t.ekf_flags is not None and math.isfinite(t.battery_remaining_frac),
            p.telemetry_timeout_s)
    tel = link.telemetry()
    version = None
    with contextlib.suppress(FlockctlError, TimeoutError):
        version = await link.autopilot_version(timeout_s=2.0)
    checks.append(judge_autopilot(tel.autopilot_type, version))
    datum = cfg.swarm.datum
    dist, alt_diff = math.nan, math.nan
    if tel.has_position:
        enu = fix_to_enu(tel.lat_deg, tel.lon_deg, tel.alt_amsl_m, datum)
        dist, alt_diff = math.hypot(enu[0], enu[1]), float(tel.alt_amsl_m - datum.alt_m)
    home_alt = tel.home.alt_amsl_m if tel.home is not None else (tel.alt_amsl_m if tel.has_position
                                                                 else math.nan)
    values: dict[str, float | None] = {}
    for name in PARAMS:
        try:
            values[name] = await link.get_param(name)
        except (FlockctlError, TimeoutError) as exc:
            log.info("preflight: cannot read %s: %s", name, exc)
            values[name] = None
    checks += judge_params(values, cfg, home_alt, dist)
    checks += judge_gnss(tel.gps_fix_type, tel.gps_satellites, tel.gps_h_acc_m, p)
    checks.append(judge_ekf(tel.ekf_flags, tel.ekf_pos_horiz_accuracy_m, tel.sensors_health,
                            tel.has_position, p))
    checks.append(judge_datum(dist, alt_diff, cfg, p))
    checks.append(judge_battery(tel.battery_remaining_frac, p))
    return checks, {"vehicle_offset_s": tel.vehicle_time_offset_s}


#: an early listen ends once every live member was heard this often, after at least MIN_LISTEN_S
EARLY_HEARD = 3
MIN_LISTEN_S = 0.5


async def _bus_listen(bus: Any, agent_id: int | None, listen_s: float,
                      early: bool = False) -> tuple[dict[int, float], int]:
    """Listen ``listen_s``: per neighbour the smallest (our clock - its stamp), and how many
    states carried our own id. ``early``: end as soon as every live member (liveliness) was
    heard ``EARLY_HEARD`` times, or our id is among them, after at least ``MIN_LISTEN_S`` (an agent restarted
    in the air rejoins sooner; a taken id shows at once by its liveliness token, and its states
    come as often as the others')."""
    from flockctl.transport import AgentState

    offsets: dict[int, float] = {}
    heard: dict[int, int] = {}
    own = 0
    monotonic, clock = getattr(bus, "clocks", (_clock.monotonic, _clock.now))  # the bus's own
    start = monotonic()
    end = start + listen_s
    while monotonic() < end:
        for ev in bus.poll_events():
            if isinstance(ev, AgentState):
                if ev.agent_id == agent_id:
                    own += 1
                    continue
                off = clock() - ev.t_s
                offsets[ev.agent_id] = min(off, offsets.get(ev.agent_id, math.inf))
                heard[ev.agent_id] = heard.get(ev.agent_id, 0) + 1
        if early and monotonic() - start >= MIN_LISTEN_S:
            members = set(bus.members())
            if agent_id in members:  # taken: the check fails whatever else is heard
                break
            if members and all(heard.get(m, 0) >= EARLY_HEARD for m in members):
                break
        await asyncio.sleep(0.05)
    return offsets, own


def _zenoh_counts(bus: Any) -> tuple[int, int]:
    session = getattr(bus, "session", None)
    if session is None:
        return 0, 0
    try:
        info = session.info
        return len(list(info.peers_zid())), len(list(info.routers_zid()))
    except Exception:  # noqa: BLE001 - diagnostics only
        return 0, 0


async def run_preflight(cfg: Any, link: Any, agent_id: int | None, *,
                        bus_factory: Callable[[], Any] | None = None,
                        chrony: Callable[[], dict | None] | None = chrony_tracking,
                        early_listen: bool = False) -> Report:
    """The whole checklist. ``link``: an open AutopilotLink (connected here if it is not);
    ``bus_factory()``: an unopened observer NeighborBus (default: a ZenohBus with ``cfg.zenoh``);
    ``early_listen``: the bus listen ends once every live member was heard (the agent's start-up
    check; ``flockctl preflight`` listens ``listen_s``)."""
    p = cfg.preflight
    checks: list[Check] = []
    extra: dict[str, Any] = {"vehicle_offset_s": math.nan}
    try:
        await link.connect(timeout_s=cfg.agent.connect_timeout_s)
    except (FlockctlError, TimeoutError) as exc:
        checks.append(Check("autopilot", Level.FAIL, f"not reachable: {exc}", exit_code=4))
    else:
        vehicle, extra = await _vehicle_checks(cfg, link, p)
        checks += vehicle
    if bus_factory is None:
        from flockctl.security import bus_options
        from flockctl.transport import ZenohBus

        def bus_factory():  # the agent's keys and limits: with security on it must read MACs
            return ZenohBus(cfg.swarm.name, None, cfg.swarm.datum, config=cfg.zenoh, dims=3,
                            **bus_options(cfg))
    offsets: dict[int, float] = {}
    mode = getattr(cfg.zenoh, "mode", "?")
    try:
        async with bus_factory() as bus:
            offsets, own = await _bus_listen(bus, agent_id, p.listen_s, early=early_listen)
            peers, routers = _zenoh_counts(bus)
            if getattr(bus, "session", None) is None:  # an in-memory bus: always "connected"
                peers = max(peers, 1)
            checks += judge_zenoh(None, mode, peers, routers, agent_id, bus.members(), own)
    except FlockctlError as exc:
        checks += judge_zenoh(str(exc), mode, 0, 0, agent_id, (), 0)
    # no chrony to ask (None): a lockstep run's virtual clock, synchronised by construction
    chrony_state = await asyncio.to_thread(chrony) if chrony is not None else None
    checks.append(judge_clock(offsets, chrony_state, extra["vehicle_offset_s"], p))
    return Report(tuple(checks))


def log_report(report: Report, logger: logging.Logger = log, prefix: str = "") -> None:
    """Each line as a log record (FAIL -> error, WARN -> warning, PASS -> info)."""
    levels = {Level.PASS: logging.INFO, Level.WARN: logging.WARNING, Level.FAIL: logging.ERROR}
    for c in report.checks:
        logger.log(levels[c.level], "%spreflight %s %s: %s", prefix, c.level.name, c.item, c.detail,
                   extra={"preflight_item": c.item, "preflight_level": c.level.name})
    logger.log(logging.INFO if report.ok else logging.ERROR, "%s%s", prefix, report.summary())



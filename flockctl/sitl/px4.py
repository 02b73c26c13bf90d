"""Real PX4 SITL vehicles: a PX4 build folder, N instances, SIH's ground truth, failure injection.

A PX4 SITL build folder is what ``make px4_sitl_default`` leaves in
``build/px4_sitl_default/`` (``bin/px4``, ``etc/``); the archive the tests use has the same
layout. ``FLOCKCTL_PX4_BUILD`` names one for the tests and benchmarks (docs/px4_sitl.md).

PX4's multi-instance conventions (v1.16, ``etc/init.d-posix/px4-rc.mavlink``): instance ``i`` is
MAVLink system ``i + 1`` and

- API / offboard link: PX4 binds 14580+i and sends to 14540+i (an agent's
  ``udpin:127.0.0.1:14540+i``);
- GCS link: PX4 binds 18570+i and sends to 14550, shared by every instance;
- SIH display link: PX4 binds 19450+i and sends to 19410+i: HIL_STATE_QUATERNION at ~25 Hz
  (SIH's true state; ``time_usec`` is 0, so samples are stamped on receipt), HIL_ACTUATOR_CONTROLS
  (its ``mode`` carries the armed flag), HEARTBEAT (the flight mode). The runner owns that link:
  its ground truth, and its own way to command a vehicle (failure injection) with the ACK coming
  back to it.

Above instance 9 PX4 sends every API link to 14549, so at most ``MAX_INSTANCES`` instances on
one machine can be told apart by port. Instance indices are machine-wide (PX4 keeps
``/tmp/px4-sock-<i>``): a fleet holds a file lock per index for its life, so two runs on one
machine (two test sessions) take turns instead of colliding.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import fcntl
import logging
import math
import os
import shutil
import signal
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np

from flockctl.errors import ConfigError, FlockctlError
from flockctl.frames import Datum, geodetic_to_enu

log = logging.getLogger(__name__)

ENV_VAR = "FLOCKCTL_PX4_BUILD"
MAX_INSTANCES = 10
API_REMOTE_BASE, API_LOCAL_BASE = 14540, 14580
GCS_LOCAL_BASE, GCS_REMOTE = 18570, 14550
DISPLAY_REMOTE_BASE, DISPLAY_LOCAL_BASE = 19410, 19450
READY_LINE = b"Ready for takeoff!"
#: what every instance gets unless the caller sets it: no ulog (~27 MB per 40 s flight)
DEFAULT_PARAMS: dict[str, float] = {"SDLOG_MODE": -1}
_MAV_MODE_FLAG_SAFETY_ARMED = 128
_MAV_CMD_INJECT_FAILURE = 420
#: MAVLink FAILURE_UNIT / FAILURE_TYPE values PX4 v1.16 handles in SITL (see docs/px4_sitl.md)
FAILURE_UNIT = {"gps": 4, "motor": 101}  # FAILURE_UNIT_SENSOR_GPS, FAILURE_UNIT_SYSTEM_MOTOR
FAILURE_TYPE = {"ok": 0, "off": 1}
#: MAV_LANDED_STATE as sim_bridge's ground truth reports it
ON_GROUND, IN_AIR = 1, 2
#: SIH's true height above the vehicle's home below which it is on the ground
GROUND_HEIGHT_M = 0.25


class Px4Error(FlockctlError):
    """A PX4 instance could not be started, or stopped answering."""


@dataclass(frozen=True)
class Px4Build:
    """A PX4 SITL build folder (``bin/px4`` and ``etc/``)."""

    root: Path

    @property
    def px4(self) -> Path:
        return self.root / "bin" / "px4"

    @property
    def etc(self) -> Path:
        return self.root / "etc"

    @classmethod
    def at(cls, path: str | os.PathLike) -> Px4Build:
        """The build at ``path``; ConfigError naming what is missing if it is not one."""
        root = Path(path).expanduser().resolve()
        build = cls(root)
        if not root.is_dir():
            raise ConfigError(f"PX4 build folder {root} does not exist", key="px4_build")
        if not (build.px4.is_file() and os.access(build.px4, os.X_OK)):
            raise ConfigError(f"{root} is not a PX4 SITL build folder: no executable bin/px4 "
                              "(build one with `make px4_sitl_default`: build/px4_sitl_default/)",
                              key="px4_build")
        if not (build.etc / "init.d-posix" / "rcS").is_file():
            raise ConfigError(f"{root} is not a PX4 SITL build folder: no etc/init.d-posix/rcS",
                              key="px4_build")
        return build

    @classmethod
    def from_env(cls) -> Px4Build:
        """The build ``FLOCKCTL_PX4_BUILD`` names; ConfigError when unset or not a build."""
        value = os.environ.get(ENV_VAR, "").strip()
        if not value:
            raise ConfigError(f"no PX4 SITL build: set {ENV_VAR} to a PX4 build folder "
                              "(bin/px4, etc/) or pass --px4-build DIR", key="px4_build")
        return cls.at(value)


def dies_with_parent() -> list[str]:
    """A command prefix that gives the child the parent-death signal SIGTERM (util-linux
    ``setpriv``), so that it stops even when its parent is killed outright (SIGKILL, OOM);
    empty where ``setpriv`` is missing (the parent's own stop paths still stop it)."""
    setpriv = shutil.which("setpriv")
    return [setpriv, "--pdeathsig", "TERM", "--"] if setpriv else []


def api_url(i: int) -> str:
    """The MAVLink URL an agent flies instance ``i`` with."""
    return f"udpin:127.0.0.1:{API_REMOTE_BASE + i}"


def _mavlink():
    from pymavlink.dialects.v20 import common

    mav = common.MAVLink(None, srcSystem=255, srcComponent=190)
    mav.robust_parsing = True
    return common, mav


class _InstanceLock:
    """A machine-wide lock on one PX4 instance index (a file lock: released if we die)."""

    def __init__(self, index: int):
        self.index = index
        self.path = Path(tempfile.gettempdir()) / f"flockctl-px4-{index}.lock"
        self._fd: int | None = None

    async def acquire(self, timeout_s: float) -> None:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        deadline = time.monotonic() + timeout_s
        waited = False
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES):
                    os.close(fd)
                    raise
            if time.monotonic() >= deadline:
                os.close(fd)
                raise Px4Error(f"PX4 instance {self.index} stayed in use by another run for "
                               f"{timeout_s:.0f} s (lock {self.path})")
            if not waited:
                log.info("px4: instance %d is in use by another run; waiting", self.index)
                waited = True
            await asyncio.sleep(0.5)
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


class Px4Fleet:
    """N real PX4 SITL instances (SIH), each in a fresh working folder of ``work_dir``.

    ``async with Px4Fleet(build, homes, work_dir) as fleet:`` starts instances 0..N-1 with their
    homes (lat, lon, alt), waits until each says it is ready for take-off, and on leaving stops
    every one of them by its PID (SIGTERM, SIGKILL after ``stop_timeout_s``), on success, error or
    cancellation alike. Each runs in a session of its own (a terminal's Ctrl-C reaches the caller,
    which lands the flock first) with the parent-death signal set where ``setpriv`` exists, so a
    killed caller takes its instances with it.
    """

    def __init__(self, build: Px4Build, homes: Sequence[tuple[float, float, float]],
                 work_dir: str | os.PathLike, *, params: Mapping[str, float] | None = None,
                 model: str = "sihsim_quadx", ready_timeout_s: float = 60.0,
                 lock_timeout_s: float = 900.0, stop_timeout_s: float = 5.0):
        n = len(homes)
        if not 1 <= n <= MAX_INSTANCES:
            raise ConfigError(f"PX4 SITL runs 1..{MAX_INSTANCES} instances on one machine "
                              f"(above instance 9 PX4 sends every API link to port 14549), not {n}",
                              key="vehicles")
        self.build = build
        self.homes = [tuple(map(float, h)) for h in homes]
        self.work_dir = Path(work_dir)
        self.params = {**DEFAULT_PARAMS, **dict(params or {})}
        for name in self.params:
            if not name.replace("_", "").isalnum() or not name.isupper():
                raise ConfigError(f"{name!r} is not a PX4 parameter name", key="px4_params")
        self.model = model
        self.ready_timeout_s = ready_timeout_s
        self.lock_timeout_s = lock_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.procs: list[asyncio.subprocess.Process] = []
        self._locks = [_InstanceLock(i) for i in range(n)]
        self._logs: list[Any] = []

    @property
    def n(self) -> int:
        return len(self.homes)

    @property
    def pids(self) -> list[int]:
        return [p.pid for p in self.procs]

    def log_path(self, i: int) -> Path:
        return self.work_dir / str(i) / "out.log"

    def api_url(self, i: int) -> str:
        return api_url(i)

    async def __aenter__(self) -> Self:
        try:
            for lock in self._locks:
                await lock.acquire(self.lock_timeout_s)
            for i in range(self.n):
                await self._start(i)
            await asyncio.gather(*(self._wait_ready(i) for i in range(self.n)))
        except BaseException:
            await self.stop()
            raise
        log.info("px4: %d instances ready (pids %s)", self.n, self.pids)
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def _start(self, i: int) -> None:
        lat, lon, alt = self.homes[i]
        wd = self.work_dir / str(i)
        if wd.exists():  # a fresh folder is a factory-fresh vehicle (parameters, dataman)
            shutil.rmtree(wd)
        wd.mkdir(parents=True)
        env = dict(os.environ, PX4_SIM_MODEL=self.model, HEADLESS="1",
                   PX4_HOME_LAT=f"{lat:.9f}", PX4_HOME_LON=f"{lon:.9f}", PX4_HOME_ALT=f"{alt:.3f}")
        for name, value in self.params.items():
            env[f"PX4_PARAM_{name}"] = f"{value:g}" if isinstance(value, float) else str(value)
        cmd = [*dies_with_parent(), str(self.build.px4), "-i", str(i), "-d", str(self.build.etc)]
        logf = self.log_path(i).open("wb")  # closed in stop()
        self._logs.append(logf)
        proc = await asyncio.create_subprocess_exec(
            *cmd, cwd=wd, env=env, stdin=asyncio.subprocess.DEVNULL, stdout=logf, stderr=logf,
            start_new_session=True)
        self.procs.append(proc)
        log.info("px4: instance %d started (pid %d) at %.7f, %.7f, %.1f", i, proc.pid, lat, lon, alt)

    async def _wait_ready(self, i: int) -> None:
        proc, path = self.procs[i], self.log_path(i)
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            text = path.read_bytes()
            if READY_LINE in text:
                return
            if proc.returncode is not None:
                raise Px4Error(f"PX4 instance {i} exited ({proc.returncode}) before it was ready: "
                               f"{_tail(text)}")
            await asyncio.sleep(0.2)
        raise Px4Error(f"PX4 instance {i} not ready for take-off after {self.ready_timeout_s:.0f} s: "
                       f"{_tail(path.read_bytes())}")

    async def stop(self) -> None:
        """Stop every instance by its PID (SIGTERM, then SIGKILL); release the instance locks."""
        for p in self.procs:
            _signal(p.pid, signal.SIGTERM, p)
        deadline = time.monotonic() + self.stop_timeout_s
        for p in self.procs:
            try:
                async with asyncio.timeout(max(deadline - time.monotonic(), 0.1)):
                    await p.wait()
            except TimeoutError:
                _signal(p.pid, signal.SIGKILL, p)
                await p.wait()
        self.kill_now()
        for f in self._logs:
            f.close()
        self._logs.clear()
        for lock in self._locks:
            lock.release()

    def kill_now(self) -> None:
        """SIGKILL every instance still running (synchronous: a last resort on any exit path)."""
        for p in self.procs:
            _signal(p.pid, signal.SIGKILL, p)


def _signal(pid: int, sig: int, proc: asyncio.subprocess.Process) -> None:
    if proc.returncode is not None:
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, sig)  # the instance's session: px4 and the shell its rcS may still run
    with contextlib.suppress(ProcessLookupError):
        os.kill(pid, sig)


def _tail(text: bytes, lines: int = 6) -> str:
    return " | ".join(text.decode(errors="replace").strip().splitlines()[-lines:]) or "(no output)"


# --------------------------------------------------------------------------- ground truth


class _DisplayLink(asyncio.DatagramProtocol):
    """One instance's SIH display link: the latest true state, the mode, and command ACKs."""

    def __init__(self, index: int, datum: Datum):
        self.index = index
        self.datum = datum
        self.common, self.mav = _mavlink()
        self.transport: asyncio.DatagramTransport | None = None
        self.t_rx = -math.inf  # monotonic time of the last true state
        self.pos_enu_m = np.zeros(3)
        self.vel_enu_m_s = np.zeros(3)
        self.home_up_m: float | None = None  # the first true height: the vehicle's ground
        self.armed = False
        self.custom_mode: int | None = None  # from its HEARTBEAT (1 Hz)
        self.acks: dict[int, asyncio.Future] = {}
        self.param_waits: dict[str, asyncio.Future] = {}
        self.bad = 0

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink raises assorted errors on garbage
            self.bad += 1
            return
        for m in msgs:
            t = m.get_msgId()
            if t == self.common.MAVLINK_MSG_ID_HIL_STATE_QUATERNION:
                try:
                    p = geodetic_to_enu(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, self.datum)
                except FlockctlError:
                    self.bad += 1
                    continue
                self.pos_enu_m = p
                self.vel_enu_m_s = np.array([m.vy, m.vx, -m.vz], dtype=float) * 0.01
                if self.home_up_m is None:
                    self.home_up_m = float(p[2])
                self.t_rx = time.monotonic()
            elif t == self.common.MAVLINK_MSG_ID_HIL_ACTUATOR_CONTROLS:
                self.armed = bool(m.mode & _MAV_MODE_FLAG_SAFETY_ARMED)
            elif t == self.common.MAVLINK_MSG_ID_HEARTBEAT and m.autopilot == 12:
                self.custom_mode = int(m.custom_mode)
            elif t == self.common.MAVLINK_MSG_ID_COMMAND_ACK:
                fut = self.acks.get(int(m.command))
                if fut is not None and not fut.done():
                    fut.set_result(int(m.result))
            elif t == self.common.MAVLINK_MSG_ID_PARAM_VALUE:
                name = m.param_id.rstrip("\x00") if isinstance(m.param_id, str) else ""
                fut = self.param_waits.get(name)
                if fut is not None and not fut.done():
                    fut.set_result((float(m.param_value), int(m.param_type)))

    def send(self, msg) -> None:
        if self.transport is not None:
            self.transport.sendto(msg.pack(self.mav), ("127.0.0.1", DISPLAY_LOCAL_BASE + self.index))

    def snapshot(self, mode_name) -> dict[str, Any]:
        up = float(self.pos_enu_m[2]) - (self.home_up_m or 0.0)
        return {"id": self.index, "pos_enu_m": self.pos_enu_m.tolist(),
                "vel_enu_m_s": self.vel_enu_m_s.tolist(), "armed": self.armed,
                "landed_state": ON_GROUND if up < GROUND_HEIGHT_M else IN_AIR,
                "mode": mode_name(self.custom_mode), "custom_mode": self.custom_mode,
                "motor_failed": False}


class Px4Truth:
    """Every instance's SIH display link: ground truth as sim_bridge's truth snapshots.

    ``snapshot()`` -> the list of vehicle dicts sim_bridge's truth datagrams carry (``id``,
    ``pos_enu_m``, ``vel_enu_m_s``, ``armed``, ``landed_state``, ``mode``, ``motor_failed``), or
    None until every instance has sent a HEARTBEAT and a true state in the last ``stale_s``. ``landed_state`` is
    judged from SIH's true height above the vehicle's first reported one (its ground).
    """

    def __init__(self, n: int, datum: Datum, stale_s: float = 1.0):
        self.links = [_DisplayLink(i, datum) for i in range(n)]
        self.stale_s = stale_s
        self.motor_failed: set[int] = set()
        self._stack = contextlib.AsyncExitStack()

    async def __aenter__(self) -> Self:
        loop = asyncio.get_running_loop()
        try:
            for link in self.links:
                tr, _ = await loop.create_datagram_endpoint(
                    lambda link=link: link, local_addr=("127.0.0.1", DISPLAY_REMOTE_BASE + link.index))
                self._stack.callback(tr.close)
        except OSError as exc:
            await self._stack.aclose()
            raise Px4Error(f"SIH display port in use ({exc}): another PX4 ground-truth reader "
                           "runs on this machine") from exc
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self._stack.aclose()

    def snapshot(self) -> list[dict[str, Any]] | None:
        from flockctl.autopilot.port import decode_px4_custom_mode

        now = time.monotonic()
        if any(now - link.t_rx > self.stale_s or link.custom_mode is None for link in self.links):
            return None
        out = [link.snapshot(lambda c: decode_px4_custom_mode(c).name) for link in self.links]
        for v in out:
            v["motor_failed"] = v["id"] in self.motor_failed
        return out

    async def inject_failure(self, i: int, unit: str, kind: str, instance: int = 0,
                             timeout_s: float = 3.0) -> int | None:
        """PX4's own failure injection (MAV_CMD_INJECT_FAILURE, SYS_FAILURE_EN = 1) on vehicle
        ``i``: ``unit`` in FAILURE_UNIT ("gps", "motor"), ``kind`` in FAILURE_TYPE ("off", "ok"),
        ``instance`` 0 = all. Returns the COMMAND_ACK result (0 accepted), None without one."""
        link = self.links[i]
        msg = link.common.MAVLink_command_long_message(
            i + 1, 1, _MAV_CMD_INJECT_FAILURE, 0, FAILURE_UNIT[unit], FAILURE_TYPE[kind],
            instance, 0, 0, 0, 0)
        result = await _ask(link, link.acks, _MAV_CMD_INJECT_FAILURE, msg, timeout_s)
        if unit == "motor" and result == 0:
            (self.motor_failed.add if kind == "off" else self.motor_failed.discard)(i)
        return result

    async def set_param(self, i: int, name: str, value: float, timeout_s: float = 3.0) -> float:
        """Set PX4 parameter ``name`` on vehicle ``i`` (its type read first; PX4 encodes
        integers bytewise in PARAM_SET's float); returns the value PX4 echoes. Px4Error on no
        answer."""
        import struct

        link, c = self.links[i], self.links[i].common
        pid = name.encode()
        got = await _ask(link, link.param_waits, name,
                         c.MAVLink_param_request_read_message(i + 1, 1, pid, -1), timeout_s)
        if got is None:
            raise Px4Error(f"vehicle {i}: no PARAM_VALUE for {name} in {timeout_s:g} s")
        ptype = got[1]
        wire = (struct.unpack("<f", struct.pack("<i", int(value)))[0]
                if ptype == c.MAV_PARAM_TYPE_INT32 else float(value))
        got = await _ask(link, link.param_waits, name,
                         c.MAVLink_param_set_message(i + 1, 1, pid, wire, ptype), timeout_s)
        if got is None:
            raise Px4Error(f"vehicle {i}: PX4 did not echo {name} = {value:g} in {timeout_s:g} s")
        if ptype == c.MAV_PARAM_TYPE_INT32:
            return float(struct.unpack("<i", struct.pack("<f", got[0]))[0])
        return got[0]

    async def vehicle_fault(self, i: int, unit: str, kind: str) -> str:
        """A vehicle fault the way this PX4 build takes it; returns what was done.

        Motors: PX4's failure injection. GNSS: PX4's failure injection where the build answers
        it; v1.16 SIH answers none, so its simulated receiver is switched off instead
        (SIM_GPS_USED = 0 satellites; back on with 10, PX4 SITL's default; docs/px4_sitl.md)."""
        result = await self.inject_failure(i, unit, kind, timeout_s=1.5 if unit == "gps" else 3.0)
        if result is not None:
            return f"INJECT_FAILURE {unit} {kind}: " + ("accepted" if result == 0 else
                                                       f"refused (MAV_RESULT {result})")
        if unit != "gps":
            raise Px4Error(f"vehicle {i}: no COMMAND_ACK to INJECT_FAILURE {unit} {kind}")
        used = await self.set_param(i, "SIM_GPS_USED", 0 if kind == "off" else 10)
        return f"no INJECT_FAILURE for the GNSS on this build: SIM_GPS_USED = {used:g}"


async def _ask(link: _DisplayLink, waits: dict, key, msg, timeout_s: float):
    """Send ``msg`` every 0.5 s until ``waits[key]`` is answered; None after ``timeout_s``."""
    fut = asyncio.get_running_loop().create_future()
    waits[key] = fut
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            link.send(msg)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(min(0.5, max(deadline - time.monotonic(), 0.01))):
                    return await asyncio.shield(fut)
        return None
    finally:
        waits.pop(key, None)


def px4_failure(changes: Mapping[str, Any]) -> list[tuple[str, str]]:
    """A fault file's vehicle event (sim_bridge's fields) as PX4 failure injections
    ``[(unit, kind)]``; ValueError naming what PX4 cannot inject."""
    out: list[tuple[str, str]] = []
    for key, value in changes.items():
        if key == "gps" and value in ("lost", "ok"):
            out.append(("gps", "off" if value == "lost" else "ok"))
        elif key == "motor_failure" and isinstance(value, bool):
            out.append(("motor", "off" if value else "ok"))
        else:
            raise ValueError(f"vehicle fault {key} = {value!r} has no PX4 failure injection "
                             "(PX4: gps = \"lost\" / \"ok\", motor_failure = true / false)")
    return out


def homes_from_spawn(spawn_enu_m: np.ndarray, datum: Datum) -> list[tuple[float, float, float]]:
    """(lat, lon, alt) homes of vehicles spawned at (east, north) m about the datum, on its
    altitude."""
    from flockctl.frames import enu_to_geodetic

    spawn = np.asarray(spawn_enu_m, dtype=float)
    pos = np.concatenate([spawn[:, :2], np.zeros((len(spawn), 1))], axis=1)
    lat, lon, alt = enu_to_geodetic(pos, datum)
    return [(float(a), float(b), float(c)) for a, b, c in zip(lat, lon, alt, strict=True)]

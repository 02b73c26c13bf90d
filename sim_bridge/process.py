"""Run a bridge as a subprocess (``python -m sim_bridge``) from asyncio code.

async with BridgeProcess(["--vehicles", "10", "--base-port", "24540"]) as proc:
    proc.ready["api_local"]   # the JSON the CLI printed on its "sim-bridge ready" line
"""

from __future__ import annotations

import asyncio
import json
import shutil
import sys
from typing import Any

__all__ = ["BridgeProcess"]


class BridgeProcess:
    """A ``sim-bridge`` child process; ``ready`` holds its ports once started."""

    def __init__(self, args: list[str], startup_timeout_s: float = 30.0) -> None:
        self.args = list(args)
        self.timeout_s = startup_timeout_s
        self.proc: asyncio.subprocess.Process | None = None
        self.ready: dict[str, Any] = {}

    async def __aenter__(self) -> BridgeProcess:
        setpriv = shutil.which("setpriv")  # the bridge stops even if its parent is killed outright
        self.proc = await asyncio.create_subprocess_exec(
            *([setpriv, "--pdeathsig", "TERM", "--"] if setpriv else []),
            sys.executable,
            "-m",
            "sim_bridge",
            *self.args,
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
        )
        try:
            async with asyncio.timeout(self.timeout_s):
                while True:
                    line = await self.proc.stdout.readline()
                    if not line:
                        err = (await self.proc.stderr.read()).decode(errors="replace")
                        raise RuntimeError(f"sim-bridge exited before ready: {err.strip()}")
                    text = line.decode(errors="replace").strip()
                    if text.startswith("sim-bridge ready "):
                        self.ready = json.loads(text[len("sim-bridge ready ") :])
                        break
        except BaseException:
            await self._stop()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self._stop()

    async def _stop(self) -> None:
        if self.proc is None or self.proc.returncode is not None:
            return
        self.proc.terminate()
        try:
            async with asyncio.timeout(5.0):
                await self.proc.wait()
        except TimeoutError:
            self.proc.kill()
            await self.proc.wait()

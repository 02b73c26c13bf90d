"""Structured logs: one JSON object per line (``flockctl --log-format json ...``).

Each line carries ``t`` (UNIX time, s), ``level``, ``logger``, ``msg`` (the formatted message),
any fields passed with ``extra={...}``, and ``exc`` (the formatted traceback) when there is one::

    {"t": 1765630000.123, "level": "WARNING", "logger": "flockctl.agent.runner",
     "msg": "agent 3: safety hold: fix lost 3.2 s"}

The flight record (``flockctl.agent.record``) holds the per-tick numbers; the log holds the
events. Both are written by the agent, the log to stderr (``flockctl swarm`` puts each agent's
in ``logs/agent_<id>.jsonl``).
"""

from __future__ import annotations

import json
import logging
import math

# Attributes every LogRecord has; anything else on a record came from ``extra=``.
_STANDARD = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime", "taskName"}


def _plain(v):
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)  # JSON has no NaN/inf
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if hasattr(v, "tolist"):  # numpy arrays and scalars
        return _plain(v.tolist())
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return str(v)


class JsonLinesFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {"t": round(record.created, 6), "level": record.levelname, "logger": record.name,
               "msg": record.getMessage()}
        for k, v in vars(record).items():
            if k not in _STANDARD and not k.startswith("_"):
                out[k] = _plain(v)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, ensure_ascii=False)


def configure(level: int, fmt: str = "text") -> None:
    """Root logging for the CLIs: ``text`` (human) or ``json`` (one object per line)."""
    handler = logging.StreamHandler()
    if fmt == "json":
        handler.setFormatter(JsonLinesFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)

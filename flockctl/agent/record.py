"""Flight record: one CSV row per control tick, per agent (format in docs/agent.md).

Columns (ENU metres / m/s in the swarm's shared frame; NaN where not applicable)::

    wall_s        UNIX time of the tick
    t_model_s     time since the flock's start epoch (NaN before it)
    state         lifecycle state name
    pos_e,pos_n,pos_u      own measured position
    ref_e,ref_n            the law's reference position (field law), else NaN
    n_neighbors            neighbours inside the interaction radius
    n_known                neighbours in the table (heard within the timeout)
    nbr_age_max_s          oldest neighbour age in the table
    nbr_delay_s            mean age of the neighbours' references (swarm clock minus their stamps)
    acc_e,acc_n            the model's acceleration this tick
    cmd_e,cmd_n,cmd_u      the velocity setpoint sent (ENU; PX4 gets it as NED)
    action                 safety verdict while flying (continue | brake | hold | land | rtl),
                           else what the state does: hold | passive | link_lost | land | rtl
    flags                  '|'-joined reasons (guard, tether, breach, geofence, orphan, ...)
    n_orphans              orphans kept as obstacles by the safety layer (docs/agent.md)

One row per tick in every state that ticks (READY, FLOCKING, HOLD, PASSIVE, LINK_LOST, LANDING,
RTL). Rows are buffered and flushed about once a second; the file is closed on exit, whatever the
exit. ``read_record`` loads a file back as a dict of numpy arrays / lists.
"""

from __future__ import annotations

import csv
import io
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

COLUMNS = (
    "wall_s", "t_model_s", "state", "pos_e", "pos_n", "pos_u", "ref_e", "ref_n", "n_neighbors",
    "n_known", "nbr_age_max_s", "nbr_delay_s", "acc_e", "acc_n", "cmd_e", "cmd_n", "cmd_u", "action", "flags",
    "n_orphans",
)
_TEXT = {"state", "action", "flags"}
_KINDS = tuple((c, c in _TEXT) for c in COLUMNS)
_TEXT_AT = tuple(i for i, c in enumerate(COLUMNS) if c in _TEXT)
#: A row as the csv writer writes it when no text needs quoting (its default dialect: "\r\n").
_ROW_FORMAT = ",".join("%.3f" if c == "wall_s" else "%s" if c in _TEXT else "%.6g" for c in COLUMNS) + "\r\n"
_NEEDS_QUOTING = re.compile(r'[,"\r\n]')


class FlightRecorder:
    def __init__(self, path: Path | None, flush_every: int = 20):
        self.path = path
        self._fh: io.TextIOBase | None = None
        self._w: Any = None
        self._pending = 0
        self._flush_every = flush_every
        self.rows = 0
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(path, "w", newline="")
            self._w = csv.writer(self._fh)
            self._w.writerow(COLUMNS)

    def write(self, **row: Any) -> None:
        """One row: ``wall_s`` as ``%.3f``, the other numbers as ``%.6g`` (any None: nan), the text
        columns as given; a missing column is NaN (numbers) or empty (text). The row is formatted
        at once; a text that CSV must quote (or a non-text there) goes through the csv writer.
        Per tick and agent: ~3x cheaper than formatting column by column."""
        fh = self._fh
        if fh is None:
            return
        get, nan = row.get, math.nan
        vals = [get(c, "") if text else (nan if (v := get(c, nan)) is None else float(v))
                for c, text in _KINDS]
        texts = [vals[i] for i in _TEXT_AT]
        if all(type(t) is str for t in texts) and not _NEEDS_QUOTING.search("".join(texts)):
            fh.write(_ROW_FORMAT % tuple(vals))
        else:
            self._w.writerow([v if text else f"{v:.3f}" if c == "wall_s" else f"{v:.6g}"
                              for (c, text), v in zip(_KINDS, vals)])
        self.rows += 1
        self._pending += 1
        if self._pending >= self._flush_every:
            fh.flush()
            self._pending = 0

    def close(self) -> None:
        if self._fh is not None:
            self._fh.flush()
            self._fh.close()
            self._fh = None
            self._w = None

    def __enter__(self) -> "FlightRecorder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def read_record(path: Path) -> dict[str, Any]:
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    out: dict[str, Any] = {}
    for c in COLUMNS:
        vals = [r[c] for r in rows]
        out[c] = vals if c in _TEXT else np.array([float(v) for v in vals])
    return out

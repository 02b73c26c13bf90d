"""The flight record's rows: written at once, byte for byte what the csv writer wrote column by
column (the form before), and read back."""

from __future__ import annotations

import csv
import io
import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from flockctl.agent.record import _TEXT, COLUMNS, FlightRecorder, read_record


def csv_rows(rows: list[dict]) -> str:
    """The writer before: each column formatted on its own, then csv.writer (the reference)."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(COLUMNS)
    for row in rows:
        out = []
        for c in COLUMNS:
            v = row.get(c, "" if c in _TEXT else math.nan)
            if c == "wall_s":
                v = f"{float(v):.3f}"
            elif c not in _TEXT:
                v = f"{float(v):.6g}" if v is not None else "nan"
            out.append(v)
        w.writerow(out)
    return buf.getvalue()


number = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**6, 10**6), st.none(),
    st.floats(-1e6, 1e6).map(np.float64), st.floats(-1e6, 1e6, width=32).map(np.float32),
)
text = st.one_of(st.sampled_from(["FLOCKING", "continue", "guard|tether", ""]), st.text(max_size=8))
rows = st.lists(st.fixed_dictionaries(
    {"wall_s": st.floats(0, 2e9)},
    optional={c: (text if c in _TEXT else number) for c in COLUMNS if c != "wall_s"},
), max_size=6)


@settings(max_examples=300, deadline=None)
@given(rows=rows)
def test_rows_are_the_column_by_column_csv_bytes(tmp_path_factory, rows):
    path = tmp_path_factory.mktemp("rec") / "agent_1.csv"
    with FlightRecorder(path, flush_every=4) as rec:
        for row in rows:
            rec.write(**row)
    assert path.read_bytes() == csv_rows(rows).encode()


def test_a_record_reads_back(tmp_path):
    path = tmp_path / "agent_2.csv"
    with FlightRecorder(path) as rec:
        rec.write(wall_s=1.8e9 + 0.0504, t_model_s=1.25, state="FLOCKING", pos_e=np.float64(1.5),
                  n_neighbors=27, action="brake", flags="guard|tether", acc_e=None)
        rec.write(wall_s=1.8e9 + 0.1, state='odd, "quoted"\nname')
    got = read_record(path)
    assert got["state"] == ["FLOCKING", 'odd, "quoted"\nname'] and got["flags"] == ["guard|tether", ""]
    assert got["wall_s"][0] == 1800000000.050 and got["n_neighbors"][0] == 27
    assert got["t_model_s"][0] == 1.25 and math.isnan(got["t_model_s"][1]) and math.isnan(got["acc_e"][0])

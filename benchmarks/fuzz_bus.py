"""Fuzz the bus decoders: every payload kind (plain and sealed), the trailer, the receive path.

    python benchmarks/fuzz_bus.py [--n 100000] [--only codec|bus]

codec: ``Codec.decode`` (2D and 3D) and ``Authenticator.open`` on mutated payloads of every
kind and random bytes: PayloadError or a valid message that re-encodes to itself. bus: the
receive path of four in-memory buses (open, with limits, secure, digest-fed) on random keys:
never raises, logs no error, delivers no forged command/epoch on the secure bus and no
non-finite position. Zero crashes expected (docs/security.md).
"""

from __future__ import annotations

import sys

from hypothesis import strategies as st

from fuzz_run import run
from fuzz_targets import BusHarness, keys, payloads, target_codec

if __name__ == "__main__":
    sys.exit(run(__doc__, {
        "codec": (payloads(), None, lambda h, data: target_codec(data)),
        "bus": (st.tuples(keys(), payloads()), BusHarness, lambda h, kd: h.feed(*kd)),
    }))

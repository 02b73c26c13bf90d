"""Cost of payload authentication per message: the swarm-key MAC vs an Ed25519 signature.

    python benchmarks/bench_auth.py [--n 20000]

For a 3D state with its reference (the agent's 20 Hz message) and a command: encode alone,
seal (MAC or signature), open (check) and the whole receive path of a bus (check + decode).
The figures decide the design (flockctl/security/auth.py): an agent checks every neighbour's
state, and a flood of forged states must cost little to refuse. Times are per message, us,
median of 5 runs on this (shared) machine; ratios against the plain codec matter more than
the absolute values.
"""

from __future__ import annotations

import argparse
import statistics
import time

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from flockctl.frames import Datum
from flockctl.security import Authenticator
from flockctl.security.auth import MAX_VERIFY_PER_S
from flockctl.transport import AgentState, Codec, Command, CommandKind, Lifecycle


def per_call_us(fn, n: int) -> float:
    runs = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        runs.append((time.perf_counter() - t) / n * 1e6)
    return statistics.median(runs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=20000)
    args = ap.parse_args()
    n = args.n
    codec = Codec("bench", Datum(47.397742, 8.545594, 488.0).tag, 3)
    gcs = Ed25519PrivateKey.generate()
    key = bytes(32)
    sender = Authenticator(swarm_key=key, gcs_private=gcs)
    receiver = Authenticator(swarm_key=key, gcs_public=gcs.public_key())
    receiver._verify_budget._rate = 1e12  # measure the check itself, not the flood limit
    receiver._verify_budget._tokens = 1e12
    state = AgentState(agent_id=3, seq=1, t_s=1.8e9, pos_enu_m=(1.0, 2.0, 10.0),
                       lifecycle=Lifecycle.FLOCKING, ref_enu_m=(1.1, 2.1, 10.0))
    cmd = Command(kind=CommandKind.HOLD, command_id=1)
    rows = []
    for name, msg, scheme in (("state (3D + ref)", state, "HMAC-SHA256/128, swarm key"),
                              ("command", cmd, "Ed25519, ground station")):
        plain = codec.encode(msg)
        sealed = sender.seal(plain)
        enc = per_call_us(lambda: codec.encode(msg), n)
        dec = per_call_us(lambda: codec.decode(plain), n)
        m = n if scheme.startswith("HMAC") else max(n // 20, 200)
        seal = per_call_us(lambda: sender.seal(plain), m)
        check = per_call_us(lambda: receiver.open(sealed), m)
        rx = per_call_us(lambda: codec.decode(receiver.open(sealed).data), m)
        rows.append((name, scheme, len(plain), len(sealed), enc, dec, seal, check, rx))
    # the alternative not chosen for states: an Ed25519 signature per agent state
    plain = codec.encode(state)
    sig = gcs.sign(plain)
    pub = gcs.public_key()
    ed_verify = per_call_us(lambda: pub.verify(sig, plain), max(n // 20, 200))
    print("| message | scheme | bytes plain -> sealed | encode | decode | seal | check | check+decode |")
    print("|---|---|---|---|---|---|---|---|")
    for name, scheme, b0, b1, enc, dec, seal, check, rx in rows:
        print(f"| {name} | {scheme} | {b0} -> {b1} | {enc:.1f} | {dec:.1f} | {seal:.1f} | {check:.1f} | {rx:.1f} |")
    hmac_check = rows[0][7]
    print(f"\nEd25519 verify of a state (per-agent signatures, not chosen): {ed_verify:.1f} us"
          f" = {ed_verify / hmac_check:.0f}x the MAC check")
    # us per message x 10^4 messages/s = us x 1 % of a core
    print(f"refusing 10^4 forged states/s costs {hmac_check:.1f} % of a core with the MAC,"
          f" {ed_verify:.0f} % with signatures")
    print(f"signature checks of commands/epochs are rate-limited to {MAX_VERIFY_PER_S:g}/s per bus")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

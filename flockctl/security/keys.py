"""The swarm's keys: ``flockctl keys init``, the ``[security]`` config section, loading.

    keys/gcs.key        Ed25519 private key of the ground station (PEM, mode 0600; only on the GCS)
    keys/gcs.pub        its public key (PEM; on every agent)
    keys/swarm.key      32-byte swarm secret, hex (mode 0600; agents, relay, GCS)
    keys/tls/           CA, certificates and keys for Zenoh TLS (mutual authentication)
    keys/zenoh-*.json5  Zenoh config fragments: TLS endpoints and the key-space ACL

Paths in ``[security]`` are relative to the config file's directory.
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import math
import os
import secrets
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from flockctl.errors import ConfigError, ParameterError
from flockctl.transport.config import MAX_MESSAGE_BYTES, size_filter

__all__ = ["SecurityParams", "init_keys", "load_authenticator", "bus_limits"]


@dataclass(frozen=True)
class SecurityParams:
    """``[security]``: who may say what on the bus, and what is believed from anyone.

    Attributes:
        enabled: refuse every command/epoch not signed by the ground station's key and every
            state/p(0)/digest without the swarm key's MAC.
        keys_dir: where ``flockctl keys init`` wrote the keys (relative to the config file).
        command_window_s: a signed command sent longer ago (or ahead) than this is a replay.
        state_window_s: a state's time stamp further than this from the local clock is refused.
        max_neighbors: distinct agent ids any table keeps (a flood of fake ids cannot grow them).
        max_distance_m: positions farther than this from the datum are refused.
        max_neighbor_speed_m_s: a neighbour's position never moves faster on the bus.
        epoch_max_lead_s / epoch_max_age_s: a start epoch's t0 must lie in
            [now - age, now + lead] of the local clock.
        mavlink_signing: sign the agent's MAVLink 2 link with the key in
            ``keys_dir/mavlink.key`` (pymavlink link only; the autopilot must hold the same key).
    """

    enabled: bool = False
    keys_dir: str = "keys"
    command_window_s: float = 30.0
    state_window_s: float = 5.0
    max_neighbors: int = 128
    max_distance_m: float = 5000.0
    max_neighbor_speed_m_s: float = 15.0
    epoch_max_lead_s: float = 60.0
    epoch_max_age_s: float = 86400.0
    mavlink_signing: bool = False
    base_dir: str = ""  # set by the loader: the config file's directory

    def __post_init__(self) -> None:
        for name in ("enabled", "mavlink_signing"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(name, f"must be true or false, got {getattr(self, name)!r}")
        bounds = {"command_window_s": (0.5, 600.0), "state_window_s": (0.1, 600.0),
                  "max_distance_m": (10.0, 100_000.0), "max_neighbor_speed_m_s": (0.5, 100.0),
                  "epoch_max_lead_s": (1.0, 86400.0), "epoch_max_age_s": (60.0, 30 * 86400.0)}
        for name, (lo, hi) in bounds.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or not lo <= v <= hi:
                raise ParameterError(name, f"must be a number in [{lo:g}, {hi:g}], got {v!r}")
        v = self.max_neighbors
        if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 4096:
            raise ParameterError("max_neighbors", f"must be an integer in [1, 4096], got {v!r}")
        if not isinstance(self.keys_dir, str) or not self.keys_dir:
            raise ParameterError("keys_dir", f"must be a directory path, got {self.keys_dir!r}")

    @property
    def keys_path(self) -> Path:
        p = Path(self.keys_dir).expanduser()
        return p if p.is_absolute() or not self.base_dir else Path(self.base_dir) / p

    def with_(self, **changes: Any) -> "SecurityParams":
        return replace(self, **changes)


def bus_limits(sec: SecurityParams, neighbor_timeout_s: float = 1.5):
    """The BusLimits an agent's bus runs with."""
    from flockctl.transport.guard import BusLimits

    return BusLimits(
        max_neighbors=sec.max_neighbors, max_distance_m=sec.max_distance_m,
        state_window_s=sec.state_window_s, max_neighbor_speed_m_s=sec.max_neighbor_speed_m_s,
        stale_s=neighbor_timeout_s, epoch_max_lead_s=sec.epoch_max_lead_s,
        epoch_max_age_s=sec.epoch_max_age_s, command_window_s=sec.command_window_s,
        max_command_speed_m_s=10.0,  # AgentParams' migration bound
    )


# ---------------------------------------------------------------------------------- files


def _write_secret(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    os.chmod(path, 0o600)


def _read(path: Path, what: str) -> bytes:
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{what} not found (run 'flockctl keys init --out {path.parent}')",
                          file=str(path)) from None
    except OSError as exc:
        raise ConfigError(f"cannot read {what}: {exc}", file=str(path)) from None


def load_swarm_key(path: Path) -> bytes:
    text = _read(path, "swarm key").strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        raise ConfigError("swarm key must be hex", file=str(path)) from None
    if len(key) < 16:
        raise ConfigError(f"swarm key is {len(key)} bytes; at least 16 needed", file=str(path))
    return key


def load_gcs_public(path: Path):
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
    from cryptography.hazmat.primitives.serialization import load_pem_public_key

    try:
        key = load_pem_public_key(_read(path, "ground-station public key"))
    except ValueError as exc:
        raise ConfigError(f"not a PEM public key: {exc}", file=str(path)) from None
    if not isinstance(key, Ed25519PublicKey):
        raise ConfigError("ground-station key must be Ed25519", file=str(path))
    return key


def gcs_public_hex(sec: SecurityParams) -> str | None:
    """The ground station's Ed25519 public key, raw bytes in hex (security off: None): what a
    recording keeps so that replay believes only the epochs the ground station signed."""
    if not sec.enabled:
        return None
    from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

    d = sec.keys_path
    pub = load_gcs_public(d / "gcs.pub") if (d / "gcs.pub").exists() else \
        load_gcs_private(d / "gcs.key").public_key()
    return pub.public_bytes(Encoding.Raw, PublicFormat.Raw).hex()


def load_gcs_private(path: Path):
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import load_pem_private_key

    try:
        key = load_pem_private_key(_read(path, "ground-station private key"), password=None)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"not an unencrypted PEM private key: {exc}", file=str(path)) from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigError("ground-station key must be Ed25519", file=str(path))
    return key


def load_authenticator(sec: SecurityParams, *, ground_station: bool = False, clock=None,
                       monotonic=None):
    """The Authenticator of an agent (``ground_station`` False) or of the ground station / relay.

    Security off: None (plain payloads, trailers of others ignored). On: the swarm key and
    the GCS public key (agents) or private key (ground station); missing files are a
    ConfigError naming the file.
    """
    if not sec.enabled:
        return None
    from flockctl.security.auth import Authenticator

    d = sec.keys_path
    swarm_key = load_swarm_key(d / "swarm.key")
    kw: dict[str, Any] = {}
    if clock is not None:
        kw["clock"] = clock
    if monotonic is not None:
        kw["monotonic"] = monotonic
    if ground_station:
        priv = load_gcs_private(d / "gcs.key")
        return Authenticator(swarm_key=swarm_key, gcs_private=priv, required=True, **kw)
    return Authenticator(swarm_key=swarm_key, gcs_public=load_gcs_public(d / "gcs.pub"),
                         required=True, **kw)


def load_mavlink_key(sec: SecurityParams) -> bytes | None:
    """The 32-byte MAVLink 2 signing key, or None if signing is off."""
    if not sec.mavlink_signing:
        return None
    path = sec.keys_path / "mavlink.key"
    text = _read(path, "MAVLink signing key").strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        raise ConfigError("MAVLink signing key must be hex", file=str(path)) from None
    if len(key) != 32:
        raise ConfigError(f"MAVLink signing key is {len(key)} bytes; 32 needed", file=str(path))
    return key


# ---------------------------------------------------------------------------------- init


def _tls(out: Path, swarm: str, agents: int, hosts: list[str], days: int) -> list[Path]:
    """A swarm CA and one certificate per identity (router, gcs, agent-<id>)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    tls = out / "tls"
    tls.mkdir(parents=True, exist_ok=True)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"flockctl {swarm}"),
                          x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def pem_key(k) -> bytes:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name(f"{swarm} CA")).issuer_name(name(f"{swarm} CA"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=days))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                       content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    written = [tls / "ca.pem", tls / "ca.key"]
    (tls / "ca.pem").write_bytes(ca.public_bytes(serialization.Encoding.PEM))
    _write_secret(tls / "ca.key", pem_key(ca_key))
    sans: list[x509.GeneralName] = []
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    for ident in ["router", "gcs"] + [f"agent-{i}" for i in range(agents)]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(ident)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5))
                .not_valid_after(now + datetime.timedelta(days=days))
                .add_extension(x509.SubjectAlternativeName([x509.DNSName(ident), *sans]), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        (tls / f"{ident}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_secret(tls / f"{ident}.key", pem_key(key))
        written += [tls / f"{ident}.pem", tls / f"{ident}.key"]
    return written


def zenoh_fragments(swarm: str, agents: int, router_endpoint: str,
                    tls_dir: str = "tls") -> dict[str, dict[str, Any]]:
    """Zenoh config fragments (JSON5-compatible JSON): the router's and one per identity.

    The router listens on TLS with client certificates required (mutual authentication) and
    enforces the key-space ACL by certificate common name: only ``gcs`` may put ``cmd`` and
    ``epoch``; ``agent-<i>`` may put only its own ``state/<i>``, ``init/<i>``, ``ack/<i>`` and liveliness.
    """
    root = f"flock/{swarm}"

    def tls(ident: str, listen: bool) -> dict[str, Any]:
        t: dict[str, Any] = {"root_ca_certificate": f"{tls_dir}/ca.pem",
                             "enable_mtls": True,
                             "connect_certificate": f"{tls_dir}/{ident}.pem",
                             "connect_private_key": f"{tls_dir}/{ident}.key"}
        if listen:
            t.update({"listen_certificate": f"{tls_dir}/{ident}.pem",
                      "listen_private_key": f"{tls_dir}/{ident}.key"})
        return {"transport": {"link": {"tls": t}}}

    rules = [
        # the router delivers everything of the swarm to every authenticated identity
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable",
                      "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
         "key_exprs": [f"{root}/**"]},
        # everyone may subscribe, query, and serve the p(0)/epoch/command caches (signed payloads)
        {"id": "listen", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_queryable", "query", "liveliness_query",
                      "declare_liveliness_subscriber"],
         "key_exprs": [f"{root}/**"]},
        {"id": "serve-caches", "permission": "allow", "flows": ["ingress"], "messages": ["reply"],
         "key_exprs": [f"{root}/init/**", f"{root}/epoch", f"{root}/cmd"]},
        {"id": "gcs-commands", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
         "key_exprs": [f"{root}/cmd", f"{root}/epoch", f"{root}/digest"]},
    ]
    subjects = [{"id": "gcs", "cert_common_names": ["gcs"]}]
    common = ["deliver", "listen", "serve-caches"]
    policies = [{"rules": [*common, "gcs-commands"], "subjects": ["gcs"]}]
    for i in range(agents):
        rules.append({"id": f"own-{i}", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "liveliness_token"],
                      "key_exprs": [f"{root}/state/{i}", f"{root}/init/{i}", f"{root}/ack/{i}",
                                    f"{root}/alive/{i}"]})
        subjects.append({"id": f"agent-{i}", "cert_common_names": [f"agent-{i}"]})
        policies.append({"rules": [*common, f"own-{i}"], "subjects": [f"agent-{i}"]})
    router = {"mode": "router", "listen": {"endpoints": [router_endpoint]}, **tls("router", True),
              # large messages dropped on the way in, before they reach any agent's link
              "low_pass_filter": size_filter(MAX_MESSAGE_BYTES),
              "access_control": {"enabled": True, "default_permission": "deny", "rules": rules,
                                 "subjects": subjects, "policies": policies}}
    out = {"router": router}
    for ident in ["gcs"] + [f"agent-{i}" for i in range(agents)]:
        out[ident] = {"mode": "client", "connect": {"endpoints": [router_endpoint]}, **tls(ident, False)}
    return out


def init_keys(out: str | Path, *, swarm: str = "demo", agents: int = 10, tls: bool = True,
              hosts: tuple[str, ...] = ("127.0.0.1", "localhost"),
              router_endpoint: str = "tls/127.0.0.1:7447", days: int = 365,
              force: bool = False) -> list[Path]:
    """Generate a swarm's keys under ``out``; returns the files written. Refuses to overwrite
    existing keys unless ``force``."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    d = Path(out)
    if (d / "gcs.key").exists() and not force:
        raise ConfigError("keys exist already (use --force to replace them)", file=str(d / "gcs.key"))
    d.mkdir(parents=True, exist_ok=True)
    gcs = Ed25519PrivateKey.generate()
    _write_secret(d / "gcs.key", gcs.private_bytes(serialization.Encoding.PEM,
                                                   serialization.PrivateFormat.PKCS8,
                                                   serialization.NoEncryption()))
    (d / "gcs.pub").write_bytes(gcs.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    _write_secret(d / "swarm.key", secrets.token_bytes(32).hex().encode() + b"\n")
    _write_secret(d / "mavlink.key", secrets.token_bytes(32).hex().encode() + b"\n")
    written = [d / "gcs.key", d / "gcs.pub", d / "swarm.key", d / "mavlink.key"]
    if tls:
        written += _tls(d, swarm, agents, list(hosts), days)
        frags = zenoh_fragments(swarm, agents, router_endpoint, str((d / "tls").resolve()))
        for ident, frag in frags.items():
            p = d / f"zenoh-{ident}.json5"
            p.write_text(json.dumps(frag, indent=2) + "\n")
            written.append(p)
    return written


def bus_options(cfg, *, ground_station: bool = False, clock=None, monotonic=None) -> dict[str, Any]:
    """Keyword arguments for a bus of this config (``ZenohBus(..., **bus_options(cfg))``):
    the limits of ``[security]`` and, if enabled, the authenticator (an agent's, or the ground
    station's / relay's with ``ground_station``)."""
    sec = cfg.security
    return {"limits": bus_limits(sec, cfg.agent.neighbor_timeout_s),
            "auth": load_authenticator(sec, ground_station=ground_station, clock=clock,
                                       monotonic=monotonic)}

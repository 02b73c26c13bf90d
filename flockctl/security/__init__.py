"""Security of the swarm: payload authentication, key files, ``flockctl keys init``.

    from flockctl.security import Authenticator, SecurityParams, load_keys

See docs/security.md for what is protected, against whom, and what is not.
"""

from __future__ import annotations

from flockctl.security.auth import AUTH_FLAG, Authenticator, AuthError, Opened, open_payload
from flockctl.security.keys import SecurityParams, bus_options, gcs_public_hex, init_keys, load_authenticator

__all__ = [
    "gcs_public_hex",
    "AUTH_FLAG",
    "AuthError",
    "Authenticator",
    "Opened",
    "SecurityParams",
    "bus_options",
    "init_keys",
    "load_authenticator",
    "open_payload",
]

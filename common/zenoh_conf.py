"""Zenoh session configuration for common.bus: profiles, endpoints, closing at exit.

Profiles are deploy/zenoh/<name>.json5 (FLEXFORM_ZENOH_PROFILE, default "local");
connect/listen endpoints come from arguments or FLEXFORM_ZENOH_CONNECT /
FLEXFORM_ZENOH_LISTEN (comma-separated); Zenoh's thread pools from ZENOH_RUNTIME
(default RUNTIME below).
"""

from __future__ import annotations

import os
import re
import threading
import weakref
from collections.abc import Iterable
from pathlib import Path

from common.env import ENV_ZENOH_PROFILE

PROFILE_DIR = Path(__file__).resolve().parent.parent / "deploy" / "zenoh"

# Zenoh's thread pools (its ZRuntime, read once per process from this variable, RON syntax).
# Its acceptor and network runtimes each keep a thread that woke once per control tick in
# every node (per-thread context switches, paper-s1 lockstep); handed over to the receive
# runtime, that work runs on threads that are awake anyway. Measured: lockstep real-time
# factor 3.43/3.66/3.59 -> 3.75/3.79/3.75 (alternating runs). A ZENOH_RUNTIME already set wins.
ENV_RUNTIME = "ZENOH_RUNTIME"
RUNTIME = "(acc: (handover: rx), net: (handover: rx))"


def set_runtime() -> None:
    """ZENOH_RUNTIME for this process (and its children) unless already set."""
    os.environ.setdefault(ENV_RUNTIME, RUNTIME)

# Zenoh ignores a malformed connect endpoint silently; catch the common slips here.
_ENDPOINT_RE = re.compile(r"^(tcp|udp|tls|quic|ws)/(\[[0-9a-fA-F:.]+\]|[^\s/:\[\]]+):\d{1,5}(#\S*)?$")


def endpoints(arg: Iterable[str] | None, env: str) -> list[str] | None:
    if arg is not None:
        eps, source = [str(e) for e in arg], "argument"
    elif (value := os.environ.get(env)) is not None:
        eps, source = [e.strip() for e in value.split(",") if e.strip()], env
    else:
        return None
    for e in eps:
        if e.split("/", 1)[0] in ("tcp", "udp", "tls", "quic", "ws") and not _ENDPOINT_RE.match(e):
            raise ValueError(f"{source}: Zenoh endpoint {e!r} is not like tcp/127.0.0.1:7447")
    return eps


def profile_path(profile: str | os.PathLike | None) -> Path:
    profile = profile or os.environ.get(ENV_ZENOH_PROFILE) or "local"
    path = Path(profile)
    if path.suffix != ".json5":
        path = PROFILE_DIR / f"{profile}.json5"
    if not path.is_file():
        raise FileNotFoundError(f"Zenoh profile {profile!r} not found at {path}")
    return path


def close_at_exit(bus) -> None:
    # A callback subscriber owns a non-daemon thread that threading._shutdown joins before
    # atexit runs: the interpreter hangs at exit unless the session is closed first.
    ref = weakref.ref(bus)

    def close() -> None:
        if (b := ref()) is not None:
            b.close()

    register = getattr(threading, "_register_atexit", None)
    try:
        (register or __import__("atexit").register)(close)
    except RuntimeError:  # interpreter already shutting down
        pass

"""Every Zenoh key expression of flexform, spelled in one place.

All keys live under ``flexform/<ns>/``. Build them with ``Topics(ns)``; turn a
received key back into (kind, robot index / service) with ``Topics.parse`` or
the module-level ``parse_key`` / ``parse_robot_key``. Robot indices are 0-based.
A method taking ``i: int | None`` returns the wildcard ``*`` for ``None``.
"""

from __future__ import annotations

import re
from enum import StrEnum
from typing import NamedTuple

ROOT = "flexform"

# Zenoh reserves these in key expressions; a namespace holding one would alias other stacks.
_BAD_NS_CHARS = set("/*$#?@")
_SERVICE_RE = re.compile(r"^[A-Za-z0-9_.\-]+$")


class Kind(StrEnum):
    """What a key carries; also the key of ``messages.TYPE_BY_KIND``."""

    CLOCK = "clock"
    ODOM = "odom"
    ACTUATION = "actuation"
    DETECTIONS = "detections"
    SHEET = "sheet"
    EVENTS = "events"
    TRUTH = "truth"
    STATE = "state"
    CMD = "cmd"
    TRACKS = "tracks"
    STATUS = "controller_status"
    TARGET = "target"
    FAULTS = "faults"
    ALIVE = "alive"


# Relative key (under flexform/<ns>/) of every kind without an index.
_FIXED = {
    "world/clock": Kind.CLOCK,
    "world/obstacles/detections": Kind.DETECTIONS,
    "world/sheet": Kind.SHEET,
    "world/events": Kind.EVENTS,
    "supervisor/events": Kind.EVENTS,  # restarts, the halt request (its own key: its own seq)
    "world/truth": Kind.TRUTH,
    "obstacles/tracks": Kind.TRACKS,
    "controller/status": Kind.STATUS,
    "target": Kind.TARGET,
    "admin/faults": Kind.FAULTS,
}
# Per-robot kinds: (prefix, suffix) around the index.
_ROBOT = {
    ("world/robot", "odom"): Kind.ODOM,
    ("world/robot", "actuation"): Kind.ACTUATION,
    ("robot", "state"): Kind.STATE,
    ("robot", "cmd"): Kind.CMD,
}
ROBOT_KINDS = frozenset(_ROBOT.values())
ROBOT_TOPICS = frozenset({"odom", "actuation", "state", "cmd"})  # Topics methods taking a robot index

# The liveliness names (alive/<name>) of a stack's services; a per-robot process is <name>-<i>.
WORLD = "world"
DRIVER = "driver"
TRACKER = "tracker"
CONTROLLER = "controller"
RECORDER = "recorder"
SUPERVISOR = "supervisor"
ROUTER = "router"  # a secure run's Zenoh router (services.router)


def relative(topic: str, i: int | None = None) -> str:
    """The key of a Topics method under flexform/<ns>/: relative("cmd") = "robot/*/cmd"."""
    make = getattr(Topics("ns"), topic)
    return (make(i) if topic in ROBOT_TOPICS else make()).split("/", 2)[2]


def robot_service(name: str, i: int | None) -> str:
    """<name>-<i>: the process of robot i (None: the pattern <name>-* of all of them)."""
    return f"{name}-{'*' if i is None else i}"


def robot_host(name: str, robots) -> str:
    """<name>s-<first>-<last>: the process that serves robots first..last (robots_per_process > 1)."""
    return f"{name}s-{robots[0]}-{robots[-1]}"


def driver(i: int | None = None) -> str:
    """driver-<i>, or the pattern driver-* for None."""
    return robot_service(DRIVER, i)


class ParsedKey(NamedTuple):
    ns: str
    kind: Kind
    robot: int | None = None  # for per-robot kinds
    service: str | None = None  # for Kind.ALIVE


def validate_ns(ns: str) -> str:
    """Return ns if it is a usable namespace, else raise ValueError saying why."""
    if not isinstance(ns, str) or not ns:
        raise ValueError(f"namespace must be a non-empty string, got {ns!r}")
    bad = sorted(set(ns) & _BAD_NS_CHARS)
    if bad or any(c.isspace() or not c.isprintable() for c in ns):
        raise ValueError(f"namespace {ns!r} holds forbidden characters {bad or 'whitespace'}")
    return ns


def validate_service(service: str) -> str:
    if not isinstance(service, str) or not _SERVICE_RE.match(service):
        raise ValueError(f"service name {service!r} must match {_SERVICE_RE.pattern}")
    return service


def _index(i: int | None) -> str:
    if i is None:
        return "*"
    if isinstance(i, bool) or not isinstance(i, int) or i < 0:
        raise ValueError(f"robot index must be an int >= 0 or None, got {i!r}")
    return str(i)


class Topics:
    """Key expressions of one stack namespace."""

    def __init__(self, ns: str):
        self.ns = validate_ns(ns)
        self.prefix = f"{ROOT}/{ns}"

    def _k(self, rel: str) -> str:
        return f"{self.prefix}/{rel}"

    def all(self) -> str:
        return self._k("**")

    # world
    def clock(self) -> str:
        return self._k("world/clock")

    def odom(self, i: int | None = None) -> str:
        return self._k(f"world/robot/{_index(i)}/odom")

    def actuation(self, i: int | None = None) -> str:
        return self._k(f"world/robot/{_index(i)}/actuation")

    def detections(self) -> str:
        return self._k("world/obstacles/detections")

    def sheet(self) -> str:
        return self._k("world/sheet")

    def events(self) -> str:
        return self._k("world/events")

    def truth(self) -> str:
        return self._k("world/truth")

    def supervisor_events(self) -> str:
        """The supervisor's events: a restart, the request that the world end the run (halt)."""
        return self._k("supervisor/events")

    # robots / drivers
    def state(self, i: int | None = None) -> str:
        return self._k(f"robot/{_index(i)}/state")

    def cmd(self, i: int | None = None) -> str:
        return self._k(f"robot/{_index(i)}/cmd")

    # tracker, controller, operator
    def tracks(self) -> str:
        return self._k("obstacles/tracks")

    def status(self) -> str:
        return self._k("controller/status")

    def target(self) -> str:
        return self._k("target")

    def faults(self) -> str:
        return self._k("admin/faults")

    def supervisor_files(self, host: str | None = None) -> str:
        """A joined host's supervisor's queryable: its share of the run folder (deploy/run_files.py),
        or ``*`` for every joined host."""
        return self._k(f"supervisor/files/{'*' if host is None else validate_service(host)}")

    def recorder_received(self) -> str:
        """The recorder's queryable: how many messages it has taken (a replay's end-of-stream check)."""
        return self._k("recorder/received")

    def hello(self, service: str | None = None) -> str:
        """The start-up handshake's key of one service (common.bus.Bus.hello), or ``*`` for all:
        outside flexform/<ns>/, so that no observer of the namespace (the recorder's **) matches it."""
        return f"{ROOT}-hello/{self.ns}/{'*' if service is None else validate_service(service)}"

    def alive(self, service: str | None = None) -> str:
        """Liveliness token key of one service, or ``alive/*`` for all."""
        return self._k(f"alive/{'*' if service is None else validate_service(service)}")

    def for_kind(self, kind: Kind | str, i: int | None = None) -> str:
        """Key of ``kind`` (robot index ``i`` for per-robot kinds)."""
        kind = Kind(kind)
        if kind is Kind.ALIVE:
            raise ValueError("use Topics.alive(service) for liveliness keys")
        if kind in ROBOT_KINDS:
            (pre, suf) = next(ps for ps, k in _ROBOT.items() if k is kind)
            return self._k(f"{pre}/{_index(i)}/{suf}")
        return self._k(next(rel for rel, k in _FIXED.items() if k is kind))

    def parse(self, key: str) -> ParsedKey:
        """Parse a concrete key of this namespace; ValueError for anything else."""
        parsed = parse_key(key)
        if parsed.ns != self.ns:
            raise ValueError(f"key {key!r} is not in namespace {self.ns!r}")
        return parsed


def parse_key(key: str) -> ParsedKey:
    """Parse a concrete flexform key (no wildcards); ValueError if it is not one."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise ValueError(f"key {key!r} is not under {ROOT}/<ns>/")
    ns, rel = parts[1], parts[2:]
    validate_ns(ns)
    joined = "/".join(rel)
    if joined in _FIXED:
        return ParsedKey(ns, _FIXED[joined])
    if len(rel) == 2 and rel[0] == "alive":
        return ParsedKey(ns, Kind.ALIVE, service=validate_service(rel[1]))
    for n_pre in (1, 2):
        if len(rel) == n_pre + 2:
            kind = _ROBOT.get(("/".join(rel[:n_pre]), rel[-1]))
            idx = rel[n_pre]
            # Canonical decimal only, so "robot/01/cmd" and "robot/1/cmd" never both exist.
            if kind is not None and idx.isdigit() and str(int(idx)) == idx:
                return ParsedKey(ns, kind, robot=int(idx))
    raise ValueError(f"key {key!r} is not a flexform key")


def parse_robot_key(key: str) -> tuple[Kind, int]:
    """(kind, robot index) of a per-robot key; ValueError otherwise."""
    parsed = parse_key(key)
    if parsed.robot is None:
        raise ValueError(f"key {key!r} is not a per-robot key")
    return parsed.kind, parsed.robot

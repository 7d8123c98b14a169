"""Declared ports: what a service reads and writes, the tick barrier, and the stack's graph.

A service says at the top of its node what it takes and gives::

    PORTS = Ports("driver", per_robot=True, inputs={
        "odom": In("odom", Odom, Role.TICK, owner=WORLD, own=True),
        "cmd": In("cmd", Cmd, Role.TICK, owner=CONTROLLER, own=True, wake=True),
    }, outputs={"state": Out("state", State, own=True), "actuation": Out("actuation", Actuation, own=True)})

A port's topic is a ``common.topics.Topics`` method ("odom", "state", ...); a per-robot
topic (ROBOT_TOPICS) is one key per robot, and ``own`` narrows it to the node's robot.
Roles: ``TICK``, required every tick from every live owner (the lockstep barrier waits
for it); ``LATEST``, the newest value whenever it comes (the bus keeps only the newest);
``EVENT``, every message in order. A TICK input names its owner, the liveliness name of
the process that publishes it (``driver`` for a per-robot topic: driver-<i> owns key i).

``Node(PORTS, args, robot=...)`` opens the process's Bus and declares every port in that
order (subscriptions, publishers, then the owners' presence). Then:

- ``node.publish(port, msg)``: on the port's key (a per-robot port: msg.robot's key);
- ``node.missing(tick, *ports)``: the owners that are alive and whose message of that tick
  has not crossed Zenoh yet (delivered, or withheld by the fault layer);
- ``node.wait(tick, *ports, deadline=..., take=...)``: the lockstep barrier: hands every
  delivery to ``take`` until nothing is missing, ``done()`` holds, or the wall deadline.

``Graph`` puts the ports of a stack's processes together: who publishes what, who needs it
every tick; ``problems()`` names a required input nobody in the stack publishes (the
supervisor refuses such a stack before it starts anything); ``text()`` and ``mermaid()``
draw it (`flexform graph`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum

from common.stats import Hops, StatsFile, fault_counts
from common.topics import ROBOT_TOPICS, robot_service
from common.topics import relative as relative_key
from common.wake import VIOLATIONS

log = logging.getLogger("flexform.dataflow")


class Role(StrEnum):
    TICK = "tick"  # required every tick from every live owner
    LATEST = "latest"  # the newest value
    EVENT = "event"  # every message, in order


@dataclass(frozen=True)
class In:
    topic: str  # a Topics method name: "odom", "state", "all", ...
    msg: type | None  # the message type (None: the type each key carries, e.g. "all")
    role: Role = Role.EVENT
    owner: str | None = None  # TICK: who publishes it (per-robot topic: <owner>-<i> owns key i)
    own: bool = False  # a per-robot topic: only this node's robot's key
    wake: bool | str = False  # the loop sleeps in this subscription's channel (True, or "lockstep")
    capacity: int = 10_000

    def __post_init__(self):
        if self.role is Role.TICK and not self.owner:
            raise ValueError(f"input {self.topic!r}: a TICK input names its owner")


@dataclass(frozen=True)
class Out:
    topic: str
    msg: type
    own: bool = False  # a per-robot topic: only this node's robot's key
    reliable: bool = True


@dataclass(frozen=True)
class Ports:
    service: str  # the process's name in a stack (a per-robot one: <service>-<i>)
    inputs: dict[str, In] = field(default_factory=dict)
    outputs: dict[str, Out] = field(default_factory=dict)
    per_robot: bool = False

    def name(self, robot: int | None) -> str:
        return robot_service(self.service, robot) if self.per_robot else self.service


def _keys(topics, topic: str, own: bool, robots: tuple[int, ...], n: int) -> list[tuple[int | None, str]]:
    """(robot index or None, key) of one port."""
    make = getattr(topics, topic)
    if topic not in ROBOT_TOPICS:
        return [(None, make())]
    return [(i, make(i)) for i in (robots if own else range(n))]


def _owner(port: In, robot: int | None) -> str:
    return robot_service(port.owner, robot) if robot is not None and not port.own else port.owner


class Node:
    """The ports of one process, declared on its Bus (see the module docstring).

    Also what every node keeps: SIGINT/SIGTERM stop the loop (``stopping``), one-way latency
    per hop from each TICK input's owner (``hops``), and <run>/stats/<name>.json (``stats``).
    """

    def __init__(self, ports: Ports, bus, *, n: int, robot: int | None = None,
                 robots: Iterable[int] | None = None, realtime: bool = False):
        """robot: a per-robot process's robot; robots: a host's (several; its ``own`` ports
        then have one subscription per robot, none a waker, and its name is the bus's)."""
        host = robots is not None
        robots = tuple(robots) if host else (() if robot is None else (robot,))
        self.ports, self.bus, self.n, self.robot, self.robots = ports, bus, n, robot, robots
        self.name, self.realtime = (bus.service if host else ports.name(robot)), realtime
        bus.install_signal_handlers()
        T = bus.topics
        self.hops, self.stats_file = Hops(), StatsFile(self.name)
        self.sub: dict[str, object] = {}
        self._needs: dict[str, list[tuple[str, str]]] = {}  # TICK port -> [(key, owner)]
        self._port_of: dict[str, tuple[str, str | None]] = {}  # key -> (port, hop name)
        for name, p in ports.inputs.items():
            if p.topic == "all":
                continue  # an observer of everything takes its samples its own way (the recorder)
            keys = _keys(T, p.topic, p.own, robots, n)
            hop = f"{p.owner}->{ports.service}" if p.owner else None
            self._port_of.update({key: (name, hop) for _, key in keys})
            if p.topic not in ROBOT_TOPICS:
                exprs = [keys[0][1]]
            else:
                exprs = [key for _, key in keys] if p.own else [getattr(T, p.topic)(None)]
            wake = (p.wake is True or (p.wake == "lockstep" and not realtime)) and len(exprs) == 1
            # a host's own port: one subscription per robot (the first is where a loop sleeps)
            subs = [bus.subscribe(e, p.msg, latest_only=p.role is Role.LATEST, n_robots=n,
                                  capacity=p.capacity, wake=wake) for e in exprs]
            self.sub[name] = subs[0]
            if p.role is Role.TICK:
                self._needs[name] = [(key, _owner(p, i)) for i, key in keys]
        self._pub: dict[str, dict[int | None, object]] = {}
        for name, p in ports.outputs.items():
            self._pub[name] = {i: bus.publisher(key, p.msg, reliable=p.reliable)
                               for i, key in _keys(T, p.topic, p.own, robots, n)}
        # one presence watch per owner pattern (driver-*, controller, ...)
        patterns = {f"{p.owner}-*" if (p.topic in ROBOT_TOPICS and not p.own) else p.owner
                    for p in ports.inputs.values() if p.role is Role.TICK}
        self._watch = {pat: bus.watch_alive(pat) for pat in sorted(patterns)}
        bus.hello()  # after every subscription: a peer matching it has them all

    @property
    def stopping(self) -> bool:
        return self.bus.stopping

    def announce(self, consumers: str | Iterable[str] = (), timeout: float = 60.0) -> list[str]:
        """Declare this process ready, its liveliness token, once every one of ``consumers`` has
        heard it (the start-up handshake: their subscriptions have reached this process, so what
        it publishes reaches them; ``Bus.wait_heard_by``), or after timeout s (a dead consumer must
        not keep it from working: it is said in the log). "Alive" then implies "listening" and
        "heard by whoever needs me". Returns the consumers not heard from."""
        if isinstance(consumers, str):  # the command line's --consumers a,b,c
            consumers = [c for c in consumers.split(",") if c]
        consumers = list(consumers)
        t0 = time.monotonic()
        unheard = self.bus.wait_heard_by(consumers, timeout) if consumers else []
        self.bus.announce()
        log.info("event=heard_by consumers=%d unheard=%s waited_ms=%.1f",
                 len(consumers), unheard, (time.monotonic() - t0) * 1e3)
        return unheard

    @property
    def mode(self) -> str:
        return "realtime" if self.realtime else "lockstep"

    def set_clock(self, tick: int) -> None:
        """Lockstep: the fault layer's delays count in ticks, from this one (realtime: wall time)."""
        if not self.realtime:
            self.bus.set_clock(tick)

    def idle(self) -> None:
        """Until stopped, taking nothing (the run is over: what still comes is not this node's)."""
        while not self.bus.stopping:
            self.bus.recv(timeout=0.2)

    def take_until(self, deadline: float, take: Callable[[list], object],
                   done: Callable[[], bool] = lambda: False) -> None:
        """Realtime: hand every delivery to take until the wall deadline (monotonic s), done() or stop."""
        while not self.bus.stopping and not done() and (left := deadline - time.monotonic()) > 0:
            take(self.recv(timeout=left))
        take(self.poll())

    def wait_participants(self, services: str | Iterable[str], timeout: float) -> bool:
        """Until every one of services (a,b,c) has its token, the owners of this node's TICK inputs
        among them on their own watches too; False (logged) if one is missing after timeout s."""
        wanted = [s for s in services.split(",") if s] if isinstance(services, str) else list(services)
        if not wanted:
            return True
        everyone = self.bus.watch_alive("*")
        mine = [w for w in wanted if any(w in self.owners(p) for p in self._needs)]
        if everyone.wait_for(wanted, timeout) and self.wait_alive(mine, timeout):
            return True
        log.error("event=not_ready missing=%s", sorted(set(wanted) - everyone.alive))
        return False

    # -- receiving ------------------------------------------------------------------------
    def _ports(self, deliveries) -> list[tuple[str, object]]:
        out = []
        for key, msg in deliveries:
            port, hop = self._port_of[key]
            if hop is not None:
                self.hops.add(hop, msg.stamp_ns, key)
            out.append((port, msg))
        return out

    def recv(self, timeout: float | None = None, sleep_in: str | None = None) -> list[tuple[str, object]]:
        """(port, message) of what is deliverable, waiting up to timeout s (``Bus.recv``);
        sleep_in: the waker input whose channel the loop sleeps in (the one it waits for;
        default the first waker)."""
        return self._ports(self.bus.recv(timeout=timeout, sleep_in=self.sub[sleep_in] if sleep_in else None))

    def waiting_for(self, tick: int, *ports: str) -> str | None:
        """The first of ports (none given: every TICK input, in declared order) with a message
        of tick still ``missing``: the input a lockstep loop sleeps on (``recv(sleep_in=...)``),
        so its sample wakes the loop with no hand-off between threads."""
        return next((p for p in ports or self._needs if self.missing(tick, p)), None)

    def poll(self) -> list[tuple[str, object]]:
        return self._ports(self.bus.poll())

    def stats(self, build: Callable[[], dict], force: bool = False) -> None:
        """<run>/stats/<name>.json: build()'s counters and the bus's, at most once a second."""
        bus = self.bus
        self.stats_file.write(lambda: {"service": self.name, **build(), "rejected": dict(bus.rejected),
                                       "faults": fault_counts(bus), "hops_ms": self.hops.summary(),
                                       "zenoh_calls_on_callbacks": len(VIOLATIONS)}, force)

    # -- publishing -----------------------------------------------------------------------
    def publish(self, port: str, msg):
        """Put msg on the port's key (a port over every robot: msg.robot's); returns what was sent."""
        return self.publisher(port, getattr(msg, "robot", None)).put(msg)

    def publisher(self, port: str, robot: int | None = None):
        """The port's publisher (a port over every robot: robot's)."""
        pubs = self._pub[port]
        return pubs[robot] if len(pubs) > 1 else next(iter(pubs.values()))

    # -- presence and the barrier ---------------------------------------------------------
    def alive(self) -> frozenset[str]:
        """Every owner of a TICK input that is alive now."""
        out: set[str] = set()
        for w in self._watch.values():
            out |= w.alive
        return frozenset(out)

    def owners(self, *ports: str) -> list[str]:
        return [owner for p in ports for _, owner in self._needs[p]]

    def wait_alive(self, owners: Iterable[str], timeout: float) -> bool:
        """Until every one of owners is alive; False on timeout."""
        owners = list(owners)
        ok = True
        for pat, w in self._watch.items():
            mine = [o for o in owners if o == pat or (pat.endswith("-*") and o.startswith(pat[:-1]))]
            if mine:
                ok &= w.wait_for(mine, timeout)
        return ok

    def missing(self, tick: int, *ports: str, among: Iterable[str] | None = None) -> list[str]:
        """Owners of the ports' keys that are alive (and in ``among``, if given) and whose message
        of ``tick`` has not crossed Zenoh (delivered, or withheld by the fault layer)."""
        last, live = self.bus.last_tick, self.alive()
        if among is not None:
            live = live & frozenset(among)
        return [owner for p in ports for key, owner in self._needs[p]
                if owner in live and last.get(key, -1) < tick]

    def heard(self, tick: int, *ports: str) -> bool:
        """Whether the message of ``tick`` crossed Zenoh on every key of the ports (owners alive
        or not)."""
        last = self.bus.last_tick
        return all(last.get(key, -1) >= tick for p in ports for key, _ in self._needs[p])

    def wait(self, tick: int, *ports: str, deadline: float, take: Callable[[list], object],
             among: Iterable[str] | None = None, done: Callable[[], bool] = lambda: False,
             every: tuple[float, Callable[[], object]] | None = None) -> list[str]:
        """The lockstep barrier of tick: deliveries go to ``take`` until ``missing`` is empty,
        ``done()`` holds, the bus stops, or ``deadline`` (monotonic s) passes; returns what is
        still missing. ``every=(s, fn)``: call fn every s while waiting."""
        next_call = time.monotonic() + every[0] if every else None
        while True:
            take(self.poll())
            miss = self.missing(tick, *ports, among=among)
            now = time.monotonic()
            if not miss or done() or self.bus.stopping or now > deadline:
                return miss
            if next_call is not None and now > next_call:
                every[1]()
                next_call = now + every[0]
            take(self.recv(timeout=min(0.05, max(deadline - now, 0.0)), sleep_in=self.waiting_for(tick, *ports)))


# -- the graph --------------------------------------------------------------------------------


@dataclass(frozen=True)
class Process:
    name: str  # as in the stack ("driver": driver-0 .. driver-<N-1>)
    ports: Ports | None  # None: a module without declared ports


class Graph:
    """The dataflow of a stack: processes, topics, who publishes, who needs what every tick."""

    def __init__(self, processes: list[Process]):
        self.processes = processes

    def publishers(self, topic: str) -> list[str]:
        return [p.name for p in self.processes if p.ports and any(o.topic == topic for o in p.ports.outputs.values())]

    def problems(self) -> list[tuple[str, str, str]]:
        """(process, key, what is wrong) for every required input without a publisher in the stack
        (the key relative to flexform/<ns>/, a per-robot one with its * for the robot)."""
        names = {p.name for p in self.processes}
        out = []
        for p in self.processes:
            for port in (p.ports.inputs.values() if p.ports else ()):
                if port.role is not Role.TICK:
                    continue
                key = relative_key(port.topic)
                if port.owner not in names:
                    out.append((p.name, key, f"needs {key} every tick from {port.owner}, and the stack "
                                             f"has no process {port.owner!r}"))
                elif port.owner not in self.publishers(port.topic):
                    out.append((p.name, key, f"needs {key} every tick from {port.owner}, which does not "
                                             f"publish it"))
        return out

    def edges(self) -> list[tuple[str, str, str, Role]]:
        """(publisher, topic, consumer, role) for every topic a process takes from another."""
        out = []
        for c in self.processes:
            for port in (c.ports.inputs.values() if c.ports else ()):
                if port.topic == "all":
                    out += [(p.name, "*", c.name, port.role) for p in self.processes
                            if p.ports and p.ports.outputs and p is not c]
                    continue
                out += [(pub, port.topic, c.name, port.role) for pub in self.publishers(port.topic)]
        return out

    def text(self) -> str:
        """Per process: each input (key, role, from whom) and output (key, to whom)."""
        lines, edges = [], self.edges()
        observers = sorted({c for _, t, c, _ in edges if t == "*"})
        for p in self.processes:
            if p.ports is None:
                lines.append(f"{p.name}: no declared ports")
                continue
            lines.append(p.name + (" (one per robot)" if p.ports.per_robot else ""))
            for port in p.ports.inputs.values():
                if port.topic == "all":
                    lines.append("  <- every key of the namespace")
                    continue
                src = [port.owner] if port.owner else self.publishers(port.topic) or ["outside the stack"]
                role = "every tick" if port.role is Role.TICK else port.role.value
                lines.append(f"  <- {relative_key(port.topic):<26} {role:<10} from {', '.join(src)}")
            for port in p.ports.outputs.values():
                to = sorted({c for pub, t, c, _ in edges if pub == p.name and t == port.topic})
                lines.append(f"  -> {relative_key(port.topic):<26} {'':<10} to {', '.join(to + observers)}")
        return "\n".join(lines)

    def mermaid(self) -> str:
        lines = ["flowchart LR"]
        merged: dict[tuple[str, str], list[str]] = {}
        for pub, topic, con, role in self.edges():
            label = relative_key(topic) if topic != "*" else topic
            label += " (every tick)" if role is Role.TICK else ""
            merged.setdefault((pub, con), []).append(label)
        for (pub, con), labels in merged.items():
            arrow = "-.->" if all(t == "*" for t in labels) else "-->"
            text = "everything" if all(t == "*" for t in labels) else ", ".join(labels)
            lines.append(f'  {pub} {arrow}|"{text}"| {con}')
        return "\n".join(lines)

"""One Zenoh session per process: typed publish/subscribe, liveliness, receive filter.

Discovery with multicast off: one process (the supervisor, or a test) listens on
``tcp/127.0.0.1:PORT`` (PORT free per run); every node gets
``FLEXFORM_ZENOH_CONNECT=tcp/127.0.0.1:PORT`` and listens on an ephemeral loopback
port. Gossip passes locators through that rendezvous and the peers connect to each
other directly: a full mesh (traffic keeps flowing after the rendezvous dies).

A node loop::

    with Bus("driver-0", ns) as bus:
        bus.install_signal_handlers()          # SIGINT/SIGTERM -> bus.stopping
        cmds = bus.subscribe(bus.topics.cmd(0), Cmd, n_robots=n)
        state = bus.publisher(bus.topics.state(0), State)
        while not bus.stopping:
            for key, msg in bus.recv(timeout=0.1):   # first recv announces alive/<service>
                ...

Samples are copied out of Zenoh's thread into per-subscription inboxes and only
decoded in ``poll``/``recv`` on the node's thread. A payload that fails decode is
counted in ``bus.rejected[key]`` and logged (rate-limited), never raised. One
subscription per bus may be its waker (``subscribe(..., wake=True)``, the node's main
input): its samples skip the callback thread, the loop sleeps in its Zenoh channel,
and every other wake-up (samples of other subscriptions, stop, presence, timeouts)
kicks that channel with a local DELETE (``Bus._raise``; from a Zenoh callback the alarm
thread makes it, ``Bus._raise_from_callback``: no Zenoh call is ever made on a callback's
thread, common.wake).

Receive filter and fault layer: every decoded message goes through
``filter(key, msg, now) -> [(deliver_at, msg), ...]``; an empty list drops it,
``deliver_at > now`` holds it until ``bus.now() >= deliver_at``. The default filter
is the seeded fault layer (common.faults): at construction the bus reads
FLEXFORM_FAULTS (a faults TOML), FLEXFORM_SEED and FLEXFORM_MODE (lockstep|realtime),
and live policy changes arrive on admin/faults (FaultPolicyMsg, applied on the node
thread in poll, never in Zenoh's callback). ``bus.fault_counts`` counts dropped and
delayed messages per key (relative to flexform/<ns>/). Every key can be faulted
except admin/faults, world/truth and world/events (common.faults.PROTECTED: the
policy channel and the observer's ground truth); liveliness tokens are not samples.
``set_receive_filter(fn)`` replaces the layer (tests); ``Bus(..., fault_layer=False)``
has none (observers: the supervisor, `flexform faults`, monitors).

Clock: ``now`` is the tick in lockstep, ``time.monotonic()`` seconds in realtime.
Lockstep nodes call ``bus.set_clock(tick)``; in FLEXFORM_MODE=lockstep the clock also
advances by itself to the newest tick that crossed Zenoh on any key, so a held
message is released on time even when every message it would wait for is faulted.
``bus.last_tick[key]`` is the newest tick that crossed Zenoh on a key, delivered or
not, so lockstep bookkeeping never waits for a withheld message; in lockstep ``recv``
returns early (maybe empty) when a message arrived but was withheld, so a loop
re-checks it. ``poll`` returns deliveries oldest tick first across subscriptions.

Validation (every subscriber): decode (common.messages) plus plausible ticks: a tick
older than the newest already seen on that key, or more than MAX_TICKS_AHEAD past
the newest tick this bus has seen anywhere (or its clock), is rejected; ``target``
and ``admin/faults`` carry operator ticks and are exempt. Rejections are counted in
``bus.rejected[key]`` and logged with the key and reason, never raised.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import NamedTuple

import msgspec
import zenoh

from common.credentials import read_password
from common.env import (
    ENV_CONNECT,
    ENV_CREDENTIALS,
    ENV_FAULTS,
    ENV_KEYS,
    ENV_LISTEN,
    ENV_MODE,
    ENV_RUN_DIR,
    ENV_SEED,
)
from common.keys import client_tls
from common.messages import FaultPolicyMsg, Message, MessageError, decode, encode, type_for_key
from common.presence import AliveWatch
from common.receive import MAX_TICKS_AHEAD, NodeFaults, TickGuard
from common.toml_fields import ConfigError
from common.topics import Kind, Topics, parse_key, validate_service
from common.wake import Alarm, Wake, callback, no_zenoh_here
from common.zenoh_conf import (
    close_at_exit,
    endpoints,
    profile_path,
    set_runtime,
)

log = logging.getLogger("flexform.bus")

MODES = ("lockstep", "realtime")
REJECT_LOG_PERIOD = 1.0  # s between "rejected" log lines per key (the counter is exact)
__all__ = ["Bus", "Delivery", "Publisher", "Subscription", "AliveWatch", "deliver_now", "MAX_TICKS_AHEAD",
           "ENV_CONNECT", "ENV_LISTEN", "ENV_FAULTS", "ENV_SEED", "ENV_MODE", "ENV_RUN_DIR"]
OPERATOR_KINDS = (Kind.TARGET, Kind.FAULTS)  # ticks set by people, not the world's clock

ReceiveFilter = Callable[[str, Message, float], Iterable[tuple[float, Message]]]


def deliver_now(key: str, msg: Message, now: float) -> list[tuple[float, Message]]:
    """Default receive filter: every message, immediately."""
    return [(now, msg)]


def _ignore(sample) -> None:
    """The handshake subscriber's callback: nothing is ever put on a hello key."""


class Delivery(NamedTuple):
    key: str
    msg: Message


def _tick_of(d: Delivery) -> int:
    return d.msg.tick


class Publisher:
    """Typed publisher on one concrete key; ``put`` stamps stamp_ns and seq."""

    def __init__(self, bus: Bus, key: str, msg_type: type[Message], reliable: bool):
        self.key, self.msg_type = key, msg_type
        self._robot = parse_key(key).robot
        self._seq = 0
        self._pub = bus.session.declare_publisher(
            key,
            encoding=zenoh.Encoding.APPLICATION_JSON,
            # BLOCK: a full queue slows the sender instead of silently dropping state/commands.
            congestion_control=zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP,
            # Not express: a node's burst (the world's odom x N, detections, truth, clock) leaves
            # as one batch per link instead of one frame each. Measured: receiver CPU 267 -> 111 us
            # per 8-message burst, round trip 461 -> 222 us; a lone message is not delayed
            # (196 vs 203 us); paper-s1 lockstep 1.49/1.55 -> 1.74/1.74 (docs/benchmarks.md).
            express=False)

    def put(self, msg: Message) -> Message:
        """Stamp, validate (MessageError if a receiver would reject it), send; returns what was sent."""
        if type(msg) is not self.msg_type:
            raise TypeError(f"{self.key} carries {self.msg_type.__name__}, got {type(msg).__name__}")
        robot = getattr(msg, "robot", None)
        if self._robot is not None and robot is not None and robot != self._robot:
            raise ValueError(f"{self.key} is robot {self._robot}'s key, message says robot {robot}")
        sent = msgspec.structs.replace(msg, stamp_ns=time.time_ns(), seq=self._seq)
        no_zenoh_here("put")
        self._pub.put(encode(sent))
        self._seq += 1
        return sent

    def wait_matched(self, timeout: float) -> bool:
        """Wait until at least one subscriber matches this key; False on timeout."""
        deadline = time.monotonic() + timeout
        while not self._pub.matching_status.matching:
            if time.monotonic() > deadline:
                return False
            time.sleep(0.02)
        return True

    @property
    def published(self) -> int:
        """Messages put so far (their seqs are 0 .. published - 1)."""
        return self._seq

    def undeclare(self) -> None:
        self._pub.undeclare()


def write_ledger(run_dir: str | os.PathLike, service: str, counts: dict[str, int]) -> None:
    """<run>/published/<service>-<pid>.json: what this process published, per key. Written at a
    clean close (the counts are final); a process killed -9 leaves none, and the run's account
    says its keys cannot be checked (services.recorder.ledger)."""
    from pathlib import Path

    folder = Path(run_dir) / "published"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{service}-{os.getpid()}.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(msgspec.json.encode({"service": service, "pid": os.getpid(), "published": counts}).decode())
    tmp.replace(path)


class Subscription:
    """Typed subscription; samples wait in an inbox until the node loop polls.

    A waker subscription (``wake=True``) has no callback: its samples wait in a Zenoh
    channel (FIFO, ``capacity`` deep: a loop that stops reading slows the senders, nothing
    is dropped) that the node loop blocks on and drains itself.
    """

    def __init__(self, bus: Bus, key_expr: str, msg_type: type[Message] | None, latest_only: bool,
                 n_robots: int | None, capacity: int, wake: bool = False):
        self.key_expr, self.msg_type, self.n_robots = key_expr, msg_type, n_robots
        self.latest_only = latest_only
        self._bus = bus
        self._lock = threading.Lock()
        self._fifo: deque[tuple[str, bytes]] = deque()
        self._capacity = capacity
        self._latest: dict[str, bytes] = {}  # latest_only: newest payload per key
        self._held: list[tuple[float, int, str, Message]] = []  # heap of withheld messages
        self._order = itertools.count()
        self._key_info: dict[str, tuple[type[Message] | None, int | None, Kind]] = {}
        if wake:
            self._chan = bus.session.declare_subscriber(key_expr, zenoh.handlers.FifoChannel(capacity))
            self._sub = self._chan
        else:
            self._chan = None
            self._sub = bus.session.declare_subscriber(key_expr, callback(self._on_sample))

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Zenoh's thread: copy the bytes out and wake the node loop; no decoding, no Zenoh calls
        # (a kick of the waker's channel is made by the alarm thread: Bus._raise_from_callback).
        if sample.kind == zenoh.SampleKind.PUT:
            self._queue(str(sample.key_expr), sample.payload.to_bytes())
            self._bus._raise_from_callback()

    def push(self, key: str, data: bytes) -> None:
        """Queue a raw payload as if it had just crossed Zenoh on key (thread safe)."""
        self._queue(key, data)
        self._bus._raise()

    def _queue(self, key: str, data: bytes) -> None:
        with self._lock:
            self._bus._count(self._bus._received, key)
            if self.latest_only:
                self._latest[key] = data
            else:
                if len(self._fifo) >= self._capacity:
                    self._fifo.popleft()
                    self._bus._count(self._bus._overflowed, key)
                self._fifo.append((key, data))

    def _block(self) -> None:
        """Waker: sleep in Zenoh's channel until a sample (or a kick, a local DELETE) comes."""
        self._keep(self._chan.recv())

    def _keep(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:  # a DELETE only woke the loop (Bus._raise)
            self._queue(str(sample.key_expr), sample.payload.to_bytes())

    def _take(self) -> list[tuple[str, bytes]]:
        if self._chan is not None:  # the waker: what waits in Zenoh's channel, without blocking
            while (sample := self._chan.try_recv()) is not None:
                self._keep(sample)
        if not (self._fifo or self._latest):  # the usual poll: nothing new, no lock needed
            return []  # (a sample pushed meanwhile raises the bus's wake flag: polled again)
        with self._lock:
            raw = list(self._fifo) if not self.latest_only else list(self._latest.items())
            self._fifo.clear()
            self._latest.clear()
        return raw

    def _decode(self, key: str, data: bytes) -> Message | None:
        """Decode and validate one payload; None (counted, logged) if it is rejected."""
        try:
            if key not in self._key_info:  # (type, robot index, kind) from the key, once per key
                try:
                    parsed = parse_key(key)
                except ValueError as e:
                    raise MessageError(str(e)) from None
                cls = self.msg_type or type_for_key(key)
                self._key_info[key] = (cls, parsed.robot, parsed.kind)
            cls, robot, kind = self._key_info[key]
            if cls is None:
                raise MessageError("no message type is carried on this key")
            msg = decode(cls, data, n_robots=self.n_robots)
            if robot is not None and getattr(msg, "robot", robot) != robot:
                raise MessageError(f"robot {msg.robot} sent on robot {robot}'s key")
            if kind not in OPERATOR_KINDS:
                bus = self._bus
                bus._ticks.check(key, msg.tick, bus._clock if bus.mode != "realtime" else None)
            return msg
        except MessageError as e:
            self._bus._reject(key, e.reason)
            return None

    def poll(self) -> list[Delivery]:
        """Everything deliverable now, oldest first; never blocks."""
        bus = self._bus
        bus.announce()
        bus._poll_admin()
        decoded = self._ingest()
        return self._deliver(decoded, bus.now())

    def _ingest(self) -> list[tuple[str, Message]]:
        """Decode and validate the inbox; every valid message counts as arrived (last_tick)."""
        bus, out = self._bus, []
        for key, data in self._take():
            msg = self._decode(key, data)
            if msg is None:
                continue
            bus._ticks.arrived(key, msg.tick, self._key_info[key][2] not in OPERATOR_KINDS)
            bus._arrival = True
            out.append((key, msg))
        return out

    def _deliver(self, decoded: list[tuple[str, Message]], now: float) -> list[Delivery]:
        """Fault-filter the decoded messages; release the held ones that are due at now."""
        bus = self._bus
        fresh: list[Delivery] = []
        for key, msg in decoded:
            for at, m in bus._filter(key, msg, now):
                if at <= now:
                    fresh.append(Delivery(key, m))
                elif len(self._held) < self._capacity:
                    heapq.heappush(self._held, (at, next(self._order), key, m))
                else:
                    bus._count(bus._overflowed, key)
        out: list[Delivery] = []
        while self._held and self._held[0][0] <= now:  # held ones are older: release first
            _, _, key, m = heapq.heappop(self._held)
            out.append(Delivery(key, m))
        return out + fresh

    def recv(self, timeout: float | None = None) -> list[Delivery]:
        """Wait up to timeout s (None = until stopping) for at least one delivery."""
        return self._bus._wait(self.poll, timeout, presence=False, sub=self)

    def next_release(self) -> float | None:
        """deliver_at of the first withheld message, if any."""
        return self._held[0][0] if self._held else None

    def undeclare(self) -> None:
        self._sub.undeclare()


class Answerer:
    """A queryable whose queries wait in a channel until the node's loop answers them
    (``answer``): no Zenoh call on Zenoh's thread."""

    def __init__(self, session, key: str):
        self.key = key
        self._queryable = session.declare_queryable(key, zenoh.handlers.FifoChannel(64))

    def answer(self, payload: bytes) -> int:
        """Reply ``payload`` to every query waiting; returns how many."""
        n = 0
        while (query := self._queryable.try_recv()) is not None:
            query.reply(self.key, payload)
            query.drop()  # the final reply: the asker's get() ends here
            n += 1
        return n

    def undeclare(self) -> None:
        self._queryable.undeclare()


class Bus:
    """The process's Zenoh session for one service in one namespace."""

    def __init__(self, service: str, ns: str, *, profile: str | os.PathLike | None = None,
                 connect: Iterable[str] | None = None, listen: Iterable[str] | None = None,
                 mode: str | None = None, fault_layer: bool = True, identity: str | None = None,
                 credentials: str | os.PathLike | None = None, keys: str | os.PathLike | None = None,
                 speaks_as: Iterable[str] | None = None):
        """mode: lockstep|realtime (default FLEXFORM_MODE; unset = the clock decides, see now()).
        speaks_as: the names this process is on the bus (its liveliness tokens and handshake
        subscribers; default [service]): a host of several robots speaks as each robot's
        driver-<i>, so the others see what K single drivers would show them.
        fault_layer=False: no faults at all, no admin/faults subscription (observers).
        credentials (default FLEXFORM_CREDENTIALS): a secure run's credentials file; the session
        logs in to the router as ``identity`` (default the service) with its password there.
        keys (default FLEXFORM_KEYS): an mTLS run's key folder; the session presents
        ``identity``'s certificate (common.keys)."""
        self.service = validate_service(service)
        self.speaks_as = tuple(validate_service(x) for x in speaks_as) if speaks_as else (self.service,)
        self.topics = Topics(ns)
        self.ns = ns
        self.mode = mode or os.environ.get(ENV_MODE) or None
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"{ENV_MODE}/mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        self.faults = NodeFaults(self.service, self.mode, self.speaks_as) if fault_layer else None
        self._ticks = TickGuard()
        self.last_tick = self._ticks.last_tick  # newest valid tick per key, delivered or not
        self._arrival = False  # a message arrived (delivered or withheld) since the last check
        self._admin: Subscription | None = None
        self._received: dict[str, int] = {}  # written on Zenoh's thread: read via the property
        self._overflowed: dict[str, int] = {}
        self.rejected: dict[str, int] = {}  # failed decode/validation, per key (node thread)
        self._filter: ReceiveFilter = self._fault_filter if self.faults else deliver_now
        self._clock: float | None = None
        self._wake = Wake()
        self._stop = threading.Event()
        self._presence = threading.Event()  # a liveliness token came or went
        self._count_lock = threading.Lock()
        self._last_reject_log: dict[str, float] = {}
        self._subs: list[Subscription] = []
        self._waker: Subscription | None = None  # the subscription recv() sleeps in, if any
        self._kick_key: str | None = None
        self._kick_keys: list[str] = []  # one per waker: a kick wakes whichever channel the loop is in
        self._asleep = False  # the loop is blocked in a waker's channel (or about to be)
        self._alarm: Alarm | None = None
        self._watches: list[AliveWatch] = []
        self._pubs: list[Publisher] = []
        self._answerers: list[Answerer] = []
        self._token = None  # the liveliness tokens, one per speaks_as name, once announced
        self._hello = None  # the handshake subscribers (hello), one per speaks_as name
        self._hello_pubs: list = []  # and publishers (wait_heard_by)
        self._closed = False
        self._session_closed = False
        self._close_lock = threading.Lock()

        conf = zenoh.Config.from_file(str(profile_path(profile)))
        for name, arg, env in (("connect", connect, ENV_CONNECT), ("listen", listen, ENV_LISTEN)):
            eps = endpoints(arg, env)
            if eps is not None:
                conf.insert_json5(f"{name}/endpoints", msgspec.json.encode(eps).decode())
        creds = credentials or os.environ.get(ENV_CREDENTIALS)
        folder = keys or os.environ.get(ENV_KEYS)
        who = validate_service(identity or service)
        if creds:  # CredentialsError (a ValueError) names the file: unreadable, shared, no line for us
            login = {"user": who, "password": read_password(creds, who)}
            conf.insert_json5("transport/auth/usrpwd", msgspec.json.encode(login).decode())
        if folder:
            conf.insert_json5("transport/link/tls", msgspec.json.encode(client_tls(folder, who)).decode())
        login = creds or folder  # for the refusal's message below
        set_runtime()  # before Zenoh starts its thread pools (at the process's first open)
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as e:
            if not login:
                raise
            # a client refused at the handshake (wrong password, no router): say who and where
            raise ConnectionRefusedError(f"{service}: cannot log in to the router at "
                                         f"{endpoints(connect, ENV_CONNECT)} as {who}: {e}") from None
        close_at_exit(self)
        if self.faults is not None:  # internal: its messages change the policy, never reach the loop
            self._admin = Subscription(self, self.topics.faults(), FaultPolicyMsg, False, None, 1000)
            self.faults.write_policy()
        log.info("service=%s event=bus_open ns=%s zid=%s connect=%s listen=%s", service, ns,
                 self.session.zid(), endpoints(connect, ENV_CONNECT), endpoints(listen, ENV_LISTEN))

    # -- declarations ---------------------------------------------------------------------
    def publisher(self, key: str, msg_type: type[Message], reliable: bool = True) -> Publisher:
        pub = Publisher(self, self._own(key), msg_type, reliable)
        self._pubs.append(pub)
        return pub

    def answerer(self, key: str) -> Answerer:
        """A queryable on ``key``, answered from the loop (``Answerer.answer``); closed with the bus."""
        a = Answerer(self.session, self._own(key))
        self._answerers.append(a)
        return a

    def published(self) -> dict[str, int]:
        """Messages put per key by this process (every publisher it declared)."""
        out: dict[str, int] = {}
        for pub in self._pubs:
            out[pub.key] = out.get(pub.key, 0) + pub.published
        return out

    def subscribe(self, key_expr: str, msg_type: type[Message] | None, *,
                  latest_only: bool = False, n_robots: int | None = None,
                  capacity: int = 10_000, wake: bool = False) -> Subscription:
        """msg_type None = the type each key carries (e.g. a recorder on topics.all()).

        latest_only keeps only the newest undelivered message per key (latest-value topics);
        otherwise up to ``capacity`` wait per subscription and the oldest overflow is counted.

        wake: the loop sleeps in this subscription's Zenoh channel: the first waker is where
        ``recv`` sleeps (the input the loop waits for most), a later one where its own
        ``Subscription.recv`` does (a lockstep driver waits for odometry, then for its command,
        each in its own channel). A waker's samples reach the loop without the hand-off through
        a callback thread that every other subscription's samples take (measured: Zenoh
        ping-pong round trip 54 -> 38 us, and less CPU per message). Samples of the callback
        subscriptions, stop requests, presence changes and timeouts wake it with a local DELETE
        on each waker's key; a waker's samples wake only a loop asleep in its own channel (the
        other channel's loop takes them at its next poll). Whole-chunk wildcards only.
        """
        key_expr = self._own(key_expr)
        if wake:
            chunks = key_expr.split("/")
            if any(("*" in c or "$" in c) and c not in ("*", "**") for c in chunks):
                raise ValueError(f"waker key expression {key_expr!r} may only hold whole-chunk wildcards")
            kick = "/".join("wake" if c in ("*", "**") else c for c in chunks)
        sub = Subscription(self, key_expr, msg_type, latest_only, n_robots, capacity, wake)
        self._subs.append(sub)
        if wake:
            self._kick_keys.append(kick)
            if self._waker is None:
                self._waker, self._kick_key = sub, kick
                self._alarm = Alarm(self._raise, self._kick)
        return sub

    def watch_alive(self, pattern: str = "*") -> AliveWatch:
        """Watch liveliness tokens alive/<pattern>; pattern is one chunk, "*" or e.g. "driver-*"."""
        # Not cut short by a stop request: a stopping supervisor waits for its children to go.
        watch = AliveWatch(self.session, self.topics.alive("x")[:-1], pattern, self._presence_changed,
                           lambda done, timeout: self._wait(lambda: done() or [], timeout, announce=False,
                                                            stoppable=False, presence=False))
        self._watches.append(watch)
        return watch

    def hello(self) -> None:
        """Declare this service's handshake subscriber (after every data subscription): a peer
        whose publisher on hello/<service> matches it knows every subscription declared before
        it has reached that peer (``wait_heard_by``)."""
        if self._hello is None:
            self._hello = [self.session.declare_subscriber(self.topics.hello(x), callback(_ignore))
                           for x in self.speaks_as]

    def wait_heard_by(self, services: Iterable[str], timeout: float) -> list[str]:
        """Wait until each service's hello subscriber matches a publisher of ours (its subscriptions
        have reached this process, so what we publish for it reaches it); the ones still unheard
        after timeout s."""
        pubs = {s: self.session.declare_publisher(self.topics.hello(s)) for s in services}
        self._hello_pubs += pubs.values()
        deadline = time.monotonic() + timeout
        while True:
            missing = [s for s, p in pubs.items() if not p.matching_status.matching]
            if not missing or time.monotonic() > deadline or self.stopping:
                return missing
            time.sleep(0.002)

    def announce(self) -> None:
        """Declare alive/<name> for each speaks_as name. Done after the subscriptions so "alive"
        implies "listening"."""
        if self._token is None:
            self._token = [self.session.liveliness().declare_token(self.topics.alive(x)) for x in self.speaks_as]

    def _own(self, key: str) -> str:
        if not key.startswith(self.topics.prefix + "/"):
            raise ValueError(f"key {key!r} is outside this bus's namespace {self.topics.prefix}/")
        return key

    # -- receiving ------------------------------------------------------------------------
    def set_receive_filter(self, fn: ReceiveFilter | None) -> None:
        """Replace the fault layer with fn; None restores it (or deliver-now without one)."""
        self._filter = fn or (self._fault_filter if self.faults else deliver_now)

    def set_clock(self, now: float) -> None:
        """Lockstep: the current tick; held messages are released against it."""
        self._clock = now

    def _lockstep(self) -> bool:
        return self.mode == "lockstep" or (self.mode is None and self._clock is not None)

    def now(self) -> float:
        """Lockstep: max(set_clock tick, newest tick seen); realtime: monotonic seconds."""
        if self.mode == "lockstep":
            clock = -1 if self._clock is None else self._clock
            return max(clock, -1 if self._ticks.newest is None else self._ticks.newest)
        return time.monotonic() if self._clock is None else self._clock

    def _fault_filter(self, key: str, msg: Message, now: float) -> list[tuple[float, Message]]:
        rel = key[len(self.topics.prefix) + 1:]
        return self.faults.decide(rel, msg, now, self._lockstep())

    # -- the fault layer ------------------------------------------------------------------
    @property
    def fault_counts(self) -> dict[str, dict[str, int]]:
        """{key under flexform/<ns>/: {"dropped": n, "delayed": n}} (a snapshot)."""
        return {} if self.faults is None else self.faults.snapshot_counts

    def apply_fault_policy(self, msg: FaultPolicyMsg) -> None:
        """Apply one admin/faults message now; ConfigError if its key or parameters are bad."""
        if self.faults is not None:
            self.faults.apply(msg)

    def _poll_admin(self) -> None:
        if self._admin is None:
            return
        for key, data in self._admin._take():
            msg = self._admin._decode(key, data)
            if msg is None:
                continue
            try:
                self.faults.apply(msg)
            except ConfigError as e:
                self._reject(key, f"{e.field}: {e.problem}")

    def poll(self) -> list[Delivery]:
        """Everything deliverable now from every subscription, oldest tick first.

        Sorted across subscriptions, so a message released by the fault layer in the same
        poll that brought a newer tick (lockstep clock) is handled before that newer one.
        """
        self.announce()
        self._poll_admin()
        decoded = [sub._ingest() for sub in self._subs]  # first every arrival: it moves the clock
        now = self.now()
        out = [d for sub, dec in zip(self._subs, decoded, strict=True) if dec or sub._held
               for d in sub._deliver(dec, now)]
        if len(out) > 1:
            out.sort(key=_tick_of)  # stable: arrival order within a tick
        return out

    def recv(self, timeout: float | None = None, sleep_in: Subscription | None = None) -> list[Delivery]:
        """Deliveries from every subscription; waits up to timeout s for at least one.

        Returns early, possibly empty, when stopping, when a watched liveliness token came
        or went (so a lockstep loop re-checks who it is waiting for), or, in lockstep, when a
        message arrived but the fault layer withheld it (last_tick changed). sleep_in: the
        waker whose channel the loop sleeps in (default the first): the one whose sample it
        waits for, so that sample wakes it directly (the other wakers' samples wait in their
        channels until the next poll).
        """
        return self._wait(self.poll, timeout, sub=sleep_in)

    def _wait(self, poll: Callable[[], list], timeout: float | None, *, announce: bool = True,
              stoppable: bool = True, presence: bool = True, sub: Subscription | None = None) -> list:
        if announce:
            self.announce()
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            self._wake.clear()  # before polling, so a sample arriving meanwhile re-sets it
            self._arrival = False
            out = poll()
            if out or (stoppable and self._stop.is_set()):
                return out or []
            if self._arrival and self._lockstep():  # withheld or dropped: last_tick changed
                return []
            if presence and self._presence.is_set():  # let the loop re-check who is alive
                self._presence.clear()
                return []
            wait = None if deadline is None else deadline - time.monotonic()
            if wait is not None and wait <= 0:
                return []
            if not self._lockstep():  # realtime: wake when a held message falls due
                due = [t for s in self._subs if (t := s.next_release()) is not None]
                if due:
                    until = max(0.0, min(due) - time.monotonic())
                    wait = until if wait is None else min(wait, until)
            self._sleep(wait, sub)

    def _sleep(self, wait: float | None, sub: Subscription | None = None) -> None:
        """Until the wake flag is raised (or, with a waker, a sample of it comes) or wait s; in
        sub's channel if sub is a waker, else in the first waker's."""
        if self._waker is None:
            self._wake.wait(wait)
            return
        # "asleep" before the last look at the flag: a raise after that look sees it and kicks
        self._asleep = True
        try:
            if self._wake.is_set() or (wait is not None and wait <= 0):  # raised since the poll
                return
            if wait is not None:
                self._alarm.arm(time.monotonic() + wait)
            try:
                (sub if sub is not None and sub._chan is not None else self._waker)._block()
            finally:
                self._alarm.disarm()
        finally:
            self._asleep = False

    def _raise(self) -> None:
        """Wake the node loop (any thread but a Zenoh callback's, or a signal handler): raise the
        flag and, if this raised it and the loop sleeps in a Zenoh channel, kick that channel."""
        if self._wake.set() and self._kick_key is not None:
            self._kick()

    def _presence_changed(self) -> None:
        """A liveliness token came or went (Zenoh's callback thread): the loop re-checks who is alive."""
        self._presence.set()
        self._raise_from_callback()

    def _raise_from_callback(self) -> None:
        """_raise for a Zenoh callback: the kick (a Zenoh call) is the alarm thread's to make, and
        only when the loop is asleep in a channel (a loop still running sees the flag itself:
        no kick, and no stale kick in the channel to wake it for nothing later)."""
        if self._wake.set() and self._asleep and self._alarm is not None:
            self._alarm.kick()

    def _kick(self) -> None:
        """A local DELETE on each waker's key: the loop asleep in one of their channels wakes up."""
        if self._session_closed:
            return
        try:
            no_zenoh_here("delete")
            for key in self._kick_keys:
                self.session.delete(key, allowed_destination=zenoh.Locality.SESSION_LOCAL)
        except Exception as e:  # closing: the loop is not sleeping in the channel any more
            log.debug("service=%s event=kick_failed error=%s", self.service, e)

    @property
    def received(self) -> dict[str, int]:
        """Samples that crossed Zenoh per key, rejected ones included (a snapshot).

        A waker subscription's samples count once the loop has taken them from Zenoh's channel."""
        with self._count_lock:
            return dict(self._received)

    @property
    def overflowed(self) -> dict[str, int]:
        """Samples dropped per key because a subscription's inbox was full (a snapshot)."""
        with self._count_lock:
            return dict(self._overflowed)

    def _count(self, table: dict[str, int], key: str) -> None:
        with self._count_lock:
            table[key] = table.get(key, 0) + 1

    def _reject(self, key: str, reason: str) -> None:
        self._count(self.rejected, key)
        now = time.monotonic()
        if now - self._last_reject_log.get(key, -1e9) >= REJECT_LOG_PERIOD:
            self._last_reject_log[key] = now
            log.warning("service=%s event=rejected key=%s reason=%r count=%d",
                        self.service, key, reason, self.rejected[key])

    # -- stopping -------------------------------------------------------------------------
    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def request_stop(self) -> None:
        """Make the node loop end: recv returns and ``stopping`` turns True. Thread/signal safe."""
        self._stop.set()
        self._raise()

    def install_signal_handlers(self, signals=(signal.SIGINT, signal.SIGTERM)) -> None:
        """First SIGINT/SIGTERM stops the loop gracefully; a second one acts as default."""
        def handler(signum, frame):
            log.info("service=%s event=signal signal=%s", self.service, signal.Signals(signum).name)
            for s in signals:  # a second signal must still be able to kill a stuck loop
                default = signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL
                signal.signal(s, default)
            self.request_stop()

        for s in signals:
            signal.signal(s, handler)

    def close(self) -> None:
        """Undeclare everything and close the session. Idempotent."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        self.request_stop()
        run_dir = os.environ.get(ENV_RUN_DIR)
        if run_dir:
            try:
                write_ledger(run_dir, self.service, self.published())
            except OSError as e:  # the run's account will say this process's counts are unknown
                log.warning("service=%s event=ledger_failed error=%s", self.service, e)
        for obj in [*self._subs, self._admin, *self._watches, *self._pubs, *self._answerers, *(self._hello or ()),
                    *self._hello_pubs, *(self._token or ())]:
            try:
                if obj is not None:
                    obj.undeclare()
            except Exception as e:  # a half-dead session must still be closed below
                log.debug("service=%s event=undeclare_failed error=%s", self.service, e)
        if self._alarm is not None:
            self._alarm.close()
        self._session_closed = True
        self.session.close()
        log.info("service=%s event=bus_closed", self.service)

    def __enter__(self) -> Bus:
        return self

    @property
    def closed(self) -> bool:
        return self._closed

    def __exit__(self, *exc) -> None:
        self.close()

"""The supervisor behind `flexform up`: start, watch, restart and stop the stack.

It opens the rendezvous Zenoh session (listening on a free loopback port that
every child connects to), starts the stack's processes at once in stack order, each in
its own session so a terminal Ctrl-C reaches only the supervisor, waits for each one's
liveliness token, and writes each one's log to <run>/logs/<service>.log. While
the run goes it shows a status line, restarts failed services per their policy,
and keeps the run's books from the world's ground truth and the controller's
status. The run ends when the target is reached and held (sim time), at t_max,
on Ctrl-C, or when a service fails past its restart budget; then everything is
stopped: every one but the first together, then the first (SIGINT, SIGTERM after
5 s, SIGKILL after 5 more) and summary.json is written.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.env import (
    ENV_CONNECT,
    ENV_CREDENTIALS,
    ENV_FAULTS,
    ENV_KEYS,
    ENV_MODE,
    ENV_RT_PRIORITY,
    ENV_RUN_DIR,
    ENV_SEED,
    ENV_STACK_FILE,
    ENV_ZENOH_PROFILE,
)
from common.messages import Event
from common.scenario import Scenario
from common.sched import CpuLatency, set_rt_priority
from common.toml_fields import ConfigError
from common.topics import CONTROLLER, RECORDER, ROUTER, SUPERVISOR, WORLD, robot_service
from common.verdict import run_exit_code
from deploy.graph import check_stack, consumers, stack_grants
from deploy.run_summary import Books, RunRecord, outage, read_stats
from deploy.stack import ProcessSpec, Stack
from services.controller.backends import DEFAULT_BACKEND

EXIT_OK, EXIT_UNSAFE, EXIT_BAD_INPUT, EXIT_SERVICE_FAILED = 0, 1, 2, 3
STOP_GRACE_S = 5.0
# The supervisor keeps its books in batches, one wake-up per period instead of two per tick
# (truth + status): it is a ninth process on the run's CPUs. Measured on paper-s1 lockstep:
# its CPU 3.4 -> 2.5 s of a 21 s run. The books are decided from message content, so
# batching changes no result; a run's end is noticed at most one period late.
SUPERVISE_PERIOD_S = 0.02
FILES_WAIT_S = 10.0  # a joined host's files: how long the run's supervisor waits for them, and it to be asked
HALT_WAIT_S = 3.0  # how long a halted run waits for the world's end event

BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def _last_value(argv: list[str], flag: str) -> str | None:
    """The value of the last `flag VALUE` in argv (argparse's rule: a later one overrides), or None."""
    values = [argv[i + 1] for i in range(len(argv) - 1) if argv[i] == flag]
    return values[-1] if values else None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Child:
    spec: ProcessSpec
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen | None = None
    restarts: int = 0
    next_start: float = 0.0  # monotonic time of a pending restart
    pids: list[int] = field(default_factory=list)
    tokens: list[str] = field(default_factory=list)  # its liveliness names (default: [name])

    def __post_init__(self):
        self.tokens = self.tokens or [self.name]

    def start(self, env: dict) -> str:
        """Spawn it; returns its scheduling ("normal", "rr:<p>" or why not)."""
        prio = self.spec.rt_priority
        if prio:
            env = {**env, ENV_RT_PRIORITY: str(prio)}
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.argv, stdout=log, stderr=subprocess.STDOUT, env=env,
                                     start_new_session=True, cwd=os.getcwd())
        log.close()
        self.pids.append(self.proc.pid)
        # At once, while it is still starting Python: a node that imports at normal priority
        # behind a lockstep chain at real-time priority gets almost no CPU (measured: a restarted
        # controller took 2.7 s to start instead of 0.5). The node sets it again itself (a no-op
        # here), which also covers nodes started by other means.
        return set_rt_priority(self.proc.pid, prio) if prio else "normal"

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


class Supervisor:
    def __init__(self, stack: Stack, scenario: Scenario, scenario_path: str, run_dir: Path, *,
                 ns: str, realtime: bool = False, seed: int | None = None, quiet: bool = False,
                 extra_args: dict[str, list[str]] | None = None, faults: Path | None = None,
                 only: set[str] | None = None, port: int | None = None, host: str = "127.0.0.1",
                 observers: tuple[str, ...] = (), join: Path | None = None):
        check_stack(stack)  # before anything starts: every required input has a publisher
        self.stack, self.sc, self.run_dir = stack, scenario, run_dir
        self.ns, self.realtime, self.quiet = ns, realtime, quiet
        self.seed = scenario.seed if seed is None else seed
        self.port = port or free_port()
        self.host = host
        self.join = join  # up --join: this host's share of the run in that folder (_run_joined)
        (run_dir / "logs").mkdir(parents=True, exist_ok=True)
        self.log = open(run_dir / "logs" / ("supervisor-join.log" if join else "supervisor.log"), "a", buffering=1)
        common = ["--scenario", scenario_path, "--ns", ns, "--seed", str(self.seed)]
        if realtime:
            common.append("--realtime")
        self.children: list[Child] = []
        extra_args = extra_args or {}

        heard_by = consumers(stack, scenario.n)  # the start-up handshake (common.dataflow.Node.announce)

        # The world waits for every participant before tick 0, also those started elsewhere
        # (--only: a real driver or tracker brought up by hand must come up in time), and for
        # observers outside the stack (up --wait-for: a `flexform monitor --connect` started
        # first), which must also have heard the world: tick 0's truth reaches them.
        participants = [n for sp in stack.processes if sp.wait and sp.name != WORLD for n in sp.bus_names(scenario.n)]
        participants += [o for o in observers if o not in participants]
        heard_by[WORLD] = list(dict.fromkeys([*heard_by.get(WORLD, []), *observers]))
        self.elsewhere: list[str] = []  # --only: the services another host (or a hand) starts
        self.elsewhere_files: set[str] = set()  # their names in stats/ and published/ (deploy/run_files.py)
        for spec in stack.processes:
            for name, robots in spec.groups(scenario.n):
                # what it speaks as on the bus: its own name, or (per robot) each robot's
                tokens = [robot_service(spec.name, i) for i in robots] if spec.per_robot else [name]
                if only is not None and spec.name not in only and name not in only:
                    self.elsewhere += tokens
                    self.elsewhere_files.update([*tokens, name])  # the stats and ledgers it may send
                    continue
                argv = [sys.executable, "-m", spec.module, *common, *spec.args, *extra_args.get(spec.name, [])]
                if spec.per_robot and spec.robots_per_process == 1:
                    argv += ["--robot", str(robots[0])]
                elif spec.per_robot:
                    argv += ["--robots", ",".join(map(str, robots)), "--name", name]
                heard = list(dict.fromkeys(c for t in tokens for c in heard_by.get(t, [])))
                if heard:
                    argv += ["--consumers", ",".join(heard)]
                if spec.name == WORLD:
                    argv += ["--wait-for", ",".join(participants), "--ready-timeout", str(stack.readiness_timeout),
                             "--hold", repr(stack.hold_reached_s)]
                self.children.append(Child(spec, name, argv, run_dir / "logs" / f"{name}.log", tokens=tokens))
        self.secure = stack.security != "none" or join is not None
        self.router = self._router(common, observers) if self.secure and join is None else None
        if join is not None:  # the joined run's router, and its credentials or key folder
            from common.credentials import run_login

            login = run_login(join)
            self.endpoint = login["connect"][0]
            self.logins = {ENV_CREDENTIALS: str(Path(login["credentials"]).resolve())} if "credentials" in login \
                else {ENV_KEYS: stack.keys or login["keys"]}
        self.env = {**os.environ, ENV_CONNECT: f"tcp/{host}:{self.port}",
                    ENV_ZENOH_PROFILE: "secure" if self.secure else stack.zenoh_profile, ENV_RUN_DIR: str(run_dir),
                    ENV_SEED: str(self.seed), ENV_MODE: "realtime" if realtime else "lockstep",
                    ENV_STACK_FILE: str(Path(stack.source).resolve()), "PYTHONUNBUFFERED": "1"}
        for var in BLAS_THREAD_VARS:  # each node does small linear algebra on 2 cores: BLAS worker
            self.env.setdefault(var, "1")  # threads only spin and steal CPU from the other nodes
        self.env.pop(ENV_FAULTS, None)  # only --faults decides, never a stray environment
        self.env.pop(ENV_CREDENTIALS, None)
        self.env.pop(ENV_KEYS, None)
        if self.secure:
            self.env.update(self.logins)
            self.env[ENV_CONNECT] = self.endpoint
        self.env.pop(ENV_RT_PRIORITY, None)  # only the stack file's rt_priority decides
        if faults is not None:
            self.env[ENV_FAULTS] = str(Path(faults).resolve())
        self.interrupted = False
        self.tokens_gone: dict[str, int] = {}  # summary.json's outage: tokens that went mid-run
        self.failed: str | None = None
        self.events = None  # the supervisor/events publisher while the bus is open

    def _router(self, common: list[str], observers: tuple[str, ...]) -> Child:
        """A secure run: the credentials of every identity (common.credentials) and the router's
        configuration (listen, logins, the ACL of this stack: common.acl), both in the run
        folder; the router is started first and stopped last (run)."""
        from common import keys
        from common.acl import access_control
        from common.credentials import FILE_NAME, CredentialsError, write_credentials

        table = stack_grants(self.stack, self.ns, self.sc.n, observers)
        identities = sorted({g.identity for g in table})
        if self.stack.security == "mtls":
            try:  # before anything starts: a missing, foreign, expired or shared key is a bad config
                keys.check(Path(self.stack.keys), [ROUTER, *identities])
            except CredentialsError as e:
                raise ConfigError(self.stack.source, "keys", str(e)) from None
            self.endpoint = f"tls/{self.host}:{self.port}"
            self.logins = {ENV_KEYS: self.stack.keys}
            transport = {"link": {"tls": keys.router_tls(self.stack.keys)}}
            by = "cert_common_names"
        else:
            self.endpoint = f"tcp/{self.host}:{self.port}"
            credentials = write_credentials(self.run_dir / FILE_NAME, identities)
            self.logins = {ENV_CREDENTIALS: str(credentials)}
            transport = {"auth": {"usrpwd": {"dictionary_file": str(credentials.resolve())}}}
            by = "usernames"
        conf = {"mode": "router", "listen": {"endpoints": [self.endpoint]},
                "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                "transport": transport, "access_control": access_control(self.ns, table, by=by)}
        path = self.run_dir / "router.json"
        path.write_text(json.dumps(conf, indent=1) + "\n")
        # every message of the run goes through it: it runs at the chain's priority
        prio = max((sp.rt_priority for sp in self.stack.processes), default=0)
        spec = ProcessSpec(name=ROUTER, module="services.router", restart="on-failure", max_restarts=5, wait=False,
                           rt_priority=prio)
        argv = [sys.executable, "-m", spec.module, *common, "--config", str(path.resolve())]
        return Child(spec, ROUTER, argv, self.run_dir / "logs" / f"{ROUTER}.log")

    def _start_router(self) -> bool:
        """Start the router and wait (readiness_timeout) until it accepts connections."""
        sched = self.router.start(self.env)
        self.say(f"event=spawn service={ROUTER} pid={self.router.proc.pid} sched={sched!r}")
        deadline = time.monotonic() + self.stack.readiness_timeout
        while self.router.running and time.monotonic() < deadline and not self.interrupted:
            try:
                with socket.create_connection((self.host, self.port), timeout=0.2):
                    self.say(f"event=ready service={ROUTER} pid={self.router.proc.pid}")
                    return True
            except OSError:
                time.sleep(0.05)
        why = f"exited with code {self.router.proc.poll()}" if not self.router.running else "not ready in time"
        self.say(f"event=not_ready service={ROUTER} reason={why}")
        sys.stderr.write(f"flexform: {ROUTER} {why}; see {self.router.log_path}\n")
        self.failed = ROUTER
        return False

    def say(self, msg: str) -> None:
        self.log.write(f"{time.strftime('%H:%M:%S')} service=supervisor {msg}\n")

    # ------------------------------------------------------------------ run

    def run(self) -> int:
        if self.join is not None:
            return self._run_joined()
        from common.bus import Bus, write_ledger
        from common.messages import ControllerStatus, Truth

        prev = signal.signal(signal.SIGINT, self._on_sigint)
        signal.signal(signal.SIGTERM, self._on_sigint)
        wall0 = time.monotonic()
        book = Books(self.sc, self.stack.hold_reached_s)
        self.cpu_latency = CpuLatency(self.stack.cpu_latency_us)  # held until this process ends
        try:
            if self.router is not None and not self._start_router():
                return self._finish(book, wall0, EXIT_SERVICE_FAILED)
            # no fault layer: the supervisor keeps the books from what was really sent. A secure
            # run: a client of the router; otherwise the rendezvous the peers meet through.
            endpoint = f"tcp/{self.host}:{self.port}"
            links = dict(profile="secure", connect=[self.endpoint], listen=[],
                         credentials=self.logins.get(ENV_CREDENTIALS), keys=self.logins.get(ENV_KEYS)) \
                if self.secure else dict(profile=self.stack.zenoh_profile, listen=[endpoint], connect=[])
            with Bus(SUPERVISOR, self.ns, fault_layer=False, **links) as bus:
                T = bus.topics
                bus.subscribe(T.truth(), Truth, n_robots=self.sc.n)
                bus.subscribe(T.status(), ControllerStatus)
                bus.subscribe(T.events(), Event)
                self.events = bus.publisher(T.supervisor_events(), Event)
                alive = bus.watch_alive("*")
                bus.announce()
                self.say(f"event=start pid={os.getpid()} port={self.port} ns={self.ns} "
                         f"mode={'realtime' if self.realtime else 'lockstep'} "
                         f"cpu_latency={self.cpu_latency.state!r}")
                # how other tools join this run: flexform monitor/faults --run DIR read it
                tmp = self.run_dir / "stack.json.tmp"  # then renamed: a joining host never reads half
                tmp.write_text(json.dumps({
                    "ns": self.ns, "connect": self.endpoint if self.secure else f"tcp/{self.host}:{self.port}",
                    "port": self.port,
                    "supervisor_pid": os.getpid(), "mode": "realtime" if self.realtime else "lockstep",
                    "scenario": self.sc.name, "stack": self.stack.name, "security": self.stack.security,
                    "seed": self.seed, "faults": self.env.get(ENV_FAULTS),
                    "keys": self.stack.keys if self.stack.security == "mtls" else None},
                    indent=2) + "\n")
                tmp.replace(self.run_dir / "stack.json")
                if not self._start_all(alive):
                    return self._finish(book, wall0, EXIT_SERVICE_FAILED)
                last_line = 0.0
                while not self.interrupted and self.failed is None and not book.over:
                    time.sleep(SUPERVISE_PERIOD_S)
                    for _, m in bus.poll():
                        book.take(m)
                    self._watch_children(book)
                    self._watch_progress(book)
                    if time.monotonic() - last_line > 0.5:
                        last_line = time.monotonic()
                        self._status_line(book)
                self.tokens_gone = {k: v for k, v in alive.gone.items() if v}  # before the stop takes them
                if not book.over:  # Ctrl-C, a failed service, a stall: the world ends the run
                    self._halt(bus, book, alive)
                # Messages of ticks up to the end may still be in flight: drain briefly.
                drain = time.monotonic() + 0.3
                while time.monotonic() < drain:
                    for _, m in bus.recv(timeout=0.05):
                        book.take(m)
                if not self.quiet and sys.stderr.isatty():
                    sys.stderr.write("\n")
                code = EXIT_SERVICE_FAILED if self.failed else None
                self.stop_all()
                self._wait_elsewhere(alive)
                if self.secure and self.elsewhere:
                    self._fetch_joined_files(bus)
                write_ledger(self.run_dir, SUPERVISOR, bus.published())
                return self._finish(book, wall0, code)
        finally:
            self.stop_all()
            if self.router is not None and self.router.running:  # last: everyone else is its client
                self._stop_wave([self.router])
            self.cpu_latency.release()
            signal.signal(signal.SIGINT, prev)
            self.log.close()

    def _on_sigint(self, signum, frame) -> None:
        self.interrupted = True

    def _event(self, book: Books, kind: str, detail: str) -> None:
        """An event of the supervisor's (supervisor/events): in the recording and the viewer."""
        if self.events is not None:
            self.events.put(Event(tick=max(book.last_tick, 0), t=max(book.t, 0.0), kind=kind, detail=detail))

    def _halt(self, bus, book: Books, alive) -> None:
        """Ask the world to end the run now and wait (up to HALT_WAIT_S) for its end event, so
        the run has one end also when it is cut short; a world that is gone ends it where it was."""
        why = "interrupted (Ctrl-C)" if self.interrupted else (
            "the run stalled" if self.failed == "stalled" else f"{self.failed} failed")
        self._continue_all()  # a stopped (SIGSTOP) world must be able to answer
        self._event(book, "halt", why)
        self.say(f"event=halt why={why!r} tick={book.last_tick}")
        deadline = time.monotonic() + HALT_WAIT_S
        while not book.over and time.monotonic() < deadline and (WORLD in alive.alive or any(
                c.running for c in self.children if c.spec.name == WORLD)):
            for _, m in bus.recv(timeout=0.05):
                book.take(m)
        if not book.over:
            book.end_at_last_truth("the world did not end the run")

    def _wait_elsewhere(self, alive, timeout: float = 2 * STOP_GRACE_S) -> None:
        """After the run: until the services started elsewhere (--only) are gone too, so their
        last stats and digests (written as they stop) are in when summary.json is made. A
        joined host (up --join) stops its services at the world's end event."""
        if self.elsewhere and not alive.wait_for(self.elsewhere, timeout, present=False):
            self.say(f"event=elsewhere_still_up services={sorted(set(self.elsewhere) & alive.alive)}")

    def _fetch_joined_files(self, bus) -> None:
        """The joined hosts' stats and ledgers (deploy/run_files.py) into this run folder: on
        real machines they were written to the robot host's copy of it."""
        from deploy.run_files import accept

        hosts = []
        for reply in bus.session.get(bus.topics.supervisor_files(), timeout=FILES_WAIT_S):
            if reply.ok is None:
                continue
            host, written, refused = accept(self.run_dir, reply.ok.payload.to_bytes(), self.elsewhere_files)
            hosts.append(host)
            self.say(f"event=joined_files host={host} written={len(written)} refused={refused}")
        if not hosts:
            self.say("event=joined_files none: the services started elsewhere sent no files (not --join, "
                     "or gone); their stats are in summary.json only if this folder has them")

    def _serve_files(self, bus, answerer, alive) -> None:
        """After this host's services stopped: answer the run's supervisor with their stats and
        ledgers (it asks once the services are gone), for up to FILES_WAIT_S."""
        from deploy.run_files import collect, encode

        names = [t for c in self.children for t in dict.fromkeys([c.name, *c.tokens])]
        pids = [pid for c in self.children for pid in c.pids]
        payload = encode(self.files_host, collect(self.run_dir, names, pids))
        deadline = time.monotonic() + FILES_WAIT_S
        while time.monotonic() < deadline:
            if answerer.answer(payload):
                self.say(f"event=files_sent host={self.files_host} bytes={len(payload)}")
                return
            time.sleep(0.02)
        self.say(f"event=files_not_asked host={self.files_host} waited_s={FILES_WAIT_S}")

    def _run_joined(self) -> int:
        """up --join DIR: this host's services (--only) of the run in DIR, as clients of its router.

        They are started, watched and restarted as in any run; they are stopped when the run
        ends (the world's end event), when its supervisor is gone, or on Ctrl-C. The books and
        summary.json are the run's own supervisor's; exit 0 when nothing here failed."""
        from common.bus import Bus

        prev = signal.signal(signal.SIGINT, self._on_sigint)
        signal.signal(signal.SIGTERM, self._on_sigint)
        book = Books(self.sc, self.stack.hold_reached_s)
        self.cpu_latency = CpuLatency(self.stack.cpu_latency_us)
        try:
            with Bus(SUPERVISOR, self.ns, fault_layer=False, profile="secure", connect=[self.endpoint], listen=[],
                     credentials=self.logins.get(ENV_CREDENTIALS), keys=self.logins.get(ENV_KEYS)) as bus:
                bus.subscribe(bus.topics.events(), Event)
                self.events = bus.publisher(bus.topics.supervisor_events(), Event)
                from deploy.run_files import host_label

                self.files_host = host_label(socket.gethostname(), os.getpid())
                files = bus.answerer(bus.topics.supervisor_files(self.files_host))
                alive = bus.watch_alive("*")
                self.say(f"event=join pid={os.getpid()} run={self.join} connect={self.endpoint} ns={self.ns} "
                         f"services={[c.name for c in self.children]}")
                if not alive.wait_for([SUPERVISOR], self.stack.readiness_timeout):
                    sys.stderr.write(f"flexform: no supervisor of the run in {self.join} answers at "
                                     f"{self.endpoint} (ns {self.ns})\n")
                    return EXIT_SERVICE_FAILED
                if not self._start_all(alive):
                    return EXIT_SERVICE_FAILED
                while not self.interrupted and self.failed is None and not book.over:
                    time.sleep(SUPERVISE_PERIOD_S)
                    for _, m in bus.poll():
                        book.take(m)
                    self._watch_children(book)
                    if SUPERVISOR not in alive.alive:
                        self.say("event=supervisor_gone")
                        break
                self.say(f"event=end over={book.over} failed={self.failed} interrupted={self.interrupted}")
                self.stop_all()
                if not self.interrupted:
                    self._serve_files(bus, files, alive)
                return EXIT_SERVICE_FAILED if self.failed else EXIT_OK
        finally:
            self.stop_all()
            self.cpu_latency.release()
            signal.signal(signal.SIGINT, prev)
            self.log.close()

    def _start_all(self, alive) -> bool:
        """Spawn every child at once, in stack order, then wait until each is alive.

        Not one after another: the nodes' imports overlap on the cores (8 processes of the
        default stack: 4.0 s -> 1.9 s from the first spawn to the last ready, measured). Order
        still holds where it matters: the world waits for every participant's token before
        tick 0, and the recorder's subscriptions are declared before its token."""
        deadline = time.monotonic() + self.stack.readiness_timeout
        for c in self.children:
            sched = c.start(self.env)
            self.say(f"event=spawn service={c.name} pid={c.proc.pid} sched={sched!r}")
        for c in self.children:
            while not set(c.tokens) <= alive.alive:
                if self.interrupted or not c.running or time.monotonic() > deadline:
                    why = "interrupted" if self.interrupted else (
                        f"exited with code {c.proc.poll()}" if not c.running else "not ready in time")
                    self.say(f"event=not_ready service={c.name} reason={why}")
                    if not self.interrupted:
                        self.failed = c.name
                        self._dump_stacks([c])
                        sys.stderr.write(f"flexform: {c.name} {why}; see {c.log_path}\n")
                    return False
                time.sleep(0.02)
            self.say(f"event=ready service={c.name} pid={c.proc.pid}")
        return True

    def _watch_progress(self, book: Books) -> None:
        """A started run whose clock stopped (every service alive, no tick for stall_timeout_s
        of wall time: a lost link, a stuck node) fails instead of waiting forever."""
        if book.first_wall is None or self.failed:
            return
        idle = time.monotonic() - book.last_wall
        if idle > self.stack.stall_timeout_s:
            self.failed = "stalled"
            self.say(f"event=stalled tick={book.last_tick} idle_s={idle:.1f}")
            self._dump_stacks(self.children)
            sys.stderr.write(f"\nflexform: no new tick for {idle:.0f} s (stall_timeout_s) after tick "
                             f"{book.last_tick}; see the logs in {self.run_dir / 'logs'}\n")

    def _dump_stacks(self, children: list[Child]) -> None:
        """SIGUSR1: each running node writes every thread's stack into its log (common.node.run)."""
        for c in children:
            if c.running:
                try:
                    os.kill(c.proc.pid, signal.SIGUSR1)
                except ProcessLookupError:
                    pass
        time.sleep(0.3)

    def _watch_children(self, book: Books) -> None:
        now = time.monotonic()
        # a secure run's router too: its clients reconnect to a restarted one by themselves
        # (measured: a client of a router killed and started again delivered again within 2 s)
        for c in [*self.children, *([self.router] if self.router is not None else [])]:
            if c.running:
                continue
            if c.next_start:
                if now >= c.next_start:
                    c.next_start = 0.0
                    sched = c.start(self.env)
                    self.say(f"event=restart service={c.name} pid={c.proc.pid} restarts={c.restarts} "
                             f"sched={sched!r}")
                    self._event(book, "restart", f"{c.name} restarted as pid {c.proc.pid} "
                                                 f"(restart {c.restarts} of {c.spec.max_restarts})")
                continue
            code = c.proc.poll()
            spec = c.spec
            want = spec.restart == "always" or (spec.restart == "on-failure" and code != 0)
            self.say(f"event=exit service={c.name} pid={c.proc.pid} code={code}")
            self._event(book, "exit", f"{c.name} pid {c.proc.pid} exited with code {code}")
            if spec.required or (want and c.restarts >= spec.max_restarts):
                self.failed = c.name
                sys.stderr.write(f"\nflexform: {c.name} exited (code {code}) "
                                 f"{'and is required' if spec.required else 'past its restart budget'}; "
                                 f"see {c.log_path}\n")
                return
            if want:
                c.next_start = now + min(spec.backoff_s * 2**c.restarts, spec.backoff_cap_s)
                c.restarts += 1
            else:  # stays down ("never"): the safety behaviour covers its absence
                c.next_start = float("inf")

    def _status_line(self, book: Books) -> None:
        if self.quiet:
            return
        restarts = sum(c.restarts for c in self.children)
        s = book.last_status
        line = (f"t={book.t:6.2f}s  gamma={s.gamma if s else float('nan'):.2e}  "
                f"|e_g|={s.e_g_norm if s else float('nan'):6.3f} m  "
                f"min_d={book.min_d:5.3f} m  QP={s.qp_ms if s else float('nan'):5.2f} ms  restarts={restarts}")
        if sys.stderr.isatty():
            sys.stderr.write("\r" + line)
            sys.stderr.flush()

    def _continue_all(self) -> None:
        """SIGCONT to every running child: one stopped by SIGSTOP handles its signals again."""
        for c in self.children:
            if c.running:
                try:
                    c.proc.send_signal(signal.SIGCONT)
                except ProcessLookupError:
                    pass

    def stop_all(self) -> None:
        """Every child but the stack's first together (signalled in reverse order), then the first
        (the recorder of the default stack: it stops once everything it records has). For each:
        SIGINT, SIGTERM after STOP_GRACE_S, SIGKILL after 5 s more; each signal followed by SIGCONT
        (as systemd does), so a stopped process handles it at once. Together, not one by one: a
        node's close takes ~0.3 s (8 processes: 2.1 -> 0.6 s, measured)."""
        for c in self.children:
            c.next_start = 0.0
        rest = list(reversed(self.children[1:]))
        for wave in (rest, self.children[:1]):
            self._stop_wave([c for c in wave if c.running])

    def _stop_wave(self, wave: list[Child]) -> None:
        steps = ((signal.SIGINT, STOP_GRACE_S), (signal.SIGTERM, STOP_GRACE_S), (signal.SIGKILL, 5.0))
        pending = list(wave)
        for sig, wait in steps:
            for c in pending:
                try:
                    c.proc.send_signal(sig)
                    if sig != signal.SIGKILL:
                        c.proc.send_signal(signal.SIGCONT)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait
            while pending and time.monotonic() < deadline:
                for c in [c for c in pending if c.proc.poll() is not None]:
                    pending.remove(c)
                    self.say(f"event=stopped service={c.name} pid={c.proc.pid} code={c.proc.poll()}")
                time.sleep(0.01)
            for c in pending:
                if sig != signal.SIGKILL:
                    self.say(f"event=stop_escalate service={c.name} pid={c.proc.pid} signal={sig.name}")
        for c in pending:  # SIGKILL did not end it within 5 s (uninterruptible sleep)
            self.say(f"event=stopped service={c.name} pid={c.proc.pid} code={c.proc.poll()}")

    # ------------------------------------------------------------------ summary

    def record(self) -> RunRecord:
        # what the controller said it ran (also one started elsewhere: --only); else its command line
        backend = read_stats(self.run_dir).get(CONTROLLER, {}).get("backend") or next(
            (_last_value(c.argv, "--backend") for c in self.children if c.spec.name == CONTROLLER), None) \
            or DEFAULT_BACKEND
        return RunRecord(self.run_dir, self.realtime, self.seed, backend, self.interrupted, self.failed,
                         [(c.name, c.restarts, c.pids) for c in self.children], self.cpu_latency.state)

    def _finish(self, book: Books, wall0: float, code: int | None) -> int:
        wall = time.monotonic() - wall0
        s = book.summary(self.record())
        s["wall_s"] = round(wall, 3)
        run_wall = book.wall_span()
        s["stack"]["wall_s"] = round(wall, 3)
        s["stack"]["realtime_factor"] = round(book.t / run_wall, 3) if run_wall > 0 else None
        s["recording"] = self._recording_account()
        s["outage"] = outage(read_stats(self.run_dir), s["stack"]["hops_ms"], self.tokens_gone)
        (self.run_dir / "summary.json").write_text(json.dumps(s, indent=2) + "\n")
        if code is None:
            code = run_exit_code(s)
        self.say(f"event=end code={code} reached={s['reached']} interrupted={self.interrupted}")
        return code


    def _recording_account(self) -> dict | None:
        """What the recording holds against what every process published (services.recorder.
        ledger), with how late the recorder got its messages; None when nothing recorded."""
        from services.recorder.ledger import account_run

        if not any(c.spec.name == RECORDER for c in self.children):
            return None
        processes = [(c.name, pid) for c in self.children for pid in c.pids] + [(SUPERVISOR, os.getpid())]
        out = account_run(self.run_dir, processes)
        rec = read_stats(self.run_dir).get(RECORDER, {})
        out.update(arrival_lag_ms=rec.get("arrival_lag_ms"),
                   queue_lag_ms=rec.get("queue_lag_ms"), most_queued=rec.get("most_queued"))
        return out

"""Driver node: one per robot (`python -m services.driver --robot I`).

odom(k) from the world -> state(k) to the controller, acknowledging the command
its last actuation applied (State.cmd_tick); cmd(k) from the controller ->
checked by the core -> actuation(k) to the world. Lockstep: after
reporting state(k) it waits for cmd(k) while the controller is alive (or until
the wall deadline), then actuates; with no fresh command the core brakes.
Realtime: state on every odom, actuation on every odom and every command.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections import deque

from common.bus import Bus
from common.messages import Actuation, Cmd, Odom, State
from common.node import (
    Hops,
    StatsFile,
    Window,
    fault_counts,
    load_or_exit,
    node_parser,
    setup_logging,
)
from services.driver.core import DriverCore


class DigestChain:
    """Running sha256 over repr(entry) of one stream, with its hexdigest after each entry.

    Only the checkpoints of the last `keep` entries are ever read, once, at exit (the
    supervisor compares runs up to their common end tick). So an entry stays raw while
    it is in that window and is hashed as it leaves; `checkpoints()` replays the window.
    Same values as hashing every entry at once, without a hexdigest per tick.
    """

    def __init__(self, keep: int):
        self.keep = keep
        self._before = hashlib.sha256()  # every entry older than the window
        self._window: deque[tuple[int, tuple]] = deque()  # (tick, entry), oldest first

    def add(self, tick: int, entry: tuple) -> None:
        window = self._window
        window.append((tick, entry))
        if len(window) > self.keep:
            self._before.update(repr(window.popleft()[1]).encode())

    def checkpoints(self) -> dict[int, str]:
        """tick -> hexdigest of the stream up to that tick's entry (its last, if several)."""
        h, out = self._before.copy(), {}
        for tick, entry in self._window:
            h.update(repr(entry).encode())
            out[tick] = h.hexdigest()
        return out


def main(argv: list[str] | None = None) -> int:
    p = node_parser("driver")
    p.add_argument("--robot", type=int, required=True, help="robot index, 0-based")
    p.add_argument("--cmd-timeout", type=int, default=6, help="control periods without a fresh command before braking")
    args = p.parse_args(argv)
    service = f"driver-{args.robot}"
    log = setup_logging(service)
    sc = load_or_exit(args, service)
    i = args.robot
    if not 0 <= i < sc.n:
        p.error(f"--robot {i} outside [0, {sc.n}) for scenario {sc.name}")
    realtime = args.realtime
    core = DriverCore(i, float(sc.alpha[i]), sc.dt, args.cmd_timeout, realtime=realtime)
    stats = StatsFile(service)
    latency_ms = Window(20000)
    hops = Hops()
    sent_at: dict[int, float] = {}  # tick -> wall time state(tick) was published, oldest first
    # Running digests of what this robot reported and was told, checkpointed per tick, so
    # the supervisor can compare runs up to their common end tick (lockstep determinism).
    chains = {"state": DigestChain(keep=3000), "cmd": DigestChain(keep=3000)}
    state_chain, cmd_chain = chains["state"], chains["cmd"]
    with Bus(service, args.ns) as bus:
        def snapshot() -> dict:
            return {"service": service, **core.stats(), "rejected": dict(bus.rejected), "faults": fault_counts(bus),
                    "state_to_cmd_ms": latency_ms.percentiles(), "hops_ms": hops.summary()}

        bus.install_signal_handlers()
        T = bus.topics
        cmd_key = T.cmd(i)
        bus.subscribe(T.odom(i), Odom, n_robots=sc.n)
        cmd_sub = bus.subscribe(cmd_key, Cmd, n_robots=sc.n, wake=True)
        pub_state = bus.publisher(T.state(i), State)
        pub_act = bus.publisher(T.actuation(i), Actuation)
        ctrl = bus.watch_alive("controller")
        bus.announce()
        log.info("event=start pid=%d robot=%d mode=%s", os.getpid(), i, "realtime" if realtime else "lockstep")

        def take_cmds(deliveries) -> None:
            now = time.monotonic()
            for _, m in deliveries:
                hops.add("controller->driver", m.stamp_ns)
                cmd_chain.add(m.tick, (m.tick, *m.u))
                ok, reason = core.on_cmd(m.tick, m.seq, m.u, now=now if realtime else None)
                sent = sent_at.pop(m.tick, None)
                if sent is not None:
                    latency_ms.append((now - sent) * 1e3)
                if not ok and reason != "duplicate":
                    log.info("event=cmd_rejected tick=%d reason=%s", m.tick, reason)

        def actuate(tick: int, t: float) -> None:
            u, braking = core.actuation(time.monotonic() if realtime else tick)
            pub_act.put(Actuation(tick=tick, t=t, robot=i, u=u.tolist(), braking=braking))

        last = None
        seen_controller = False
        while not bus.stopping:
            for _, m in bus.recv(timeout=0.2):
                if isinstance(m, Cmd):
                    take_cmds([(None, m)])
                    if realtime and last is not None:
                        actuate(last.tick, last.t)  # act on a new command at once
                    continue
                hops.add("world->driver", m.stamp_ns)
                if core.on_odom(m.tick, m.t, m.p, m.v) is None:
                    continue
                last = m
                if not realtime:
                    bus.set_clock(m.tick)  # lockstep: the fault layer's delays count in ticks
                # cmd_tick: the command the last actuation applied (lockstep: actuation(k-1)); not in
                # the digest, so the chain stays what it was (a pure function of p, v per tick)
                pub_state.put(State(tick=m.tick, t=m.t, robot=i, p=m.p, v=m.v, cmd_tick=core.applied_tick))
                state_chain.add(m.tick, (m.tick, *m.p, *m.v))
                now = time.monotonic()
                sent_at[m.tick] = now
                if len(sent_at) > 1000:
                    del sent_at[next(iter(sent_at))]  # the oldest: odom ticks only increase
                if not realtime:
                    if not seen_controller:
                        # At the start the controller's token may not have reached us yet: a
                        # lockstep run must not begin with this robot acting without commands.
                        seen_controller = ctrl.wait_for(["controller"], args.deadline)
                        now = time.monotonic()
                    deadline, resend = now + args.deadline, now + 1.0
                    while (not bus.stopping and bus.last_tick.get(cmd_key, -1) < m.tick
                           and "controller" in ctrl.alive and time.monotonic() < deadline):
                        take_cmds(cmd_sub.recv(timeout=0.05))
                        if time.monotonic() > resend:  # a state lost to a link still coming up
                            pub_state.put(State(tick=m.tick, t=m.t, robot=i, p=m.p, v=m.v,
                                                cmd_tick=core.applied_tick))
                            resend = time.monotonic() + 1.0
                    take_cmds(cmd_sub.poll())
                    if bus.last_tick.get(cmd_key, -1) < m.tick:
                        log.warning("event=no_cmd tick=%d controller_alive=%s", m.tick, "controller" in ctrl.alive)
                actuate(m.tick, m.t)
            stats.write(snapshot)
        stats.write(lambda: {**snapshot(), "digest": {k: c.checkpoints() for k, c in chains.items()}}, force=True)
        log.info("event=stop %s", " ".join(f"{k}={v}" for k, v in core.stats().items()))
    return 0

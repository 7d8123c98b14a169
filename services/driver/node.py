"""Driver node: one robot's (`python -m services.driver --robot I`), or a host of several
(`--robots I,J,.. --name drivers-I-J`: a gateway for small robots, a big simulation).

odom(k) from the world -> state(k) to the controller, acknowledging the command
its last actuation applied (State.cmd_tick); cmd(k) from the controller ->
checked by the core -> actuation(k) to the world. Lockstep: after
reporting state(k) it waits for cmd(k) while the controller is alive (or until
the wall deadline), then actuates; with no fresh command the core brakes.
Realtime: state on every odom, actuation on every odom and every command.

A host runs one core (watchdog) per robot on one Zenoh session that speaks as each robot
(``Bus(speaks_as=...)``: a liveliness token and a handshake subscriber per driver-<i>), on
each robot's own keys: the world and the controller see what K single drivers show them.
Lockstep: it reports each robot's state(k) as its odometry comes, then waits for the
commands of tick k of all its robots, then actuates them all. Each robot keeps its own
stats file (driver-<i>.json: counters, latency, digests); the host's (<name>.json) holds
the bus's counters and its CPU.
"""

from __future__ import annotations

import argparse
import os
import time
from dataclasses import dataclass, field

from common.bus import Bus
from common.dataflow import In, Node, Out, Ports, Role
from common.messages import Actuation, Cmd, Odom, State
from common.node import load_or_exit, node_parser, setup_logging
from common.stats import DigestChain, StatsFile, Window
from common.topics import CONTROLLER, DRIVER, WORLD, robot_host, validate_service
from services.driver.core import DriverCore

PORTS = Ports(DRIVER, per_robot=True, inputs={
    # lockstep: both are wakers, the loop sleeps in the channel of the one it waits for (odometry,
    # then its command); realtime: a command must wake a loop waiting for odometry, so only cmd is
    # (a host's ports have one subscription per robot, none of them a waker)
    "odom": In("odom", Odom, Role.TICK, owner=WORLD, own=True, wake="lockstep"),
    "cmd": In("cmd", Cmd, Role.TICK, owner=CONTROLLER, own=True, wake=True),
}, outputs={
    "state": Out("state", State, own=True),
    "actuation": Out("actuation", Actuation, own=True),
})


@dataclass
class Robot:
    """One robot of this process: its watchdog, what it reported and was told."""

    core: DriverCore
    latency_ms: Window = field(default_factory=lambda: Window(20000))
    sent_at: dict[int, float] = field(default_factory=dict)  # tick -> wall time state(tick) went, oldest first
    # Running digests of what this robot reported and was told, checkpointed per tick, so
    # the supervisor can compare runs up to their common end tick (lockstep determinism).
    chains: dict[str, DigestChain] = field(default_factory=lambda: {"state": DigestChain(keep=3000),
                                                                    "cmd": DigestChain(keep=3000)})
    last: Odom | None = None  # the newest odometry taken
    pending: bool = False  # lockstep: its state of last.tick went out, its actuation not yet

    def counters(self) -> dict:
        return {**self.core.stats(), "state_to_cmd_ms": self.latency_ms.percentiles()}

    def final(self) -> dict:
        return {**self.counters(), "digest": {k: c.checkpoints() for k, c in self.chains.items()}}


def robot_list(text: str) -> list[int]:
    """--robots: distinct indices, comma-separated (argparse shows the message, exit 2)."""
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        out = []
    if not out or len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"expected distinct robot indices like 0,1,2, got {text!r}")
    return out


def service_name(text: str) -> str:
    try:
        return validate_service(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def main(argv: list[str] | None = None) -> int:
    p = node_parser(DRIVER)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--robot", type=int, help="robot index, 0-based")
    who.add_argument("--robots", type=robot_list, metavar="I,J,..", help="a host of several robots: their indices")
    p.add_argument("--name", type=service_name, help="a host's process name (default drivers-<first>-<last>)")
    p.add_argument("--cmd-timeout", type=int, default=6, help="control periods without a fresh command before braking")
    args = p.parse_args(argv)
    host = args.robots is not None
    if args.name and not host:
        p.error("--name names a host of several robots (--robots); a single robot's driver is driver-<i>")
    ids, realtime = (args.robots if host else [args.robot]), args.realtime
    service = (args.name or robot_host(DRIVER, ids)) if host else PORTS.name(ids[0])
    log = setup_logging(service)
    sc = load_or_exit(args, service)
    if bad := [i for i in ids if not 0 <= i < sc.n]:
        p.error(f"robot {bad[0]} outside [0, {sc.n}) for scenario {sc.name}")
    robots = {i: Robot(DriverCore(i, float(sc.alpha[i]), sc.dt, args.cmd_timeout, realtime=realtime)) for i in ids}
    files = {i: StatsFile(PORTS.name(i)) for i in ids} if host else {}
    with Bus(service, args.ns, speaks_as=[PORTS.name(i) for i in ids]) as bus:
        node = Node(PORTS, bus, n=sc.n, robots=ids, realtime=realtime) if host else \
            Node(PORTS, bus, n=sc.n, robot=ids[0], realtime=realtime)
        node.announce(args.consumers, args.ready_timeout)
        log.info("event=start pid=%d robots=%s mode=%s", os.getpid(), ",".join(map(str, ids)),
                 "realtime" if realtime else "lockstep")

        def actuate(r: Robot) -> None:
            u, braking = r.core.actuation(time.monotonic() if realtime else r.last.tick)
            node.publish("actuation", Actuation(tick=r.last.tick, t=r.last.t, robot=r.core.robot, u=u.tolist(),
                                                braking=braking))
            r.pending = False

        def report(r: Robot) -> None:
            # cmd_tick: the command the last actuation applied (lockstep: actuation(k-1)); not in
            # the digest, so the chain stays what it was (a pure function of p, v per tick)
            m = r.last
            node.publish("state", State(tick=m.tick, t=m.t, robot=m.robot, p=m.p, v=m.v, cmd_tick=r.core.applied_tick))

        def take(deliveries) -> None:
            now = time.monotonic()
            for port, m in deliveries:
                r = robots[m.robot]
                if port == "cmd":
                    r.chains["cmd"].add(m.tick, (m.tick, *m.u))
                    ok, reason = r.core.on_cmd(m.tick, m.seq, m.u, now=now if realtime else None)
                    sent = r.sent_at.pop(m.tick, None)
                    if sent is not None:
                        r.latency_ms.append((now - sent) * 1e3)
                    if not ok and reason != "duplicate":
                        log.info("event=cmd_rejected robot=%d tick=%d reason=%s", m.robot, m.tick, reason)
                    if realtime and r.last is not None:
                        actuate(r)  # act on a new command at once
                    continue
                if r.core.on_odom(m.tick, m.t, m.p, m.v) is None:
                    continue
                r.last = m
                node.set_clock(m.tick)  # lockstep: the fault layer's delays count in ticks
                report(r)
                r.chains["state"].add(m.tick, (m.tick, *m.p, *m.v))
                r.sent_at[m.tick] = time.monotonic()
                if len(r.sent_at) > 1000:
                    del r.sent_at[next(iter(r.sent_at))]  # the oldest: odom ticks only increase
                if realtime:
                    actuate(r)
                else:
                    r.pending = True

        def write_stats(force: bool = False) -> None:
            if not host:
                (r,) = robots.values()
                node.stats(lambda: r.final() if force else r.counters(), force)
                return
            node.stats(lambda: {"robots": ids, **{k: sum(r.core.stats().get(k, 0) for r in robots.values())
                                                  for k in ("accepted", "braking_ticks")}}, force)
            for i, f in files.items():
                f.write(lambda r=robots[i]: {"service": PORTS.name(r.core.robot), "host": service,
                                             **(r.final() if force else r.counters())}, force)

        seen_controller = False
        while not node.stopping:
            take(node.recv(timeout=0.2))
            waiting = [r for r in robots.values() if r.pending]
            if waiting:  # lockstep: the rest of tick k's odometry, then the commands of tick k
                k = max(r.last.tick for r in waiting)
                if host:
                    node.wait(k, "odom", deadline=time.monotonic() + args.deadline, take=take)
                    waiting = [r for r in robots.values() if r.pending]
                if not seen_controller:
                    # At the start the controller's token may not have reached us yet: a
                    # lockstep run must not begin with robots acting without commands.
                    seen_controller = node.wait_alive([CONTROLLER], args.deadline)
                # cmd(k) from a live controller; the states again every second meanwhile (one
                # lost to a link still coming up)
                node.wait(k, "cmd", deadline=time.monotonic() + args.deadline, take=take,
                          every=(1.0, lambda w=waiting: [report(r) for r in w]))
                if not node.heard(k, "cmd"):
                    log.warning("event=no_cmd tick=%d controller_alive=%s", k, CONTROLLER in node.alive())
                for r in waiting:
                    actuate(r)
            write_stats()
        write_stats(force=True)
        for r in robots.values():
            log.info("event=stop robot=%d %s", r.core.robot, " ".join(f"{k}={v}" for k, v in r.core.stats().items()))
    return 0

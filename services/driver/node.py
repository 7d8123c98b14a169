"""Driver node: one per robot (`python -m services.driver --robot I`).

odom(k) from the world -> state(k) to the controller, acknowledging the command
its last actuation applied (State.cmd_tick); cmd(k) from the controller ->
checked by the core -> actuation(k) to the world. Lockstep: after
reporting state(k) it waits for cmd(k) while the controller is alive (or until
the wall deadline), then actuates; with no fresh command the core brakes.
Realtime: state on every odom, actuation on every odom and every command.
"""

from __future__ import annotations

import os
import time

from common.bus import Bus
from common.dataflow import In, Node, Out, Ports, Role
from common.messages import Actuation, Cmd, Odom, State
from common.node import load_or_exit, node_parser, setup_logging
from common.stats import DigestChain, Window
from common.topics import CONTROLLER, DRIVER, WORLD
from services.driver.core import DriverCore

PORTS = Ports(DRIVER, per_robot=True, inputs={
    # lockstep: both are wakers, the loop sleeps in the channel of the one it waits for (odometry,
    # then its command); realtime: a command must wake a loop waiting for odometry, so only cmd is
    "odom": In("odom", Odom, Role.TICK, owner=WORLD, own=True, wake="lockstep"),
    "cmd": In("cmd", Cmd, Role.TICK, owner=CONTROLLER, own=True, wake=True),
}, outputs={
    "state": Out("state", State, own=True),
    "actuation": Out("actuation", Actuation, own=True),
})


def main(argv: list[str] | None = None) -> int:
    p = node_parser(DRIVER)
    p.add_argument("--robot", type=int, required=True, help="robot index, 0-based")
    p.add_argument("--cmd-timeout", type=int, default=6, help="control periods without a fresh command before braking")
    args = p.parse_args(argv)
    i, realtime = args.robot, args.realtime
    service = PORTS.name(i)
    log = setup_logging(service)
    sc = load_or_exit(args, service)
    if not 0 <= i < sc.n:
        p.error(f"--robot {i} outside [0, {sc.n}) for scenario {sc.name}")
    core = DriverCore(i, float(sc.alpha[i]), sc.dt, args.cmd_timeout, realtime=realtime)
    latency_ms = Window(20000)
    sent_at: dict[int, float] = {}  # tick -> wall time state(tick) was published, oldest first
    # Running digests of what this robot reported and was told, checkpointed per tick, so
    # the supervisor can compare runs up to their common end tick (lockstep determinism).
    chains = {"state": DigestChain(keep=3000), "cmd": DigestChain(keep=3000)}
    with Bus(service, args.ns) as bus:
        node = Node(PORTS, bus, n=sc.n, robot=i, realtime=realtime)

        def counters() -> dict:
            return {**core.stats(), "state_to_cmd_ms": latency_ms.percentiles()}

        node.announce(args.consumers, args.ready_timeout)
        log.info("event=start pid=%d robot=%d mode=%s", os.getpid(), i, "realtime" if realtime else "lockstep")

        def take_cmds(deliveries) -> None:
            now = time.monotonic()
            for _, m in deliveries:
                chains["cmd"].add(m.tick, (m.tick, *m.u))
                ok, reason = core.on_cmd(m.tick, m.seq, m.u, now=now if realtime else None)
                sent = sent_at.pop(m.tick, None)
                if sent is not None:
                    latency_ms.append((now - sent) * 1e3)
                if not ok and reason != "duplicate":
                    log.info("event=cmd_rejected tick=%d reason=%s", m.tick, reason)

        def actuate(tick: int, t: float) -> None:
            u, braking = core.actuation(time.monotonic() if realtime else tick)
            node.publish("actuation", Actuation(tick=tick, t=t, robot=i, u=u.tolist(), braking=braking))

        def report(m: Odom) -> None:
            # cmd_tick: the command the last actuation applied (lockstep: actuation(k-1)); not in
            # the digest, so the chain stays what it was (a pure function of p, v per tick)
            node.publish("state", State(tick=m.tick, t=m.t, robot=i, p=m.p, v=m.v, cmd_tick=core.applied_tick))

        last, seen_controller = None, False
        while not node.stopping:
            for port, m in node.recv(timeout=0.2):
                if port == "cmd":
                    take_cmds([(port, m)])
                    if realtime and last is not None:
                        actuate(last.tick, last.t)  # act on a new command at once
                    continue
                if core.on_odom(m.tick, m.t, m.p, m.v) is None:
                    continue
                last = m
                if not realtime:
                    bus.set_clock(m.tick)  # lockstep: the fault layer's delays count in ticks
                report(m)
                chains["state"].add(m.tick, (m.tick, *m.p, *m.v))
                sent_at[m.tick] = time.monotonic()
                if len(sent_at) > 1000:
                    del sent_at[next(iter(sent_at))]  # the oldest: odom ticks only increase
                if not realtime:
                    if not seen_controller:
                        # At the start the controller's token may not have reached us yet: a
                        # lockstep run must not begin with this robot acting without commands.
                        seen_controller = node.wait_alive([CONTROLLER], args.deadline)
                    # cmd(k) from a live controller; the state again every second meanwhile (one
                    # lost to a link still coming up)
                    node.wait(m.tick, "cmd", deadline=time.monotonic() + args.deadline, take=take_cmds,
                              via="cmd", every=(1.0, lambda m=m: report(m)))
                    if not node.heard(m.tick, "cmd"):
                        log.warning("event=no_cmd tick=%d controller_alive=%s", m.tick,
                                    CONTROLLER in node.alive())
                actuate(m.tick, m.t)
            node.stats(counters)
        node.stats(lambda: {**counters(), "digest": {k: c.checkpoints() for k, c in chains.items()}}, force=True)
        log.info("event=stop %s", " ".join(f"{k}={v}" for k, v in core.stats().items()))
    return 0

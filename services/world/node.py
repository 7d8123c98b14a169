"""World node: the plant on the bus, and the clock.

Lockstep tick k: detections(k) and odom(i, k) first (the critical path), then clock, truth,
sheet and events; wait for every live driver's actuation(k) and the live controller's
status(k) (a robot without one brakes: its onboard watchdog); step. Realtime: step on the wall
clock with each robot's newest actuation, braking the stale ones. The world ends the run,
once: on the status that holds the target (common.verdict.HoldRule), at t_max, or on the
supervisor's halt; world/events "end" names the last tick published, and no later tick
follows (in lockstep decided by message content alone).
"""

from __future__ import annotations

import os
import time

import numpy as np

from common.bus import Bus
from common.dataflow import In, Node, Out, Ports, Role
from common.messages import (
    Actuation,
    Clock,
    ControllerStatus,
    Detections,
    Event,
    Odom,
    Sheet,
    Truth,
)
from common.node import load_or_exit, node_parser, setup_logging
from common.stats import Histogram
from common.topics import CONTROLLER, DRIVER, WORLD

LATE_LOGGED = 50  # realtime: deadline misses logged one by one, then only counted

PORTS = Ports(WORLD, inputs={
    # the loop's waker in lockstep only: realtime is paced by the wall clock, and a waker's timeouts
    # are less punctual (tick start jitter p99 0.63-1.82 vs 0.67-0.77 ms, docs/architecture.md)
    "actuation": In("actuation", Actuation, Role.TICK, owner=DRIVER, wake="lockstep"),
    "status": In("status", ControllerStatus, Role.TICK, owner=CONTROLLER, wake="lockstep"),  # the hold rule ends the run
    "halt": In("supervisor_events", Event),  # ... or the supervisor's halt
}, outputs={
    "detections": Out("detections", Detections), "odom": Out("odom", Odom), "clock": Out("clock", Clock),
    "truth": Out("truth", Truth), "sheet": Out("sheet", Sheet),  # reliable: recordings must be complete
    "events": Out("events", Event),
})


def main(argv: list[str] | None = None) -> int:
    p = node_parser(WORLD)
    p.add_argument("--wait-for", default="", help="comma-separated services to wait for before tick 0")
    p.add_argument("--hold", type=float, default=1.0,
                   help="sim s the target must stay reached before the run ends (the stack's hold_reached_s)")
    args = p.parse_args(argv)
    # pymunk here, not at import: `flexform graph` and the supervisor's check read PORTS without it
    from services.world import core

    log = setup_logging(WORLD)
    sc = load_or_exit(args, WORLD)
    world, n, dt = core.World(sc, seed=sc.seed), sc.n, sc.dt
    layout, inputs = core.sheet_layout(world), core.Inputs(n, args.hold)
    absent_ticks, late_ticks = 0, 0  # late: realtime ticks that started more than half a period late
    lateness = Histogram()  # realtime: how late each tick's loop started, ms
    with Bus(WORLD, args.ns) as bus:
        node = Node(PORTS, bus, n=n, realtime=args.realtime)

        def counters() -> dict:
            return {"tick": world.tick, "t": world.t, "absent_robot_ticks": absent_ticks,
                    "wall_s": time.monotonic() - t_wall0, "late_ticks": late_ticks,
                    "tick_start_late_ms": lateness.summary() if args.realtime else None}

        def take(deliveries) -> None:
            inputs.take(deliveries, time.monotonic())

        node.announce(args.consumers, args.ready_timeout)
        log.info("event=start pid=%d mode=%s n=%d dt=%g", os.getpid(), node.mode, n, dt)
        # each participant's token says whoever needs it has heard it: tick 0 reaches everyone
        if not node.wait_participants(args.wait_for, args.ready_timeout):
            return 3
        t_wall0, last_sent = time.monotonic(), None  # (tick, t) of the last tick published
        while not node.stopping:
            k, t = world.tick, world.t
            if t > sc.t_max + 1e-9:
                inputs.end(f"t_max={sc.t_max:g} s reached")
            if inputs.over():  # the run is over: say so once, then idle until stopped
                end_k, end_t = last_sent or (k, t)
                node.publish("events", Event(tick=end_k, t=end_t, kind="end", detail=inputs.end_why))
                log.info("event=end tick=%d t=%.3f why=%s", end_k, end_t, inputs.end_why)
                node.idle()
                break
            node.set_clock(k)  # lockstep: the fault layer's delays count in ticks
            # only drivers up when odom(k) goes out can answer it (a driver's token follows its
            # odom subscription): one restarted mid-tick misses odom(k), and waiting for its
            # actuation(k) would stall a lockstep run for the whole deadline
            sent_to = node.alive()
            started = time.monotonic()  # tick k starts for the chain: its odometry goes out now
            for port, m in core.critical_messages(world):  # the tick's critical path first
                node.publish(port, m)
            for port, m in core.observer_messages(world, layout):
                node.publish(port, m)
            last_sent = (k, t)
            node.stats(counters)  # the counters up to the last step, as before this tick's wait
            if args.realtime:
                late = started - (t_wall0 + k * dt)
                late_ticks, _ = late_ticks + int(late > 0.5 * dt), lateness.add(late * 1e3)
                if late > 0.5 * dt and late_ticks <= LATE_LOGGED:  # a deadline miss: when, by how much
                    log.warning("event=late_tick tick=%d late_ms=%.2f%s", k, late * 1e3,
                                " (no more logged)" if late_ticks == LATE_LOGGED else "")
                node.take_until(t_wall0 + (k + 1) * dt, take, done=inputs.over)
                present = inputs.present(k, time.monotonic(), dt)
            else:
                node.wait(k, "actuation", "status", deadline=time.monotonic() + args.deadline, take=take,
                          among=sent_to, done=inputs.over)
                present = inputs.present(k)
            absent = n - int(np.count_nonzero(present))
            if absent and not args.realtime:  # a lockstep run is no longer reproducible from its seed
                log.warning("event=robots_absent tick=%d robots=%s live=%s", k, np.flatnonzero(~present).tolist(),
                            sorted(node.alive()))
            absent_ticks += absent
            if not inputs.over():  # else tick k was the last: no step, nothing of tick k + 1
                world.advance(inputs.U.copy(), present)
        node.stats(counters, force=True)
        log.info("event=stop tick=%d t=%.3f absent_robot_ticks=%d", world.tick, world.t, absent_ticks)
    return 0

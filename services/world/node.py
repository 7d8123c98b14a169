"""World node: the plant on the bus. The world is the clock.

Lockstep tick k: publish detections(k) and odom(i, k) (what the tracker and the
drivers wait for), then compute and publish what observers want: clock(k),
truth(k), the sheet every n ticks, events; wait until every live driver's
actuation(k) and the live controller's status(k) have crossed Zenoh (or the token
is gone, or the wall deadline passed: that robot brakes, its onboard watchdog);
step the physics. Realtime: step on the wall clock with the newest actuation of
each robot, braking robots whose actuation is stale.

The world ends the run, once: on the status that holds the target (common.verdict.
HoldRule, the supervisor's rule), at t_max, or on the supervisor's halt request
(supervisor/events, kind "halt": Ctrl-C, a failed service, a stall). It publishes
world/events kind "end" with the last tick it published and then ticks no more,
so nothing in the run carries a later tick; it idles until it is stopped. In
lockstep the end tick is decided by message content alone (the same every run).
"""

from __future__ import annotations

import os
import time

import numpy as np

from common.braking import ONBOARD_WATCHDOG_PERIODS
from common.bus import Bus
from common.dataflow import In, Node, Out, Ports, Role
from common.messages import (
    Actuation,
    Clock,
    ControllerStatus,
    Detection,
    Detections,
    Event,
    Odom,
    Sheet,
    Truth,
)
from common.node import load_or_exit, node_parser, setup_logging
from common.stats import Histogram
from common.topics import CONTROLLER, DRIVER, WORLD
from common.verdict import HoldRule

PORTS = Ports(WORLD, inputs={
    # Lockstep: the actuations are what the loop waits for, so they wake it straight from
    # Zenoh's channel. Realtime: the wall clock is, and a bus timeout on a waker comes from
    # its alarm thread (tick start jitter p50 / p99 0.51-0.60 / 0.63-1.82 ms in 5 runs, vs
    # 0.47-0.49 / 0.67-0.77 with a timed wait), so the actuations take the callback path.
    "actuation": In("actuation", Actuation, Role.TICK, owner=DRIVER, wake="lockstep"),
    "status": In("status", ControllerStatus, Role.TICK, owner=CONTROLLER),  # the hold rule ends the run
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
    from services.world.core import (  # pymunk: not for the graph
        World,
        sheet_layout,
        sheet_message,
        truth_message,
    )

    log = setup_logging(WORLD)
    sc = load_or_exit(args, WORLD)
    world = World(sc, seed=sc.seed)
    layout = sheet_layout(world)
    n, dt = sc.n, sc.dt
    U = np.zeros((2, n))
    got_tick = np.full(n, -1)  # tick of the newest actuation per robot
    got_at = np.zeros(n)  # wall time it arrived (realtime staleness)
    absent_ticks, late_ticks = 0, 0  # late: realtime ticks that started more than half a period late
    lateness = Histogram()  # realtime: how late each tick's loop started, ms
    hold = HoldRule(args.hold)
    end_why: str | None = None  # why the run is over, once it is
    with Bus(WORLD, args.ns) as bus:
        node = Node(PORTS, bus, n=n, realtime=args.realtime)

        def counters() -> dict:
            return {"tick": world.tick, "t": world.t, "absent_robot_ticks": absent_ticks,
                    "wall_s": time.monotonic() - t_wall0, "late_ticks": late_ticks,
                    "tick_start_late_ms": lateness.summary() if args.realtime else None}

        node.announce(args.consumers, args.ready_timeout)
        log.info("event=start pid=%d mode=%s n=%d dt=%g", os.getpid(),
                 "realtime" if args.realtime else "lockstep", n, dt)
        wanted = [s for s in args.wait_for.split(",") if s]
        if wanted:
            everyone = bus.watch_alive("*")
            if not (everyone.wait_for(wanted, args.ready_timeout)
                    and node.wait_alive([w for w in wanted if w in node.owners("actuation")], args.ready_timeout)):
                log.error("event=not_ready missing=%s", sorted(set(wanted) - everyone.alive))
                return 3
            # Each participant's token says every process that needs it every tick has heard it,
            # and ours that we were heard by ours (the start-up handshake, Node.announce): tick 0
            # reaches everyone, without a settle sleep (it was 1 s).
        t_wall0 = time.monotonic()

        def take(deliveries):
            """Actuations into U; statuses through the hold rule, in tick order; a halt request."""
            nonlocal end_why
            for port, m in deliveries:
                if port == "actuation":
                    if m.tick >= got_tick[m.robot]:
                        got_tick[m.robot], U[:, m.robot], got_at[m.robot] = m.tick, m.u, time.monotonic()
                elif port == "status":
                    if hold.take(m.t, m.reached) and end_why is None:
                        end_why = f"target reached at t={hold.t_reached:.4g} s and held {args.hold:g} s"
                elif m.kind == "halt" and end_why is None:
                    end_why = f"halted by the supervisor: {m.detail}"

        def over() -> bool:
            return end_why is not None

        last_sent: tuple[int, float] | None = None  # (tick, t) of the last tick published
        while not node.stopping:
            k, t = world.tick, world.t
            if t > sc.t_max + 1e-9 and end_why is None:
                end_why = f"t_max={sc.t_max:g} s reached"
            if end_why is not None:  # the run is over: say so once, then idle until stopped
                end_k, end_t = last_sent or (k, t)
                node.publish("events", Event(tick=end_k, t=end_t, kind="end", detail=end_why))
                log.info("event=end tick=%d t=%.3f why=%s", end_k, end_t, end_why)
                while not node.stopping:
                    bus.recv(timeout=0.2)
                break
            if not args.realtime:
                bus.set_clock(k)  # lockstep: the fault layer's delays count in ticks
            P, Pdot = world.odom()
            # the tick's critical path first (tracker, drivers); what observers want after it
            node.publish("detections", Detections(tick=k, t=t, obstacles=[
                Detection(id=j, p=q.tolist(), r=r) for j, q, r in world.detections()]))
            # only drivers up when odom(k) goes out can answer it (a driver's token follows its
            # odom subscription): one restarted mid-tick misses odom(k), and waiting for its
            # actuation(k) would stall a lockstep run for the whole deadline
            sent_to = node.alive()
            for i in range(n):
                node.publish("odom", Odom(tick=k, t=t, robot=i, p=P[:, i].tolist(), v=Pdot[:, i].tolist()))
            tr = world.ground_truth()
            node.publish("clock", Clock(tick=k, t=t, dt=dt))
            node.publish("truth", truth_message(world, tr))
            if k % sc.sheet.publish_every == 0:
                node.publish("sheet", sheet_message(world, layout))
            if tr.contact:
                node.publish("events", Event(tick=k, t=t, kind="contact", detail=str(tr.counts)))
            last_sent = (k, t)
            node.stats(counters)  # the counters up to the last step, as before this tick's wait
            if args.realtime:
                late = time.monotonic() - (t_wall0 + k * dt)
                late_ticks += int(late > 0.5 * dt)
                lateness.add(late * 1e3)
                deadline = t_wall0 + (k + 1) * dt
                while not node.stopping and end_why is None and (left := deadline - time.monotonic()) > 0:
                    take(node.recv(timeout=left))
                take(node.poll())
                present = (time.monotonic() - got_at) < ONBOARD_WATCHDOG_PERIODS * dt
            else:
                node.wait(k, "actuation", "status", deadline=time.monotonic() + args.deadline, take=take,
                          among=sent_to, done=over)
                present = got_tick >= k
            absent = n - int(np.count_nonzero(present))
            if absent and not args.realtime:  # a lockstep run is no longer reproducible from its seed
                live = node.alive()
                log.warning("event=robots_absent tick=%d robots=%s live=%s", k, np.flatnonzero(~present).tolist(),
                            [i for i, name in enumerate(node.owners("actuation")) if name in live])
            absent_ticks += absent
            if end_why is not None:
                continue  # tick k was the last: no step, nothing of tick k + 1
            world.advance(U.copy(), present)
        node.stats(counters, force=True)
        log.info("event=stop tick=%d t=%.3f absent_robot_ticks=%d", world.tick, world.t, absent_ticks)
    return 0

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
from common.node import (
    Histogram,
    Hops,
    StatsFile,
    fault_counts,
    load_or_exit,
    node_parser,
    setup_logging,
)
from common.verdict import HoldRule
from services.world.core import World

SERVICE = "world"


def truth_msg(world: World, tr) -> Truth:
    sc = world.scenario
    P, _ = world.odom()
    Q = [o.state(world.t)[0].tolist() for o in sc.obstacles]

    def fin(x: float) -> float | None:  # JSON has no inf: "undefined" is None
        return float(x) if np.isfinite(x) else None

    return Truth(tick=tr.tick, t=tr.t, min_dist_agent_agent=fin(tr.d_min_agent),
                 min_dist_agent_obstacle=fin(tr.d_min_obstacle), max_pair_dist=fin(tr.d_max_pair),
                 contact_agent_agent=len(tr.robot_robot), contact_agent_obstacle=len(tr.robot_obstacle),
                 contact_object_obstacle=len(tr.object_obstacle), max_strain=float(tr.max_strain),
                 robots=P.T.tolist(), obstacles=Q)


def main(argv: list[str] | None = None) -> int:
    p = node_parser(SERVICE)
    p.add_argument("--wait-for", default="", help="comma-separated services to wait for before tick 0")
    p.add_argument("--settle", type=float, default=1.0, help="s to let the Zenoh mesh settle before tick 0")
    p.add_argument("--hold", type=float, default=1.0,
                   help="sim s the target must stay reached before the run ends (the stack's hold_reached_s)")
    args = p.parse_args(argv)
    log = setup_logging(SERVICE)
    sc = load_or_exit(args, SERVICE)
    world = World(sc, seed=sc.seed)
    # a grid sheet goes out as nx x ny (its springs implied); a meshed one with its springs
    nx, ny = world.sheet.grid or (world.sheet.n_particles, 1)
    springs = [] if world.sheet.grid else world.sheet.edges.tolist()
    n, dt = sc.n, sc.dt
    stats = StatsFile(SERVICE)
    with Bus(SERVICE, args.ns) as bus:
        def snapshot() -> dict:
            return {"service": SERVICE, "tick": world.tick, "t": world.t, "absent_robot_ticks": absent_ticks,
                    "rejected": dict(bus.rejected), "faults": fault_counts(bus),
                    "wall_s": time.monotonic() - t_wall0, "late_ticks": late_ticks, "hops_ms": hops.summary(),
                    "tick_start_late_ms": lateness.summary() if args.realtime else None}

        bus.install_signal_handlers()
        T = bus.topics
        pub_clock = bus.publisher(T.clock(), Clock)
        pub_odom = [bus.publisher(T.odom(i), Odom) for i in range(n)]
        pub_det = bus.publisher(T.detections(), Detections)
        pub_truth = bus.publisher(T.truth(), Truth)
        pub_sheet = bus.publisher(T.sheet(), Sheet)  # reliable: recordings must be complete
        pub_event = bus.publisher(T.events(), Event)
        # Lockstep: the actuations are what the loop waits for, so they wake it straight from
        # Zenoh's channel. Realtime: the wall clock is, and a bus timeout on a waker comes from
        # its alarm thread (tick start jitter p50 / p99 0.51-0.60 / 0.63-1.82 ms in 5 runs, vs
        # 0.47-0.49 / 0.67-0.77 with a timed wait), so the actuations take the callback path.
        bus.subscribe(T.actuation(), Actuation, n_robots=n, wake=not args.realtime)
        bus.subscribe(T.status(), ControllerStatus)  # the world ends the run (hold rule) ...
        bus.subscribe(T.supervisor_events(), Event)  # ... or on the supervisor's halt
        alive = bus.watch_alive("driver-*")
        controller = bus.watch_alive("controller")
        bus.announce()
        log.info("event=start pid=%d mode=%s n=%d dt=%g", os.getpid(),
                 "realtime" if args.realtime else "lockstep", n, dt)
        wanted = [s for s in args.wait_for.split(",") if s]
        if wanted:
            everyone = bus.watch_alive("*")
            drivers = [w for w in wanted if w.startswith("driver-")]
            if not (everyone.wait_for(wanted, args.ready_timeout)
                    and alive.wait_for(drivers, args.ready_timeout)):
                log.error("event=not_ready missing=%s", sorted(set(wanted) - everyone.alive))
                return 3
            # A token can reach us through the rendezvous before the peers' direct links and
            # subscriptions are all up (measured: ~100 ms); a first tick sent into that gap is
            # lost and the run is no longer reproducible. Let the mesh settle first.
            time.sleep(args.settle)
        drivers = [(T.actuation(i), f"driver-{i}") for i in range(n)]  # (actuation key, token)
        last_tick = bus.last_tick  # newest tick that crossed Zenoh per key (one dict, kept)
        U = np.zeros((2, n))
        got_tick = np.full(n, -1)  # tick of the newest actuation per robot
        got_at = np.zeros(n)  # wall time it arrived (realtime staleness)
        absent_ticks = 0
        late_ticks = 0  # realtime: ticks that started more than half a period late
        lateness = Histogram()  # realtime: how late each tick's loop started, ms
        t_wall0 = time.monotonic()
        status_key = T.status()
        hold = HoldRule(args.hold)
        end_why: str | None = None  # why the run is over, once it is

        hops = Hops()

        def take(deliveries):
            """Actuations into U; statuses through the hold rule, in tick order; a halt request."""
            nonlocal end_why
            for _, m in deliveries:
                if isinstance(m, Actuation):
                    hops.add("driver->world", m.stamp_ns)
                    if m.tick >= got_tick[m.robot]:
                        got_tick[m.robot], U[:, m.robot], got_at[m.robot] = m.tick, m.u, time.monotonic()
                elif isinstance(m, ControllerStatus):
                    if hold.take(m.t, m.reached) and end_why is None:
                        end_why = f"target reached at t={hold.t_reached:.4g} s and held {args.hold:g} s"
                elif isinstance(m, Event) and m.kind == "halt" and end_why is None:
                    end_why = f"halted by the supervisor: {m.detail}"

        last_sent: tuple[int, float] | None = None  # (tick, t) of the last tick published
        while not bus.stopping:
            k, t = world.tick, world.t
            if t > sc.t_max + 1e-9 and end_why is None:
                end_why = f"t_max={sc.t_max:g} s reached"
            if end_why is not None:  # the run is over: say so once, then idle until stopped
                end_k, end_t = last_sent or (k, t)
                pub_event.put(Event(tick=end_k, t=end_t, kind="end", detail=end_why))
                log.info("event=end tick=%d t=%.3f why=%s", end_k, end_t, end_why)
                while not bus.stopping:
                    bus.recv(timeout=0.2)
                break
            if not args.realtime:
                bus.set_clock(k)  # lockstep: the fault layer's delays count in ticks
            P, Pdot = world.odom()
            # the tick's critical path first (tracker, drivers); what observers want after it
            pub_det.put(Detections(tick=k, t=t, obstacles=[Detection(id=j, p=q.tolist(), r=r)
                                                             for j, q, r in world.detections()]))
            # only drivers up when odom(k) goes out can answer it (a driver's token follows its
            # odom subscription): one restarted mid-tick misses odom(k), and waiting for its
            # actuation(k) would stall a lockstep run for the whole deadline
            sent_to, ctrl_up = alive.alive, "controller" in controller.alive
            for i in range(n):
                pub_odom[i].put(Odom(tick=k, t=t, robot=i, p=P[:, i].tolist(), v=Pdot[:, i].tolist()))
            tr = world.ground_truth()
            pub_clock.put(Clock(tick=k, t=t, dt=dt))
            pub_truth.put(truth_msg(world, tr))
            if k % sc.sheet.publish_every == 0:
                X, strain = world.sheet_state()
                pub_sheet.put(Sheet(tick=k, t=t, nx=nx, ny=ny, positions=X.tolist(),
                                    strain_max=float(max(strain.max(), 0.0)), strains=strain.tolist(),
                                    springs=springs))
            if tr.contact:
                pub_event.put(Event(tick=k, t=t, kind="contact", detail=str(tr.counts)))
            last_sent = (k, t)
            stats.write(snapshot)  # the counters up to the last step, as before this tick's wait
            if args.realtime:
                late = time.monotonic() - (t_wall0 + k * dt)
                late_ticks += int(late > 0.5 * dt)
                lateness.add(late * 1e3)
                deadline = t_wall0 + (k + 1) * dt
                while not bus.stopping and end_why is None and (left := deadline - time.monotonic()) > 0:
                    take(bus.recv(timeout=left))
                take(bus.poll())
                present = (time.monotonic() - got_at) < ONBOARD_WATCHDOG_PERIODS * dt
            else:
                deadline = time.monotonic() + args.deadline
                while not bus.stopping:
                    take(bus.poll())
                    # wait for the drivers whose actuation(k) has not crossed and that are alive
                    waiting = [name for key, name in drivers if last_tick.get(key, -1) < k and name in sent_to]
                    status_due = ctrl_up and last_tick.get(status_key, -1) < k and "controller" in controller.alive
                    if end_why is not None or time.monotonic() > deadline or (
                            (not waiting or alive.alive.isdisjoint(waiting)) and not status_due):
                        break
                    take(bus.recv(timeout=min(0.05, max(deadline - time.monotonic(), 0.0))))
                present = got_tick >= k
            absent = n - int(np.count_nonzero(present))
            if absent and not args.realtime:  # a lockstep run is no longer reproducible from its seed
                live = alive.alive
                log.warning("event=robots_absent tick=%d robots=%s live=%s", k,
                            np.flatnonzero(~present).tolist(),
                            [i for i, (_, name) in enumerate(drivers) if name in live])
            absent_ticks += absent
            if end_why is not None:
                continue  # tick k was the last: no step, nothing of tick k + 1
            world.advance(U.copy(), present)
        stats.write(snapshot, force=True)
        log.info("event=stop tick=%d t=%.3f absent_robot_ticks=%d", world.tick, world.t, absent_ticks)
    return 0

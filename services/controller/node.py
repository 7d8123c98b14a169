"""Controller node: robot states + obstacle tracks -> commands, once per tick.

Tick K is computed once the state(K) of every live robot and tracks(K) have
crossed Zenoh (lockstep), or a fraction of a period after the first state of
tick K (realtime), or when the wall deadline passes. Missing inputs never stop
it (DESIGN §5): a robot state older than K is predicted forward with the
double-integrator model (the last command while the driver would still hold
it, braking after), and obstacles are extrapolated from their tracks with their
radii inflated by the distance they could have moved unseen (services/controller/stale.py).

Per robot it also knows whether its commands are being applied (the driver's token,
the age of its newest state, the state's acknowledgement State.cmd_tick:
services/controller/control_status.py). An uncontrolled robot brakes on its own, so its
stale state is predicted braking from its last known state, the core plans around it
(`uncontrolled=`), and ControllerStatus.uncontrolled reports it.
"""

from __future__ import annotations

import math
import os
import time
from collections import deque

import numpy as np

from common.bus import Bus
from common.dataflow import In, Node, Out, Ports, Role
from common.messages import Cmd, ControllerStatus, State, Target, Tracks
from common.node import load_or_exit, node_parser, setup_logging
from common.stats import Window
from common.topics import CONTROLLER, DRIVER, TRACKER

PORTS = Ports(CONTROLLER, inputs={
    "state": In("state", State, Role.TICK, owner=DRIVER, wake=True),
    "tracks": In("tracks", Tracks, Role.TICK, owner=TRACKER),
    "target": In("target", Target),
}, outputs={
    "cmd": Out("cmd", Cmd),
    "status": Out("status", ControllerStatus),
})


def main(argv: list[str] | None = None) -> int:
    # the QP stack (scipy, daqp) here, not at import: `flexform graph` and the supervisor's check
    # read PORTS without it
    from services.controller.backends import BACKENDS
    from services.controller.control_status import ControlStatus
    from services.controller.core import Controller
    from services.controller.stale import (
        CommandHistory,
        current_states,
        median_ticks,
        obstacles_from_tracks,
    )

    p = node_parser(CONTROLLER)
    p.add_argument("--backend", choices=tuple(BACKENDS), default="daqp",
                   help="QP backend (default daqp in the stack until cvxpy-param handles pinned robots fast)")
    p.add_argument("--form", choices=("paper", "sound"))
    p.add_argument("--cmd-timeout", type=int, default=6, help="the drivers' watchdog, in control periods")
    args = p.parse_args(argv)
    log = setup_logging(CONTROLLER)
    sc = load_or_exit(args, CONTROLLER)
    n, dt = sc.n, sc.dt
    ctrl = Controller(sc, backend=args.backend, form=args.form)
    mode = "realtime" if args.realtime else "lockstep"
    wait_s = 0.3 * dt if args.realtime else args.deadline
    tick_ms = Window(50000)
    with Bus(CONTROLLER, args.ns) as bus:
        node = Node(PORTS, bus, n=n, realtime=args.realtime)

        def counters() -> dict:
            pc = tick_ms.percentiles() if len(tick_ms) else {"p50": 0.0, "p99": 0.0}
            top = float(tick_ms.values().max()) if len(tick_ms) else 0.0
            return {**ctrl.stats, "tick_ms": {"p50": pc["p50"], "p99": pc["p99"], "max": top}}

        node.announce(args.consumers, args.ready_timeout)
        # know who takes part before tick 0 (short: at a fresh start they are all up already; after
        # a restart, a dead one must not hold the controller back); realtime too, briefly: a driver
        # whose token has not reached us yet would be flagged uncontrolled (no_driver) at first
        drivers = node.owners("state")
        if not node.wait_alive(drivers + ([] if args.realtime else [TRACKER]), 0.5 if args.realtime else 2.0):
            log.warning("event=participants_missing alive=%s", sorted(node.alive()))
        log.info("event=start pid=%d mode=%s backend=%s form=%s", os.getpid(), mode, args.backend, ctrl.form)
        states: dict[int, State] = {}
        # stale after cmd_timeout periods, not the onboard watchdog's 3: at 3, realtime runs with
        # 20 +- 10 ms of delay flagged robots falsely ~40 times a run, and each false flag brakes
        # a robot that was obeying (measured: not reached, 45 violation ticks). The price: a
        # frozen driver's robot is planned as obeying for 3 periods while it brakes (2-3 mm
        # past D_min under SIGSTOP, docs/resilience.md §5).
        control = ControlStatus(n, args.cmd_timeout)
        tracks: Tracks | None = None
        sent = CommandHistory()
        latency: deque[int] = deque(maxlen=50)  # ticks between K and the freshest state, per tick
        done_tick, K, first_seen = -1, -1, 0.0
        state_keys = [bus.topics.state(i) for i in range(n)]
        while not node.stopping:
            for port, m in node.recv(timeout=0.05 if K <= done_tick else min(wait_s, 0.01)):
                if port == "state":
                    if m.robot not in states or m.tick > states[m.robot].tick:
                        states[m.robot] = m
                elif port == "tracks":
                    if tracks is None or m.tick >= tracks.tick:
                        tracks = m
                else:
                    ctrl.set_target(np.array(m.P_d, float).T, m.s_d, m.theta_d)
                    log.info("event=target tick=%d s_d=%g theta_d=%g", m.tick, m.s_d, m.theta_d)
            # K: the newest tick whose state crossed Zenoh, delivered or withheld by the fault layer
            heard = [bus.last_tick.get(k, -1) for k in state_keys]
            if max(heard) > K:
                if K < 0 and max(heard) == 0:  # here since tick 0: every robot is still at rest at its start
                    for i in range(n):
                        states.setdefault(i, State(tick=0, t=0.0, robot=i, p=tuple(sc.start[:, i]), v=(0.0, 0.0)))
                K, first_seen = max(heard), time.monotonic()
                if not args.realtime:
                    bus.set_clock(K)  # lockstep: the fault layer's delays count in ticks
            if K <= done_tick or len(states) < n:
                continue
            missing = node.missing(K, "state", "tracks")
            if missing and time.monotonic() - first_seen < wait_s:
                continue
            if missing and not args.realtime:
                log.warning("event=incomplete_tick tick=%d states=%s tracks=%s missing=%s", K,
                            {i: s.tick for i, s in states.items()}, None if tracks is None else tracks.tick, missing)
            t0 = time.perf_counter()
            # Command latency L, estimated as the state latency (a symmetric network): the command
            # computed now acts L ticks later, so plan for the state at K + L.
            latency.append(K - max(s.tick for s in states.values()))
            L = min(median_ticks(latency), args.cmd_timeout - 1)
            # who is controlled: token, newest state that crossed (delivered or withheld), its ack
            live = node.alive()
            ticks = [states[i].tick for i in range(n)]
            uncontrolled = control.update(K, [name in live for name in drivers], ticks,
                                          [states[i].cmd_tick for i in range(n)], heard=heard)
            for i, v in control.changes:
                if v.controlled:
                    log.info("event=controlled tick=%d robot=%d", K, i)
                else:
                    log.warning("event=uncontrolled tick=%d robot=%d why=%s state_tick=%d cmd_tick=%d", K, i,
                                v.why, ticks[i], states[i].cmd_tick)
            P, Pdot, uncertainty = current_states(states, K, L, sent, uncontrolled, sc.alpha, dt,
                                                  args.cmd_timeout, sc.cbf.accel_error)
            extra = 0.0 if tracks is None else max(K + L - tracks.tick, 0) * dt
            U, d = ctrl.step(P, Pdot, obstacles_from_tracks(tracks, extra), K * dt, uncontrolled=uncontrolled,
                             uncertainty=uncertainty)
            t = K * dt
            for i, u_i in enumerate(U.T.tolist()):
                node.publish("cmd", Cmd(tick=K, t=t, robot=i, u=u_i, fallback=d.fallback))
            control.sent(K)
            sent.add(K, U)
            ms = (time.perf_counter() - t0) * 1e3
            tick_ms.append(ms)
            node.publish("status", ControllerStatus(
                tick=K, t=t, gamma=d.gamma, e_s=d.e_s, e_theta=d.e_theta, e_g=d.e_g.tolist(),
                e_g_norm=d.e_g_norm, min_h={k: v for k, v in d.min_h.items() if math.isfinite(v)},  # no row: no key
                qp_ms=d.solve_ms, tick_ms=ms, slack=d.slack, fallback=d.fallback, infeasible=d.infeasible,
                active=[list(a) for a in d.active[:64]], reached=d.reached, mode=mode,
                uncontrolled=control.uncontrolled))
            done_tick = K
            node.stats(counters)
        node.stats(counters, force=True)
        log.info("event=stop ticks=%d infeasible=%d fallbacks=%d", ctrl.stats["ticks"],
                 ctrl.stats["infeasible"], ctrl.stats["fallbacks"])
    return 0

"""Controller node: robot states + obstacle tracks -> commands, once per tick.

Tick K is computed once the state(K) of every live robot and tracks(K) have crossed Zenoh
(lockstep), or a fraction of a period after the first state of tick K (realtime), or when
the wall deadline passes. Missing inputs never stop it (DESIGN §5): a stale state is
predicted forward and stale tracks are extrapolated with inflated radii
(services/controller/stale.py). Per robot it also knows whether its commands are being
applied (services/controller/control_status.py): an uncontrolled robot brakes on its own,
so it is predicted braking, the core plans around it, and ControllerStatus.uncontrolled
reports it.
"""

from __future__ import annotations

import os
import time

from common.bus import Bus
from common.dataflow import In, Node, Out, Ports, Role
from common.messages import Cmd, ControllerStatus, State, Target, Tracks
from common.node import load_or_exit, node_parser, setup_logging
from common.stats import Window
from common.topics import CONTROLLER, DRIVER, TRACKER

PORTS = Ports(CONTROLLER, inputs={
    "state": In("state", State, Role.TICK, owner=DRIVER, wake=True),
    "tracks": In("tracks", Tracks, Role.TICK, owner=TRACKER, wake="lockstep"),  # lockstep: sleep in the one awaited
    "target": In("target", Target),
}, outputs={
    "cmd": Out("cmd", Cmd),
    "status": Out("status", ControllerStatus),
})


def main(argv: list[str] | None = None) -> int:
    # the QP stack here, not at import: `flexform graph` and the supervisor's check read PORTS only
    import numpy as np

    from services.controller import stale
    from services.controller.backends import BACKENDS, DEFAULT_BACKEND
    from services.controller.control_status import ControlStatus
    from services.controller.core import Controller, status_message

    p = node_parser(CONTROLLER)
    p.add_argument("--backend", choices=tuple(BACKENDS), default=DEFAULT_BACKEND,
                   help=f"QP backend (default {DEFAULT_BACKEND}: CVXPY + Clarabel; daqp: the fast cross-check)")
    p.add_argument("--form", choices=("paper", "sound"))
    p.add_argument("--cmd-timeout", type=int, default=6, help="the drivers' watchdog, in control periods")
    args = p.parse_args(argv)
    log = setup_logging(CONTROLLER)
    sc = load_or_exit(args, CONTROLLER)
    n, dt, T = sc.n, sc.dt, args.cmd_timeout
    ctrl = Controller(sc, backend=args.backend, form=args.form)
    wait_s = 0.3 * dt if args.realtime else args.deadline
    tick_ms = Window(50000)
    # stale after cmd_timeout periods, not the onboard watchdog's 3: at 3, realtime runs with 20 +- 10
    # ms of delay flagged robots falsely ~40 times a run, each false flag braking an obeying robot
    # (not reached, 45 violation ticks); the price: 2-3 mm past D_min under SIGSTOP (resilience §5)
    control, sent, inputs = ControlStatus(n, T), stale.CommandHistory(), stale.Inputs(sc.start)
    with Bus(CONTROLLER, args.ns) as bus:
        node = Node(PORTS, bus, n=n, realtime=args.realtime)

        def counters() -> dict:
            pc = tick_ms.percentiles() if len(tick_ms) else {"p50": 0.0, "p99": 0.0}
            top = float(tick_ms.values().max()) if len(tick_ms) else 0.0
            return {**ctrl.stats, "tick_ms": {"p50": pc["p50"], "p99": pc["p99"], "max": top},
                    "pruning": ctrl.pruning(), "backend": args.backend}

        node.announce(args.consumers, args.ready_timeout)
        # who takes part, before tick 0 (briefly: after a restart a dead one must not hold us back;
        # in realtime a driver whose token has not come yet would be flagged uncontrolled at first)
        drivers = node.owners("state")
        if not node.wait_alive(drivers + ([] if args.realtime else [TRACKER]), 0.5 if args.realtime else 2.0):
            log.warning("event=participants_missing alive=%s", sorted(node.alive()))
        log.info("event=start pid=%d mode=%s backend=%s form=%s", os.getpid(), node.mode, args.backend, ctrl.form)
        done_tick, first_seen = -1, 0.0
        state_keys = [bus.topics.state(i) for i in range(n)]
        while not node.stopping:
            for port, m in node.recv(timeout=0.05 if inputs.K <= done_tick else min(wait_s, 0.01),
                                     sleep_in=None if args.realtime else node.waiting_for(done_tick + 1)):
                if port == "target":
                    ctrl.set_target(np.array(m.P_d, float).T, m.s_d, m.theta_d)
                    log.info("event=target tick=%d s_d=%g theta_d=%g", m.tick, m.s_d, m.theta_d)
                else:
                    inputs.take(port, m)
            heard = [bus.last_tick.get(k, -1) for k in state_keys]
            if inputs.new_tick(heard):
                first_seen = time.monotonic()
                node.set_clock(inputs.K)  # lockstep: the fault layer's delays count in ticks
            K, states, tracks = inputs.K, inputs.states, inputs.tracks
            if K <= done_tick or not inputs.every_robot:
                continue
            missing = node.missing(K, "state", "tracks")
            if missing and time.monotonic() - first_seen < wait_s:
                continue
            if missing and not args.realtime:
                log.warning("event=incomplete_tick tick=%d states=%s tracks=%s missing=%s", K,
                            {i: s.tick for i, s in states.items()}, None if tracks is None else tracks.tick, missing)
            t0 = time.perf_counter()
            L = inputs.command_latency(cap=T - 1)
            # who is controlled: token, newest state that crossed (delivered or withheld), its ack
            live, ticks = node.alive(), [states[i].tick for i in range(n)]
            acks = [states[i].cmd_tick for i in range(n)]
            uncontrolled = control.update(K, [name in live for name in drivers], ticks, acks, heard=heard)
            control.log_changes(log, K, ticks, acks)
            P, Pdot, uncertainty = stale.current_states(states, K, L, sent, uncontrolled, sc.alpha, dt, T,
                                                        sc.cbf.accel_error)
            extra = 0.0 if tracks is None else max(K + L - tracks.tick, 0) * dt
            U, d = ctrl.step(P, Pdot, stale.obstacles_from_tracks(tracks, extra), K * dt,
                             uncontrolled=uncontrolled, uncertainty=uncertainty)
            for i, u_i in enumerate(U.T.tolist()):
                node.publish("cmd", Cmd(tick=K, t=K * dt, robot=i, u=u_i, fallback=d.fallback))
            control.sent(K)
            sent.add(K, U)
            tick_ms.append(ms := (time.perf_counter() - t0) * 1e3)
            node.publish("status", status_message(d, K, K * dt, ms, node.mode, control.uncontrolled))
            done_tick = K
            node.stats(counters)
        node.stats(counters, force=True)
        log.info("event=stop ticks=%d infeasible=%d fallbacks=%d", *(ctrl.stats[k] for k in ("ticks", "infeasible", "fallbacks")))
    return 0

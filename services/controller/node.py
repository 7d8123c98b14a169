"""Controller node: robot states + obstacle tracks -> commands, once per tick.

Tick K is computed once the state(K) of every live robot and tracks(K) have
crossed Zenoh (lockstep), or a fraction of a period after the first state of
tick K (realtime), or when the wall deadline passes. Missing inputs never stop
it (DESIGN §5): a robot state older than K is predicted forward with the
double-integrator model (the last command while the driver would still hold
it, braking after), and obstacles are extrapolated from their tracks with their
radii inflated by the distance they could have moved unseen.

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

from common.braking import brake
from common.bus import Bus
from common.messages import Cmd, ControllerStatus, State, Target, Tracks
from common.node import (
    Hops,
    StatsFile,
    Window,
    fault_counts,
    load_or_exit,
    node_parser,
    setup_logging,
)
from services.controller.cbf_rows import Obstacles
from services.controller.control_status import ControlStatus
from services.controller.core import Controller
from services.controller.qp import BACKENDS

SERVICE = "controller"
HISTORY = 256  # ticks of sent commands kept, to predict stale states
MAX_UNCERTAINTY = 2.0  # [m] a long-lost robot's uncertainty, capped (as stale tracks' inflation)


def predict_state(p, v, u_last, ticks: int, hold: int, alpha: float, dt: float):
    """A stale state moved forward `ticks` periods with the double-integrator model (DESIGN §5).

    u_last is either the (2,) command held for the first `hold` periods, or an (m, 2)
    array of the command of each stale period, oldest first (row k for period k, used
    while k < min(m, hold)); past those, and on a non-finite row, the robot brakes at
    alpha as its driver's watchdog would. Zero-order hold: p += v dt + u dt^2 / 2.
    """
    p, v = np.array(p, float), np.array(v, float)
    u_in = np.asarray(u_last, float)
    per_tick = u_in.ndim == 2
    used = min(hold, len(u_in)) if per_tick else hold
    for k in range(min(ticks, 10_000)):
        u = (u_in[k] if per_tick else u_in) if k < used else None
        if u is None or not np.all(np.isfinite(u)):
            u = brake(v, alpha, dt)
        p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
    return p, v


def median_ticks(ticks) -> int:
    """int(np.median(ticks)) for non-negative integers, without numpy's ~40 us per call
    (a fifth of the controller's own CPU per tick when it was np.median)."""
    s = sorted(ticks)
    n = len(s)
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) // 2


def largest_eigenvalue_2x2(a, b, c):
    """Largest eigenvalue of the symmetric [[a, b], [b, c]], elementwise (closed form).

    (a + c)/2 + sqrt(((a - c)/2)^2 + b^2), with hypot against overflow. Equals
    np.linalg.eigvalsh(...)[..., -1] to an ulp or two (tests/unit/test_controller_fast.py);
    both blocks of 3 tracks in 2.3 us, against 8.4 us for the two eigvalsh calls.
    """
    return 0.5 * (a + c) + np.hypot(0.5 * (a - c), b)


def obstacles_from_tracks(msg: Tracks | None, extra_s: float) -> Obstacles:
    """Tracks as the controller should see them `extra_s` seconds after the message's tick.

    Centres: extrapolated at the tracked velocity (exact for constant velocity).
    Radii are inflated by 3 sigma of that extrapolation (position and velocity
    covariance) plus the distance the obstacle could have moved unseen, |v| times
    the time since its last detection (the track's age + extra_s): that covers an
    obstacle that stopped, or turned by up to 60 degrees, while nobody saw it.
    Capped at 2 m so a long-dead tracker cannot make the world unpassable.
    """
    if msg is None or not msg.tracks:
        return Obstacles.empty()
    extra_s = max(float(extra_s), 0.0)
    # One pass over the tracks into one C-ordered 12 x M array (a ufunc on its rows costs
    # ~0.3 us, ~0.7 us on the strided rows of the bare transpose). Of each 4x4 row-major cov,
    # the lower triangle of the position and velocity blocks, as eigvalsh would read them:
    # a = (cov[0], cov[10]), b = (cov[4], cov[14]), c = (cov[5], cov[15]). paper-s2: 22.0 -> 13.7 us.
    T = np.array([(*tr.p, *tr.v, tr.r, tr.age, tr.cov[0], tr.cov[10], tr.cov[4], tr.cov[14], tr.cov[5], tr.cov[15])
                  for tr in msg.tracks], float).T.copy()
    p, v, r, age = T[0:2], T[2:4], T[4], T[5]
    sigma_p, sigma_v = np.sqrt(np.maximum(largest_eigenvalue_2x2(T[6:8], T[8:10], T[10:12]), 0.0))
    unseen = age + extra_s
    inflate = 3.0 * (sigma_p + sigma_v * extra_s) + np.hypot(v[0], v[1]) * unseen
    return Obstacles(p + v * extra_s, v, r, np.minimum(inflate, 2.0))


def main(argv: list[str] | None = None) -> int:
    p = node_parser(SERVICE)
    p.add_argument("--backend", choices=tuple(BACKENDS), default="daqp",
                   help="QP backend (default daqp in the stack until cvxpy-param handles pinned robots fast)")
    p.add_argument("--form", choices=("paper", "sound"))
    p.add_argument("--cmd-timeout", type=int, default=6, help="the drivers' watchdog, in control periods")
    args = p.parse_args(argv)
    log = setup_logging(SERVICE)
    sc = load_or_exit(args, SERVICE)
    n, dt = sc.n, sc.dt
    ctrl = Controller(sc, backend=args.backend, form=args.form)
    mode = "realtime" if args.realtime else "lockstep"
    wait_s = 0.3 * dt if args.realtime else args.deadline
    stats = StatsFile(SERVICE)
    tick_ms = Window(50000)
    hops = Hops()
    with Bus(SERVICE, args.ns) as bus:
        bus.install_signal_handlers()
        T = bus.topics
        bus.subscribe(T.state(), State, n_robots=n, wake=True)
        bus.subscribe(T.tracks(), Tracks)
        bus.subscribe(T.target(), Target, n_robots=n)
        pub_cmd = [bus.publisher(T.cmd(i), Cmd) for i in range(n)]
        pub_status = bus.publisher(T.status(), ControllerStatus)
        drivers = bus.watch_alive("driver-*")
        tracker = bus.watch_alive("tracker")
        bus.announce()
        if not args.realtime:  # lockstep: know who takes part before tick 0
            # (short: at a fresh start they are all up already; after a restart, a dead one must
            # not hold the controller back)
            if not (drivers.wait_for([f"driver-{i}" for i in range(n)], 2.0)
                    and tracker.wait_for(["tracker"], 2.0)):
                log.warning("event=participants_missing drivers=%s tracker=%s", sorted(drivers.alive),
                            sorted(tracker.alive))
        elif not drivers.wait_for([f"driver-{i}" for i in range(n)], 0.5):
            # realtime too, briefly: a driver whose token has not reached us yet would be flagged
            # uncontrolled (no_driver) on the first ticks
            log.warning("event=participants_missing drivers=%s", sorted(drivers.alive))
        log.info("event=start pid=%d mode=%s backend=%s form=%s", os.getpid(), mode, args.backend, ctrl.form)
        states: dict[int, State] = {}
        state_keys = [T.state(i) for i in range(n)]
        driver_names = [f"driver-{i}" for i in range(n)]
        # stale after cmd_timeout periods, not the onboard watchdog's 3: at 3, realtime runs with
        # 20 +- 10 ms of delay flagged robots falsely ~40 times a run, and each false flag brakes
        # a robot that was obeying (measured: not reached, 45 violation ticks). The price: a
        # frozen driver's robot is planned as obeying for 3 periods while it brakes (2-3 mm
        # past D_min under SIGSTOP, docs/resilience.md §5).
        control = ControlStatus(n, args.cmd_timeout)
        tracks: Tracks | None = None
        U_hist: dict[int, np.ndarray] = {}  # tick -> U (2 x n) sent for it, the last HISTORY ticks
        latency: deque[int] = deque(maxlen=50)  # ticks between K and the freshest state, per tick
        done_tick, K, first_seen = -1, -1, 0.0
        while not bus.stopping:
            for _, m in bus.recv(timeout=0.05 if K <= done_tick else min(wait_s, 0.01)):
                if isinstance(m, State):
                    hops.add("driver->controller", m.stamp_ns)
                    if m.robot not in states or m.tick > states[m.robot].tick:
                        states[m.robot] = m
                elif isinstance(m, Tracks):
                    hops.add("tracker->controller", m.stamp_ns)
                    if tracks is None or m.tick >= tracks.tick:
                        tracks = m
                elif isinstance(m, Target):
                    ctrl.set_target(np.array(m.P_d, float).T, m.s_d, m.theta_d)
                    log.info("event=target tick=%d s_d=%g theta_d=%g", m.tick, m.s_d, m.theta_d)
            # K: the newest tick whose state crossed Zenoh, delivered or withheld by the fault layer
            arrived = max(bus.last_tick.get(k, -1) for k in state_keys)
            if arrived > K:
                if K < 0 and arrived == 0:  # here since tick 0: every robot is still at rest at its start
                    for i in range(n):
                        states.setdefault(i, State(tick=0, t=0.0, robot=i, p=tuple(sc.start[:, i]), v=(0.0, 0.0)))
                K, first_seen = arrived, time.monotonic()
                if not args.realtime:
                    bus.set_clock(K)  # lockstep: the fault layer's delays count in ticks
            if K <= done_tick or len(states) < n:
                continue
            live = drivers.alive
            complete = all(bus.last_tick.get(state_keys[i], -1) >= K for i in range(n) if driver_names[i] in live)
            complete &= ("tracker" not in tracker.alive) or bus.last_tick.get(T.tracks(), -1) >= K
            if not complete and time.monotonic() - first_seen < wait_s:
                continue
            if not complete and not args.realtime:
                log.warning("event=incomplete_tick tick=%d states=%s tracks=%s live=%s", K,
                            {i: s.tick for i, s in states.items()}, None if tracks is None else tracks.tick,
                            sorted(live))
            t0 = time.perf_counter()
            # Command latency L, estimated as the state latency (a symmetric network): the command
            # computed now acts L ticks later, so plan for the state at K + L; at tick j the robots
            # apply the command sent for j - L.
            latency.append(K - max(s.tick for s in states.values()))
            L = min(median_ticks(latency), args.cmd_timeout - 1)
            # All states as received in one call (3.8 -> 2.9 us at N = 5), then the stale ones replaced
            PPdot = np.array([(*states[i].p, *states[i].v) for i in range(n)], float).T.copy()
            P, Pdot = PPdot[:2], PPdot[2:]
            # who is controlled: token, newest state that crossed (delivered or withheld), its ack
            ticks = [states[i].tick for i in range(n)]
            uncontrolled = control.update(K, [name in live for name in driver_names], ticks,
                                          [states[i].cmd_tick for i in range(n)],
                                          heard=[bus.last_tick.get(k, -1) for k in state_keys])
            for i, v in control.changes:
                if v.controlled:
                    log.info("event=controlled tick=%d robot=%d", K, i)
                else:
                    log.warning("event=uncontrolled tick=%d robot=%d why=%s state_tick=%d cmd_tick=%d", K, i,
                                v.why, ticks[i], states[i].cmd_tick)
            uncertainty = None
            for i, s in states.items():
                if s.tick < K + L:  # stale: predict forward with the commands sent meanwhile (DESIGN §5)
                    nan = np.full((2, n), np.nan)
                    u = np.array([U_hist.get(k - L, nan)[:, i] for k in range(s.tick, min(K + L, s.tick + HISTORY))])
                    u = u.reshape(-1, 2)
                    ahead, a_i = K + L - s.tick, float(sc.alpha[i])
                    # Two stories since its last state: it applied the commands sent (up to its
                    # driver's watchdog), or it has been braking on its own. An uncontrolled robot
                    # (no driver, frozen, commands not applied) is planned as braking, a
                    # controlled one as obeying; either way the other story's distance from it
                    # is its uncertainty, with what the acceleration error adds over the time.
                    # (an uncontrolled one obeyed at most its driver's watchdog's worth of them)
                    obeys = predict_state(s.p, s.v, u, ahead,
                                          min(len(u), args.cmd_timeout) if uncontrolled[i] else len(u), a_i, dt)
                    brakes = predict_state(s.p, s.v, u, ahead, 0, a_i, dt)
                    P[:, i], Pdot[:, i] = brakes if uncontrolled[i] else obeys
                    tau = ahead * dt
                    r = float(np.hypot(*(obeys[0] - brakes[0]))) + 0.5 * sc.cbf.accel_error * tau * tau
                    if r > 0.0:
                        if uncertainty is None:
                            uncertainty = np.zeros(n)
                        uncertainty[i] = min(r, MAX_UNCERTAINTY)
            extra = 0.0 if tracks is None else max(K + L - tracks.tick, 0) * dt
            U, d = ctrl.step(P, Pdot, obstacles_from_tracks(tracks, extra), K * dt, uncontrolled=uncontrolled,
                             uncertainty=uncertainty)
            t = K * dt
            for i, u_i in enumerate(U.T.tolist()):
                pub_cmd[i].put(Cmd(tick=K, t=t, robot=i, u=u_i, fallback=d.fallback))
            control.sent(K)
            U_hist[K] = U
            while (oldest := next(iter(U_hist))) <= K - HISTORY:  # keys in insertion (tick) order
                del U_hist[oldest]
            ms = (time.perf_counter() - t0) * 1e3
            tick_ms.append(ms)
            pub_status.put(ControllerStatus(
                tick=K, t=t, gamma=d.gamma, e_s=d.e_s, e_theta=d.e_theta, e_g=d.e_g.tolist(),
                e_g_norm=d.e_g_norm, min_h={k: v for k, v in d.min_h.items() if math.isfinite(v)},  # no row: no key
                qp_ms=d.solve_ms, tick_ms=ms, slack=d.slack, fallback=d.fallback, infeasible=d.infeasible,
                active=[list(a) for a in d.active[:64]], reached=d.reached, mode=mode,
                uncontrolled=control.uncontrolled))
            done_tick = K
            stats.write(lambda: _stats(ctrl, bus, tick_ms, hops))
        stats.write(lambda: _stats(ctrl, bus, tick_ms, hops), force=True)
        log.info("event=stop ticks=%d infeasible=%d fallbacks=%d", ctrl.stats["ticks"],
                 ctrl.stats["infeasible"], ctrl.stats["fallbacks"])
    return 0


def _stats(ctrl: Controller, bus: Bus, tick_ms: Window, hops) -> dict:
    pc = tick_ms.percentiles() if len(tick_ms) else {"p50": 0.0, "p99": 0.0}
    top = float(tick_ms.values().max()) if len(tick_ms) else 0.0
    return {"service": SERVICE, **ctrl.stats, "rejected": dict(bus.rejected), "faults": fault_counts(bus),
            "tick_ms": {"p50": pc["p50"], "p99": pc["p99"], "max": top}, "hops_ms": hops.summary()}

"""Tracker node: obstacle detections(k) -> tracks(k), every tick.

It publishes on every detections message, also when nothing was seen (the
filter then predicts), so the controller always knows a tick's tracks are in.
"""

from __future__ import annotations

import os

from common.bus import Bus
from common.dataflow import In, Node, Out, Ports, Role
from common.messages import Detections, Track, Tracks
from common.node import load_or_exit, node_parser, setup_logging
from common.topics import TRACKER, WORLD
from services.tracker.core import TrackerCore

PORTS = Ports(TRACKER, inputs={
    "detections": In("detections", Detections, Role.TICK, owner=WORLD, wake=True),
}, outputs={
    "tracks": Out("tracks", Tracks),
})


def main(argv: list[str] | None = None) -> int:
    p = node_parser(TRACKER)
    p.add_argument("--drop-after", type=float, default=1.0, help="drop a track unseen this long [s]")
    args = p.parse_args(argv)
    log = setup_logging(TRACKER)
    sc = load_or_exit(args, TRACKER)
    # the sensor's noise, floored: a zero-noise sensor would make the filter singular
    core = TrackerCore(sc.dt, sigma_meas=max(sc.sensors.detection_sigma, 1e-3), drop_after=args.drop_after,
                       r_default=max((o.radius for o in sc.obstacles), default=0.5))
    with Bus(TRACKER, args.ns) as bus:
        node = Node(PORTS, bus, n=sc.n, realtime=args.realtime)

        def counters() -> dict:
            return {"detections_rejected": dict(core.rejected), "resets": core.resets, "dropped": core.dropped}

        node.announce(args.consumers, args.ready_timeout)
        log.info("event=start pid=%d mode=%s", os.getpid(), "realtime" if args.realtime else "lockstep")
        last = -1  # newest detections tick used
        while not node.stopping:
            for _, m in node.recv(timeout=0.2):
                if m.tick <= last:  # a repeated tick must not update the filter twice
                    continue
                last = m.tick
                if not args.realtime:
                    bus.set_clock(m.tick)  # lockstep: the fault layer's delays count in ticks
                tracks = core.update(m.t, [(d.id, d.p, d.r) for d in m.obstacles])
                node.publish("tracks", Tracks(tick=m.tick, t=m.t, tracks=[
                    Track(id=tr.id, p=tr.p.tolist(), v=tr.v.tolist(), r=tr.r, cov=tr.cov.ravel().tolist(),
                          age=tr.age) for tr in tracks]))
            node.stats(counters)
        node.stats(counters, force=True)
        log.info("event=stop resets=%d dropped=%d", core.resets, core.dropped)
    return 0

"""A tiny flexform node run as a separate process by the bus integration tests.

    python -m tests.integration.bus_child ROLE --ns NS --service NAME [--connect EP] [--listen EP]

Roles:
  echo  - for every robot/<i>/cmd (i in --robots) publish robot/<i>/state with p = u,
          same tick: a ping/pong partner and a "messages flow" witness. --wake: the loop
          sleeps in the first cmd key's Zenoh channel (Bus.subscribe(wake=True)).
  idle  - only announce alive/<service> (a rendezvous or presence witness).
  ping  - a measurement, not a test: listen on --listen, start an echo child, and print
          the cmd->state round trip p50/p99 (JSON encode/validate/decode both ways).
On SIGINT/SIGTERM the loop stops, the bus closes, and the final counters are
printed as one JSON line on stdout. With --no-close the bus is never closed
explicitly (checks that the interpreter still exits).
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import logging
import os
import signal
import subprocess
import sys
import time

from common.bus import Bus
from common.messages import Cmd, State


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("role", choices=["echo", "idle", "ping"])
    ap.add_argument("--ns", required=True)
    ap.add_argument("--service", required=True)
    ap.add_argument("--connect", action="append")
    ap.add_argument("--listen", action="append")
    ap.add_argument("--robots", default="0", help="comma-separated robot indices to echo")
    ap.add_argument("--n-robots", type=int, default=4)
    ap.add_argument("--no-signals", action="store_true", help="keep Python's default handlers")
    ap.add_argument("--no-close", action="store_true", help="exit without closing the bus")
    ap.add_argument("--count", type=int, default=5000, help="ping: round trips per rate")
    ap.add_argument("--wake", action="store_true", help="echo: the first cmd key is the bus's waker")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, stream=sys.stderr, format="%(message)s")
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # kill -USR1: where is it stuck?
    if args.role == "ping":
        return ping(args)

    bus = Bus(args.service, args.ns, connect=args.connect, listen=args.listen)
    if not args.no_signals:
        bus.install_signal_handlers()
    else:  # Python's default (KeyboardInterrupt), even when started from a background job,
        signal.signal(signal.SIGINT, signal.default_int_handler)  # which inherits SIGINT ignored
    t = bus.topics
    pubs = {}
    if args.role == "echo":
        for j, i in enumerate(int(x) for x in args.robots.split(",")):
            bus.subscribe(t.cmd(i), Cmd, n_robots=args.n_robots, wake=args.wake and j == 0)
            pubs[i] = bus.publisher(t.state(i), State)
    bus.announce()  # after subscribing: seeing alive/<service> means we are listening
    try:
        while not bus.stopping:
            for _key, cmd in bus.recv(timeout=0.5):
                pubs[cmd.robot].put(State(tick=cmd.tick, t=cmd.t, robot=cmd.robot, p=cmd.u, v=(0, 0)))
    finally:
        counters = {"received": bus.received, "rejected": bus.rejected}
        if not args.no_close:
            bus.close()
        print(json.dumps(counters), flush=True)
    return 0


def ping(args) -> int:
    echo = subprocess.Popen([sys.executable, "-m", "tests.integration.bus_child", "echo",
                             "--ns", args.ns, "--service", "pong", "--connect", args.listen[0]],
                            stderr=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            env={**os.environ, "PYTHONPATH": os.getcwd()})
    try:
        with Bus(args.service, args.ns, listen=args.listen) as bus:
            states = bus.subscribe(bus.topics.state(0), State)
            cmds = bus.publisher(bus.topics.cmd(0), Cmd)
            if not bus.watch_alive().wait_for({"pong"}, 15):
                raise SystemExit("echo child never appeared")

            def run(n: int, period: float) -> list[float]:
                rtt = []
                for k in range(n):
                    t0 = time.perf_counter()
                    cmds.put(Cmd(tick=k, t=0.0, robot=0, u=(1.0, 2.0)))
                    got = states.recv(timeout=2.0)
                    assert got and got[-1].msg.tick == k, f"lost round trip {k}"
                    rtt.append((time.perf_counter() - t0) * 1e6)
                    time.sleep(max(0.0, period - (time.perf_counter() - t0)))
                return sorted(rtt)

            run(500, 0.0)  # warm-up: Zenoh latency is higher on cold sessions
            for label, period in (("back-to-back", 0.0), ("100 Hz", 0.01), ("33 Hz", 0.03)):
                n = args.count if period == 0 else max(100, args.count // (1 + int(period * 500)))
                r = run(n, period)
                print(f"rtt {label:12s} n={n:5d} p50={r[n // 2]:.0f}us p99={r[int(n * .99)]:.0f}us "
                      f"max={r[-1]:.0f}us", flush=True)
    finally:
        echo.terminate()
        echo.wait(timeout=10)
    return 0


if __name__ == "__main__":
    sys.exit(main())

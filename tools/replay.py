"""`flexform replay REC.mcap|RUN_DIR`: put a recording back on the bus.

Every recorded payload is published again, byte for byte (header, stamp and seq
as recorded), on its key under the recorded namespace or ``--ns``, with the
original timing (log_time deltas / ``--speed``) or ``--asap``. Any Zenoh client
— monitor, recorder, report tooling — consumes it like a live run. The replay
opens its own session (service "replay"): it connects to ``--connect`` (or
FLEXFORM_ZENOH_CONNECT), else it listens on a free loopback port and prints it.
It holds the first message until some subscriber matches one of its keys, or
with ``--wait-for recorder,monitor`` until those services' liveliness tokens are
up (a subscriber that joins late misses the start; ``--no-wait`` to start anyway).
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import socket
import sys
import time

from common.env import ENV_CONNECT
from common.topics import RECORDER, ROOT

EXIT_OK, EXIT_BAD_INPUT, EXIT_NOT_READY = 0, 2, 3


def rewrite(topic: str, ns: str | None) -> tuple[str, str]:
    """(recorded ns, key under the target ns) of a recorded topic flexform/<ns>/<rel>."""
    root, old, rel = topic.split("/", 2)
    if root != ROOT:
        raise ValueError(f"{topic!r} is not a flexform key")
    return old, f"{ROOT}/{ns or old}/{rel}"


def selected(topic: str, patterns: list[str] | None) -> bool:
    """--only: patterns relative to flexform/<ns>/, '*' matching any run of characters."""
    if not patterns:
        return True
    rel = topic.split("/", 2)[2]
    return any(fnmatch.fnmatchcase(rel, p) for p in patterns)


def schedule(log_times: list[int], speed: float | None) -> list[float]:
    """Seconds after the start at which each message goes out (None speed = as fast as possible)."""
    if speed is None or not log_times:
        return [0.0] * len(log_times)
    t0, out, last = log_times[0], [], 0.0
    for lt in log_times:
        last = max(last, (lt - t0) / 1e9 / speed)  # never back in time (receive stamps can jitter)
        out.append(last)
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_recorded(bus, sent: int, timeout: float) -> bool:
    """Keep the session open until the recorder says it has taken ``sent`` messages: closing it
    earlier drops what is still queued (a fixed 0.5 s linger lost the last two sheets of a
    replay under a busy machine: the recorder runs niced and drains slowly). False at timeout."""
    key = bus.topics.recorder_received()
    deadline = time.monotonic() + timeout
    got = -1
    while time.monotonic() < deadline and not bus.stopping:
        for reply in bus.session.get(key, timeout=1.0):
            if reply.ok is not None:
                got = max(got, int(reply.ok.payload.to_bytes()))
        if got >= sent:
            return True
        time.sleep(0.05)
    sys.stderr.write(f"flexform replay: the recorder took {got} of {sent} messages within {timeout:g} s\n")
    return False


def _wait_for_listeners(bus, pubs: dict, args: argparse.Namespace) -> bool:
    """--wait-for SERVICES: their liveliness tokens; else (unless --no-wait) any matching subscriber."""
    if args.wait_for:
        wanted = [x for x in args.wait_for.split(",") if x]
        watch = bus.watch_alive("*")
        if not watch.wait_for(wanted, args.wait_timeout):
            sys.stderr.write(f"flexform replay: {sorted(set(wanted) - watch.alive)} not up within "
                             f"{args.wait_timeout:g} s\n")
            return False
        # a token can come before the subscriptions declared ahead of it have reached us
        # (a margin of 0.2 s here lost tick 0 under load): wait until each has heard us
        unheard = bus.wait_heard_by(wanted, args.wait_timeout)
        if unheard:
            sys.stderr.write(f"flexform replay: {unheard} up but not listening within {args.wait_timeout:g} s\n")
            return False
    elif not args.no_wait:
        print("replay: waiting for a subscriber on the recorded keys", flush=True)
        deadline = time.monotonic() + args.wait_timeout
        while not any(p.matching_status.matching for p in pubs.values()):
            if bus.stopping or time.monotonic() > deadline:
                sys.stderr.write(f"flexform replay: no subscriber within {args.wait_timeout:g} s\n")
                return False
            time.sleep(0.02)
    return True


def cmd_replay(args: argparse.Namespace) -> int:
    import zenoh

    from common.bus import Bus
    from services.recorder.core import ReadStats, read_messages, segments

    try:
        files = segments(args.recording)
    except FileNotFoundError as e:
        sys.stderr.write(f"flexform replay: error: {e}\n")
        return EXIT_BAD_INPUT
    if args.speed is not None and args.speed <= 0:
        sys.stderr.write("flexform replay: error: --speed must be > 0\n")
        return EXIT_BAD_INPUT
    only = [p.strip() for p in args.only.split(",") if p.strip()] if args.only else None
    stats = ReadStats([], [])
    recs = [r for r in read_messages(args.recording, stats=stats) if selected(r.topic, only)]
    if not recs:
        sys.stderr.write(f"flexform replay: error: nothing to replay in {args.recording}\n")
        return EXIT_BAD_INPUT
    src_ns = rewrite(recs[0].topic, None)[0]
    ns = args.ns or src_ns
    speed = None if args.asap else (args.speed or 1.0)
    at = schedule([r.log_time for r in recs], speed)
    connect = [args.connect] if args.connect else None
    listen = None
    if connect is None and not os.environ.get(ENV_CONNECT):
        listen = [f"tcp/127.0.0.1:{free_port()}"]
        connect = []
    with Bus("replay", ns, connect=connect, listen=listen) as bus:
        bus.install_signal_handlers()
        if listen:
            print(f"replay: listening on {listen[0]}  (FLEXFORM_ZENOH_CONNECT={listen[0]})", flush=True)
        print(f"replay: {len(recs)} messages from {len(files)} segment(s) ns={src_ns} -> {ns} "
              f"{'asap' if speed is None else f'speed={speed:g}'} span={at[-1]:.1f} s"
              + (f" truncated={len(stats.truncated)}" if stats.truncated else ""), flush=True)
        # One publisher per recorded key, declared up front so we can see who listens.
        pubs: dict[str, zenoh.Publisher] = {
            topic: bus.session.declare_publisher(
                rewrite(topic, ns)[1], encoding=zenoh.Encoding.APPLICATION_JSON,
                congestion_control=zenoh.CongestionControl.BLOCK, express=speed is not None)
            for topic in dict.fromkeys(r.topic for r in recs)}
        sent = 0
        try:
            if not _wait_for_listeners(bus, pubs, args):
                return EXIT_NOT_READY
            bus.announce()
            start = time.monotonic()
            for r, due in zip(recs, at, strict=True):
                if bus.stopping:
                    break
                wait = start + due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                pubs[r.topic].put(r.data)
                sent += 1
            if args.wait_for and RECORDER in args.wait_for.split(","):
                _wait_recorded(bus, sent, args.wait_timeout)
            else:
                time.sleep(args.linger)  # let the last batches leave before the session closes
        finally:
            for pub in pubs.values():
                pub.undeclare()
        print(f"replay: done sent={sent} wall_s={time.monotonic() - start:.2f}"
              + (" interrupted" if bus.stopping else ""), flush=True)
    return EXIT_OK if sent == len(recs) else 130


def register(subparsers) -> None:
    r = subparsers.add_parser(
        "replay", help="put a recording back on the bus (original timing or as fast as possible)",
        description="Publish every message of a recording (one .mcap, or a run folder's segments in "
                    "order) again on its key, with its original timing, so any Zenoh client can "
                    "consume it like a live run.")
    r.add_argument("recording", metavar="REC.mcap|RUN_DIR")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--speed", type=float, help="time scale: 2 = twice as fast (default 1)")
    g.add_argument("--asap", action="store_true", help="as fast as the bus takes it")
    r.add_argument("--ns", help="namespace to publish under (default: the recorded one)")
    r.add_argument("--only", metavar="KEYS",
                   help="comma-separated keys under flexform/<ns>/, * wildcards "
                        "(e.g. world/truth,controller/status,robot/*/state)")
    r.add_argument("--connect", metavar="EP", help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 "
                                                   "(default FLEXFORM_ZENOH_CONNECT, else listen on a free port)")
    r.add_argument("--wait-for", metavar="SERVICES",
                   help="comma-separated services to wait for before playing (default: any subscriber)")
    r.add_argument("--no-wait", action="store_true", help="start at once, subscribers or not")
    r.add_argument("--wait-timeout", type=float, default=60.0, help="seconds to wait for them (default 60)")
    r.add_argument("--linger", type=float, default=0.5,
                   help="seconds to keep the session open after the last message (with --wait-for recorder: until "
                        "the recorder has taken every message, up to --wait-timeout)")
    r.set_defaults(func=cmd_replay)


if __name__ == "__main__":
    from tools.cli import standalone

    sys.exit(standalone("replay"))

"""Recorder node: every message of flexform/<ns>/** -> <run>/recording.mcap.

A sidecar: the supervisor starts it first (the world waits for its token, so it
sees tick 0) and stops it last. Zenoh's thread only stamps the receive time and
queues (key, raw bytes, time); the node loop validates and writes them through
the core, and flushes the chunk in progress every ``--flush`` seconds, so a
kill -9 loses at most that much. A restarted recorder writes the next segment
(recording-1.mcap, ...), never over the previous one. SIGINT/SIGTERM: drain,
write the seq accounting and the index (finish), exit 0.
"""

from __future__ import annotations

import os
import time
from collections import deque
from pathlib import Path

from common.bus import Bus
from common.dataflow import In, Ports
from common.env import ENV_RUN_DIR
from common.node import load_or_exit, node_parser, setup_logging
from common.stats import Histogram, StatsFile
from common.topics import RECORDER
from common.wake import callback
from services.recorder.core import CHUNK_SIZE, RecorderCore, open_next_segment
from services.recorder.meta import run_metadata

SERVICE = RECORDER
# Every message of the namespace: an observer, needed by nobody; its samples take their own path
# (the receive time stamped on Zenoh's thread), not common.dataflow.Node's.
PORTS = Ports(RECORDER, inputs={"all": In("all", None)})
BACKLOG_WARN = 50_000  # queued payloads: the recorder is falling behind
# The loop drains the queue on a period instead of being woken per sample: a wake-up per
# sample cost 40 % more CPU (thread switches, GIL hand-offs) for nothing (log_time is stamped
# on arrival anyway).
POLL_S = 0.02


def main(argv: list[str] | None = None) -> int:
    p = node_parser(SERVICE)
    p.add_argument("--out", metavar="FILE",
                   help=f"MCAP file (default ${ENV_RUN_DIR}/recording.mcap); an existing one gets a new segment")
    p.add_argument("--flush", type=float, default=0.5, help="seconds between chunk flushes (what a crash can lose)")
    p.add_argument("--chunk-kib", type=int, default=CHUNK_SIZE // 1024, help="chunk size before an early flush")
    p.add_argument("--nice", type=int, default=10,
                   help="scheduling niceness increment: the stack's critical path gets the CPU first (default 10)")
    p.add_argument("--no-validate", action="store_true", help="write payloads without decoding them fully")
    args = p.parse_args(argv)
    if not 0 < args.flush <= 1.0:
        p.error(f"--flush {args.flush} outside (0, 1] s: a crash must lose at most a second")
    log = setup_logging(SERVICE)
    sc = load_or_exit(args, SERVICE)
    if args.nice:
        os.nice(args.nice)  # a sidecar: it buffers, the lockstep chain must not wait for CPU behind it
    run_dir = os.environ.get(ENV_RUN_DIR)
    if args.out is None and not run_dir:
        p.error(f"give --out FILE or set {ENV_RUN_DIR}")
    base = Path(args.out) if args.out else Path(run_dir) / "recording.mcap"
    path, segment, stream = open_next_segment(base)
    core = RecorderCore(stream, run_metadata(args, sc.seed, segment, path), chunk_size=args.chunk_kib * 1024,
                        validate=not args.no_validate)
    core.flush()  # the metadata is on disk before the first message
    stats = StatsFile(SERVICE)
    inbox: deque[tuple[str, bytes, int]] = deque()  # appends/pops are thread-safe

    def on_sample(sample) -> None:
        # Zenoh's thread: stamp, copy, queue. No decoding, no Zenoh calls (DESIGN: never in a callback).
        inbox.append((str(sample.key_expr), sample.payload.to_bytes(), time.time_ns()))

    queue_lag = Histogram(bin_ms=0.5, top_ms=10_000.0)  # arrival -> written, ms
    most_queued = 0

    def drain() -> int:
        nonlocal most_queued
        most_queued = max(most_queued, len(inbox))
        n, now = 0, time.time_ns()
        while inbox:
            key, data, t_ns = inbox.popleft()
            core.add(key, data, t_ns)
            queue_lag.add((now - t_ns) * 1e-6)
            n += 1
        return n

    def stats_data() -> dict:
        rep = core.seq_report()
        return {"service": SERVICE, "file": str(path), "segment": segment, **rep, "backlog": len(inbox),
                "most_queued": most_queued, "queue_lag_ms": queue_lag.summary()}

    with Bus(SERVICE, args.ns) as bus:
        bus.install_signal_handlers()
        sub = bus.session.declare_subscriber(bus.topics.all(), callback(on_sample))
        received = bus.answerer(bus.topics.recorder_received())  # how much it has taken (replay --wait-for)
        try:
            bus.hello()  # after the subscription: a publisher matching it reaches the recording
            bus.announce()  # "alive" implies "listening"
            log.info("event=start pid=%d file=%s segment=%d mode=%s flush_s=%g", os.getpid(), path, segment,
                     "realtime" if args.realtime else "lockstep", args.flush)
            next_flush = time.monotonic() + args.flush
            while not bus.stopping:
                bus.recv(timeout=POLL_S)  # the bus holds no subscription: a stop-aware sleep
                drain()
                received.answer(str(core.taken).encode())
                if time.monotonic() >= next_flush:
                    core.flush()
                    next_flush = time.monotonic() + args.flush
                    if len(inbox) > BACKLOG_WARN:
                        log.warning("event=backlog queued=%d", len(inbox))
                    stats.write(stats_data)
        finally:
            sub.undeclare()  # before the session closes (else the interpreter hangs at exit)
            drain()
            report = core.finish({"stopped_ns": str(time.time_ns())})
            stream.close()
        stats.write(stats_data, force=True)
        log.info("event=stop file=%s written=%d channels=%d gaps=%d missing=%d rejected=%d", path,
                 report["written"], len(report["channels"]), report["gaps"], report["missing"],
                 sum(report["rejected"].values()))
    return 0

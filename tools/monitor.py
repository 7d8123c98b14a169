"""`flexform monitor`: a Rerun view of a live stack (Zenoh) or of a recording (--from REC.mcap).

    flexform monitor [--spawn | --web PORT | --save FILE.rrd] [--ns NS] [--connect EP]
                     [--run RUN_DIR] [--from REC.mcap] [--scenario S] [--rate HZ]

Every entity is logged at its message's sim time (timeline `sim_time`, seconds).
--from: the recording in sim-time order (the recorder's log-time order runs streams
seconds apart): every truth, sheet, target and event, and of the controller status, tracks
and robot states one per 1/--rate s of sim time (every status is read for the events); the
view opens at t = 0 and plays. Live: a Bus "monitor" in namespace NS (connect via
--connect, --run's supervisor port, or FLEXFORM_ZENOH_CONNECT) draws, at most --rate times
per wall second, the newest truth, sheet, status, tracks and states, each at its own sim
time, and every event and target as it comes; every status is read for the events. The
view follows the newest data. Not every truth: decoding and drawing each costs more CPU
than a lockstep stack's real-time processes leave an ordinary process (the kernel's
RT-throttle remainder), and a monitor that drew them all fell seconds behind the run.
The whole run, every truth and sheet, is `flexform monitor --from RUN_DIR`.
Sinks combine (--spawn --save x.rrd). What is drawn, and where, is tools/monitor_log.py.
Also a stack node: `python -m tools.monitor --scenario S --ns NS [--seed N] [--realtime]
--spawn` (declares alive/monitor).
"""

from __future__ import annotations

import argparse
import heapq
import json
import logging
import re
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path

from common.dataflow import In, Ports
from common.messages import (
    MESSAGE_TYPES,
    ControllerStatus,
    Event,
    Message,
    MessageError,
    Sheet,
    State,
    Target,
    Tracks,
    Truth,
    decode,
    type_for_key,
)
from common.scenario import load_scenario, parse_scenario
from common.toml_fields import ConfigError

# As a stack service: an observer of the whole namespace, needed by nobody (deploy.graph).
PORTS = Ports("monitor", inputs={"all": In("all", None)})

# Rerun is imported when the monitor runs, not when `flexform` builds its parser
# (importing it costs ~0.5 s on every other subcommand).
rr = MonitorLog = Scene = blueprint = None


def _load_rerun() -> None:
    global rr, MonitorLog, Scene, blueprint
    import rerun

    from tools import monitor_log

    rr, MonitorLog, Scene, blueprint = rerun, monitor_log.MonitorLog, monitor_log.Scene, monitor_log.blueprint

SERVICE = "monitor"
EXIT_BAD_INPUT = 2
RATE_DEFAULT = 30.0  # paced streams: per wall second live, per sim second --from
GRPC_PORT_DEFAULT = 9876
DRAWN = frozenset({Truth, Sheet, Tracks, ControllerStatus, Target, Event, State})
EVERY = (Event, Target)  # rare: drawn each as it comes, live and --from
PACED = frozenset({ControllerStatus, Tracks, State})  # --from: one per 1/rate s of sim time
# --from: how far (sim s) a recording's log-time order may run one stream behind another
# and still be drawn in sim-time order (which the active rows' join with truth needs)
REORDER_S = 60.0
log = logging.getLogger("flexform.monitor")


# ------------------------------------------------------------------ command line

def add_arguments(p: argparse.ArgumentParser) -> None:
    sink = p.add_argument_group("where the view goes (combine freely; default --spawn)")
    sink.add_argument("--spawn", action="store_true", help="start a local Rerun viewer and stream to it")
    sink.add_argument("--web", type=int, metavar="PORT", help="serve the web viewer on PORT (and gRPC on --grpc-port)")
    sink.add_argument("--save", metavar="FILE.rrd", help="write the view to an .rrd file")
    sink.add_argument("--grpc-port", type=int, default=GRPC_PORT_DEFAULT, help="--web: gRPC data port (default 9876)")
    sink.add_argument("--host", default="127.0.0.1",
                      help="--web: the address browsers use to reach this machine (printed URL)")
    src = p.add_argument_group("what to watch")
    src.add_argument("--from", dest="from_", metavar="REC.mcap",
                     help="a recording (or a run folder holding recording.mcap) instead of the live bus")
    src.add_argument("--ns", help="stack namespace (default: --run's, else 'default')")
    src.add_argument("--connect", metavar="EP", help="Zenoh endpoint(s), comma-separated, e.g. tcp/127.0.0.1:7447")
    src.add_argument("--run", metavar="RUN_DIR", help="a `flexform up --out RUN_DIR` folder: take its port and ns")
    src.add_argument("--profile", help="Zenoh profile (local, multi-host or a .json5 path)")
    src.add_argument("--scenario", help="scenario name or .toml (robot size, target, obstacle radii)")
    src.add_argument("--rate", type=float, default=RATE_DEFAULT,
                     help="frames per second: live (wall), of the newest of each stream; --from (sim), "
                          "of status, tracks and states (truth, sheet, events: every one) (default 30)")
    # what every stack node accepts (common.node.node_parser), so the supervisor can start this one
    p.add_argument("--seed", type=int, help=argparse.SUPPRESS)
    p.add_argument("--realtime", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--deadline", type=float, help=argparse.SUPPRESS)
    p.add_argument("--ready-timeout", type=float, help=argparse.SUPPRESS)
    p.add_argument("--consumers", help=argparse.SUPPRESS)


def register(subparsers) -> None:
    """Add `monitor` to the `flexform` command line."""
    m = subparsers.add_parser("monitor", help="live Rerun view of a running stack, or of a recording",
                              description="Rerun view (sim time timeline): robots, sheet strain, obstacles "
                                          "true and tracked, target, virtual agents, active CBF rows, and "
                                          "gamma, e_s, e_theta, |e_g|, min h, QP time.")
    add_arguments(m)
    m.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    _load_rerun()
    from common.node import setup_logging

    setup_logging(SERVICE)
    if args.rate <= 0:
        return _bad_input(f"--rate must be > 0, got {args.rate}")
    try:
        ns, connect = _live_target(args)
    except (OSError, ValueError) as e:
        return _bad_input(str(e))
    if args.from_ and Path(args.from_).is_dir():  # a run folder
        args.from_ = str(Path(args.from_) / "recording.mcap")
    if args.from_ and not Path(args.from_).is_file():
        return _bad_input(f"--from {args.from_}: no such file")
    try:
        scene = Scene.from_scenario(load_scenario(args.scenario)) if args.scenario else None
    except ConfigError as e:
        return _bad_input(str(e))
    if not (args.spawn or args.web or args.save):
        args.spawn = True
    stop = threading.Event()
    rec = rr.RecordingStream("flexform", recording_id=f"flexform-{ns}" if not args.from_ else None)
    try:
        if args.from_:
            metadata, recorded = read_metadata(Path(args.from_))
            scene = scene or scene_from_mcap_metadata(metadata, args.from_) or Scene()
            open_sinks(rec, args, blueprint(scene))
            _install_signals(stop)
            code = from_mcap(rec, Path(args.from_), scene, recorded, args.rate, stop)
            if args.web and not stop.is_set():  # the server lives in this process: keep it up for viewers
                print("flexform monitor: recording done; serving it until Ctrl-C", flush=True)
                while not stop.wait(0.2):  # a timeout: the signal may land on one of Rerun's threads
                    pass
            return code
        scene = scene or Scene()
        open_sinks(rec, args, blueprint(scene, live=True))
        return live(rec, ns, connect, args.profile, scene, args.rate, Path(args.run) if args.run else None)
    finally:
        try:
            rec.flush(timeout_sec=3.0)
        except RuntimeError as e:  # e.g. the spawned viewer never came up: the file sink is still fine
            log.warning("event=flush_failed error=%r", str(e))
        rec.disconnect()  # the .rrd is complete only after this


def _bad_input(problem: str) -> int:
    sys.stderr.write(f"flexform monitor: error: {problem}\n")
    return EXIT_BAD_INPUT


def _live_target(args) -> tuple[str, list[str] | None]:
    """(namespace, connect endpoints or None for FLEXFORM_ZENOH_CONNECT) from --ns/--connect/--run."""
    ns, connect = args.ns, None
    if args.run:
        logf = Path(args.run) / "logs" / "supervisor.log"
        m = re.search(r"event=start pid=\d+ port=(\d+) ns=(\S+)", logf.read_text())
        if m is None:
            raise ValueError(f"--run {args.run}: {logf} has no start line (is the run up?)")
        connect = [f"tcp/127.0.0.1:{m.group(1)}"]
        ns = ns or m.group(2)
    if args.connect:
        connect = [e.strip() for e in args.connect.split(",") if e.strip()]
    return ns or "default", connect


def open_sinks(rec: rr.RecordingStream, args, bp) -> None:
    sinks: list = []
    if args.save:
        sinks.append(rr.FileSink(args.save))
    if args.spawn:
        port = args.grpc_port + 1 if args.web else args.grpc_port
        exe = Path(sys.executable).with_name("rerun")  # the venv's viewer, even if .venv/bin is not on PATH
        rr.spawn(port=port, connect=False, executable_path=str(exe) if exe.exists() else None, recording=rec)
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{port}/proxy"))
    server = None
    if args.web:
        server = rr.GrpcServerSink(port=args.grpc_port)
        sinks.append(server)
    rec.set_sinks(*sinks, default_blueprint=bp)
    if server is not None:
        url = server.uri.replace("0.0.0.0", args.host)
        rr.serve_web_viewer(web_port=args.web, open_browser=False, connect_to=url)
        print(f"flexform monitor: web viewer at http://{args.host}:{args.web}/?url={url}", flush=True)
        print(f"flexform monitor: or a native viewer: rerun --connect {url}", flush=True)


def _install_signals(stop: threading.Event) -> None:
    def handler(signum, frame):
        for s in (signal.SIGINT, signal.SIGTERM):  # a second signal kills as usual
            signal.signal(s, signal.SIG_DFL)
        stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, handler)


# ------------------------------------------------------------------ live

def live(rec: rr.RecordingStream, ns: str, connect: list[str] | None, profile: str | None,
         scene: Scene, rate: float, run: Path | None = None) -> int:
    from common.bus import Bus
    from common.credentials import run_login

    mon = MonitorLog(rec, scene)
    mon.setup()
    period = 1.0 / rate
    try:
        login = run_login(run)  # a secure run: the secure profile, logged in as the monitor
        bus = Bus(SERVICE, ns, profile=login.pop("profile", profile), connect=login.pop("connect", connect),
                  fault_layer=False, **login)
    except (ValueError, FileNotFoundError) as e:  # a malformed endpoint, namespace or profile
        return _bad_input(str(e))
    with bus:
        bus.install_signal_handlers()
        T = bus.topics
        # Only what is drawn: odom/cmd/actuation never cross to this process. Every status is
        # taken (for the events between frames), of the rest the newest per key.
        bus.subscribe(T.status(), None)
        for key in (T.truth(), T.sheet(), T.tracks(), T.target(), T.state()):
            bus.subscribe(key, None, latest_only=True)
        for key in (T.events(), T.supervisor_events()):
            bus.subscribe(key, Event)
        bus.hello()  # after the subscriptions: a node whose publisher matches it reaches this view
        bus.announce()
        log.info("event=start ns=%s connect=%s rate=%g", ns, connect, rate)
        next_frame = time.monotonic()
        while not bus.stopping:
            for _, msg in bus.poll():
                if isinstance(msg, EVERY):
                    mon.draw(msg)
                else:
                    mon.take(msg)
            mon.frame()
            next_frame = max(next_frame + period, time.monotonic())
            while not bus.stopping and (left := next_frame - time.monotonic()) > 0:
                time.sleep(min(left, 0.05))  # frame pacing; a stop request is seen within 50 ms
        rejected, overflowed = sum(bus.rejected.values()), sum(bus.overflowed.values())
    log.info("event=stop frames=%d drawn=%d t=%.3f rejected=%d overflowed=%d", mon.frames, mon.drawn, mon.t,
             rejected, overflowed)
    return 0


# ------------------------------------------------------------------ recordings

def scene_from_mcap_metadata(metadata: dict[str, str], source: str) -> Scene | None:
    """The scenario TOML text in the recording's "flexform" metadata record, if any."""
    text = metadata.get("scenario") or metadata.get("scenario_toml")
    if not text:
        return None
    try:
        return Scene.from_scenario(parse_scenario(tomllib.loads(text), f"{source} (metadata scenario)"))
    except (tomllib.TOMLDecodeError, ConfigError) as e:
        log.warning("event=metadata_scenario_unusable source=%s error=%r", source, str(e))
        return None


def read_metadata(path: Path) -> tuple[dict[str, str], set[type[Message]]]:
    """The recording's "flexform" metadata and the message types its channels carry
    (from the summary: empty for a crash-truncated file without one)."""
    from mcap.reader import make_reader

    metadata: dict[str, str] = {}
    recorded: set[type[Message]] = set()
    with open(path, "rb") as f:
        reader = make_reader(f)
        try:
            for md in reader.iter_metadata():
                if md.name == "flexform":
                    metadata = dict(md.metadata)
            summary = reader.get_summary()
        except Exception as e:  # a truncated file still has its messages
            log.warning("event=metadata_unreadable path=%s error=%r", path, str(e))
            summary = None
        if summary is not None:
            for ch in summary.channels.values():
                sch = summary.schemas.get(ch.schema_id)
                cls = (MESSAGE_TYPES.get(sch.name) if sch is not None else None) or type_for_key(ch.topic)
                if cls is not None:
                    recorded.add(cls)
    return metadata, recorded


def read_mcap(path: Path, types: frozenset[type[Message]]) -> tuple[Iterator[Message], dict[str, int]]:
    """(the messages of these types in file order, rejected count per topic being filled)."""
    from mcap.reader import make_reader

    rejected: dict[str, int] = {}

    def messages() -> Iterator[Message]:
        with open(path, "rb") as f:
            it = make_reader(f).iter_messages(log_time_order=False)  # file order: in_sim_time_order sorts
            while True:
                try:
                    schema, channel, m = next(it)
                except StopIteration:
                    return
                except Exception as e:  # crash-truncated recording: keep what came before
                    log.warning("event=recording_ends_early path=%s error=%r", path, str(e))
                    return
                cls = MESSAGE_TYPES.get(schema.name) if schema is not None else None
                cls = cls or type_for_key(channel.topic)
                if cls not in types:
                    continue
                try:
                    yield decode(cls, m.data)
                except MessageError:
                    rejected[channel.topic] = rejected.get(channel.topic, 0) + 1

    return messages(), rejected


def in_sim_time_order(messages: Iterator[Message], window: float) -> Iterator[Message]:
    """messages by (sim time, publish stamp), holding each until the stream has run window s
    of sim time past it; one that comes later than that is yielded as soon as it comes."""
    heap: list[tuple[float, int, int, Message]] = []
    newest = 0.0
    for n, msg in enumerate(messages):
        heapq.heappush(heap, (msg.t, msg.stamp_ns, n, msg))
        newest = max(newest, msg.t)
        while heap[0][0] < newest - window:
            yield heapq.heappop(heap)[-1]
    while heap:
        yield heapq.heappop(heap)[-1]


def from_mcap(rec: rr.RecordingStream, path: Path, scene: Scene, recorded: set[type[Message]],
              rate: float, stop: threading.Event) -> int:
    """Draw the recording, each message at its own sim time; the paced streams at rate per sim s."""
    # robots come from the world's truth; the drivers' states only when nothing recorded truth
    types = DRAWN - {State} if Truth in recorded else DRAWN
    messages, rejected = read_mcap(path, types)
    mon = MonitorLog(rec, scene)
    mon.setup()
    period, due = 1.0 / rate, {}
    late, t_prev = 0, 0.0
    for msg in in_sim_time_order(messages, REORDER_S):
        late += msg.t < t_prev  # drawn at its time all the same; only its joins may be off
        t_prev = max(t_prev, msg.t)
        kind = type(msg)
        if kind not in PACED or msg.t >= due.get(kind, 0.0):
            mon.draw(msg)
            due[kind] = max(due.get(kind, 0.0) + period, msg.t)  # on a grid: rate per sim second
        else:
            mon.note(msg)
        if stop.is_set():
            break
    log.info("event=done path=%s drawn=%d t_end=%.3f late=%d rejected=%s", path, mon.drawn, mon.t, late,
             json.dumps(rejected))
    return 0


def main(argv: list[str] | None = None) -> int:
    from common.node import NodeArgs

    p = NodeArgs(prog="python -m tools.monitor")
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())

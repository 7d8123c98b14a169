"""The secure run's Zenoh router: every other process of the run is its client.

Started first by the supervisor when the stack's ``security = "usrpwd"``. Its whole
configuration is one file the supervisor writes into the run folder (``--config``): where it
listens, the credentials file it checks logins against, the access control generated from the
stack's ports (common/acl.py). It declares nothing and reads nothing: it routes, and refuses
what the table does not allow. SIGINT/SIGTERM close it.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from pathlib import Path

from common.dataflow import Ports
from common.node import node_parser, setup_logging
from common.topics import ROUTER
from common.zenoh_conf import set_runtime
from services.router.refusals import Refusals

PORTS = Ports(ROUTER)  # no data of its own


# Zenoh's own log, at the levels where it says what it refused (services/router/refusals.py)
ZENOH_LOG = ("warn,zenoh::net::routing::interceptor::access_control=trace,"
             "zenoh_transport::unicast::establishment::accept=debug")


class ZenohLog:
    """Zenoh's log (Rust's tracing writes it to fd 1) through a pipe into Refusals; what that
    gives goes to the log through Python's logging (fd 2), rate-limited."""

    def __init__(self, log):
        self.log, self.refusals, self.lock = log, Refusals(), threading.Lock()
        self.out = os.dup(1)
        r, w = os.pipe()
        os.dup2(w, 1)
        os.close(w)
        sys.stdout = os.fdopen(os.dup(self.out), "w", buffering=1)  # a print() still reaches the file
        self.reader = threading.Thread(target=self._read, args=(r,), name="zenoh-log", daemon=True)
        self.reader.start()

    def _read(self, r: int) -> None:
        with os.fdopen(r, "r", errors="replace") as f:
            for line in f:
                with self.lock:
                    self._emit(self.refusals.take(line, time.monotonic()))

    def _emit(self, lines: list[str]) -> None:
        for ln in lines:
            self.log.warning(ln)

    def flush(self, force: bool = False) -> None:
        with self.lock:
            self._emit(self.refusals.flush(time.monotonic(), force))

    def close(self) -> None:
        os.dup2(self.out, 1)  # the pipe's last writer closes: the reader sees its end
        self.reader.join(timeout=2.0)
        self.flush(force=True)


def main(argv: list[str] | None = None) -> int:
    import zenoh

    p = node_parser(ROUTER)
    p.add_argument("--config", required=True, metavar="FILE", help="the router's Zenoh configuration (JSON)")
    args = p.parse_args(argv)
    log = setup_logging(ROUTER)
    conf = json.loads(Path(args.config).read_text())
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    set_runtime()  # Zenoh's thread pools as in every node (common/zenoh_conf.py), before any Zenoh call
    zlog = ZenohLog(log)
    zenoh.init_log_from_env_or(ZENOH_LOG)
    with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as session:
        log.info("event=start pid=%d zid=%s listen=%s rules=%d", os.getpid(), session.zid(),
                 conf["listen"]["endpoints"], len(conf["access_control"]["rules"]))
        while not stop.wait(0.5):
            zlog.flush()
    zlog.close()
    log.info("event=stop refused=%d", zlog.refusals.total)
    return 0

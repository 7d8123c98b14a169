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
import threading
from pathlib import Path

from common.dataflow import Ports
from common.node import node_parser, setup_logging
from common.topics import ROUTER

PORTS = Ports(ROUTER)  # no data of its own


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
    with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as session:
        log.info("event=start pid=%d zid=%s listen=%s rules=%d", os.getpid(), session.zid(),
                 conf["listen"]["endpoints"], len(conf["access_control"]["rules"]))
        while not stop.wait(0.5):
            pass
    log.info("event=stop")
    return 0

"""What every service process shares: its command line, logging, how it starts.

A node is `python -m services.<name> --scenario S --ns NS [--seed N] [--realtime]`;
the supervisor passes the Zenoh endpoints in FLEXFORM_ZENOH_CONNECT and the run
folder in FLEXFORM_RUN_DIR. Bad arguments or a bad scenario: one line, exit 2.
"""

from __future__ import annotations

import argparse
import faulthandler
import logging
import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from common import sched
from common.env import ENV_CPROFILE, ENV_RT_PRIORITY
from common.scenario import Scenario, load_scenario
from common.toml_fields import ConfigError

EXIT_BAD_INPUT = 2


def run(module: str, name: str) -> NoReturn:
    """A service's ``__main__``: import ``module`` and exit with its main()'s code; under
    cProfile if FLEXFORM_PROFILE is set. Importing here, after the USR1 handler, lets a
    node stuck while importing still say where.

    ``FLEXFORM_PROFILE=/tmp/prof flexform up paper-s1`` profiles every node of a run;
    read one with ``python -m pstats /tmp/prof/driver-1234.prof``.
    """
    # `kill -USR1 PID`: every thread's Python stack into the node's log (the supervisor does it
    # to a node that is not ready in time or whose run stalled)
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    try:
        sched.CURRENT = sched.apply_rt_priority(os.environ.get(ENV_RT_PRIORITY))
    except ValueError as e:
        sys.stderr.write(f"{name}: error: {e}\n")
        sys.exit(EXIT_BAD_INPUT)
    import importlib

    main: Callable[[], int] = importlib.import_module(module).main
    folder = os.environ.get(ENV_CPROFILE)
    if not folder:
        sys.exit(main())
    import cProfile

    prof = cProfile.Profile()
    prof.enable()
    try:
        rc = main()
    finally:
        prof.disable()
        Path(folder).mkdir(parents=True, exist_ok=True)
        prof.dump_stats(Path(folder) / f"{name}-{os.getpid()}.prof")
    sys.exit(rc)


class NodeArgs(argparse.ArgumentParser):
    def error(self, message: str):  # one line, exit 2
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(EXIT_BAD_INPUT)


def node_parser(prog: str) -> argparse.ArgumentParser:
    p = NodeArgs(prog=prog)
    p.add_argument("--scenario", required=True, help="scenario name or .toml path")
    p.add_argument("--ns", default="default", help="stack namespace (keys under flexform/<ns>/)")
    p.add_argument("--seed", type=int, help="seed (default: the scenario's)")
    p.add_argument("--realtime", action="store_true", help="wall-clock mode (default lockstep)")
    p.add_argument("--ready-timeout", type=float, default=60.0,
                   help="wall seconds to wait for the other participants (and for --consumers) at start")
    p.add_argument("--consumers", default="", metavar="S,..",
                   help="services that must hear this one before it says it is ready (its liveliness "
                        "token); the supervisor passes them from the stack's graph")
    # Generous: a dead participant is noticed at once (its liveliness token goes); the deadline
    # only catches a live but stuck one, and must not fire on a merely slow, loaded machine,
    # or a lockstep run stops being reproducible (measured: 2 s fired at load 8 on 2 cores).
    p.add_argument("--deadline", type=float, default=10.0,
                   help="lockstep: wall seconds to wait for a live participant before treating it as absent")
    return p


def setup_logging(service: str) -> logging.Logger:
    """One line per event, service first, key=value (the supervisor keeps the file)."""
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s service={service} level=%(levelname)s %(message)s")
    log = logging.getLogger(f"flexform.{service}")
    (log.warning if sched.CURRENT.startswith("normal (") else log.info)("event=sched policy=%r", sched.CURRENT)
    return log


def load_or_exit(args: argparse.Namespace, service: str) -> Scenario:
    try:
        sc = load_scenario(args.scenario)
    except ConfigError as e:
        sys.stderr.write(f"{service}: error: {e}\n")
        sys.exit(EXIT_BAD_INPUT)
    if args.seed is not None:
        sc = sc.replace(seed=args.seed)
    return sc



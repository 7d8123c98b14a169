"""`flexform faults`: change or show the fault policy of a running stack.

    flexform faults set KEY_EXPR drop=0.1 delay=3 [--run DIR | --ns NS --connect EP]
    flexform faults clear [KEY_EXPR]              (default **: every policy)
    flexform faults show [--run DIR]

KEY_EXPR is relative to flexform/<ns>/ (e.g. "robot/*/cmd"); parameters are the
ones of a faults file (common.faults.PARAMS: drop, delay, jitter, reorder,
reorder_by, burst.p_enter, burst.p_leave, burst.loss, from_tick, to_tick), delay
in ticks (lockstep) or ms (realtime). `set` replaces the whole policy of that exact
KEY_EXPR. set/clear publish a FaultPolicyMsg on admin/faults; every node's bus
applies it on its own thread.

--run DIR (a `flexform up` run folder) gives the namespace and the supervisor's
port from DIR/logs/supervisor.log, and lets set/clear confirm: each node writes
its current policy to DIR/faults/<service>.json, and the tool waits until every
node that is alive has the change. `show` prints those files and the dropped /
delayed counters from DIR/stats/*.json (the nodes rewrite them once a second).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

from common.credentials import CredentialsError
from common.env import ENV_CONNECT
from common.faults import FaultPolicy, check_key, make_policy, parse_assignments
from common.toml_fields import ConfigError
from common.topics import WORLD

EXIT_OK, EXIT_NOT_APPLIED, EXIT_BAD_INPUT = 0, 1, 2
WAIT_S = 10.0


def register(subparsers) -> None:
    p = subparsers.add_parser("faults", help="change or show the fault policy of a running stack",
                              description=__doc__.split("\n\n", 2)[1],
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="faults_command", required=True, parser_class=type(p))
    s = sub.add_parser("set", help="set the policy of one key expression")
    s.add_argument("key_expr", metavar="KEY_EXPR", help='relative to flexform/<ns>/, e.g. "robot/*/cmd"')
    s.add_argument("params", nargs="+", metavar="NAME=VALUE", help="drop=0.1 delay=3 jitter=1 ...")
    c = sub.add_parser("clear", help="remove the policies KEY_EXPR covers (default: all)")
    c.add_argument("key_expr", nargs="?", default="**", metavar="KEY_EXPR")
    w = sub.add_parser("show", help="print each node's policy and counters (from a run folder)")
    for q in (s, c, w):
        q.add_argument("--run", metavar="DIR", help="the run folder of `flexform up` (default: newest in runs/)")
    for q in (s, c):
        q.add_argument("--ns", help="namespace (default: from --run)")
        q.add_argument("--connect", metavar="EP", help="Zenoh endpoint, e.g. tcp/127.0.0.1:7447 (default: from --run)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    try:
        if args.faults_command == "show":
            return show(_run_dir(args.run, required=True))
        return send(args)
    except (ConfigError, CredentialsError, ConnectionRefusedError) as e:  # a secure run: an unusable login
        sys.stderr.write(f"flexform faults: error: {e}\n")
        return EXIT_BAD_INPUT


# ---------------------------------------------------------------- set / clear


def send(args: argparse.Namespace) -> int:
    from common.bus import Bus, write_ledger
    from common.messages import FaultPolicyMsg

    if args.faults_command == "set":
        pol = make_policy(args.key_expr, parse_assignments(args.params), "flexform faults set")
        msg = FaultPolicyMsg(tick=0, t=0.0, op="set", key_expr=pol.key, params=pol.params())
    else:
        msg = FaultPolicyMsg(tick=0, t=0.0, op="clear", key_expr=check_key(args.key_expr, "flexform faults clear"))
    run = _run_dir(args.run, required=not (args.ns and (args.connect or os.environ.get(ENV_CONNECT))))
    ns, connect = args.ns, [args.connect] if args.connect else None
    if run is not None:
        port, run_ns = _supervisor_endpoint(run)
        ns = ns or run_ns
        connect = connect or [f"tcp/127.0.0.1:{port}"]
    from common.acl import ADMIN
    from common.credentials import run_login

    # a secure run: logged in as admin, the one identity that may change the fault policy
    login = run_login(run)
    with Bus(f"faults-cli-{os.getpid()}", ns, connect=login.pop("connect", connect), fault_layer=False,
             identity=ADMIN, **login) as bus:
        try:
            return _send(bus, msg, run, ns, connect)
        finally:
            if run is not None:  # the run's recording account counts what this process sent
                write_ledger(run, bus.service, bus.published())


def _send(bus, msg, run: Path | None, ns: str, connect) -> int:
    from common.messages import FaultPolicyMsg

    alive = bus.watch_alive("*")
    pub = bus.publisher(bus.topics.faults(), FaultPolicyMsg)
    if not pub.wait_matched(WAIT_S):
        sys.stderr.write(f"flexform faults: no node of namespace {ns!r} is listening "
                         f"(connect={connect or os.environ.get('FLEXFORM_ZENOH_CONNECT')})\n")
        return EXIT_NOT_APPLIED
    # who must confirm: every node of the run with a fault layer (it wrote its policy file
    # at start) that is alive; liveliness history may take a moment to arrive
    layered = {f.stem for f in (run / "faults").glob("*.json")} if run is not None else set()
    alive.wait_for(layered or {WORLD}, 3.0)
    services = sorted(s for s in alive.alive if not s.startswith("faults-cli-")
                      and (run is None or s in layered))
    t0 = time.time_ns()
    pub.put(msg)
    if run is None:
        time.sleep(0.3)  # no way to confirm: send once more for nodes whose routes were late
        pub.put(msg)
        print(f"flexform faults: sent {msg.op} {msg.key_expr}{_params(msg.params)} to ns {ns} "
              f"({len(services)} services alive)")
        return EXIT_OK
    missing = _wait_applied(run, services, t0, lambda: pub.put(msg))
    if missing:
        sys.stderr.write(f"flexform faults: not confirmed by {', '.join(missing)} within {WAIT_S:g} s\n")
        return EXIT_NOT_APPLIED
    print(f"flexform faults: {msg.op} {msg.key_expr}{_params(msg.params)} applied by "
          f"{len(services)} services in ns {ns}")
    return EXIT_OK


def _wait_applied(run: Path, services: list[str], t0: int, resend) -> list[str]:
    """Services whose DIR/faults/<service>.json was not rewritten after t0 (resending meanwhile)."""
    deadline, next_send = time.monotonic() + WAIT_S, time.monotonic() + 0.5
    missing = services
    while time.monotonic() < deadline:
        missing = [s for s in services if _policy_file(run, s).get("updated_ns", 0) < t0]
        if not missing:
            return []
        if time.monotonic() > next_send:  # idempotent: a node that had it ignores the repeat
            resend()
            next_send = time.monotonic() + 0.5
        time.sleep(0.05)
    return missing


def _params(params: dict) -> str:
    return "".join(f" {k}={v:g}" for k, v in params.items())


# ---------------------------------------------------------------- show


def show(run: Path) -> int:
    files = sorted((run / "faults").glob("*.json"))
    if not files:
        sys.stderr.write(f"flexform faults: {run}/faults/ holds no policy files (is it a run folder "
                         f"of a stack with the fault layer?)\n")
        return EXIT_NOT_APPLIED
    print(f"run {run}")
    for f in files:
        d = _policy_file(run, f.stem)
        pols = [FaultPolicy(**p).describe() for p in d.get("policies", [])]
        counts = _stats(run, f.stem).get("faults") or {}
        print(f"  {f.stem:<12} mode={d.get('mode')} seed={d.get('seed')}  "
              f"{'; '.join(pols) if pols else 'no faults'}")
        for key, c in sorted(counts.items()):
            print(f"  {'':<12}   {key}: dropped={c.get('dropped', 0)} delayed={c.get('delayed', 0)}")
    return EXIT_OK


# ---------------------------------------------------------------- run folders


def _run_dir(arg: str | None, required: bool) -> Path | None:
    if arg:
        run = Path(arg)
        if not (run / "logs" / "supervisor.log").is_file():
            raise ConfigError(str(run), "--run", "not a run folder (no logs/supervisor.log)")
        return run
    if not required:
        return None
    runs = [p.parent.parent for p in Path("runs").glob("*/logs/supervisor.log")]
    if not runs:
        raise ConfigError("runs/", "--run", "no run folder found; give --run DIR (or --ns and --connect)")
    return max(runs, key=lambda p: (p / "logs" / "supervisor.log").stat().st_mtime)


def _supervisor_endpoint(run: Path) -> tuple[int, str]:
    text = (run / "logs" / "supervisor.log").read_text()
    starts = re.findall(r"event=start pid=\d+ port=(\d+) ns=(\S+)", text)
    if not starts:
        raise ConfigError(str(run), "--run", "supervisor.log has no start line (is the run up?)")
    port, ns = starts[-1]
    return int(port), ns


def _policy_file(run: Path, service: str) -> dict:
    try:
        return json.loads((run / "faults" / f"{service}.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def _stats(run: Path, service: str) -> dict:
    try:
        return json.loads((run / "stats" / f"{service}.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


if __name__ == "__main__":
    from tools.cli import standalone

    sys.exit(standalone("faults"))

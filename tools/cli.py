"""The `flexform` command line. Each subcommand imports its tool lazily.

Exit codes (common/verdict.py): 0 reached with no violation and no contact (in
every mode, --no-cbf too; `up`: and not interrupted), 1 run finished otherwise,
2 bad input (arguments, config files, a start that breaks a CBF bound without
--allow-unsafe-start), 3 a service failed past its restart budget.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

from common.toml_fields import ConfigError
from common.topics import CONTROLLER
from common.verdict import EXIT_BAD_INPUT, run_exit_code
from services.controller.backends import BACKENDS, DEFAULT_BACKEND


class _Parser(argparse.ArgumentParser):
    """argparse, but a bad argument is one line on stderr and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        sys.stderr.write(f"{self.prog}: error: {message} (see {self.prog} --help)\n")
        sys.exit(EXIT_BAD_INPUT)


def _default_run_dir(label: str) -> Path:
    return Path("runs") / f"{label}-{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_sim(args: argparse.Namespace) -> int:
    from common.scenario import load_scenario
    from tools.sim import result_table, run_sim, write_outputs

    sc = load_scenario(args.scenario)
    _check_scene(sc, args.allow_unsafe_start)
    res = run_sim(sc, backend=args.backend, form=args.form, cbf=not args.no_cbf, seed=args.seed,
                  progress=not args.quiet, hold_s=args.hold)
    out = Path(args.out) if args.out else _default_run_dir(sc.name)
    write_outputs(res, out)
    print(result_table(res.summary))
    print(f"wrote {out}/summary.json and {out}/trajectory.npz")
    return run_exit_code(res.summary)  # --no-cbf too: exit 0 only for reached, no violation, no contact


def _check_scene(sc, allow_unsafe_start: bool) -> None:
    """Before any process starts: a start that breaks a CBF bound is a ConfigError (exit 2)
    unless allowed; an unreachable target (and an allowed unsafe start) is a warning line."""
    from common.scene_check import check_scene

    for line in check_scene(sc, allow_unsafe_start):
        sys.stderr.write(f"flexform: warning: {line}\n")


def cmd_up(args: argparse.Namespace) -> int:
    import secrets

    from common.scenario import load_scenario, resolve_scenario_path
    from deploy.stack import STACK_DIR, load_stack, resolve_stack_path
    from deploy.supervisor import Supervisor

    stack_path = resolve_stack_path(args.target)
    if stack_path is not None:
        stack = load_stack(stack_path)
        scenario_arg = stack.scenario
    else:
        scenario_arg = args.target
        stack = load_stack(STACK_DIR / f"{args.stack}.toml", scenario=scenario_arg)
    sc = load_scenario(scenario_arg)
    _check_scene(sc, args.allow_unsafe_start)
    scenario_path = str(resolve_scenario_path(scenario_arg).resolve())
    join = _joined_run(args, sc.name, stack.readiness_timeout) if args.join else None
    out = Path(args.out) if args.out else Path(args.join) if args.join else _default_run_dir(sc.name)
    if out.exists() and any(out.iterdir()) and not (args.join and out.resolve() == Path(args.join).resolve()):
        raise ConfigError(str(out), "--out", "run folder exists and is not empty (nothing is overwritten)")
    ns = join["ns"] if join else args.ns or f"run-{secrets.token_hex(3)}"
    extra = {CONTROLLER: ["--backend", args.backend]} if args.backend else {}
    from dataclasses import replace

    from deploy.stack import ProcessSpec

    procs = list(stack.processes)
    if args.no_record:
        procs = [sp for sp in procs if sp.module != "services.recorder"]
    if args.robots_per_process is not None:
        procs = [replace(sp, robots_per_process=args.robots_per_process) if sp.per_robot else sp for sp in procs]
    if args.monitor and not any(sp.name == "monitor" for sp in procs):
        procs.append(ProcessSpec(name="monitor", module="tools.monitor", args=("--spawn",), restart="never",
                                 wait=False))
    if args.keys and args.secure:
        raise ConfigError(stack.source, "--keys", "give --secure (passwords) or --keys DIR (mTLS), not both")
    if args.keys:
        stack = replace(stack, security="mtls", keys=str(Path(args.keys).resolve()))
    stack = replace(stack, processes=tuple(procs), security="usrpwd" if args.secure else stack.security)
    only = None
    if args.only:
        only = {x.strip() for x in args.only.split(",") if x.strip()}
        known = {name for sp in procs for name, _ in sp.groups(sc.n)} | {sp.name for sp in procs}
        unknown = sorted(only - known)
        if unknown:
            raise ConfigError(stack.source, "--only", f"unknown service {unknown[0]!r}; expected one of {sorted(known)}")
    observers: tuple[str, ...] = ()
    if args.wait_for:
        from common.topics import validate_service

        try:
            observers = tuple(validate_service(x.strip()) for x in args.wait_for.split(",") if x.strip())
        except ValueError as e:
            raise ConfigError(stack.source, "--wait-for", str(e)) from None
    faults = None
    if args.faults:
        faults = Path(args.faults)
        if not faults.is_file():
            raise ConfigError(str(faults), "--faults", "no such faults file")
        _check_faults_file(faults)
    if join:
        faults = Path(join["faults"]) if join.get("faults") else None
        sup = Supervisor(stack, sc, scenario_path, out, ns=ns, realtime=join["mode"] == "realtime",
                         seed=join["seed"], quiet=True, extra_args=extra, faults=faults, only=only,
                         observers=observers, join=Path(args.join))
        code = sup.run()
        print(f"flexform up --join: {', '.join(c.name for c in sup.children)} "
              f"{'failed: ' + sup.failed if sup.failed else 'done'}; the run's summary is in {args.join}")
        return code
    sup = Supervisor(stack, sc, scenario_path, out, ns=ns, realtime=args.realtime, seed=args.seed,
                     quiet=args.quiet, extra_args=extra, faults=faults, only=only, port=args.port,
                     host=args.host, observers=observers)
    sup.run()
    s = json.loads((out / "summary.json").read_text())
    from tools.stack_report import summary_table

    print(summary_table(s))
    print(f"run folder: {out}  (summary.json, logs/)")
    return run_exit_code(s)  # the same rule as `flexform sim`, from what summary.json says


def _joined_run(args: argparse.Namespace, scenario: str, timeout: float) -> dict:
    """up --join DIR: the run's stack.json (waited for up to timeout s: that host may still be
    starting), checked against this command line; the run's own options come from it."""
    folder = Path(args.join)
    where = str(folder / "stack.json")
    for opt in ("ns", "seed", "port", "faults", "wait_for"):
        if getattr(args, opt) is not None:
            raise ConfigError(where, "--join", f"--{opt.replace('_', '-')} comes from the joined run; "
                                               "give it to the run's own `flexform up`")
    if args.realtime or args.secure or args.host != "127.0.0.1" or args.monitor:
        raise ConfigError(where, "--join", "--realtime, --secure, --host and --monitor come from the joined run")
    if not args.only:
        raise ConfigError(where, "--join", "name this host's services with --only (e.g. world,driver)")
    deadline = time.monotonic() + timeout
    while True:  # polled: that host may start later, and writes stack.json once it is up
        try:
            info = json.loads((folder / "stack.json").read_text())
            break
        except (OSError, ValueError) as e:
            if time.monotonic() > deadline:
                why = "no run there" if isinstance(e, FileNotFoundError) else f"unreadable ({e})"
                raise ConfigError(where, "--join", f"{why} within {timeout:g} s (start its `flexform up` first)") \
                    from None
            time.sleep(0.1)
    missing = [k for k in ("ns", "connect", "mode", "seed", "scenario") if k not in info] \
        if isinstance(info, dict) else []
    if not isinstance(info, dict) or missing:
        raise ConfigError(where, "--join", f"not a run's stack.json (no {', '.join(missing) or 'object'})")
    if info.get("security", "none") == "none":
        raise ConfigError(where, "--join", "that run is not secure: hosts join a run's router "
                                           "(its `flexform up --secure` or `--keys DIR`; docs/security.md)")
    if info.get("scenario") != scenario:
        raise ConfigError(where, "--join", f"that run is scenario {info.get('scenario')!r}, not {scenario!r}")
    if info["security"] == "usrpwd" and not args.keys:
        from common.credentials import FILE_NAME, CredentialsError, check_private

        try:  # before anything starts: every process here logs in from it
            check_private(folder / FILE_NAME)
        except CredentialsError as e:
            raise ConfigError(where, "--join", str(e)) from None
    return info


def cmd_keys(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from common.keys import init
    from common.topics import ROUTER
    from deploy.graph import stack_grants
    from deploy.stack import STACK_DIR, load_stack, resolve_stack_path

    path = resolve_stack_path(args.stack)
    if path is None:
        raise ConfigError(str(STACK_DIR / f"{args.stack}.toml"), "--stack", "no such stack file")
    stack = load_stack(path)
    if args.robots_per_process is not None:  # the hosts' identities (drivers-<a>-<b>), as up's option
        stack = replace(stack, processes=tuple(replace(sp, robots_per_process=args.robots_per_process)
                                               if sp.per_robot else sp for sp in stack.processes))
    who = sorted({g.identity for g in stack_grants(stack, "keys", args.robots)})
    made = init(Path(args.folder), [ROUTER, *who], days=args.days)
    print(f"flexform keys: a CA and {len(made)} certificates (CN = identity, valid {args.days} days) in "
          f"{args.folder}: {', '.join(p.stem for p in made)}")
    return 0


def cmd_graph(args: argparse.Namespace) -> int:
    from deploy.graph import check_stack, stack_graph
    from deploy.stack import STACK_DIR, load_stack, resolve_stack_path

    path = resolve_stack_path(args.stack)
    if path is None:
        raise ConfigError(str(STACK_DIR / f"{args.stack}.toml"), "stack", "no such stack file")
    stack = load_stack(path)
    graph = stack_graph(stack)
    print(graph.mermaid() if args.mermaid else graph.text())
    check_stack(stack)  # a broken stack: the first problem on stderr, exit 2
    return 0


def _check_faults_file(path: Path) -> None:
    """Validate a faults file before any process starts (ConfigError names file and field)."""
    try:
        from common.faults import load_faults
    except ImportError:  # the fault layer is not installed in this build
        return
    load_faults(path)


def nonnegative(what: str):
    """An argparse type: a finite number >= 0, or an error that says it should be `what`."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value >= 0):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what} (a finite number >= 0)")
        return value

    return parse


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number >= 1")
    return value


load_limit = nonnegative("a load average")  # --wait-idle's LOAD
hold_seconds = nonnegative("a hold time in seconds")  # sim --hold's S


def cmd_bench(args: argparse.Namespace) -> int:
    from tools import bench

    return bench.main(args)


# the controller's QP backends, default first (backends imports its solvers only when one is made:
# `flexform --help` loads no CVXPY)
BACKEND_NAMES = (DEFAULT_BACKEND, *(b for b in BACKENDS if b != DEFAULT_BACKEND))
UNSAFE_START_HELP = ("run even if the start breaks a CBF bound (robots closer than cbf.d_min_agent or "
                     "farther than cbf.d_max, a robot inside an obstacle's bound): recovery experiments")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="flexform", description="Multi-robot deformable-sheet transport with CBFs, over Zenoh.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("sim", help="the paper's setting in one process (ideal double integrators, no Zenoh)",
                       description="Run a scenario with ideal double integrators in one process; "
                                   "writes DIR/summary.json and DIR/trajectory.npz.")
    s.add_argument("scenario", help="scenario name in deploy/scenarios (paper-s1) or a path to a .toml")
    s.add_argument("--no-cbf", action="store_true", help="no CBF rows: U = U_f clipped to the box")
    s.add_argument("--form", choices=("paper", "sound"), help="CBF form (default: the scenario's cbf.form)")
    s.add_argument("--backend", choices=BACKEND_NAMES, default=BACKEND_NAMES[0],
                   help=f"QP backend (default {BACKEND_NAMES[0]}: CVXPY + Clarabel, compiled once; daqp: the fast cross-check)")
    s.add_argument("--out", metavar="DIR", help="output folder (default runs/<scenario>-<timestamp>/)")
    s.add_argument("--seed", type=int, help="noise seed (default: the scenario's)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.add_argument("--hold", metavar="S", type=hold_seconds,
                   help="end once the target is reached and held S seconds, as a stack run ends "
                        "(default: run to t_max); campaigns use 1")
    s.add_argument("--allow-unsafe-start", action="store_true", help=UNSAFE_START_HELP)
    s.set_defaults(func=cmd_sim)

    u = sub.add_parser("up", help="run the stack: every service its own process, over Zenoh",
                       description="Start the stack's processes (world, drivers, tracker, controller), "
                                   "run until the target is reached and held or t_max, write "
                                   "runs/<id>/summary.json and logs/.")
    u.add_argument("target", metavar="STACK_OR_SCENARIO",
                   help="a stack in deploy/stacks (or .toml path), or a scenario (gets the default stack)")
    u.add_argument("--realtime", action="store_true", help="wall-clock mode (default lockstep)")
    u.add_argument("--seed", type=int, help="seed (default: the scenario's)")
    u.add_argument("--ns", help="Zenoh namespace (default: a fresh one per run)")
    u.add_argument("--out", metavar="DIR", help="run folder (default runs/<scenario>-<timestamp>/)")
    u.add_argument("--stack", default="default", help="stack for a bare scenario (default: default)")
    u.add_argument("--backend", choices=BACKEND_NAMES, help="override the controller's QP backend")
    u.add_argument("--faults", metavar="FILE", help="fault policy (TOML) applied on every node's receive side")
    u.add_argument("--port", type=int, help="rendezvous port other tools connect to (default: a free one)")
    u.add_argument("--host", default="127.0.0.1",
                   help="address the rendezvous listens on (a LAN address for services on other hosts)")
    u.add_argument("--secure", action="store_true",
                   help="a router with access control, every service its client with its own login "
                        "(the stack file's security = \"usrpwd\"; docs/security.md)")
    u.add_argument("--keys", metavar="DIR", help="like --secure, with mTLS: each service presents its "
                                                 "certificate from DIR (flexform keys init DIR)")
    u.add_argument("--no-record", action="store_true", help="do not run the MCAP recorder")
    u.add_argument("--robots-per-process", type=positive_int, metavar="K",
                   help="each per-robot process (the drivers) serves K robots (the stack file's robots_per_process)")
    u.add_argument("--monitor", action="store_true", help="also run the Rerun monitor (flexform monitor --spawn)")
    u.add_argument("--only", metavar="S,..", help="start only these services (others are brought up elsewhere)")
    u.add_argument("--join", metavar="DIR",
                   help="start this host's services (--only) in the secure run whose folder is DIR, as "
                        "clients of its router: another host's share of one run (docs/security.md)")
    u.add_argument("--wait-for", metavar="S,..",
                   help="tick 0 also waits for these services outside the stack (e.g. a `flexform monitor "
                        "--connect` started first: it sees the run from its start)")
    u.add_argument("--quiet", action="store_true", help="no live status line")
    u.add_argument("--allow-unsafe-start", action="store_true", help=UNSAFE_START_HELP)
    u.set_defaults(func=cmd_up)

    g = sub.add_parser("graph", help="the stack's dataflow: processes, keys, who needs what every tick",
                       description="Print the dataflow of a stack from its services' declared ports "
                                   "(common.dataflow): text, or Mermaid with --mermaid. Exit 2 if a "
                                   "process needs an input every tick that no process publishes.")
    g.add_argument("stack", nargs="?", default="default", help="a stack in deploy/stacks or a .toml path")
    g.add_argument("--mermaid", action="store_true", help="a Mermaid flowchart instead of text")
    g.set_defaults(func=cmd_graph)

    k = sub.add_parser("keys", help="mTLS keys for secure runs: a CA and a certificate per identity",
                       description="Make a CA (kept if DIR has one) and a key and certificate per identity "
                                   "of a stack (CN = the identity) in DIR, for security = \"mtls\" "
                                   "(docs/security.md). Private keys: mode 0600.")
    k_sub = k.add_subparsers(dest="keys_command", required=True)
    ki = k_sub.add_parser("init", help="make the keys")
    ki.add_argument("folder", metavar="DIR")
    ki.add_argument("--stack", default="default", help="whose identities (default: the default stack)")
    ki.add_argument("--robots", type=positive_int, default=8, help="drivers driver-0 .. driver-<N-1> (default 8)")
    ki.add_argument("--days", type=positive_int, default=365, help="validity (default 365)")
    ki.add_argument("--robots-per-process", type=positive_int, metavar="K",
                    help="certificates for driver hosts of K robots (drivers-<a>-<b>), as `up --robots-per-process K`")
    ki.set_defaults(func=cmd_keys)

    b = sub.add_parser("bench", help="benchmarks, printed and written as JSON")
    b.add_argument("what", choices=("controller", "stack", "secure", "scale"),
                   help="which benchmark (secure: the secure profile against the peer mesh; scale: the "
                        "stack at N = 4, 20, 50 with drivers hosting several robots)")
    b.add_argument("--json", metavar="FILE", help="also write the records as JSON")
    b.add_argument("--quick", action="store_true", help="fewer ticks (a smoke run, not for docs)")
    b.add_argument("--wait-idle", metavar="LOAD", type=load_limit,
                   help="first wait (up to 10 min) until the 1-minute load average is at most LOAD")
    b.set_defaults(func=cmd_bench)

    import importlib

    for name in TOOLS:
        importlib.import_module(name).register(sub)
    return p


TOOLS = ("tools.monitor", "tools.replay", "tools.report", "tools.faults", "tools.chaos",
         "tools.campaign")  # modules with register(subparsers): their own subcommands


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as e:
        sys.stderr.write(f"flexform: error: {e}\n")
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        sys.stderr.write("flexform: interrupted\n")
        return 130


def standalone(command: str) -> int:
    """`python -m tools.<command> ARGS` = `flexform <command> ARGS` (same parser, same errors)."""
    return main([command, *sys.argv[1:]])


if __name__ == "__main__":
    sys.exit(main())

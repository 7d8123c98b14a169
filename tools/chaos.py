"""`flexform chaos`: seeded faulty runs through the real stack -> a table of outcomes.

    flexform chaos [--quick] [--json FILE] [--md FILE] [--out DIR] [--seed S] [--jobs N]
    flexform chaos --realtime [--quick] [--rows all|faults|kills] [--scenarios A,B] [--seeds 1,2,3]
                   [--match GLOB] [--json FILE] [--md FILE] [--out DIR]

The matrix: drop in {0, 0.1, 0.3} x delay in {0, 3, 10} ticks on robot/*/state,
robot/*/cmd and obstacles/tracks together, for paper-s1 and paper-s2 (18 runs), in
lockstep. Each run is `python -m tools.cli up SCENARIO --faults F --seed S --out
DIR --quiet` (separate processes, real Zenoh), judged from DIR/summary.json.

One record per run: scenario, drop, delay_ticks, seed, reached, t_reached,
contacts (sum of ground-truth contacts), violations (sum), dropped, delayed,
min_dist, breach (how far each broken CBF bound was crossed, metres: D_min -
min distance for collisions, max pair distance - D_max for overstretch), the
command that reproduces it (lockstep + seed = the same run again).

Expectations (exit code 1 if broken): no contact in any run; with drop <= 0.1 and
delay <= 3 also no violation and the target reached. --quick runs a subset that
checks both (for `make test`).

--realtime: `flexform up SCENARIO --realtime` instead, for paper-s1, paper-s2 and
hexagon-gap (--scenarios), at 3 seeds each (--seeds; default the scenario's seed
and the next two). Two kinds of rows (--rows):

- fault rows: drop in {0, 0.1, 0.3} x delay in {0, 10, 30} ms on robot/*/state and
  robot/*/cmd, with jitter +- delay/2 (uniform, so 10 ms is 5..15 ms, 30 ms is
  15..45 ms; each hop, so a state->command round trip carries two of them);
- kill rows, no fault policy: `kill -9` of driver-i (each i, one run each), `kill -9`
  of the controller, and SIGSTOP of driver-i for 2 s then SIGCONT (each i), each
  10 s of sim time into the run (read from the world's stats/world.json; realtime:
  sim time is wall time since tick 0). The PID is the newest `event=spawn|restart
  service=NAME pid=P` of the run's logs/supervisor.log; only that PID is signalled
  (after checking it is a flexform service). The supervisor restarts a killed one.

Realtime records carry, besides the lockstep fields, delay_ms / jitter_ms, the
action done (kind, service, pid, at_s sim time, resumed_at_s for SIGSTOP, the
restarted pids), summary.json's `uncontrolled` intervals ({robot, from, to, why,
min_dist}) and stack.restarts / stack.deadline_misses, plus the commit the services ran
from (`code`) and the machine's 1-min load average at the start and at most during the
run (other work on the CPUs makes realtime ticks late). Expectations (exit 1 if
broken): no contact in any run; no violation with drop <= 0.1 and delay <= one
control period (the scenario's dt), and in every kill / SIGSTOP run; a kill /
SIGSTOP run must also reach the target, and one of a driver must show an
uncontrolled interval for that driver's robot starting near the action. A realtime
run is not reproducible tick by tick; each record's `reproduce` reruns its row
(`--match` selects rows by label). --realtime --quick: SIGSTOP of driver-1 in
paper-s1 and kill -9 of driver-2 in paper-s2, one seed (for `make test`).
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from common.topics import CONTROLLER, driver, relative

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ("paper-s1", "paper-s2")
DROPS = (0.0, 0.1, 0.3)
DELAYS = (0, 3, 10)
KEYS = (relative("state"), relative("cmd"), relative("tracks"))
QUICK = (("paper-s1", 0.1, 3, None), ("paper-s2", 0.3, 10, 6.0))  # (scenario, drop, delay, t_max)
RUN_TIMEOUT_S = 900.0

# realtime rows
RT_SCENARIOS = ("paper-s1", "paper-s2", "hexagon-gap")
RT_DROPS = (0.0, 0.1, 0.3)
RT_DELAYS_MS = (0, 10, 30)
RT_JITTER = 0.5  # jitter = this x delay (ms, uniform +-)
RT_KEYS = (relative("state"), relative("cmd"))
ACTION_AT_S = 10.0  # sim s into the run
STOP_S = 2.0  # SIGSTOP lasts this long (wall s)
# (scenario, kind, service): one SIGSTOP and one kill -9 of a driver, each scenario's own seed
RT_QUICK = (("paper-s1", "sigstop", driver(1)), ("paper-s2", "kill9", driver(2)))
SIGNALS = {"kill9": signal.SIGKILL, "sigstop": signal.SIGSTOP}


def register(subparsers) -> None:
    p = subparsers.add_parser("chaos", help="a matrix of seeded faulty runs through the stack",
                              description=__doc__.split("\n\n", 2)[2].split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a small subset (for make test)")
    p.add_argument("--json", metavar="FILE", help="write the records as JSON")
    p.add_argument("--md", metavar="FILE", help="write the table as markdown")
    p.add_argument("--out", metavar="DIR", help="run folders go here (default runs/chaos-<time>/)")
    p.add_argument("--seed", type=int, help="seed of every run (default: each scenario's)")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (each is 7 processes)")
    rt = p.add_argument_group("realtime rows")
    rt.add_argument("--realtime", action="store_true",
                    help="the realtime matrix: drop x delay [ms] and kill -9 / SIGSTOP rows")
    rt.add_argument("--rows", choices=("all", "faults", "kills"), default="all",
                    help="realtime: which rows (default all)")
    rt.add_argument("--scenarios", metavar="A,B", help=f"realtime: scenarios (default {','.join(RT_SCENARIOS)})")
    rt.add_argument("--seeds", metavar="S,S,S",
                    help="realtime: seeds of every row (default the scenario's seed and the next two)")
    rt.add_argument("--match", metavar="GLOB", action="append",
                    help="realtime: only rows whose label matches (e.g. '*kill9-driver-2'; repeatable)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    rt_only = [f for f, v in (("--scenarios", args.scenarios), ("--seeds", args.seeds), ("--match", args.match),
                              ("--rows", None if args.rows == "all" else args.rows)) if v]
    if args.realtime:
        if args.seed is not None:
            sys.stderr.write("flexform chaos: --seed is for the lockstep matrix; use --seeds with --realtime\n")
            return 2
        return main_realtime(args)
    if rt_only:
        sys.stderr.write(f"flexform chaos: {', '.join(rt_only)} only with --realtime\n")
        return 2
    out = Path(args.out or f"runs/chaos-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    (out / "faults").mkdir(parents=True, exist_ok=True)
    plan = QUICK if args.quick else tuple((sc, d, k, None) for sc in SCENARIOS for d in DROPS for k in DELAYS)
    jobs = [(sc, drop, delay, t_max, out, args.seed) for sc, drop, delay, t_max in plan]
    return run_matrix(args, jobs, lambda j: run_one(*j), row, markdown,
                      lambda r: f"{r['scenario']} drop={r['drop']} delay={r['delay_ticks']}: "
                                f"{r['why']} (rerun: {r['reproduce']})")


def run_matrix(args, items, run, row, markdown, broken_line) -> int:
    """Run items (args.jobs at a time), print a row per record and the table, write --json /
    --md, say each run that broke an expectation; 1 if any did."""
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        records = []
        for rec in pool.map(run, items):
            records.append(rec)
            print(row(rec), flush=True)
    table = markdown(records)
    print("\n" + table)
    if args.json:
        Path(args.json).write_text(json.dumps(records, indent=2) + "\n")
    if args.md:
        Path(args.md).write_text(table + "\n")
    broken = [r for r in records if not r["as_expected"]]
    for r in broken:
        sys.stderr.write(f"flexform chaos: {broken_line(r)}\n")
    return 1 if broken else 0


def faults_toml(drop: float, delay: int) -> str:
    return "".join(f'[[fault]]\nkey = "{k}"\ndrop = {drop}\ndelay = {delay}\n\n' for k in KEYS)


def run_one(scenario: str, drop: float, delay: int, t_max: float | None, out: Path,
            seed: int | None) -> dict:
    from common.scenario import load_scenario

    sc = load_scenario(scenario)
    label = f"{scenario}-drop{drop:g}-delay{delay}" + (f"-t{t_max:g}" if t_max else "")
    faults = out / "faults" / f"drop{drop:g}-delay{delay}.toml"
    faults.write_text(faults_toml(drop, delay))
    target = scenario
    if t_max is not None:  # a shortened copy (quick runs)
        text = re.sub(r"(?m)^t_max\s*=.*$", f"t_max = {t_max}", Path(sc.source).read_text())
        target = str(out / "faults" / f"{label}.toml")
        Path(target).write_text(text)
    seed = sc.seed if seed is None else seed
    run_dir = out / label
    cmd = [sys.executable, "-m", "tools.cli", "up", target, "--faults", str(faults), "--seed", str(seed),
           "--out", str(run_dir), "--quiet"]
    t0 = time.monotonic()
    code, _ = _run(cmd, run_dir)
    rec = {"scenario": scenario, "drop": drop, "delay_ticks": delay, "seed": seed, "t_max": t_max or sc.t_max,
           "exit_code": code, "wall_s": round(time.monotonic() - t0, 1), "run_dir": str(run_dir),
           "reproduce": f"flexform up {target} --faults {faults} --seed {seed}"}
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        return {**rec, "reached": False, "contacts": None, "violations": None, "dropped": None,
                "delayed": None, "as_expected": False, "why": f"no summary.json ({e})"}
    rec.update(judge(s, sc, run_dir))
    mild = drop <= 0.1 and delay <= 3 and t_max is None
    why = []
    if rec["contacts"]:
        why.append(f"{rec['contacts']} contact ticks")
    if mild and rec["violations"]:
        why.append(f"{rec['violations']} violation ticks")
    if mild and not rec["reached"]:
        why.append("target not reached")
    if s.get("failed_service") or s.get("interrupted"):
        why.append(f"run failed ({s.get('failed_service') or 'interrupted'})")
    rec["as_expected"], rec["why"] = not why, "; ".join(why)
    return rec


def judge(s: dict, sc, run_dir: Path) -> dict:
    """Outcome numbers of one summary; fault counters from stats/ if the summary lacks them."""
    faults = s.get("faults") or _faults_from_stats(run_dir)
    md = s.get("min_dist", {})
    D_obs = max([sc.cbf.d_min_obstacle] + [o.radius + sc.d_r / 2 for o in sc.obstacles])
    bounds = {"agent_agent": sc.cbf.d_min_agent, "agent_obstacle": D_obs, "virtual_obstacle": D_obs}
    breach = {k: round(b - md[k], 4) for k, b in bounds.items() if md.get(k) is not None and md[k] < b}
    if s.get("max_pair_dist") is not None and s["max_pair_dist"] > sc.cbf.d_max:
        breach["overstretch"] = round(s["max_pair_dist"] - sc.cbf.d_max, 4)
    return {"reached": bool(s.get("reached")), "t_reached": s.get("t_reached"), "t_end": s.get("t_end"),
            "contacts": int(sum(s.get("contacts", {}).values())),
            "violations": int(sum(s.get("violations", {}).values())),
            "violations_by_kind": {k: v for k, v in s.get("violations", {}).items() if v},
            "dropped": int(faults.get("dropped", 0)), "delayed": int(faults.get("delayed", 0)),
            "min_dist": md, "max_pair_dist": s.get("max_pair_dist"), "breach": breach,
            "final_e_g": (s.get("final") or {}).get("e_g"),
            "restarts": s.get("stack", {}).get("restarts")}


def _faults_from_stats(run_dir: Path) -> dict:
    total = {"dropped": 0, "delayed": 0}
    for f in (run_dir / "stats").glob("*.json"):
        try:
            node = json.loads(f.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        for c in (node.get("faults") or {}).values():
            for k in total:
                total[k] += int(c.get(k, 0))
    return total


def _supervisor_log(run_dir: Path) -> str:
    log = run_dir / "logs" / "supervisor.log"
    return log.read_text() if log.exists() else ""


def _pids(run_dir: Path, service: str | None = None) -> list[int]:
    """PIDs the supervisor started (spawn, then restarts, in order), of one service or all."""
    name = r"\S+" if service is None else re.escape(service)
    return [int(p) for p in re.findall(rf"event=(?:spawn|restart) service={name} pid=(\d+)",
                                       _supervisor_log(run_dir))]


def _run(cmd: list[str], run_dir: Path, action: tuple[str, str] | None = None) -> tuple[int | None, dict | None]:
    """Run `flexform up` (with the action (kind, service) done mid-run); on timeout stop it
    (SIGINT, then kill it and its children by PID). Returns (exit code, what was done)."""
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + RUN_TIMEOUT_S
    done = None
    try:
        if action is not None:
            done = _act(proc, run_dir, *action, deadline=deadline)
        return proc.wait(timeout=max(deadline - time.monotonic(), 1.0)), done
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        for pid in set(_pids(run_dir)):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        return None, done


def _sim_now(run_dir: Path) -> float | None:
    """The run's sim time now, from the world's stats/world.json (t when written, rewritten once
    a second) plus the wall time since (realtime: sim time runs with the wall clock)."""
    f = run_dir / "stats" / "world.json"
    for _ in range(3):  # the file is replaced once a second: t and mtime must be of one version
        try:
            written = f.stat().st_mtime
            t = float(json.loads(f.read_text())["t"])
            if f.stat().st_mtime != written:
                continue
        except (OSError, ValueError, KeyError, TypeError):
            return None
        return t + max(time.time() - written, 0.0)
    return None


def _is_service(pid: int) -> bool:
    try:
        return b"services." in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def _act(proc: subprocess.Popen, run_dir: Path, kind: str, service: str, deadline: float,
         at_s: float = ACTION_AT_S, stop_s: float = STOP_S) -> dict:
    """kill -9 (kind "kill9") or SIGSTOP for stop_s then SIGCONT ("sigstop") the service's PID
    once the run's sim time reaches at_s. Returns what was done (or "error")."""
    done: dict = {"kind": kind, "service": service}
    while True:
        if proc.poll() is not None or time.monotonic() > deadline:
            return {**done, "error": f"the run ended before t = {at_s:g} s"}
        t = _sim_now(run_dir)
        if t is not None and t >= at_s:
            break
        time.sleep(0.02)
    pids = _pids(run_dir, service)
    if not pids or not _is_service(pids[-1]):
        return {**done, "error": f"no running {service} in logs/supervisor.log"}
    pid = pids[-1]
    os.kill(pid, SIGNALS[kind])
    done.update(pid=pid, at_s=round(_sim_now(run_dir) or t, 2))
    if kind == "sigstop":
        try:
            end = time.monotonic() + stop_s
            while time.monotonic() < end and proc.poll() is None:
                time.sleep(0.01)
        finally:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        done["resumed_at_s"] = round(_sim_now(run_dir) or (done["at_s"] + stop_s), 2)
    return done


def _breach_text(rec: dict) -> str:
    b = rec.get("breach") or {}
    return ", ".join(f"{k} {v * 1000:.0f} mm" for k, v in b.items()) or "-"


def row(rec: dict) -> str:
    return (f"{rec['scenario']} drop={rec['drop']:g} delay={rec['delay_ticks']} seed={rec['seed']}: "
            f"reached={rec['reached']} contacts={rec['contacts']} violations={rec['violations']} "
            f"dropped={rec['dropped']} delayed={rec['delayed']} breach={_breach_text(rec)} "
            f"wall={rec['wall_s']} s{'' if rec['as_expected'] else '  <- ' + rec['why']}")


def _mins(r: dict) -> str:
    md = r.get("min_dist") or {}
    return " / ".join("-" if md.get(k) is None else f"{md[k]:.3f}"
                      for k in ("agent_agent", "agent_obstacle", "virtual_obstacle"))


def _reached(r: dict) -> str:
    t = f" ({r['t_reached']:.1f} s)" if r.get("reached") and r.get("t_reached") is not None else ""
    return f"{'yes' if r.get('reached') else 'no'}{t}"


def markdown(records: list[dict]) -> str:
    head = ("| scenario | drop | delay [ticks] | seed | reached (t) | contacts | violations | "
            "dropped | delayed | min d agent / obst / virtual [m] | bound broken by | as expected |")
    lines = [head, "|" + "---|" * 12]
    for r in records:
        lines.append(f"| {r['scenario']} | {r['drop']:g} | {r['delay_ticks']} | {r['seed']} | "
                     f"{_reached(r)} | {r['contacts']} | {r['violations']} | "
                     f"{r['dropped']} | {r['delayed']} | {_mins(r)} | {_breach_text(r)} | "
                     f"{'yes' if r['as_expected'] else 'NO: ' + r['why']} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- realtime rows


def _csv(text: str | None) -> list[str]:
    return [w.strip() for w in (text or "").split(",") if w.strip()]


def realtime_plan(scenarios: list[str], seeds: list[int] | None, rows: str, quick: bool) -> list[dict]:
    """The realtime rows: dicts of scenario, seed, label, and drop/delay_ms/jitter_ms or action."""
    from common.scenario import load_scenario

    if quick:
        out = []
        for name, kind, service in RT_QUICK:
            sc = load_scenario(name)
            out.append(_rt_item(name, (seeds or [sc.seed])[0], action=(kind, service)))
        return out
    out = []
    for name in scenarios:
        sc = load_scenario(name)
        for seed in seeds or [sc.seed, sc.seed + 1, sc.seed + 2]:
            if rows in ("all", "faults"):
                out += [_rt_item(name, seed, drop=d, delay_ms=k) for d in RT_DROPS for k in RT_DELAYS_MS]
            if rows in ("all", "kills"):
                drivers = [driver(i) for i in range(sc.n)]
                out += [_rt_item(name, seed, action=("kill9", s)) for s in drivers]
                out += [_rt_item(name, seed, action=("kill9", CONTROLLER))]
                out += [_rt_item(name, seed, action=("sigstop", s)) for s in drivers]
    return out


def _rt_item(scenario: str, seed: int, drop: float = 0.0, delay_ms: float = 0, action=None) -> dict:
    if action is None:
        label = f"{scenario}-seed{seed}-drop{drop:g}-delay{delay_ms:g}ms"
    else:
        label = f"{scenario}-seed{seed}-{action[0]}-{action[1]}"
    return {"scenario": scenario, "seed": seed, "label": label, "drop": drop, "delay_ms": delay_ms,
            "jitter_ms": RT_JITTER * delay_ms, "action": action}


def rt_faults_toml(drop: float, delay_ms: float, jitter_ms: float) -> str:
    return "".join(f'[[fault]]\nkey = "{k}"\ndrop = {drop}\ndelay = {delay_ms:g}  # ms (realtime)\n'
                   f'jitter = {jitter_ms:g}\n\n' for k in RT_KEYS)


def main_realtime(args: argparse.Namespace) -> int:
    from common.scenario import load_scenario
    from common.toml_fields import ConfigError

    scenarios = _csv(args.scenarios) or list(RT_SCENARIOS)
    try:
        seeds = [int(s) for s in _csv(args.seeds)] or None
        for name in scenarios:
            load_scenario(name)
    except (ValueError, ConfigError, OSError) as e:
        sys.stderr.write(f"flexform chaos: {e}\n")
        return 2
    plan = realtime_plan(scenarios, seeds, args.rows, args.quick)
    if args.match:
        plan = [p for p in plan if any(fnmatch.fnmatchcase(p["label"], g) for g in args.match)]
    if not plan:
        sys.stderr.write("flexform chaos: no realtime row selected\n")
        return 2
    out = Path(args.out or f"runs/chaos-rt-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    (out / "faults").mkdir(parents=True, exist_ok=True)
    if args.jobs > 1:
        sys.stderr.write("flexform chaos: realtime runs are timing-sensitive; --jobs > 1 shares the CPUs\n")
    print(f"flexform chaos --realtime: {len(plan)} runs into {out} (load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())})", flush=True)
    return run_matrix(args, plan, lambda p: run_one_rt(p, out), rt_row, rt_markdown,
                      lambda r: f"{r['label']}: {r['why']} (rerun: {r['reproduce']}; logs: {r['run_dir']})")


def run_one_rt(item: dict, out: Path) -> dict:
    from common.scenario import load_scenario

    sc = load_scenario(item["scenario"])
    run_dir = out / item["label"]
    cmd = [sys.executable, "-m", "tools.cli", "up", item["scenario"], "--realtime", "--seed", str(item["seed"]),
           "--out", str(run_dir), "--quiet"]
    if item["action"] is None:
        faults = out / "faults" / f"rt-drop{item['drop']:g}-delay{item['delay_ms']:g}ms.toml"
        faults.write_text(rt_faults_toml(item["drop"], item["delay_ms"], item["jitter_ms"]))
        cmd[5:5] = ["--faults", str(faults)]
    code_version = _code_version()
    t0 = time.monotonic()
    load, stop = [os.getloadavg()[0]], threading.Event()
    sampler = threading.Thread(target=_sample_load, args=(load, stop), daemon=True)
    sampler.start()
    try:
        code, done = _run(cmd, run_dir, item["action"])
    finally:
        stop.set()
        sampler.join(2.0)
    if done is not None and "pid" in done:
        done["restarted_pids"] = [p for p in _pids(run_dir, done["service"]) if p != done["pid"]][-3:]
    rec = {"mode": "realtime", **{k: v for k, v in item.items() if k != "action"},
           "action": done, "t_max": sc.t_max, "dt": sc.dt, "exit_code": code, "code": code_version,
           "wall_s": round(time.monotonic() - t0, 1), "load_at_start": round(load[0], 2),
           "load_max": round(max(load), 2), "run_dir": str(run_dir),
           "reproduce": (f"flexform chaos --realtime --scenarios {item['scenario']} --seeds {item['seed']} "
                         f"--match '{item['label']}'")}
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        return {**rec, "reached": False, "contacts": None, "violations": None, "dropped": None, "delayed": None,
                "uncontrolled": [], "as_expected": False, "why": f"no summary.json ({e})"}
    rec.update(judge(s, sc, run_dir))
    stack = s.get("stack", {})
    rec.update(uncontrolled=s.get("uncontrolled", []), deadline_misses=stack.get("deadline_misses"),
               restarts=stack.get("restarts"), state_to_cmd_ms=stack.get("state_to_cmd_ms"))
    rec["as_expected"], rec["why"], rec["uncontrolled_hit"] = _rt_expect(rec, s, sc)
    return rec


def _code_version() -> str | None:
    """The commit the run's services came from ('+dirty': common/, services/ or deploy/ differ
    from it): code can change between the runs of a long matrix."""
    try:
        sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--", "common", "services",
                                "deploy"], capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (sha + ("+dirty" if dirty else "")) or None


def _sample_load(out: list[float], stop: threading.Event) -> None:
    """The machine's 1-min load average once a second while a run goes (other work on the
    CPUs makes realtime ticks late: the record says how busy the machine was)."""
    while not stop.wait(1.0):
        out.append(os.getloadavg()[0])


def _rt_expect(rec: dict, s: dict, sc) -> tuple[bool, str, dict | None]:
    """The realtime expectations of one record: (as expected, why not, the uncontrolled interval
    that answers the action)."""
    why, hit = [], None
    if rec["contacts"]:
        why.append(f"{rec['contacts']} contact ticks")
    done = rec["action"]
    if done is None:  # a fault row
        if rec["drop"] <= 0.1 and rec["delay_ms"] <= sc.dt * 1000 + 1e-9 and rec["violations"]:
            why.append(f"{rec['violations']} violation ticks")
    else:
        if "error" in done:
            why.append(f"{done['kind']} {done['service']} not done: {done['error']}")
        if rec["violations"]:
            why.append(f"{rec['violations']} violation ticks")
        if not rec["reached"]:
            why.append("target not reached")
        m = re.fullmatch(driver(None).replace("*", r"(\d+)"), done["service"])
        if m and "at_s" in done:
            robot, at = int(m.group(1)), done["at_s"]
            # an interval of that robot opened around the action (the sim time of the action is read
            # from the world's stats file, so allow a second either way)
            near = [iv for iv in rec["uncontrolled"] if iv["robot"] == robot and at - 1.0 <= iv["from"] <= at + 3.0]
            if near:
                hit = near[0]
            else:
                why.append(f"no uncontrolled interval for robot {robot} from t = {at:.1f} s")
    if s.get("failed_service") or s.get("interrupted"):
        why.append(f"run failed ({s.get('failed_service') or 'interrupted'})")
    if rec["exit_code"] is None:
        why.append(f"timed out after {RUN_TIMEOUT_S:g} s")
    return not why, "; ".join(why), hit


def _action_text(r: dict) -> str:
    a = r.get("action")
    if not a:
        return "-"
    if "error" in a:
        return f"{a['kind']} {a['service']}: {a['error']}"
    restarted = a.get("restarted_pids") or []
    pids = f"pid {a['pid']}" + (f" → {restarted[0]}" if restarted else "")
    if a["kind"] == "sigstop":
        return f"SIGSTOP {a['service']} {a['at_s']:.1f}–{a.get('resumed_at_s', float('nan')):.1f} s ({pids})"
    return f"kill -9 {a['service']} at {a['at_s']:.1f} s ({pids})"


def _uc_text(intervals: list[dict], limit: int = 3) -> str:
    """Uncontrolled intervals: 'r2 no_driver 10.02–10.95 s, min 1.212 m' each, at most `limit`."""
    if not intervals:
        return "-"
    parts = [f"r{iv['robot']} {iv['why']} {iv['from']:.2f}–{iv['to']:.2f} s"
             + ("" if iv.get("min_dist") is None else f", min {iv['min_dist']:.3f} m") for iv in intervals[:limit]]
    more = len(intervals) - limit
    return "; ".join(parts) + (f"; +{more} more" if more > 0 else "")


def _uc_count(intervals: list[dict]) -> str:
    """Fault rows: how many intervals, of which robots, how long in total, the smallest min_dist."""
    if not intervals:
        return "-"
    total = sum(iv["to"] - iv["from"] for iv in intervals)
    robots = ",".join(str(r) for r in sorted({iv["robot"] for iv in intervals}))
    whys = ",".join(sorted({iv["why"] for iv in intervals}))
    dists = [iv["min_dist"] for iv in intervals if iv.get("min_dist") is not None]
    return (f"{len(intervals)} (r{robots}; {whys}; {total:.2f} s"
            + (f"; min {min(dists):.3f} m" if dists else "") + ")")


def _misses(r: dict) -> str:
    """The world's late ticks, with the machine's highest 1-min load average during the run."""
    load = r.get("load_max", r.get("load_at_start"))
    return f"{r.get('deadline_misses')}" + ("" if load is None else f" ({load:.1f})")


def _expected(r: dict) -> str:
    return "yes" if r["as_expected"] else "NO: " + r["why"]


def rt_row(rec: dict) -> str:
    what = _action_text(rec) if rec.get("action") else (f"drop={rec['drop']:g} delay={rec['delay_ms']:g}"
                                                          f"±{rec['jitter_ms']:g} ms")
    return (f"{rec['scenario']} seed={rec['seed']} {what}: reached={rec['reached']} contacts={rec['contacts']} "
            f"violations={rec['violations']} breach={_breach_text(rec)} uncontrolled="
            f"{_uc_text(rec.get('uncontrolled') or [])} restarts={rec.get('restarts')} "
            f"deadline_misses={rec.get('deadline_misses')} wall={rec['wall_s']} s"
            f"{'' if rec['as_expected'] else '  <- ' + rec['why']}")


def rt_markdown(records: list[dict]) -> str:
    """Two tables: the fault rows (drop x delay) and the kill / SIGSTOP rows."""
    faults = [r for r in records if not r.get("action")]
    kills = [r for r in records if r.get("action")]
    tables = []
    if faults:
        head = ("| scenario | seed | drop | delay ± jitter [ms] | reached (t) | contacts | violations | dropped | "
                "delayed | min d agent / obst / virtual [m] | bound broken by | uncontrolled: intervals (robots; "
                "why; total; min d) | restarts | deadline misses (load) | as expected |")
        lines = [head, "|" + "---|" * 15]
        for r in faults:
            lines.append(f"| {r['scenario']} | {r['seed']} | {r['drop']:g} | {r['delay_ms']:g} ± {r['jitter_ms']:g} | "
                         f"{_reached(r)} | {r['contacts']} | {r['violations']} | {r['dropped']} | {r['delayed']} | "
                         f"{_mins(r)} | {_breach_text(r)} | {_uc_count(r.get('uncontrolled') or [])} | "
                         f"{r.get('restarts')} | {_misses(r)} | {_expected(r)} |")
        tables.append("\n".join(lines))
    if kills:
        head = ("| scenario | seed | done (sim t; pid → restarted) | reached (t) | contacts | violations | "
                "min d agent / obst / virtual [m] | bound broken by | uncontrolled (robot why from–to, min d) | "
                "restarts | deadline misses (load) | as expected |")
        lines = [head, "|" + "---|" * 12]
        for r in kills:
            lines.append(f"| {r['scenario']} | {r['seed']} | {_action_text(r)} | {_reached(r)} | {r['contacts']} | "
                         f"{r['violations']} | {_mins(r)} | {_breach_text(r)} | "
                         f"{_uc_text(r.get('uncontrolled') or [])} | {r.get('restarts')} | "
                         f"{_misses(r)} | {_expected(r)} |")
        tables.append("\n".join(lines))
    return "\n\n".join(tables)


if __name__ == "__main__":
    from tools.cli import standalone

    sys.exit(standalone("chaos"))

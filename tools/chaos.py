"""`flexform chaos`: seeded faulty runs through the real stack -> a table of outcomes.

    flexform chaos [--quick] [--json FILE] [--md FILE] [--out DIR] [--seed S] [--jobs N]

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
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ("paper-s1", "paper-s2")
DROPS = (0.0, 0.1, 0.3)
DELAYS = (0, 3, 10)
KEYS = ("robot/*/state", "robot/*/cmd", "obstacles/tracks")
QUICK = (("paper-s1", 0.1, 3, None), ("paper-s2", 0.3, 10, 6.0))  # (scenario, drop, delay, t_max)
RUN_TIMEOUT_S = 900.0


def register(subparsers) -> None:
    p = subparsers.add_parser("chaos", help="a matrix of seeded faulty runs through the stack",
                              description=__doc__.split("\n\n", 2)[2].split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="a small subset (for make test)")
    p.add_argument("--json", metavar="FILE", help="write the records as JSON")
    p.add_argument("--md", metavar="FILE", help="write the table as markdown")
    p.add_argument("--out", metavar="DIR", help="run folders go here (default runs/chaos-<time>/)")
    p.add_argument("--seed", type=int, help="seed of every run (default: each scenario's)")
    p.add_argument("--jobs", type=int, default=1, help="runs at a time (each is 7 processes)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    out = Path(args.out or f"runs/chaos-{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    (out / "faults").mkdir(parents=True, exist_ok=True)
    plan = QUICK if args.quick else tuple((sc, d, k, None) for sc in SCENARIOS for d in DROPS for k in DELAYS)
    jobs = [(sc, drop, delay, t_max, out, args.seed) for sc, drop, delay, t_max in plan]
    with ThreadPoolExecutor(max(1, args.jobs)) as pool:
        records = []
        for rec in pool.map(lambda j: run_one(*j), jobs):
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
        sys.stderr.write(f"flexform chaos: {r['scenario']} drop={r['drop']} delay={r['delay_ticks']}: "
                         f"{r['why']} (rerun: {r['reproduce']})\n")
    return 1 if broken else 0


def faults_toml(drop: float, delay: int) -> str:
    return "".join(f'[[fault]]\nkey = "{k}"\ndrop = {drop}\ndelay = {delay}\n\n' for k in KEYS)


def run_one(scenario: str, drop: float, delay: int, t_max: float | None, out: Path,
            seed: int | None) -> dict:
    from common.config import load_scenario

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
    code = _run(cmd, run_dir)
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


def _run(cmd: list[str], run_dir: Path) -> int | None:
    """Run `flexform up`; on timeout stop it (SIGINT, then kill it and its children by PID)."""
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        return proc.wait(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        log = run_dir / "logs" / "supervisor.log"
        for pid in set(re.findall(r"event=(?:spawn|restart) service=\S+ pid=(\d+)",
                                  log.read_text() if log.exists() else "")):
            try:
                os.kill(int(pid), signal.SIGKILL)
            except ProcessLookupError:
                pass
        return None


def _breach_text(rec: dict) -> str:
    b = rec.get("breach") or {}
    return ", ".join(f"{k} {v * 1000:.0f} mm" for k, v in b.items()) or "-"


def row(rec: dict) -> str:
    return (f"{rec['scenario']} drop={rec['drop']:g} delay={rec['delay_ticks']} seed={rec['seed']}: "
            f"reached={rec['reached']} contacts={rec['contacts']} violations={rec['violations']} "
            f"dropped={rec['dropped']} delayed={rec['delayed']} breach={_breach_text(rec)} "
            f"wall={rec['wall_s']} s{'' if rec['as_expected'] else '  <- ' + rec['why']}")


def markdown(records: list[dict]) -> str:
    head = ("| scenario | drop | delay [ticks] | seed | reached (t) | contacts | violations | "
            "dropped | delayed | min d agent / obst / virtual [m] | bound broken by | as expected |")
    lines = [head, "|" + "---|" * 12]
    for r in records:
        md = r.get("min_dist") or {}
        mins = " / ".join("-" if md.get(k) is None else f"{md[k]:.3f}"
                          for k in ("agent_agent", "agent_obstacle", "virtual_obstacle"))
        t = f" ({r['t_reached']:.1f} s)" if r.get("reached") and r.get("t_reached") is not None else ""
        lines.append(f"| {r['scenario']} | {r['drop']:g} | {r['delay_ticks']} | {r['seed']} | "
                     f"{'yes' if r['reached'] else 'no'}{t} | {r['contacts']} | {r['violations']} | "
                     f"{r['dropped']} | {r['delayed']} | {mins} | {_breach_text(r)} | "
                     f"{'yes' if r['as_expected'] else 'NO: ' + r['why']} |")
    return "\n".join(lines)


if __name__ == "__main__":
    from tools.cli import standalone

    sys.exit(standalone("chaos"))

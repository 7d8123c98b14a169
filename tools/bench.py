"""`flexform bench`: speed figures, printed and written as JSON.

controller: the controller tick (U_f + CBF rows + QP) on every tick of paper-s1
and paper-s2 with both backends, and a scaling table over N for random
formations with 2-3 obstacles.
"""

from __future__ import annotations

import json
import math
import platform
import statistics
import time
from pathlib import Path

import numpy as np

from common.config import load_scenario, parse_scenario
from common.metrics import tick_stats
from tools.sim import run_sim

BACKENDS = ("cvxpy", "daqp")
SCALING_N = (4, 5, 10, 20, 50)


def random_scenario(n: int, seed: int, t_max: float) -> dict:
    """N robots on a jittered grid at 1.8 m spacing, sent 12 m away past 2-3 obstacles."""
    rng = np.random.default_rng(seed)
    cols = math.ceil(math.sqrt(n))
    grid = np.array([(k % cols, k // cols) for k in range(n)], float) * 1.8
    start = grid + rng.uniform(-0.2, 0.2, grid.shape)
    target = grid + rng.uniform(-0.3, 0.3, grid.shape)
    # robots listed around the centroid: their polygon (the sheet's edges) must be simple
    c = start.mean(axis=0)
    order = np.argsort(np.arctan2(start[:, 1] - c[1], start[:, 0] - c[0]))
    start, target = start[order], target[order]
    g0, g1 = start.mean(axis=0), np.array([12.0, 12.0])
    m = int(rng.integers(2, 4))
    obstacles = [{"center": list(g0 + (g1 - g0) * f + rng.normal(0, 1.0, 2) + [0.0, 3.0]), "radius": 0.6}
                 for f in np.linspace(0.3, 0.7, m)]
    span = float(np.max(np.linalg.norm(start[:, None] - start[None], axis=-1)))
    return {
        "name": f"random-n{n}", "dt": 0.01, "t_max": t_max, "seed": seed,
        "robots": {"start": start.tolist(), "alpha": 5.0, "diameter": 0.35},
        "target": {"vertices": target.tolist(), "centroid": g1.tolist(), "rotate_deg": 30.0},
        "cbf": {"d_min_agent": 1.0, "d_min_obstacle": 1.35, "d_max": max(5.0, 1.6 * span),
                "virtual_agents": n},
        "obstacles": obstacles,
    }


def controller_records(quick: bool = False) -> list[dict]:
    records = []
    for name in ("paper-s1", "paper-s2"):
        sc = load_scenario(name)
        if quick:
            sc = sc.replace(t_max=2.0)
        for backend in BACKENDS:
            res = run_sim(sc, backend=backend)
            st = tick_stats(res.trajectory["tick_ms"][1:])  # tick 0 pays for imports/compile
            qp = tick_stats(res.trajectory["solve_ms"][1:])
            records.append({"name": f"{name}/{backend}", "scenario": name, "n_robots": sc.n, "backend": backend,
                            "ticks": len(res.trajectory["t"]) - 1, "tick_ms_p50": st["p50"],
                            "tick_ms_p99": st["p99"], "tick_ms_max": st["max"], "qp_ms_p50": qp["p50"],
                            "qp_ms_p99": qp["p99"]})
            print(_row(records[-1]), flush=True)
    for n in SCALING_N:
        sc = parse_scenario(random_scenario(n, seed=n, t_max=0.5 if quick else 3.0), f"<random n={n}>")
        for backend in BACKENDS:
            res = run_sim(sc, backend=backend)
            st = tick_stats(res.trajectory["tick_ms"][1:])
            qp = tick_stats(res.trajectory["solve_ms"][1:])
            active = float(np.mean(res.trajectory["n_active"] > 0))
            records.append({"name": f"random-n{n}/{backend}", "scenario": f"random-n{n}", "n_robots": n,
                            "backend": backend, "ticks": len(res.trajectory["t"]) - 1,
                            "tick_ms_p50": st["p50"], "tick_ms_p99": st["p99"], "tick_ms_max": st["max"],
                            "qp_ms_p50": qp["p50"], "qp_ms_p99": qp["p99"],
                            "ticks_with_active_rows": round(active, 3)})
            print(_row(records[-1]), flush=True)
    return records


def _row(r: dict) -> str:
    return (f"{r['name']:<22} N={r['n_robots']:<3} ticks={r['ticks']:<5} tick p50={r['tick_ms_p50']:.3f} ms  "
            f"p99={r['tick_ms_p99']:.3f} ms  (QP p50={r['qp_ms_p50']:.3f} ms)")


REPEATS = 3  # lockstep pairs (with / without recorder) per `bench stack`


def cpu_per_tick(summary: dict) -> dict[str, float]:
    """CPU ms per control tick of each node and of the supervisor (all threads, start-up included)."""
    ticks = max(round(summary["t_end"] / summary["dt"]), 1)
    cpu_s = {name: svc.get("cpu_s") for name, svc in summary["stack"]["services"].items()}
    cpu_s["supervisor"] = summary["stack"].get("supervisor_cpu_s")
    return {name: round(1e3 * s / ticks, 3) for name, s in cpu_s.items() if s is not None}


def scheduling(summary: dict) -> dict[str, str | None]:
    """Each node's scheduling ("rr:10", or "normal (... refused ...)"): the figures depend on it."""
    return {name: svc.get("sched") for name, svc in summary["stack"]["services"].items()}


def run_stack(scenario: str, *extra: str) -> dict:
    """One `flexform up` in a fresh run folder; returns its summary."""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory(prefix="flexform-bench-") as tmp:
        out = Path(tmp) / "run"
        subprocess.run([sys.executable, "-m", "tools.cli", "up", scenario, "--out", str(out), "--quiet", *extra],
                       check=False, capture_output=True, timeout=900)
        summary = json.loads((out / "summary.json").read_text())
        if "--no-record" not in extra and "--realtime" not in extra:
            from tools.timeline import tick_phases

            summary["tick_timeline_ms"] = tick_phases(out)  # where the tick's wall time goes
        return summary


def stack_records(quick: bool = False) -> list[dict]:
    """Lockstep real-time factor and per-hop latency; realtime state->command latency."""
    scenario = "paper-s1"
    if quick:
        import tempfile

        text = (Path(__file__).resolve().parent.parent / "deploy/scenarios/paper-s1.toml").read_text()
        scenario = str(Path(tempfile.mkdtemp(prefix="flexform-bench-")) / "paper-s1-short.toml")
        Path(scenario).write_text(text.replace("t_max = 45.0", "t_max = 3.0"))
    records = []
    # Alternating pairs, median of each: one run varies by +-10 % and the recorder's cost is
    # about that size, so a single pair cannot tell it.
    variants = [("lockstep", ()), ("lockstep-no-recorder", ("--no-record",))]
    runs: dict[str, list[dict]] = {name: [] for name, _ in variants}
    for _ in range(1 if quick else REPEATS):
        for name, extra in variants:
            runs[name].append(run_stack(scenario, *extra))
    for name, _ in variants:
        ss = sorted(runs[name], key=lambda s: s["stack"]["realtime_factor"] or 0.0)
        s = ss[len(ss) // 2]  # the median run
        st = s["stack"]
        records.append({"name": f"paper-s1/{name}", "mode": "lockstep", "n_robots": s["n_robots"],
                        "lockstep_rtf": st["realtime_factor"], "wall_s": st["wall_s"], "t_end": s["t_end"],
                        "reached": s["reached"], "hops_ms": st.get("hops_ms"),
                        "lockstep_rtf_runs": [r["stack"]["realtime_factor"] for r in runs[name]],
                        "cpu_ms_per_tick": cpu_per_tick(s), "sched": scheduling(s),
                        "cpu_latency": st.get("cpu_latency"),
                        "state_to_cmd_ms_p50": st["state_to_cmd_ms"]["p50"],
                        "state_to_cmd_ms_p99": st["state_to_cmd_ms"]["p99"]})
        if s.get("tick_timeline_ms"):
            records[-1]["tick_timeline_ms"] = s["tick_timeline_ms"]
        print(_stack_row(records[-1]), flush=True)
    rec, bare = (statistics.median(runs[n][i]["stack"]["realtime_factor"] for i in range(len(runs[n])))
                 for n, _ in variants)
    print(f"recorder cost: {100 * (1 - rec / bare):.1f} % of the lockstep real-time factor "
          f"(median {rec:.2f} vs {bare:.2f})", flush=True)
    s = run_stack(scenario, "--realtime")
    st = s["stack"]
    records.append({"name": "paper-s1/realtime", "mode": "realtime", "n_robots": s["n_robots"],
                    "lockstep_rtf": None, "realtime_factor": st["realtime_factor"], "reached": s["reached"],
                    "state_to_cmd_ms_p50": st["state_to_cmd_ms"]["p50"],
                    "state_to_cmd_ms_p99": st["state_to_cmd_ms"]["p99"],
                    "deadline_misses": st["deadline_misses"], "hops_ms": st.get("hops_ms"),
                    "tick_start_late_ms": st.get("tick_start_late_ms"),
                    "sched": scheduling(s), "cpu_latency": st.get("cpu_latency")})
    print(_stack_row(records[-1]), flush=True)
    return records


def _stack_row(r: dict) -> str:
    hops = "  ".join(f"{h} {v['p50']:.2f}/{v['p99']:.2f}" for h, v in (r.get("hops_ms") or {}).items())
    rtf = r.get("lockstep_rtf") or r.get("realtime_factor")
    line = (f"{r['name']:<28} rtf={rtf}  state->cmd p50={r['state_to_cmd_ms_p50']} ms "
            f"p99={r['state_to_cmd_ms_p99']} ms  hops p50/p99 ms: {hops}")
    if late := r.get("tick_start_late_ms"):
        line += (f"\n    tick start lateness (the world's loop against its schedule): p50 {late['p50']} ms  "
                 f"p99 {late['p99']} ms  max {late['max']} ms  deadline misses {r.get('deadline_misses')}")
    if tl := r.get("tick_timeline_ms"):
        line += "\n    tick timeline, ms after the world's first put (p50): " + "  ".join(
            f"{k} {v:.2f}" for k, v in tl.items() if k != "ticks")
    return line


def machine(load_at_start: list[float] | None) -> dict:
    import os

    return {"date": time.strftime("%Y-%m-%d"), "python": platform.python_version(),
            "machine": platform.machine(), "cpus": os.cpu_count(), "processor": platform.processor() or None,
            "load_avg_at_start": load_at_start}


IDLE_WAIT_S = 600.0


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages (None where the OS has none)."""
    import os

    try:
        return [round(x, 2) for x in os.getloadavg()]
    except (AttributeError, OSError):
        return None


def wait_idle(limit: float, timeout: float = IDLE_WAIT_S, poll: float = 5.0, load=load_average,
              sleep=time.sleep) -> bool:
    """Wait until the 1-minute load average is at most limit; False (said) if it never was."""
    waited = 0.0
    while (now := load()) is not None and now[0] > limit:
        if waited >= timeout:
            print(f"machine not idle: load average {now[0]} > {limit} after {waited:.0f} s; measuring anyway "
                  "(the records carry the load)", flush=True)
            return False
        if waited == 0.0:
            print(f"waiting for the load average to fall to {limit} (now {now[0]})", flush=True)
        sleep(poll)
        waited += poll
    return True


def main(args) -> int:
    if getattr(args, "wait_idle", None) is not None:
        wait_idle(args.wait_idle)
    load_at_start = load_average()
    print(f"load average at start: {load_at_start}", flush=True)
    if args.what == "controller":
        records = controller_records(quick=args.quick)
    elif args.what == "stack":
        records = stack_records(quick=args.quick)
    else:  # pragma: no cover - argparse restricts the choices
        raise SystemExit(2)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        m = machine(load_at_start)
        Path(args.json).write_text(json.dumps([{**r, "machine": m} for r in records], indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0

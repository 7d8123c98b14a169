"""`flexform bench`: speed figures, printed and written as JSON.

controller: the controller tick (U_f + CBF rows + QP) on every tick of paper-s1
and paper-s2 with each backend (cvxpy: prob.solve per tick; cvxpy-param: CVXPY's
compiled map + persistent Clarabel; daqp), a scaling table over N for random
formations with 2-3 obstacles, and cvxpy-param's compile time per row set.

    python -m tools.bench tolerances [--json FILE]

sweeps cvxpy-param's Clarabel tolerances: every tick's QP of five scenes (and random
states) against DAQP, max |u - u_daqp|, iterations, solve time and non-"Solved" statuses.
"""

from __future__ import annotations

import json
import math
import platform
import re
import statistics
import time
from pathlib import Path

import numpy as np

from common.metrics import tick_stats
from common.scenario import load_scenario, parse_scenario
from tools.sim import run_sim

BACKENDS = ("cvxpy", "cvxpy-param", "daqp")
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


def _record(name: str, sc, backend: str, res, **extra) -> dict:
    st = tick_stats(res.trajectory["tick_ms"][1:])  # tick 0 pays for imports/compile/solver setup
    qp = tick_stats(res.trajectory["solve_ms"][1:])
    return {"name": f"{name}/{backend}", "scenario": name, "n_robots": sc.n, "backend": backend,
            "ticks": len(res.trajectory["t"]) - 1, "tick_ms_p50": st["p50"], "tick_ms_p99": st["p99"],
            "tick_ms_max": st["max"], "qp_ms_p50": qp["p50"], "qp_ms_p99": qp["p99"],
            "first_tick_ms": round(float(res.trajectory["tick_ms"][0]), 3), **extra}


def compile_ms(sc, prune: bool | None = None) -> dict[str, float]:
    """cvxpy-param's compile of this scene's row set (both problems, self-checks included): a
    first one (cache cleared) and a second, cached one; the time to a ready Controller. A
    pruned controller compiles its row sets as it meets them (`sets_built`, in the run)."""
    from services.controller import qp_param
    from services.controller.core import Controller

    qp_param._CACHE.clear()
    t0 = time.perf_counter()
    Controller(sc, backend="cvxpy-param", prune=prune)
    t1 = time.perf_counter()
    Controller(sc, backend="cvxpy-param", prune=prune)
    t2 = time.perf_counter()
    return {"compile_ms": round(1e3 * (t1 - t0), 1), "compile_cached_ms": round(1e3 * (t2 - t1), 2)}


def controller_records(quick: bool = False) -> list[dict]:
    from services.controller.core import Controller
    from services.controller.prune import PRUNE_ABOVE_ROWS

    records = []
    scenes = [(name, load_scenario(name)) for name in ("paper-s1", "paper-s2")]
    scenes = [(name, sc.replace(t_max=2.0) if quick else sc) for name, sc in scenes]
    scenes += [(f"random-n{n}", parse_scenario(random_scenario(n, seed=n, t_max=0.5 if quick else 3.0),
                                               f"<random n={n}>")) for n in SCALING_N]
    for name, sc in scenes:
        rows = Controller(sc, backend="daqp", prune=False).rows.R
        # a scene whose controller prunes (prune.py: more than PRUNE_ABOVE_ROWS rows) also runs
        # unpruned, each backend's two runs back to back: the A/B of issue 16
        prunes = (True, False) if rows > PRUNE_ABOVE_ROWS else (None,)
        for backend in BACKENDS:  # one scene's backends back to back: the host changes slowly
            for prune in prunes:
                extra = compile_ms(sc, prune) if backend == "cvxpy-param" else {}
                res = run_sim(sc, backend=backend, prune=prune)
                if name.startswith("random"):
                    extra["ticks_with_active_rows"] = round(float(np.mean(res.trajectory["n_active"] > 0)), 3)
                extra["rows"] = rows
                if prune is not None:
                    extra["pruned"] = prune
                    if prune:
                        extra.update(res.summary["controller"]["pruning"])
                label = name if prune is None else f"{name}{'' if prune else '/unpruned'}"
                records.append(_record(label, sc, backend, res, **extra))
                print(_row(records[-1]), flush=True)
    return records


def _row(r: dict) -> str:
    line = (f"{r['name']:<28} N={r['n_robots']:<3} ticks={r['ticks']:<5} tick p50={r['tick_ms_p50']:.3f} ms  "
            f"p99={r['tick_ms_p99']:.3f} ms  (QP p50={r['qp_ms_p50']:.3f} ms)")
    if "compile_ms" in r:
        line += f"  compile {r['compile_ms']:.0f} ms (cached {r['compile_cached_ms']:.2f} ms)"
    return line


REPEATS = 3  # lockstep rounds (with / without recorder, daqp) per `bench stack`
SECURE_REPEATS = 5  # lockstep pairs (mesh / secure) per `bench secure`


def cpu_per_tick(summary: dict) -> dict[str, float]:
    """CPU ms per control tick of each node and of the supervisor (all threads, start-up included)."""
    ticks = max(round(summary["t_end"] / summary["dt"]), 1)
    cpu_s = {name: svc.get("cpu_s") for name, svc in summary["stack"]["services"].items()}
    cpu_s["supervisor"] = summary["stack"].get("supervisor_cpu_s")
    return {name: round(1e3 * s / ticks, 3) for name, s in cpu_s.items() if s is not None}


def scheduling(summary: dict) -> dict[str, str | None]:
    """Each node's scheduling ("rr:10", or "normal (... refused ...)"): the figures depend on it."""
    return {name: svc.get("sched") for name, svc in summary["stack"]["services"].items()}


def run_stack(scenario: str, *extra: str, timeline: bool = True) -> dict:
    """One `flexform up` in a fresh run folder; returns its summary (with the tick timeline of a
    recorded lockstep run, unless timeline=False)."""
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory(prefix="flexform-bench-") as tmp:
        out = Path(tmp) / "run"
        subprocess.run([sys.executable, "-m", "tools.cli", "up", scenario, "--out", str(out), "--quiet", *extra],
                       check=False, capture_output=True, timeout=900)
        summary = json.loads((out / "summary.json").read_text())
        if timeline and "--no-record" not in extra and "--realtime" not in extra:
            from tools.timeline import tick_phases

            summary["tick_timeline_ms"] = tick_phases(out)  # where the tick's wall time goes
        return summary


def stack_records(quick: bool = False) -> list[dict]:
    """Lockstep real-time factor and per-hop latency; realtime state->command latency."""
    scenario = _short_paper_s1() if quick else "paper-s1"
    records = []
    # Alternating pairs, median of each: one run varies by +-10 % and the recorder's cost is
    # about that size, so a single pair cannot tell it.
    # and the card's controller (the default, cvxpy-param) against DAQP, the fast cross-check
    variants = [("lockstep", ()), ("lockstep-no-recorder", ("--no-record",)), ("lockstep-daqp", ("--backend", "daqp"))]
    runs: dict[str, list[dict]] = {name: [] for name, _ in variants}
    for _ in range(1 if quick else REPEATS):
        for name, extra in variants:
            runs[name].append(run_stack(scenario, *extra))
    for name, _ in variants:
        ss = sorted(runs[name], key=lambda s: s["stack"]["realtime_factor"] or 0.0)
        s = ss[len(ss) // 2]  # the median run
        st = s["stack"]
        records.append({"name": f"paper-s1/{name}", "mode": "lockstep", "n_robots": s["n_robots"],
                        "backend": s["backend"], "controller_tick_ms": s["controller"]["tick_ms"],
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
    rec, bare, daqp = (statistics.median(runs[n][i]["stack"]["realtime_factor"] for i in range(len(runs[n])))
                       for n, _ in variants)
    print(f"cvxpy-param (the default) against daqp: lockstep real-time factor median {rec:.2f} vs {daqp:.2f}",
          flush=True)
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


def secure_records(quick: bool = False) -> list[dict]:
    """The secure profile (router + clients, ACL, a login each) against the peer mesh, in one
    run of the bench: paper-s1 lockstep in alternating pairs (the ratio of their median
    real-time factors) and one realtime run of each (state->command latency)."""
    scenario = _short_paper_s1() if quick else "paper-s1"
    profiles = [("mesh", ()), ("secure", ("--secure",))]
    runs: dict[str, list[dict]] = {name: [] for name, _ in profiles}
    for _ in range(1 if quick else SECURE_REPEATS):
        for name, extra in profiles:
            runs[name].append(run_stack(scenario, "--no-record", *extra))
    rtf = {n: statistics.median(r["stack"]["realtime_factor"] for r in runs[n]) for n, _ in profiles}
    records = []
    for name, extra in profiles:
        rt = run_stack(scenario, "--no-record", "--realtime", *extra)["stack"]
        records.append({"name": f"paper-s1/{name}", "profile": name, "n_robots": 4,
                        "lockstep_rtf": rtf[name],
                        "lockstep_rtf_runs": [r["stack"]["realtime_factor"] for r in runs[name]],
                        "lockstep_digests": sorted({json.dumps(r["stack"]["digests"]) for r in runs[name]}),
                        "realtime_state_to_cmd_ms_p50": rt["state_to_cmd_ms"]["p50"],
                        "realtime_state_to_cmd_ms_p99": rt["state_to_cmd_ms"]["p99"],
                        "realtime_deadline_misses": rt["deadline_misses"], "realtime_hops_ms": rt.get("hops_ms")})
    ratio = rtf["secure"] / rtf["mesh"] if rtf["mesh"] else None
    for r in records:
        r["secure_over_mesh_rtf"] = round(ratio, 3) if ratio else None
        print(f"{r['name']:<20} lockstep rtf median {r['lockstep_rtf']} (runs {r['lockstep_rtf_runs']})  "
              f"realtime state->cmd p50={r['realtime_state_to_cmd_ms_p50']} ms "
              f"p99={r['realtime_state_to_cmd_ms_p99']} ms  misses={r['realtime_deadline_misses']}", flush=True)
    print(f"secure / mesh lockstep real-time factor: {ratio:.3f}" if ratio else "no ratio", flush=True)
    return records


# `bench scale`: (scenario, mode, robots per driver process, extra `up` options). Realtime N = 20
# runs DAQP: cvxpy-param compiles a new pruned row set in 20-90 ms (docs/benchmarks.md).
SCALE = (("paper-s1", "lockstep", 1, ()), ("paper-s1", "realtime", 1, ()),
         ("grid-20", "lockstep", 1, ()), ("grid-20", "lockstep", 5, ()),
         ("grid-20", "realtime", 5, ("--backend", "daqp")), ("grid-20", "realtime", 10, ("--backend", "daqp")),
         ("grid-50", "lockstep", 10, ()), ("grid-50", "lockstep", 10, ("--backend", "daqp")))
SCALE_QUICK = (("paper-s1-short", "lockstep", 1, ()), ("paper-s1-short", "lockstep", 2, ()),
               ("paper-s1-short", "realtime", 2, ()))


def process_kind(name: str) -> str:
    """driver-3 and drivers-0-4 -> driver; world -> world."""
    return re.sub(r"s?(-\d+)+$", "", name)


def cpu_by_kind(summary: dict) -> dict[str, float]:
    """CPU ms per control tick summed over the processes of each kind (all drivers together)."""
    out: dict[str, float] = {}
    for name, ms in cpu_per_tick(summary).items():
        out[process_kind(name)] = round(out.get(process_kind(name), 0.0) + ms, 3)
    return out


def scale_records(quick: bool = False) -> list[dict]:
    """One run per (scene, mode, robots per driver process): the stack's cost as N grows."""
    records = []
    short = _short_paper_s1() if quick else None
    for scene, mode, k, extra in SCALE_QUICK if quick else SCALE:
        path = short if scene == "paper-s1-short" else scene
        s = run_stack(path, *(("--realtime",) if mode == "realtime" else ()), "--robots-per-process", str(k),
                      *extra, timeline=False)
        st = s["stack"]
        ticks = max(round(s["t_end"] / s["dt"]), 1)
        records.append({
            "name": f"{scene}/{mode}/k{k}" + ("/" + s["backend"] if extra else ""), "scenario": s["scenario"],
            "n_robots": s["n_robots"], "mode": mode, "robots_per_process": k, "backend": s["backend"],
            "processes": len(st["services"]), "ticks": ticks, "reached": s["reached"], "t_reached": s["t_reached"],
            "contacts": sum(s["contacts"].values()), "violations": sum(s["violations"].values()),
            "rtf": st["realtime_factor"], "wall_s": st["wall_s"],
            "state_to_cmd_ms_p50": st["state_to_cmd_ms"]["p50"], "state_to_cmd_ms_p99": st["state_to_cmd_ms"]["p99"],
            "deadline_misses": st["deadline_misses"] if mode == "realtime" else None,
            "deadline_miss_fraction": round(st["deadline_misses"] / ticks, 5) if mode == "realtime" else None,
            "controller_tick_ms": s["controller"]["tick_ms"], "infeasible": s["controller"]["infeasible"],
            "pruning": s["controller"].get("pruning"), "cpu_ms_per_tick": cpu_by_kind(s),
            "sched": scheduling(s), "recording_complete": (s.get("recording") or {}).get("complete")})
        print(_scale_row(records[-1]), flush=True)
    return records


def _scale_row(r: dict) -> str:
    cpu = "  ".join(f"{k} {v:.2f}" for k, v in r["cpu_ms_per_tick"].items())
    tick = r["controller_tick_ms"] or {}
    return (f"{r['name']:<34} N={r['n_robots']:<3} procs={r['processes']:<3} rtf={r['rtf']}  reached={r['reached']}  "
            f"contacts={r['contacts']} violations={r['violations']}  state->cmd p50={r['state_to_cmd_ms_p50']} "
            f"p99={r['state_to_cmd_ms_p99']} ms  misses={r['deadline_misses']}  controller tick "
            f"p50={tick.get('p50')} p99={tick.get('p99')} ms\n    cpu ms/tick: {cpu}")


def _short_paper_s1() -> str:
    import tempfile

    text = (Path(__file__).resolve().parent.parent / "deploy/scenarios/paper-s1.toml").read_text()
    scenario = str(Path(tempfile.mkdtemp(prefix="flexform-bench-")) / "paper-s1-short.toml")
    Path(scenario).write_text(text.replace("t_max = 45.0", "t_max = 3.0"))
    return scenario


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


def cpu_model() -> str | None:
    """/proc/cpuinfo's model name (platform.processor() is empty on Linux)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


def machine(load_at_start: list[float] | None) -> dict:
    import os

    return {"date": time.strftime("%Y-%m-%d"), "python": platform.python_version(),
            "machine": platform.machine(), "cpus": os.cpu_count(), "processor": cpu_model(),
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
    elif args.what == "secure":
        records = secure_records(quick=args.quick)
    elif args.what == "scale":
        records = scale_records(quick=args.quick)
    else:  # pragma: no cover - argparse restricts the choices
        raise SystemExit(2)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        m = machine(load_at_start)
        Path(args.json).write_text(json.dumps([{**r, "machine": m} for r in records], indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


# --- cvxpy-param's Clarabel tolerances (python -m tools.bench tolerances) -----------------

TOL_SCENES = (("paper-s1", None), ("paper-s2", None), ("hexagon-gap", None), ("octagon-4", None),
              ("turn-scale", None), ("paper-s2", "paper"))
TOL_GRID = ((1e-8, 1e-8), (1e-9, 1e-9), (1e-10, 1e-10), (1e-11, 1e-10), (1e-12, 1e-10), (1e-13, 1e-12),
            (1e-14, 1e-12), (1e-15, 1e-13))  # (duality gap abs = rel, feasibility)


def qp_instances(name: str, form: str | None):
    """Every tick's QP of a DAQP run (u_f, A, b, c_x, c_y) and the controller that built the rows."""
    from services.controller.core import Controller
    from tools.sim import true_obstacles

    sc = load_scenario(name)
    tr = run_sim(sc, backend="daqp", form=form).trajectory
    ctrl = Controller(sc, backend="daqp", form=form)
    out = []
    for k in range(len(tr["t"])):
        A, b, _, _, (c_x, c_y) = ctrl.rows.build(tr["P"][k], tr["Pdot"][k], true_obstacles(sc, tr["t"][k]))
        out.append((tr["U_f"][k].ravel().copy(), A.copy(), b.copy(), c_x.copy(), c_y.copy()))
    return sc, ctrl, out


def random_qp_instances(form: str, n: int = 400, seed: int = 7):
    """Random states of paper-s2 (most need the relaxed problem), as tests/unit/test_qp_backends.py."""
    from services.controller.cbf_rows import Obstacles
    from services.controller.core import Controller

    sc = load_scenario("paper-s2")
    ctrl = Controller(sc, backend="daqp", form=form)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        g = rng.uniform(2, 12, 2)
        P, Pdot = g[:, None] + rng.normal(0, 1.2, (2, sc.n)), rng.normal(0, 1.5, (2, sc.n))
        U_f = rng.normal(0, 6, (2, sc.n))
        obs = Obstacles(g[:, None] + rng.normal(0, 2.0, (2, 3)), rng.normal(0, 0.5, (2, 3)), np.full(3, 0.6))
        A, b, _, _, (c_x, c_y) = ctrl.rows.build(P, Pdot, obs)
        out.append((U_f.ravel().copy(), A.copy(), b.copy(), c_x.copy(), c_y.copy()))
    return sc, ctrl, out


def tolerance_run(sc, ctrl, instances, settings: dict) -> dict:
    """cvxpy-param's persistent solvers with `settings` (hard and relaxed alike) against DAQP
    on the same QPs; the relaxed problem where DAQP finds the hard one infeasible. The
    solver's own answer is taken (no AlmostSolved re-solve), so its failures show."""
    from services.controller.qp import DaqpQP
    from services.controller.qp_param import CvxpyParamQP

    new = CvxpyParamQP(ctrl.rows.M, ctrl.alpha, sc.cbf.slack_weight, hard_settings=settings,
                       soft_settings=settings)
    ref = DaqpQP(ctrl.rows.M, ctrl.alpha, sc.cbf.slack_weight)
    model = new.compiled.model
    out = {kind: {"du": [], "iters": [], "ms": []} for kind in ("hard", "slack")}
    statuses: dict[str, int] = {}
    for u_f, A, b, c_x, c_y in instances:
        n = len(u_f) // 2
        rd = ref.solve(u_f, A, b, c_x, c_y)
        for kind, s in (("hard", new.hard), ("slack", new.soft)):
            if kind == "slack":
                if rd.ok:
                    break
                rd = ref.solve_slack(u_f, A, b, c_x, c_y)
            t0 = time.perf_counter()
            for par, val in zip(new._tick_params, (u_f[:n], u_f[n:], c_x, c_y, b), strict=True):
                s.p[s.c.slices[par.id]] = val
            status, x = s.solve()
            out[kind]["ms"].append((time.perf_counter() - t0) * 1e3)
            out[kind]["iters"].append(s.iterations)
            if status != "optimal":
                statuses[f"{kind}:{status}"] = statuses.get(f"{kind}:{status}", 0) + 1
            if (x is not None) != rd.ok and not (kind == "hard" and status == "infeasible"):
                statuses[f"{kind}:disagrees"] = statuses.get(f"{kind}:disagrees", 0) + 1
            if x is not None and rd.ok:
                idx = s.c.var_index
                u = np.clip(np.concatenate((x[idx[model.ux.id]], x[idx[model.uy.id]])), -ref.box, ref.box)
                out[kind]["du"].append(float(np.max(np.abs(u - rd.u))))
    rec: dict = {"qps": len(out["hard"]["iters"]), "slack_qps": len(out["slack"]["iters"])}
    for kind, o in out.items():
        rec[f"{kind}_du_max"] = max(o["du"], default=None)
        rec[f"{kind}_iters_mean"] = round(float(np.mean(o["iters"])), 2) if o["iters"] else None
        rec[f"{kind}_iters_max"] = max(o["iters"], default=None)
        rec[f"{kind}_ms_p50"] = round(float(np.median(o["ms"])), 4) if o["ms"] else None
    rec["statuses"] = statuses
    return rec


def tolerance_records(equilibrate=(False,)) -> list[dict]:
    from services.controller.qp_param import HARD_SETTINGS

    sets = [(f"{n}/{f or 'sound'}", *qp_instances(n, f)) for n, f in TOL_SCENES]
    sets += [(f"random-{f}", *random_qp_instances(f)) for f in ("sound", "paper")]
    records = []
    for name, sc, ctrl, inst in sets:
        for eq in equilibrate:
            for gap, feas in TOL_GRID:
                st = {**HARD_SETTINGS, "tol_gap_abs": gap, "tol_gap_rel": gap, "tol_feas": feas,
                      "equilibrate_enable": eq}
                r = {"set": name, "gap": gap, "feas": feas, "equilibrate": eq,
                     **tolerance_run(sc, ctrl, inst, st)}
                records.append(r)
                print(json.dumps(r), flush=True)
    return records


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m tools.bench", description="cvxpy-param's tolerance sweep")
    ap.add_argument("what", choices=("tolerances",))
    ap.add_argument("--json", metavar="FILE")
    ap.add_argument("--equilibrate", action="store_true", help="also with Clarabel's equilibration on")
    a = ap.parse_args()
    m = machine(load_average())
    recs = tolerance_records((False, True) if a.equilibrate else (False,))
    if a.json:
        Path(a.json).write_text(json.dumps({"machine": m, "records": recs}, indent=1) + "\n")

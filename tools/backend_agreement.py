"""How closely the two QP backends (CVXPY/Clarabel and DAQP) agree, per scene.

    python -m tools.backend_agreement hexagon-gap octagon-4 [--json FILE] [--t-max S]

For each scene it runs `tools.sim.run_sim` with backend cvxpy and with daqp
(same seed) and reports

1. free run, per tick: max |U_cvxpy - U_daqp| over the run and the first
   tick/time it exceeds 1e-5 and 1e-3 (the two runs see different states once
   they have drifted apart, so this mixes solver disagreement with the
   closed loop's sensitivity);
2. free run: the trajectory divergence max_t max_i ||p_i,cvxpy - p_i,daqp||;
3. lockstep, on the SAME states: the cvxpy run's states (P, Pdot, and the
   obstacles at the recorded time, checked against the recorded centres Q) go
   tick by tick through a fresh daqp Controller, whose inputs are compared with
   the recorded cvxpy U. This is the solvers' own disagreement; ticks on which
   either backend needed the slack re-solve (or braked) are counted apart,
   because the relaxed QP is a different problem with its own tolerances;
4. where the free runs part: the worst input difference over the ticks before it
   first exceeds 1e-5, and its tick-to-tick ratio (about -1.5 to -3.3, sign
   alternating: a period-2 mode of the closed loop while a row is held at its
   boundary, which grows any difference, however small, into a different run).

Differences are in m/s^2 (inputs, max over robots and axes) and m (positions,
Euclidean per robot). The table goes to stdout; --json writes every figure.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from common.scenario import Scenario, load_scenario
from services.controller.core import Controller
from tools.bench import cpu_model
from tools.sim import run_sim, true_obstacles

THRESHOLDS = (1e-6, 1e-5, 1e-3)


def _first(mask: np.ndarray, t: np.ndarray) -> dict | None:
    idx = np.flatnonzero(mask)
    return None if idx.size == 0 else {"tick": int(idx[0]), "t": round(float(t[idx[0]]), 4)}


def lockstep(sc, traj: dict[str, np.ndarray], backend: str = "daqp") -> dict[str, np.ndarray]:
    """Replay a run's states through a fresh `backend` Controller, tick by tick, in order.

    Returns U (T x 2 x N), the fallback flags and the infeasible flags of the replay.
    The obstacles are the scenario's true states at the recorded time (what run_sim
    gave the controller); their centres are checked against the recorded Q.
    """
    ctrl = Controller(sc, backend=backend)
    T = len(traj["t"])
    U = np.empty_like(traj["U"])
    fallback = np.zeros(T, bool)
    infeasible = np.zeros(T, bool)
    for k in range(T):
        t = float(traj["t"][k])
        obs = true_obstacles(sc, t)
        if obs.m and not np.array_equal(obs.p, traj["Q"][k]):
            raise RuntimeError(f"{sc.name}: obstacle centres at t={t} differ from the recorded Q")
        U[k], d = ctrl.step(traj["P"][k], traj["Pdot"][k], obs, t)
        fallback[k], infeasible[k] = bool(d.fallback), d.infeasible
    return {"U": U, "fallback": fallback, "infeasible": infeasible}


def _umax(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per tick: max over robots and axes of |a - b| (T x 2 x N -> T)."""
    return np.max(np.abs(a - b), axis=(1, 2))


def onset(dU: np.ndarray, t: np.ndarray, threshold: float = 1e-5, before: int = 6) -> dict | None:
    """How the free runs part: the worst robot/axis's U difference over the `before` ticks up
    to the first tick above `threshold`, and the median tick-to-tick ratio. A ratio near -1.5
    to -3.3 (sign alternating, growing) is a period-2 (flip) mode of the closed loop, which
    amplifies any difference, however small; a solver disagreement would show as one jump."""
    du = np.max(np.abs(dU), axis=(1, 2))
    idx = np.flatnonzero(du > threshold)
    if idx.size == 0:
        return None
    k = int(idx[0])
    k0 = max(k - before, 0)
    w = np.abs(dU[k0:k + 1]).max(axis=0)
    ax, i = np.unravel_index(int(np.argmax(w)), w.shape)
    seq = dU[k0:k + 1, ax, i]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratios = seq[1:] / seq[:-1]
    ratios = ratios[np.isfinite(ratios)]
    return {"tick": k, "t": round(float(t[k]), 4), "robot": int(i), "axis": "xy"[ax],
            "du": [float(x) for x in seq], "median_ratio": float(np.median(ratios)) if ratios.size else None}


def agreement(scene: str | Scenario, t_max: float | None = None, seed: int | None = None) -> dict:
    """All the figures for one scene (a name, a path or a Scenario)."""
    sc = scene if isinstance(scene, Scenario) else load_scenario(scene)
    if t_max is not None:
        sc = sc.replace(t_max=t_max)
    runs = {backend: run_sim(sc, backend=backend, seed=seed) for backend in ("cvxpy", "daqp")}
    c, d = runs["cvxpy"].trajectory, runs["daqp"].trajectory
    t = c["t"]
    du = _umax(c["U"], d["U"])
    dp = np.max(np.hypot(*(c["P"] - d["P"]).transpose(1, 0, 2)), axis=1)  # T: worst robot
    # lockstep: the cvxpy states through a fresh daqp controller
    ls = lockstep(sc, c, "daqp")
    dl = _umax(c["U"], ls["U"])
    special = (c["fallback"] > 0) | ls["fallback"]  # slack or brake on either side
    plain = ~special
    active = c["n_active"] > 0

    def stats(x: np.ndarray) -> dict:
        if x.size == 0:
            return {"max": None, "p99": None, "p50": None}
        return {"max": float(np.max(x)), "p99": float(np.percentile(x, 99)), "p50": float(np.median(x))}

    cs, ds = runs["cvxpy"].summary, runs["daqp"].summary
    return {
        "scenario": sc.name, "n_robots": sc.n, "dt": sc.dt, "ticks": len(t), "seed": cs["seed"],
        "ticks_with_active_rows": int(np.count_nonzero(active)),
        "free": {
            "du": stats(du),
            "first_du_above": {f"{th:g}": _first(du > th, t) for th in THRESHOLDS},
            "dp_max": float(np.max(dp)),
            "dp_final": float(dp[-1]),
            "dp_first_above_1mm": _first(dp > 1e-3, t),
            "onset": onset(c["U"] - d["U"], t),
            "reached": {"cvxpy": cs["reached"], "daqp": ds["reached"]},
            "t_reached": {"cvxpy": cs["t_reached"], "daqp": ds["t_reached"]},
            "infeasible": {"cvxpy": cs["controller"]["infeasible"], "daqp": ds["controller"]["infeasible"]},
            "violations": {"cvxpy": sum(cs["violations"].values()), "daqp": sum(ds["violations"].values())},
            "contacts": {"cvxpy": sum(cs["contacts"].values()), "daqp": sum(ds["contacts"].values())},
        },
        "lockstep": {
            "du_plain": stats(dl[plain]),  # both backends solved the hard QP
            "du_plain_active": stats(dl[plain & active]),
            "du_special": stats(dl[special]),  # slack or brake on either side
            "ticks_special": int(np.count_nonzero(special)),
            "infeasible_mismatch": int(np.count_nonzero((c["infeasible"] > 0) != ls["infeasible"])),
            "ticks_du_above": {f"{th:g}": int(np.count_nonzero(dl[plain] > th)) for th in THRESHOLDS},
            "first_du_above": {f"{th:g}": _first(plain & (dl > th), t) for th in THRESHOLDS},
            "worst_tick": int(np.argmax(np.where(plain, dl, -1.0))) if plain.any() else None,
        },
        "tick_ms_p50": {"cvxpy": cs["controller"]["tick_ms"]["p50"], "daqp": ds["controller"]["tick_ms"]["p50"]},
    }


def _e(x: float | None) -> str:
    return "-" if x is None else f"{x:.1e}"


def _ft(f: dict | None) -> str:
    return "never" if f is None else f"{f['t']:.2f} s"


def table(records: list[dict]) -> str:
    head = ("scene", "N", "ticks", "active", "free max|dU|", "free >1e-5", "free >1e-3", "max|dP| [m]",
            "lock max|dU|", "lock p99", "lock >1e-6", "lock >1e-5", "slack ticks", "slack max|dU|",
            "infeas. c/d")
    rows = [head]
    for r in records:
        f, lk = r["free"], r["lockstep"]
        rows.append((r["scenario"], str(r["n_robots"]), str(r["ticks"]), str(r["ticks_with_active_rows"]),
                     _e(f["du"]["max"]), _ft(f["first_du_above"]["1e-05"]), _ft(f["first_du_above"]["0.001"]),
                     f"{f['dp_max']:.2e}", _e(lk["du_plain"]["max"]), _e(lk["du_plain"]["p99"]),
                     str(lk["ticks_du_above"]["1e-06"]), str(lk["ticks_du_above"]["1e-05"]),
                     str(lk["ticks_special"]), _e(lk["du_special"]["max"]),
                     f"{f['infeasible']['cvxpy']}/{f['infeasible']['daqp']}"))
    w = [max(len(row[i]) for row in rows) for i in range(len(head))]
    lines = ["  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(row)) for row in rows]
    lines.insert(1, "  ".join("-" * x for x in w))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.backend_agreement", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenes", nargs="+", metavar="SCENE", help="scenario names (deploy/scenarios) or paths")
    ap.add_argument("--json", metavar="FILE", help="also write every figure as JSON")
    ap.add_argument("--t-max", type=float, help="shorten every run to this many seconds")
    ap.add_argument("--seed", type=int, help="noise seed (default: each scenario's)")
    args = ap.parse_args(argv)
    records = []
    for name in args.scenes:
        r = agreement(name, t_max=args.t_max, seed=args.seed)
        records.append(r)
        lk = r["lockstep"]
        print(f"{r['scenario']}: lockstep max|dU| {_e(lk['du_plain']['max'])} (worst tick {lk['worst_tick']}), "
              f"free max|dP| {r['free']['dp_max']:.2e} m", file=sys.stderr, flush=True)
    print(table(records))
    for r in records:
        o = r["free"]["onset"]
        if o is not None:
            print(f"{r['scenario']}: free runs part at t = {o['t']:.2f} s (robot {o['robot']} {o['axis']}): "
                  f"dU {' '.join(f'{x:+.1e}' for x in o['du'])}, median ratio {o['median_ratio']:+.2f} per tick")
    print("free: cvxpy and daqp each in closed loop; lock: the cvxpy run's states through daqp "
          "(hard-QP ticks; slack ticks apart). dU in m/s^2.")
    if args.json:
        from importlib.metadata import version

        meta = {"date": time.strftime("%Y-%m-%d"), "cpu": cpu_model() or "unknown", "python": platform.python_version(),
                **{pkg: version(pkg) for pkg in ("cvxpy", "clarabel", "daqp")},
                "command": "python -m tools.backend_agreement " + " ".join(argv if argv is not None else sys.argv[1:])}
        Path(args.json).write_text(json.dumps({"meta": meta, "scenes": records}, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

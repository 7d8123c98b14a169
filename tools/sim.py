"""`flexform sim`: the paper's own setting in one process.

Ideal double integrators with an exact zero-order-hold update, true obstacle
states, no physics, no Zenoh. Writes summary.json and trajectory.npz.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.metrics import RunMetrics, tick_stats
from common.scenario import Scenario
from common.scene_check import target_problems
from common.verdict import HoldRule, why_not_reached
from deploy.run_summary import SCHEMA_VERSION
from services.controller.cbf_rows import KINDS, Obstacles
from services.controller.core import Controller

FALLBACK_CODE = {"": 0, "slack": 1, "brake": 2}
OBSTACLE_KINDS = ("agent_obstacle", "virtual_obstacle")


def true_obstacles(sc: Scenario, t: float) -> Obstacles:
    if not sc.obstacles:
        return Obstacles.empty()
    states = [o.state(t) for o in sc.obstacles]
    return Obstacles(np.array([s[0] for s in states]).T, np.array([s[1] for s in states]).T,
                     np.array([o.radius for o in sc.obstacles]))


@dataclass
class SimResult:
    summary: dict
    trajectory: dict[str, np.ndarray]


class Progress:
    """A one-line progress bar on stderr (quiet when stderr is not a terminal)."""

    def __init__(self, total: int, label: str, enabled: bool = True):
        self.total, self.label = total, label
        self.enabled = enabled and sys.stderr.isatty()
        self.last = -1

    def update(self, k: int, extra: str = "") -> None:
        if not self.enabled:
            return
        pct = int(100 * k / max(self.total, 1))
        if pct != self.last:
            self.last = pct
            bar = "#" * (pct // 4) + "." * (25 - pct // 4)
            sys.stderr.write(f"\r{self.label} [{bar}] {pct:3d}% {extra}")
            sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def run_sim(sc: Scenario, *, backend: str = "cvxpy-param", form: str | None = None, cbf: bool = True,
            seed: int | None = None, progress: bool = False, hold_s: float | None = None,
            prune: bool | None = None) -> SimResult:
    """Run sc to t_max, or (hold_s given) until the target has been reached and held hold_s,
    the rule that ends a stack's run (common.verdict.HoldRule). prune: the controller's
    (services/controller/prune.py; None: by the row count)."""
    seed = sc.seed if seed is None else seed
    hold = None if hold_s is None else HoldRule(hold_s)
    ctrl = Controller(sc, backend=backend, form=form, cbf_enabled=cbf, prune=prune)
    rng = np.random.default_rng(seed)
    n, dt = sc.n, sc.dt
    steps = int(round(sc.t_max / dt))
    P = sc.start.astype(float).copy()
    Pdot = np.zeros_like(P)
    metrics = RunMetrics(sc)
    rec = {k: [] for k in ("t", "P", "Pdot", "U", "U_f", "gamma", "e_s", "e_theta", "e_g", "slack",
                           "solve_ms", "tick_ms", "fallback", "infeasible", "n_active", "obstacle_active", "Q", "reached")}
    rec.update({f"min_h_{k}": [] for k in KINDS})
    noise_amp = sc.noise * sc.alpha  # per robot, uniform per axis
    bar = Progress(steps, f"sim {sc.name}", progress)
    wall0 = time.perf_counter()
    diag = None
    end_why = "t_max"
    for k in range(steps + 1):
        t = k * dt
        obs = true_obstacles(sc, t)
        U, diag = ctrl.step(P, Pdot, obs, t)
        for key, val in (("t", t), ("P", P.copy()), ("Pdot", Pdot.copy()), ("U", U), ("U_f", diag.U_f),
                         ("gamma", diag.gamma), ("e_s", diag.e_s), ("e_theta", diag.e_theta),
                         ("e_g", diag.e_g), ("slack", diag.slack), ("solve_ms", diag.solve_ms),
                         ("tick_ms", diag.tick_ms), ("fallback", FALLBACK_CODE[diag.fallback]),
                         ("infeasible", diag.infeasible), ("n_active", len(diag.active)),
                         ("obstacle_active", any(a[0] in OBSTACLE_KINDS for a in diag.active)),
                         ("Q", obs.p), ("reached", diag.reached)):
            rec[key].append(val)
        for kind in KINDS:
            rec[f"min_h_{kind}"].append(diag.min_h[kind])
        if hold is not None and hold.take(t, diag.reached):
            end_why = "held"
            break
        if k == steps:
            break
        if noise_amp.any():
            U = U + rng.uniform(-1.0, 1.0, size=U.shape) * noise_amp[None, :]
        P = P + Pdot * dt + 0.5 * U * dt * dt  # exact ZOH for the double integrator (eq 1)
        Pdot = Pdot + U * dt
        if k % 50 == 0:
            bar.update(k, f"t={t:5.1f}s gamma={diag.gamma:.2e}")
    bar.update(steps)
    bar.close()
    wall = time.perf_counter() - wall0
    traj = {k: np.asarray(v) for k, v in rec.items()}
    # the books over the whole run at once: the same figures as tick by tick, for a fraction
    # of the time (common.metrics.RunMetrics.update_many)
    radii = np.array([o.radius for o in sc.obstacles], float)
    metrics.update_many(traj["t"], traj["P"], traj["Q"].reshape(len(traj["t"]), 2, len(radii)), radii,
                        traj["reached"])
    st = ctrl.stats
    target = target_problems(sc)
    summary = {
        "schema_version": SCHEMA_VERSION,
        "scenario": sc.name,
        "mode": "sim",
        "n_robots": n,
        "form": ctrl.form if cbf else "none",
        "cbf": cbf,
        "backend": backend,
        "seed": seed,
        "dt": dt,
        "t_max": sc.t_max,
        "end_t": round(float(traj["t"][-1]), 6),
        "end_why": end_why,
        "reached": metrics.t_reached is not None,
        "t_reached": None if metrics.t_reached is None else round(metrics.t_reached, 4),
        "target_feasible": not target,
        "target_problems": target,
        "final": {"gamma": diag.gamma, "e_s": diag.e_s, "e_theta": diag.e_theta,
                  "e_g": round(diag.e_g_norm, 6)},
        **metrics.safety(),
        "controller": {"ticks": st["ticks"], "tick_ms": tick_stats(traj["tick_ms"]),
                       "infeasible": st["infeasible"], "fallbacks": st["fallbacks"],
                       "brakes": st["brakes"], "pruning": ctrl.pruning()},
        "wall_s": round(wall, 3),
    }
    return SimResult(summary, traj)


def write_outputs(res: SimResult, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(res.summary, indent=2) + "\n")
    np.savez_compressed(out / "trajectory.npz", **res.trajectory)


def result_table(s: dict) -> str:
    md, v, c, ctl = s["min_dist"], s["violations"], s["contacts"], s["controller"]

    def f(x, p=3):
        return "-" if x is None else f"{x:.{p}f}"

    rows = [
        ("scenario", f"{s['scenario']}  form={s['form']}  backend={s['backend']}  seed={s['seed']}"),
        ("reached", f"{s['reached']}  t_reached={f(s['t_reached'], 2)} s{why_not_reached(s)}"),
        ("final", f"gamma={s['final']['gamma']:.2e}  e_s={s['final']['e_s']:+.2e}  "
                  f"e_theta={s['final']['e_theta']:+.2e}  |e_g|={s['final']['e_g']:.3f} m"),
        ("min dist [m]", f"agent-agent {f(md['agent_agent'])}  agent-obst {f(md['agent_obstacle'])}  "
                         f"virtual-obst {f(md['virtual_obstacle'])}  polygon-obst {f(md['polygon_obstacle'])}"),
        ("max pair [m]", f(s["max_pair_dist"])),
        ("violations", "  ".join(f"{k}={n}" for k, n in v.items())),
        ("contacts", "  ".join(f"{k}={n}" for k, n in c.items())),
        ("controller", f"ticks={ctl['ticks']}  tick p50={f(ctl['tick_ms']['p50'])} ms  "
                       f"p99={f(ctl['tick_ms']['p99'])} ms  infeasible={ctl['infeasible']}  "
                       f"fallbacks={ctl['fallbacks']}"),
        ("wall", f"{s['wall_s']:.1f} s"),
    ]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {val}" for k, val in rows)

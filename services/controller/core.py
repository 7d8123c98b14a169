"""The controller core: nominal U_f, CBF rows, QP, fallbacks. No I/O, no clock.

    ctrl = Controller(scenario)
    U, diag = ctrl.step(P, Pdot, obstacles, t)

U is always finite and inside the box |U_i| <= alpha_i. If the hard QP is
infeasible it is re-solved with slack on the CBF rows; if that fails too, or
anything is non-finite, every robot brakes at its limit (never zero: for a
double integrator zero acceleration is a coast).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from common.braking import brake
from common.formation import NominalController
from common.messages import ControllerStatus
from common.object_model import virtual_weights
from common.scenario import Scenario
from services.controller.backends import make_backend
from services.controller.cbf_rows import KINDS, Obstacles, RowBuilder
from services.controller.detour import Detour
from services.controller.prune import PrunedQP

# reached (summary.json): gamma (eq 3) < 1e-3, |e_g| < 0.05 m, |e_s| < 0.01, |e_theta| < 0.01 rad
REACHED = {"gamma": 1e-3, "e_g": 0.05, "e_s": 0.01, "e_theta": 0.01}


@dataclass
class Diagnostics:
    gamma: float
    e_s: float
    e_theta: float
    e_g: np.ndarray
    min_h: dict[str, float]
    active: list[tuple[str, int, int]]
    slack: float  # largest CBF slack used this tick (0 when the hard QP was feasible)
    solve_ms: float
    tick_ms: float
    backend: str
    fallback: str  # "" | "slack" | "brake"
    infeasible: bool  # the hard QP had no solution this tick
    U_f: np.ndarray = field(repr=False, default=None)

    @property
    def e_g_norm(self) -> float:
        return float(np.hypot(*self.e_g))

    @property
    def reached(self) -> bool:
        return (self.gamma < REACHED["gamma"] and self.e_g_norm < REACHED["e_g"]
                and abs(self.e_s) < REACHED["e_s"] and abs(self.e_theta) < REACHED["e_theta"])


class Controller:
    """Formation controller + CBF safety filter for one scenario."""

    def __init__(self, scenario: Scenario, *, backend: str = "cvxpy-param", form: str | None = None,
                 cbf_enabled: bool | None = None, obstacle_slots: int | None = None,
                 prune: bool | None = None):
        cbf = scenario.cbf
        if form is not None:
            if form not in ("paper", "sound"):
                raise ValueError(f"unknown CBF form {form!r}; expected paper or sound")
            cbf = cbf.__class__(**{**cbf.__dict__, "form": form})
        if cbf_enabled is not None:
            cbf = cbf.__class__(**{**cbf.__dict__, "enabled": cbf_enabled})
        self.cbf = cbf
        self.scenario = scenario
        self.alpha = np.asarray(scenario.alpha, float)
        self.dt = scenario.dt
        self.n = scenario.n
        self.nominal = NominalController(scenario.gains, scenario.P_d, scenario.s_d, scenario.theta_d)
        if obstacle_slots is None:
            # one slot at least, so an obstacle that appears mid-run (tracker) is never ignored
            obstacle_slots = max(cbf.max_obstacles, len(scenario.obstacles), 1)
        virtual = virtual_weights(scenario.start, scenario.sheet.outline_array, cbf.virtual_agents)
        self.rows = RowBuilder(cbf, self.alpha, scenario.d_r, obstacle_slots, virtual, scenario.dt)
        self.backend_name = backend
        # prune: only the rows that can bind each tick go to the QP (prune.py; None: above
        # PRUNE_ABOVE_ROWS rows, N >= ~15)
        self.qp = make_backend(backend, self.rows.M, self.alpha, cbf.slack_weight, prune)
        self.box = np.concatenate((self.alpha, self.alpha))
        self._neg_box = -self.box
        present = [(k, sl.start) for k, sl in self.rows.slices.items() if sl.stop > sl.start]
        self._kinds_present = [k for k, _ in present]
        self._kind_starts = np.array([st for _, st in present], dtype=np.intp)
        self.stats = {"ticks": 0, "infeasible": 0, "fallbacks": 0, "brakes": 0}
        self._pinned = False  # the QP's bounds pin an uncontrolled robot's input
        pl = scenario.planner
        self.detour = Detour(pl.clearance, pl.replan_s) if pl.detour else None

    def _pin_bounds(self, pinned: np.ndarray | None, U_pin: np.ndarray | None) -> None:
        """The QP's variable bounds: the box, with each pinned robot's input fixed at U_pin."""
        if pinned is None:
            if self._pinned:
                self.qp.set_bounds(None, None)
                self._pinned = False
            return
        lo, hi = self._neg_box.copy(), self.box.copy()
        idx = np.flatnonzero(pinned)
        for axis in (0, 1):
            lo[axis * self.n + idx] = hi[axis * self.n + idx] = U_pin[axis, idx]
        self.qp.set_bounds(lo, hi)
        self._pinned = True

    def pruning(self) -> dict | None:
        """What pruning did so far (prune.py: rows per solve, row sets built), None if off."""
        if not isinstance(self.qp, PrunedQP):
            return None
        st = self.qp.stats
        n = max(st["solves"], 1)
        return {"rows": self.rows.R, "rows_needed_mean": round(st["rows_needed"] / n, 1),
                "rows_solved_mean": round(st["rows_solved"] / n, 1), "sets_built": st["sets_built"]}

    @property
    def form(self) -> str:
        return self.cbf.form

    def set_target(self, P_d: np.ndarray, s_d: float, theta_d: float) -> None:
        P_d = np.asarray(P_d, float)
        if P_d.shape != (2, self.n):
            raise ValueError(f"target P_d must be 2x{self.n}, got {P_d.shape}")
        self.nominal.set_target(P_d, s_d, theta_d)

    def step(self, P: np.ndarray, Pdot: np.ndarray, obstacles: Obstacles | None = None,
             t: float = 0.0, uncontrolled: np.ndarray | None = None,
             uncertainty: np.ndarray | None = None) -> tuple[np.ndarray, Diagnostics]:
        """One control tick: U_f from the formation errors, then the safety filter.

        uncontrolled (N bools): robots whose commands are not being applied (no driver, a
        frozen one, a broken command path); the filter plans around them (see filter).
        uncertainty (N, m): how far each robot may be from its given (predicted) state.
        """
        t0 = time.perf_counter()
        U_f, err = self.nominal(P, Pdot)
        if self.detour is not None and obstacles is not None and obstacles.m and np.isfinite(P).all():
            # the centroid term -k1g (g - g_w) in place of -k1g (g - g_d) (detour.py)
            g_d = self.nominal.g_d
            g_w = self.detour.goal(t, P, g_d, *self.rows.planning_discs(obstacles))
            U_f = U_f + (self.nominal.gains.k1g * (g_w - g_d))[:, None]
        U, diag = self.filter(P, Pdot, U_f, obstacles, uncontrolled, uncertainty)
        diag.gamma, diag.e_s, diag.e_theta, diag.e_g = err.gamma, err.e_s, err.e_theta, err.e_g
        diag.tick_ms = (time.perf_counter() - t0) * 1e3
        return U, diag

    def filter(self, P: np.ndarray, Pdot: np.ndarray, U_f: np.ndarray,
               obstacles: Obstacles | None = None, uncontrolled: np.ndarray | None = None,
               uncertainty: np.ndarray | None = None) -> tuple[np.ndarray, Diagnostics]:
        """The CBF-QP (35) around any nominal input U_f (2xN); always finite, inside the box.

        An uncontrolled robot does what its own watchdog does, brake at its limit (brake()):
        its input is that, not a decision variable, and every row with it puts the whole
        avoidance on the robots that are controlled (their share of the braking authority
        only). Its column of the returned U is that braking, what it will do.
        """
        t0 = time.perf_counter()
        pinned = None
        if uncontrolled is not None and np.any(uncontrolled):
            pinned = np.asarray(uncontrolled, bool)
            U_pin = brake(Pdot, self.alpha, self.dt) if np.isfinite(Pdot).all() else np.zeros_like(Pdot)
            U_f = np.where(pinned[None, :], U_pin, U_f)
        obstacles = obstacles if obstacles is not None else Obstacles.empty()
        self.stats["ticks"] += 1
        u_f = np.ascontiguousarray(U_f).ravel()  # [U_x; U_y]
        fallback, infeasible, slack, solve_ms = "", False, 0.0, 0.0
        min_h = dict.fromkeys(KINDS, float("inf"))
        active: list[tuple[str, int, int]] = []
        if not np.isfinite(u_f).all():  # a non-finite P or Pdot makes U_f non-finite too
            u, fallback = None, "brake"
        elif not self.cbf.enabled:
            u = np.minimum(np.maximum(u_f, self._neg_box), self.box)  # the box alone: the clipped U_f
        else:
            dense = not isinstance(self.qp, PrunedQP)  # pruned: only the kept rows of A are made
            if pinned is None and uncertainty is None:
                A, b, h, _, (c_x, c_y) = self.rows.build(P, Pdot, obstacles, dense=dense)
            else:
                A, b, h, _, (c_x, c_y) = self.rows.build(P, Pdot, obstacles, pinned, uncertainty, dense=dense)
            mins = np.minimum.reduceat(h, self._kind_starts).tolist()
            min_h.update(zip(self._kinds_present, mins, strict=True))
            self._pin_bounds(pinned, U_pin if pinned is not None else None)
            res = self.qp.solve(u_f, A, b, c_x, c_y)
            solve_ms = res.solve_ms
            u = res.u if res.ok else None
            if not res.ok:
                infeasible = True
                self.stats["infeasible"] += 1
                res = self.qp.solve_slack(u_f, A, b, c_x, c_y)
                solve_ms += res.solve_ms
                if res.ok:
                    u, fallback = res.u, "slack"
                    slack = float(np.max(res.slack, initial=0.0))
                else:
                    u, fallback = None, "brake"
            if u is not None and np.isfinite(u).all():
                Au = A @ u if A is not None else self.rows.times(c_x, c_y, u)
                act = (Au >= b - 1e-6 * (1.0 + np.abs(b))).nonzero()[0]  # np.flatnonzero: +0.7 us
                active = [self.rows.labels[i] for i in act.tolist()]
            else:
                u = None  # non-finite: brake (so from here u is finite or None, checked once)
        if u is None:
            U, fallback = brake(Pdot, self.alpha, self.dt), "brake"
        else:
            u = np.minimum(np.maximum(u, self._neg_box), self.box)  # tolerances never leave the box
            U = u.reshape(2, self.n)
            if pinned is not None:
                U = np.where(pinned[None, :], U_pin, U)
        if fallback:
            self.stats["fallbacks"] += 1
        if fallback == "brake":
            self.stats["brakes"] += 1
        nan = float("nan")
        diag = Diagnostics(gamma=nan, e_s=nan, e_theta=nan, e_g=np.full(2, nan),
                           min_h=min_h, active=active, slack=slack, solve_ms=solve_ms,
                           tick_ms=(time.perf_counter() - t0) * 1e3, backend=self.backend_name,
                           fallback=fallback, infeasible=infeasible, U_f=U_f)
        return U, diag


def status_message(d: Diagnostics, tick: int, t: float, tick_ms: float, mode: str,
                   uncontrolled: list) -> ControllerStatus:
    """controller/status of one tick from its diagnostics (a row kind without a row: no min_h key)."""
    return ControllerStatus(
        tick=tick, t=t, gamma=d.gamma, e_s=d.e_s, e_theta=d.e_theta, e_g=d.e_g.tolist(), e_g_norm=d.e_g_norm,
        min_h={k: v for k, v in d.min_h.items() if math.isfinite(v)}, qp_ms=d.solve_ms, tick_ms=tick_ms,
        slack=d.slack, fallback=d.fallback, infeasible=d.infeasible, active=[list(a) for a in d.active[:64]],
        reached=d.reached, mode=mode, uncontrolled=uncontrolled)

"""The QP (35): min sum ||U_i - U_fi||^2  s.t.  A u <= b,  |u| <= alpha.

Three backends solve the same rows:
- `CvxpyQP` ("cvxpy"): built once per scenario; every per-tick quantity is a
  cp.Parameter (DPP, compiled once). Only the per-row 2-vectors (c_x, c_y) are
  parameters; the constant sparse body map M selects the inputs, so
  A u = c_x * (M u_x) + c_y * (M u_y) and the parameter map stays O(R), not O(R N).
  Solved by `prob.solve` with Clarabel, a new solver each tick.
- "cvxpy-param" (qp_param.py): the same two problems, compiled once; per tick only
  CVXPY's compiled parameter map and one persistent Clarabel solver per problem.
- `DaqpQP` ("daqp"): the dense matrices handed straight to DAQP's active-set solver.

Variables are ordered u = [U_x (N); U_y (N)]. Their bounds are the box |u| <= alpha
unless `set_bounds` narrows them (a robot whose input is known, not chosen, is pinned
there: lo = hi = its input). Each backend also has a relaxed
problem with a nonnegative slack on every CBF row (box rows stay hard):
min ||u - u_f||^2 + w (||s||^2 + 1^T s)  s.t.  A u <= b + s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

INF = 1e30


@dataclass
class QPResult:
    ok: bool
    u: np.ndarray | None  # (2N,)
    status: str
    solve_ms: float
    slack: np.ndarray | None = None


class CvxpyQP:
    name = "cvxpy"

    def __init__(self, M: np.ndarray, alpha: np.ndarray, slack_weight: float):
        import cvxpy as cp

        self.cp = cp
        R, N = M.shape
        Msp = sp.csr_array(M)
        self.ux, self.uy = cp.Variable(N), cp.Variable(N)
        self.ufx, self.ufy = cp.Parameter(N), cp.Parameter(N)
        self.cx, self.cy, self.b = cp.Parameter(R), cp.Parameter(R), cp.Parameter(R)
        lhs = cp.multiply(self.cx, Msp @ self.ux) + cp.multiply(self.cy, Msp @ self.uy)
        self.alpha = np.asarray(alpha, float)
        # the bounds are parameters (set_bounds), the box unless a robot is pinned
        self.lox, self.loy, self.hix, self.hiy = (cp.Parameter(N) for _ in range(4))
        self.set_bounds(None, None)
        box = [self.ux <= self.hix, self.ux >= self.lox, self.uy <= self.hiy, self.uy >= self.loy]
        # ||u - u_f||^2 up to a constant: keeps u_f in the linear term only (smaller problem data)
        dist = cp.sum_squares(self.ux) + cp.sum_squares(self.uy) - 2 * (self.ufx @ self.ux + self.ufy @ self.uy)
        self.hard = cp.Problem(cp.Minimize(dist), [lhs <= self.b, *box])
        self.s = cp.Variable(R, nonneg=True)
        w = float(slack_weight)
        self.soft = cp.Problem(cp.Minimize(dist + w * cp.sum_squares(self.s) + w * cp.sum(self.s)),
                               [lhs <= self.b + self.s, *box])
        assert self.hard.is_dpp() and self.soft.is_dpp()
        # Duality gap 1e-12 (absolute and relative), not 1e-10: with a weakly active row (a
        # multiplier ~1e-4) an interior point stops with that row's slack ~ gap / multiplier,
        # and u off the exact (DAQP, active-set) solution by up to 4.5e-6 m/s^2 at 1e-10
        # (turn-scale, tick 47). At 1e-12 the same states agree to <= 5e-9 on every tick of
        # six scenes, for one more Clarabel iteration a solve (mean 11.8 -> 12.8);
        # docs/reproduction.md "Backend agreement", python -m tools.backend_agreement.
        self.opts = dict(solver=cp.CLARABEL, warm_start=False, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-10,
                         tol_ktratio=1e-8, max_iter=200)
        # The relaxed problem's objective is dominated by w s^2: it needs tighter tolerances
        # for u to match the active-set solution (measured on 155 infeasible random states of
        # paper-s2: feasibility 1e-10 gives 6e-4 m/s^2; gap 1e-12 gives 1.5e-6, gap 1e-13
        # 1.9e-8, for half an iteration more; it runs only on ticks the hard QP cannot solve).
        self.opts_soft = {**self.opts, "tol_gap_abs": 1e-13, "tol_gap_rel": 1e-13, "tol_feas": 1e-12}

    def set_bounds(self, lo: np.ndarray | None, hi: np.ndarray | None) -> None:
        """Bounds of u = [U_x; U_y] (2N each) for the next solves; None: the box."""
        a = self.alpha
        lo = np.concatenate((-a, -a)) if lo is None else np.asarray(lo, float)
        hi = np.concatenate((a, a)) if hi is None else np.asarray(hi, float)
        n = len(a)
        for par, val in ((self.lox, lo[:n]), (self.loy, lo[n:]), (self.hix, hi[:n]), (self.hiy, hi[n:])):
            par.value = val

    def _set(self, u_f, c_x, c_y, b):
        n = len(u_f) // 2
        # Shapes and finiteness are guaranteed by the caller; writing the leaf's value
        # directly skips CVXPY's per-assignment validation (~20 us per parameter).
        for par, val in ((self.ufx, u_f[:n]), (self.ufy, u_f[n:]), (self.cx, c_x), (self.cy, c_y), (self.b, b)):
            par._value = np.ascontiguousarray(val, dtype=float)

    def _run(self, prob, slack: bool) -> QPResult:
        t0 = time.perf_counter()
        try:
            prob.solve(**(self.opts_soft if slack else self.opts))
            status = prob.status
        except self.cp.error.SolverError as e:
            status = f"solver_error: {e}"
        ms = (time.perf_counter() - t0) * 1e3
        if status not in ("optimal", "optimal_inaccurate") or self.ux.value is None:
            return QPResult(False, None, status, ms)
        u = np.concatenate((self.ux.value, self.uy.value))
        return QPResult(True, u, status, ms, self.s.value.copy() if slack else None)

    def solve(self, u_f, A, b, c_x, c_y) -> QPResult:
        self._set(u_f, c_x, c_y, b)
        return self._run(self.hard, slack=False)

    def solve_slack(self, u_f, A, b, c_x, c_y) -> QPResult:
        self._set(u_f, c_x, c_y, b)
        return self._run(self.soft, slack=True)


class DaqpQP:
    name = "daqp"

    def __init__(self, M: np.ndarray, alpha: np.ndarray, slack_weight: float):
        import daqp

        self.daqp = daqp
        R, N = M.shape
        self.R, self.n = R, 2 * N
        box = np.concatenate((alpha, alpha)).astype(float)
        self.H = 2.0 * np.eye(self.n)
        self.upper = np.concatenate((box, np.zeros(R)))
        self.lower = np.concatenate((-box, np.full(R, -INF)))
        self.sense = np.zeros(self.n + R, dtype=np.int32)
        w = float(slack_weight)
        self.Hs = np.diag(np.concatenate((np.full(self.n, 2.0), np.full(R, 2.0 * w))))
        self.fs_slack = np.full(R, w)
        self.upper_s = np.concatenate((box, np.full(R, INF), np.zeros(R)))
        self.lower_s = np.concatenate((-box, np.zeros(R), np.full(R, -INF)))
        self.sense_s = np.zeros(self.n + 2 * R, dtype=np.int32)
        self.A_s = np.hstack((np.zeros((R, self.n)), -np.eye(R)))  # [A, -I]
        self.f_s = np.concatenate((np.zeros(self.n), self.fs_slack))
        self.model = self.model_s = None
        self.box = box
        self._bounds_changed = False

    def set_bounds(self, lo: np.ndarray | None, hi: np.ndarray | None) -> None:
        """Bounds of u = [U_x; U_y] (2N each) for the next solves; None: the box."""
        n = self.n
        self.upper[:n] = self.upper_s[:n] = self.box if hi is None else hi
        self.lower[:n] = self.lower_s[:n] = -self.box if lo is None else lo
        self._bounds_changed = True

    def solve(self, u_f, A, b, c_x, c_y) -> QPResult:
        self.upper[self.n:] = b
        t0 = time.perf_counter()
        # A reused workspace (daqp.Model) saves ~5 us a tick over daqp.solve's setup.
        if self.model is None:
            model = self.daqp.Model()
            flag, _ = model.setup(self.H, -2.0 * u_f, A, self.upper, self.lower, self.sense)
            if flag < 0:  # e.g. a row 0 u <= b < 0 (the paper's rows at v_r = 0 past a bound)
                return QPResult(False, None, f"daqp setup exitflag {flag}", (time.perf_counter() - t0) * 1e3)
            self.model = model
        else:
            self.model.update(f=-2.0 * u_f, A=A, bupper=self.upper,
                              **({"blower": self.lower} if self._bounds_changed else {}))
            self._bounds_changed = False
        x, _, flag, _ = self.model.solve()
        ms = (time.perf_counter() - t0) * 1e3
        if flag < 1:
            self.model = None  # start the next tick from a fresh workspace
            return QPResult(False, None, f"daqp exitflag {flag}", ms)
        return QPResult(True, np.asarray(x), "optimal", ms)

    def solve_slack(self, u_f, A, b, c_x, c_y) -> QPResult:
        self.upper_s[self.n + self.R:] = b
        self.A_s[:, : self.n] = A
        self.f_s[: self.n] = -2.0 * u_f
        t0 = time.perf_counter()
        # one workspace for the relaxed QP too (2N + R variables: its setup was most of a
        # slack tick; the paper form's infeasible runs were 46 % of a campaign's time)
        if self.model_s is None:
            model = self.daqp.Model()
            flag, _ = model.setup(self.Hs, self.f_s, self.A_s, self.upper_s, self.lower_s, self.sense_s)
            if flag < 0:
                return QPResult(False, None, f"daqp setup exitflag {flag}", (time.perf_counter() - t0) * 1e3)
            self.model_s = model
        else:
            self.model_s.update(f=self.f_s, A=self.A_s, bupper=self.upper_s, blower=self.lower_s)
        x, _, flag, _ = self.model_s.solve()
        ms = (time.perf_counter() - t0) * 1e3
        if flag < 1:
            self.model_s = None
            return QPResult(False, None, f"daqp exitflag {flag}", ms)
        x = np.asarray(x)
        return QPResult(True, x[: self.n], "optimal", ms, x[self.n:])

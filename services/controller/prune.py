"""The QP (35) on the rows that can bind this tick: a wrapper around any backend.

Every row is A_r u <= b_r with u inside the box |u| <= alpha (hard, and a pinned robot's
bounds lie inside it). Over the box, A_r u is at most reach_r = sum_k |A_rk| alpha_k, so a
row with b_r >= reach_r holds for every u the QP may choose: it can never be active, and
dropping it leaves the same feasible set, hence the same solution (the relaxed problem's
too: its slack there is 0). That is the whole test, exact, per tick, in O(R) (`reach`) —
no horizon or speed guess. What it drops at N = 50 (random-n50 of tools/bench.py, a 12 s run):
2750 rows, 135 needed a tick on average (185 at most). Far pairs are never near D_min,
near pairs never near D_max, an obstacle far from a robot is not its problem.

A backend is built for a row *set*; its set must cover the rows needed this tick. The set
is chosen wider than needed (`cover`: rows with b_r < cover * reach_r), so it lasts: on
that run, cover 1.5 kept 393 rows (14 %) and needed 5 sets in 1200 ticks; cover 1 (the
exact set) changes 70 times. DAQP's set-up is cheap, so it takes the exact set; CVXPY's
compile is not (20-90 ms per new set at N = 20-50, cached: qp_param), so it takes the
wider one.
Backends are kept per set (`keep_sets`, least recently used dropped).

A lockstep run stays deterministic: the sets are a function of the states alone.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable

import numpy as np

from services.controller.qp import QPResult

# Below this many rows the whole QP is cheap and one backend, compiled once, takes all of them
# (paper-s1: 60 rows, paper-s2: 80; random-n20: 500, random-n50: 2750).
PRUNE_ABOVE_ROWS = 250


class PrunedQP:
    """A backend (`make(M_rows)`) solving only the rows that can bind; same interface."""

    def __init__(self, make: Callable[[np.ndarray], object], M: np.ndarray, alpha: np.ndarray, *,
                 cover: float, keep_sets: int = 8):
        if cover < 1.0:
            raise ValueError(f"cover must be >= 1 (a set must hold every row needed), got {cover}")
        self.make, self.M, self.cover, self.keep_sets = make, np.asarray(M, float), float(cover), keep_sets
        self.R = len(self.M)
        # A = [c_x M, c_y M] row by row (qp.py), so sum_k |A_rk| alpha_k = (|c_x| + |c_y|) (|M| alpha)_r:
        # O(R) a tick instead of O(R N) (at N = 50, 0.12 -> 0.02 ms)
        self._m_alpha = np.abs(self.M) @ np.asarray(alpha, float)
        self._sets: OrderedDict[bytes, tuple[np.ndarray, np.ndarray, object]] = OrderedDict()
        self._cur: tuple[np.ndarray, np.ndarray, object] | None = None  # (mask, rows, backend)
        self._bounds: tuple = (None, None)
        # what pruning did: solves, rows needed and solved (sums over them), sets built
        self.stats = {"solves": 0, "rows_needed": 0, "rows_solved": 0, "sets_built": 0}

    def set_bounds(self, lo, hi) -> None:
        self._bounds = (lo, hi)
        if self._cur is not None:
            self._cur[2].set_bounds(lo, hi)

    def reach(self, c_x: np.ndarray, c_y: np.ndarray) -> np.ndarray:
        """max of A_r u over the box, per row."""
        return (np.abs(c_x) + np.abs(c_y)) * self._m_alpha

    def _select(self, b: np.ndarray, c_x: np.ndarray, c_y: np.ndarray) -> tuple[np.ndarray, object]:
        reach = self.reach(c_x, c_y)
        need = ~(b >= reach)  # NaN in b: needed (the backend then says infeasible, as unpruned)
        self.stats["solves"] += 1
        self.stats["rows_needed"] += int(np.count_nonzero(need))
        cur = self._cur
        if cur is None or (need & ~cur[0]).any():
            mask = need | (b < self.cover * reach)
            if not mask.any():  # a backend needs a row: the one nearest to binding
                mask[np.argmin(b - reach)] = True
            key = mask.tobytes()
            if key in self._sets:
                self._sets.move_to_end(key)
            else:
                rows = np.flatnonzero(mask)
                self._sets[key] = (mask, rows, self.make(self.M[rows]))
                self.stats["sets_built"] += 1
                if len(self._sets) > self.keep_sets:
                    self._sets.popitem(last=False)
            cur = self._cur = self._sets[key]
            cur[2].set_bounds(*self._bounds)
        self.stats["rows_solved"] += len(cur[1])
        return cur[1], cur[2]

    def _expand(self, res: QPResult, rows: np.ndarray) -> QPResult:
        if res.slack is not None:
            slack = np.zeros(self.R)
            slack[rows] = res.slack
            res.slack = slack
        return res

    def _rows_of_A(self, A, rows: np.ndarray, c_x: np.ndarray, c_y: np.ndarray) -> np.ndarray:
        """A's kept rows: from A, or (A None: the controller built no dense A) [c_x M, c_y M]."""
        if A is not None:
            return A[rows]
        Mr = self.M[rows]
        return np.hstack([c_x[rows, None] * Mr, c_y[rows, None] * Mr])

    def solve(self, u_f, A, b, c_x, c_y) -> QPResult:
        rows, qp = self._select(b, c_x, c_y)
        return self._expand(qp.solve(u_f, self._rows_of_A(A, rows, c_x, c_y), b[rows], c_x[rows], c_y[rows]), rows)

    def solve_slack(self, u_f, A, b, c_x, c_y) -> QPResult:
        rows, qp = self._select(b, c_x, c_y)
        return self._expand(qp.solve_slack(u_f, self._rows_of_A(A, rows, c_x, c_y), b[rows], c_x[rows], c_y[rows]),
                            rows)

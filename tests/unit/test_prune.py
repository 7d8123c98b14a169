"""Pruning (services/controller/prune.py): the QP on the rows that can bind gives the full QP's inputs.

A row with b_r >= sum_k |A_rk| alpha_k holds for every input in the box, so dropping it must
not change the solution. Checked against the unpruned controller, same backend, at 1e-6 on
random states of a 12-robot grid (crowded: many need the relaxed problem; some robots pinned),
for DAQP and for cvxpy-param; then that a run builds a handful of row sets, not one a tick.
"""

from __future__ import annotations

import numpy as np
import pytest

from common.braking import brake
from common.scenario import parse_scenario
from services.controller.cbf_rows import Obstacles
from services.controller.core import Controller
from services.controller.prune import PRUNE_ABOVE_ROWS, PrunedQP
from tools.bench import random_scenario
from tools.sim import run_sim, true_obstacles

TOL = 1e-6  # m/s^2, issue 16's acceptance


def grid_scene(n: int, t_max: float = 1.0):
    return parse_scenario(random_scenario(n, seed=n, t_max=t_max), f"<random n={n}>")


def crowded_state(sc, rng):
    """Robots on a grid squeezed to 0.55-1.1 of its spacing (pairs near and inside D_min, far
    pairs near D_max), random speeds and nominal inputs, three obstacles among them."""
    P0 = np.asarray(sc.start, float)  # 2 x N
    g = P0.mean(axis=1, keepdims=True)
    P = g + (P0 - g) * rng.uniform(0.55, 1.1) + rng.normal(0, 0.15, P0.shape)
    Pdot, U_f = rng.normal(0, 1.5, P.shape), rng.normal(0, 6, P.shape)
    obs = Obstacles(g + rng.normal(0, 3.0, (2, 3)), rng.normal(0, 0.5, (2, 3)), np.full(3, 0.6))
    return P, Pdot, U_f, obs


@pytest.mark.parametrize("backend,states", [("daqp", 300), ("cvxpy-param", 60)])
def test_pruned_qp_gives_the_full_qps_inputs(backend, states):
    sc = grid_scene(12)
    full = Controller(sc, backend=backend, prune=False)
    pruned = Controller(sc, backend=backend, prune=True)
    assert isinstance(pruned.qp, PrunedQP) and not isinstance(full.qp, PrunedQP)
    rng = np.random.default_rng(3)
    worst, relaxed, hard, pinned_ticks = 0.0, 0, 0, 0
    for k in range(states):
        P, Pdot, U_f, obs = crowded_state(sc, rng)
        unc = None
        if k % 3 == 0:  # a third with one or two robots pinned at their braking
            unc = np.zeros(sc.n, bool)
            unc[rng.choice(sc.n, 1 + k % 2, replace=False)] = True
            pinned_ticks += 1
        U_a, d_a = full.filter(P, Pdot, U_f, obs, unc)
        U_b, d_b = pruned.filter(P, Pdot, U_f, obs, unc)
        assert d_a.fallback == d_b.fallback and d_a.infeasible == d_b.infeasible, (k, d_a.fallback, d_b.fallback)
        assert d_a.slack == pytest.approx(d_b.slack, abs=TOL), k
        worst = max(worst, float(np.max(np.abs(U_a - U_b))))
        relaxed += d_a.fallback == "slack"
        hard += d_a.fallback == ""
        if unc is not None:
            np.testing.assert_array_equal(U_b[:, unc], brake(Pdot, sc.alpha, sc.dt)[:, unc])
    assert worst <= TOL, worst
    assert min(relaxed, hard) >= states // 10, (relaxed, hard)  # both problems exercised
    st = pruned.qp.stats
    # what pruning kept: far fewer rows than the full QP's (~19 % of 264 here)
    assert st["rows_solved"] < 0.5 * st["solves"] * full.rows.R, (st, full.rows.R)
    assert st["rows_needed"] <= st["rows_solved"]


def test_dropped_rows_are_inactive_in_the_full_qp():
    """The rows pruning drops: slack in the full QP's solution (A_r u < b_r), on every state."""
    sc = grid_scene(12)
    full = Controller(sc, backend="daqp", prune=False)
    rng = np.random.default_rng(5)
    for _ in range(100):
        P, Pdot, U_f, obs = crowded_state(sc, rng)
        A, b, _, _, (c_x, c_y) = full.rows.build(P, Pdot, obs)
        res = full.qp.solve(U_f.ravel(), A, b, c_x, c_y)
        if not res.ok:
            res = full.qp.solve_slack(U_f.ravel(), A, b, c_x, c_y)
        reach = np.abs(A) @ full.box
        np.testing.assert_allclose(PrunedQP(lambda M: None, full.rows.M, sc.alpha, cover=1).reach(c_x, c_y), reach,
                                   rtol=1e-12, atol=1e-12)  # the O(R) form prune.py uses
        dropped = b >= reach
        assert dropped.any()
        assert np.all((A @ res.u)[dropped] <= b[dropped] + 1e-9)
        # a pruned controller builds no dense A: its A u and kept rows from c_x, c_y and M
        np.testing.assert_allclose(full.rows.times(c_x, c_y, res.u), A @ res.u, rtol=1e-12, atol=1e-12)
        _, b2, _, _, (cx2, cy2) = full.rows.build(P, Pdot, obs, dense=False)
        np.testing.assert_array_equal(b2, b)
        rows = np.flatnonzero(~dropped)
        np.testing.assert_array_equal(PrunedQP(lambda M: None, full.rows.M, sc.alpha, cover=1)._rows_of_A(
            None, rows, cx2, cy2), A[rows])


def test_a_run_builds_a_few_row_sets_not_one_a_tick():
    """CVXPY must not recompile each tick: every state of a 3 s run of 20 robots (auto pruning:
    500 rows) through a cvxpy-param controller, which must also give DAQP's inputs there."""
    sc = grid_scene(20, t_max=3.0)
    tr = run_sim(sc, backend="daqp").trajectory
    ctrl = Controller(sc, backend="cvxpy-param")
    ref = Controller(sc, backend="daqp", prune=False)
    assert ctrl.rows.R > PRUNE_ABOVE_ROWS and isinstance(ctrl.qp, PrunedQP)
    worst = 0.0
    for k in range(len(tr["t"])):
        obs = true_obstacles(sc, tr["t"][k])
        U, _ = ctrl.filter(tr["P"][k], tr["Pdot"][k], tr["U_f"][k], obs)
        U_ref, _ = ref.filter(tr["P"][k], tr["Pdot"][k], tr["U_f"][k], obs)
        worst = max(worst, float(np.max(np.abs(U - U_ref))))
    st = ctrl.qp.stats
    assert st["solves"] >= len(tr["t"]) and 1 <= st["sets_built"] <= 10, st
    assert worst <= TOL, worst


def test_cover_below_one_is_refused():
    with pytest.raises(ValueError, match="cover"):
        PrunedQP(lambda M: None, np.zeros((3, 2)), np.ones(2), cover=0.5)

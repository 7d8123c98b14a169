"""The QP backends solve the same rows to the same answer (cvxpy-param: also test_qp_param.py).

On the same state CVXPY/Clarabel and DAQP agree to <= 1e-8 m/s^2 on every tick the
hard QP solves (measured max 4.6e-9 over six scenes, docs/reproduction.md "Backend
agreement"); the slack re-solve, a worse-conditioned problem, to ~1e-7. Closed-loop
runs are another matter: the loop amplifies these differences (see the docs).
"""

import numpy as np
import pytest

from common.scenario import load_scenario
from services.controller.cbf_rows import Obstacles
from services.controller.core import Controller
from tools.backend_agreement import lockstep
from tools.sim import run_sim, true_obstacles

HARD_TOL = 1e-8  # same state, hard QP solved by both (docs/reproduction.md)
# prob.solve's Clarabel at its default tolerances, where several rows beside one moving
# obstacle's capsule share its normal (RowBuilder._sweep): measured 6.2e-8 on these random
# states (2.6e-9 without capsules; cvxpy-param 1.4e-9)
HARD_TOL_BY = {"cvxpy": 1e-7}
SLACK_TOL = 1e-6  # same state, slack re-solve on both (measured <= 1.6e-7 on random states)


@pytest.mark.parametrize("backend", ("cvxpy", "cvxpy-param"))
@pytest.mark.parametrize("form", ("sound", "paper"))
def test_backends_agree_on_random_states(form, backend):
    sc = load_scenario("paper-s2")
    a = Controller(sc, backend=backend, form=form)
    b = Controller(sc, backend="daqp", form=form)
    rng = np.random.default_rng(7)
    n_active = 0
    for _ in range(200):
        g = rng.uniform(2, 12, 2)
        P = g[:, None] + rng.normal(0, 1.2, (2, sc.n))
        Pdot = rng.normal(0, 1.5, (2, sc.n))
        U_f = rng.normal(0, 6, (2, sc.n))
        obs = Obstacles(g[:, None] + rng.normal(0, 2.0, (2, 3)), rng.normal(0, 0.5, (2, 3)), np.full(3, 0.6))
        Ua, da = a.filter(P, Pdot, U_f, obs)
        Ub, db = b.filter(P, Pdot, U_f, obs)
        assert da.fallback == db.fallback
        tol = SLACK_TOL if da.fallback else HARD_TOL_BY.get(backend, HARD_TOL)
        assert np.max(np.abs(Ua - Ub)) < tol, (da.fallback, db.fallback)
        n_active += bool(db.active)
    assert n_active > 50  # the sample exercises active constraints, not just the box


def test_backends_agree_on_every_4th_tick_of_paper_s1():
    """prob.solve's backend against DAQP's run (every tick of it is cvxpy-param's test,
    tests/unit/test_qp_param.py; every 4th here keeps make test short)."""
    sc = load_scenario("paper-s1")
    res = run_sim(sc, backend="daqp")
    tr = res.trajectory
    cvx = Controller(sc, backend="cvxpy")
    worst = 0.0
    for k in range(0, len(tr["t"]), 4):
        U, d = cvx.filter(tr["P"][k], tr["Pdot"][k], tr["U_f"][k], true_obstacles(sc, tr["t"][k]))
        tol = SLACK_TOL if (d.fallback or tr["fallback"][k]) else HARD_TOL
        err = float(np.max(np.abs(U - tr["U"][k])))
        assert err < tol, (k, err, d.fallback)
        worst = max(worst, err)
    assert int(np.sum(tr["n_active"] > 0)) > 100  # the CBFs were really at work


def test_daqp_matches_cvxpy_on_the_states_of_a_turning_pentagon():
    """turn-scale (an irregular pentagon growing by 1.4 and turning 135 degrees): the cvxpy
    run's first 3 s of states through a fresh DAQP controller, tick by tick.

    At Clarabel's former duality-gap tolerance (1e-10) tick 47, with an overstretch row
    active at a multiplier ~1e-4, differed by 4.5e-6 m/s^2 and the typical tick (p90) by
    1.3e-9; at 1e-12 they are 2.1e-9 and 1.3e-11. Both bounds below catch a regression."""
    sc = load_scenario("turn-scale").replace(t_max=3.0)
    tr = run_sim(sc, backend="cvxpy").trajectory
    ls = lockstep(sc, tr, "daqp")
    hard = (tr["fallback"] == 0) & ~ls["fallback"]
    du = np.max(np.abs(tr["U"] - ls["U"]), axis=(1, 2))
    assert int(np.count_nonzero(hard & (tr["n_active"] > 0))) > 200  # the rows are at work, not the box
    worst = int(np.argmax(np.where(hard, du, 0.0)))
    assert du[worst] < HARD_TOL, (worst, du[worst])
    assert np.percentile(du[hard], 90) < 1e-10
    assert np.all(ls["infeasible"] == (tr["infeasible"] > 0))  # the same ticks need the slack re-solve




def test_daqp_a_failed_setup_is_an_infeasible_tick_not_a_crash():
    """DAQP's setup can itself report an infeasible problem (exitflag -1); that tick is then
    infeasible (the slack path takes it), not a workspace left half set up. The QP is campaign
    seed 1, scene 17's (paper form, N = 7) on the tick where this happened: before, the next
    tick raised "Model has not been set up" (5 of the campaign's first 56 paper runs)."""
    from pathlib import Path

    from services.controller.qp import DaqpQP

    d = np.load(Path(__file__).resolve().parent.parent / "data" / "daqp_setup_infeasible.npz")
    A, b, u_f = d["A"], d["b"], d["u_f"]
    n = u_f.size // 2
    qp = DaqpQP(np.zeros((len(b), n)), np.full(n, 5.0), 1e3)
    z = np.zeros(len(b))
    assert not qp.solve(u_f, A, b, z, z).ok
    loose = np.full(len(b), 1e3)
    good = qp.solve(u_f, A, loose, z, z)  # the next tick: a fresh workspace, solved
    assert good.ok and np.allclose(good.u, np.clip(u_f, -5, 5), atol=1e-9)
    assert qp.solve_slack(u_f, A, b, z, z).ok

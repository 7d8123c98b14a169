"""The cvxpy-param backend (CVXPY's compiled map, persistent Clarabel) solves the QP (35)
to the same inputs as DAQP and as CVXPY's own prob.solve.

Every tick of a DAQP run goes through a fresh cvxpy-param controller on the same state
(P, Pdot, U_f, the true obstacles); every k-th QP is also solved by prob.solve (the
backend's checking path). The relaxed problem is exercised where the hard one is
infeasible: paper-s2 with the paper's own rows (29 such ticks) and random states.
Measured maxima are in docs/benchmarks.md ("cvxpy-param"); the bound is acceptance's 1e-6.
"""

from dataclasses import replace

import numpy as np
import pytest

from common.scenario import load_scenario
from services.controller import qp_param
from services.controller.cbf_rows import Obstacles
from services.controller.core import Controller
from tools.sim import run_sim, true_obstacles

TOL = 1e-6  # m/s^2, max over robots and axes, hard and relaxed problems alike
SAMPLE = 300  # ticks per scene spread over the whole run, plus every tick with active rows (<= 300)
CHECK_EVERY = 5  # of those, every 5th QP is also solved by prob.solve (the checking path)


def sample(tr) -> np.ndarray:
    """Ticks to replay: SAMPLE spread over the run, up to SAMPLE with active rows, every relaxed one.
    (The QPs are independent of each other: the solver keeps data, no iterate.)"""
    T = len(tr["t"])
    active = np.flatnonzero(tr["n_active"] > 0)
    active = active[np.linspace(0, len(active) - 1, min(SAMPLE, len(active))).astype(int)] if len(active) else active
    spread = np.linspace(0, T - 1, min(SAMPLE, T)).astype(int)
    return np.unique(np.concatenate((spread, active, np.flatnonzero(tr["fallback"] > 0))))


def replay(sc, tr, ticks, form=None, check_every=0):
    """The run's states at `ticks` through a fresh cvxpy-param controller: max |U - U_run| per tick."""
    ctrl = Controller(sc, backend="cvxpy-param", form=form)
    ctrl.qp.check_every = check_every
    du, fallback = np.empty(len(ticks)), np.zeros(len(ticks), int)
    for i, k in enumerate(ticks):
        U, d = ctrl.filter(tr["P"][k], tr["Pdot"][k], tr["U_f"][k], true_obstacles(sc, tr["t"][k]))
        du[i] = np.max(np.abs(U - tr["U"][k]))
        fallback[i] = {"": 0, "slack": 1, "brake": 2}[d.fallback]
    return du, fallback, ctrl


@pytest.mark.parametrize("scene,form", [("paper-s1", None), ("paper-s2", None), ("hexagon-gap", None),
                                        ("octagon-4", None), ("turn-scale", None), ("paper-s2", "paper")])
def test_inputs_equal_daqp_and_prob_solve_on_the_ticks_of_a_run(scene, form):
    sc = load_scenario(scene)
    tr = run_sim(sc, backend="daqp", form=form).trajectory
    ticks = sample(tr)
    du, fallback, ctrl = replay(sc, tr, ticks, form, check_every=CHECK_EVERY)
    worst = int(np.argmax(du))
    assert du[worst] < TOL, (scene, int(ticks[worst]), du[worst])
    assert np.array_equal(fallback, tr["fallback"][ticks])  # the same ticks need the relaxed problem
    assert int(np.count_nonzero(tr["n_active"][ticks] > 0)) > 50  # the CBF rows were at work
    chk = ctrl.qp.check
    assert chk.solves >= len(ticks) // CHECK_EVERY and chk.status_mismatches == 0, chk
    assert chk.max_du < TOL, chk
    if form == "paper":  # paper-s2's own rows: the hard QP is infeasible on some ticks
        assert np.count_nonzero(fallback == 1) >= 20


def random_state(sc, rng):
    g = rng.uniform(2, 12, 2)
    P = g[:, None] + rng.normal(0, 1.2, (2, sc.n))
    Pdot = rng.normal(0, 1.5, (2, sc.n))
    U_f = rng.normal(0, 6, (2, sc.n))
    obs = Obstacles(g[:, None] + rng.normal(0, 2.0, (2, 3)), rng.normal(0, 0.5, (2, 3)), np.full(3, 0.6))
    return P, Pdot, U_f, obs


@pytest.mark.parametrize("form", ("sound", "paper"))
def test_relaxed_problem_on_random_states(form):
    """Random states (as test_qp_backends' random test): most need the relaxed problem."""
    sc = load_scenario("paper-s2")
    new = Controller(sc, backend="cvxpy-param", form=form)
    new.qp.check_every = 1
    ref = Controller(sc, backend="daqp", form=form)
    rng = np.random.default_rng(11)
    slack = 0
    for _ in range(150):
        P, Pdot, U_f, obs = random_state(sc, rng)
        Ua, da = new.filter(P, Pdot, U_f, obs)
        Ub, db = ref.filter(P, Pdot, U_f, obs)
        assert da.fallback == db.fallback
        assert np.max(np.abs(Ua - Ub)) < TOL, (da.fallback, np.max(np.abs(Ua - Ub)))
        if da.fallback == "slack":
            assert da.slack == pytest.approx(db.slack, abs=TOL)
        slack += da.fallback == "slack"
    assert slack > 50  # the relaxed problem, not only the hard one
    assert new.qp.check.status_mismatches == 0 and new.qp.check.max_du < TOL, new.qp.check


def test_solvers_built_on_a_tick_without_obstacles_keep_every_row():
    """Both persistent solvers are built on a tick with no obstacle (its rows 0 u <= BIG,
    coefficients exactly 0): their pattern must keep those entries, which later ticks fill."""
    sc = load_scenario("paper-s2")
    ctrl = Controller(sc, backend="daqp")  # its RowBuilder makes the rows for both backends
    new = qp_param.CvxpyParamQP(ctrl.rows.M, ctrl.alpha, sc.cbf.slack_weight)
    rng = np.random.default_rng(5)
    obstacle_rows_active = 0
    for k in range(120):
        P, Pdot, U_f, obs = random_state(sc, rng)
        A, b, _, _, (c_x, c_y) = ctrl.rows.build(P, Pdot, Obstacles.empty() if k == 0 else obs)
        u_f = U_f.ravel()
        for solve in ("solve", "solve_slack"):
            ra = getattr(new, solve)(u_f, A, b, c_x, c_y)
            rb = getattr(ctrl.qp, solve)(u_f, A, b, c_x, c_y)
            assert ra.ok == rb.ok, (k, solve, ra.status, rb.status)
            if ra.ok:
                assert np.max(np.abs(ra.u - rb.u)) < TOL, (k, solve, np.max(np.abs(ra.u - rb.u)))
        rows = ctrl.rows.obstacle_row & (A @ rb.u >= b - 1e-6)
        obstacle_rows_active += bool(k and rows.any())
    assert obstacle_rows_active > 20


def test_pinned_robots_through_the_bounds():
    """An uncontrolled robot is pinned through the variable bounds (set_bounds), which are
    parameters of the compiled map too; on and off again."""
    sc = load_scenario("paper-s2")
    new, ref = Controller(sc, backend="cvxpy-param"), Controller(sc, backend="daqp")
    rng = np.random.default_rng(3)
    tr = run_sim(sc.replace(t_max=6.0), backend="daqp").trajectory
    for k in range(0, len(tr["t"]), 2):
        unc = rng.random(sc.n) < 0.3 if k % 4 else None
        args = (tr["P"][k], tr["Pdot"][k], tr["U_f"][k], true_obstacles(sc, tr["t"][k]), unc)
        Ua, da = new.filter(*args)
        Ub, db = ref.filter(*args)
        assert da.fallback == db.fallback
        assert np.max(np.abs(Ua - Ub)) < TOL, (k, unc, np.max(np.abs(Ua - Ub)))


def test_one_compile_per_row_set():
    sc = load_scenario("paper-s2")
    a, b = Controller(sc, backend="cvxpy-param"), Controller(sc, backend="cvxpy-param")
    assert a.qp.compiled is b.qp.compiled  # the second controller compiled nothing
    assert a.qp.hard is not b.qp.hard and a.qp.soft is not b.qp.soft  # each has its own solvers
    c = Controller(sc.replace(cbf=replace(sc.cbf, slack_weight=2 * sc.cbf.slack_weight)), backend="cvxpy-param")
    assert c.qp.compiled is not a.qp.compiled  # the slack weight is in the compiled map
    d = Controller(sc.replace(cbf=replace(sc.cbf, virtual_agents=sc.cbf.virtual_agents + 1)), backend="cvxpy-param")
    assert d.qp.compiled is not a.qp.compiled  # another row set


def test_check_mode_catches_a_wrong_map(monkeypatch):
    """The checking path can fail: a map that halves b is caught by prob.solve."""
    sc = load_scenario("paper-s2")
    ctrl = Controller(sc, backend="cvxpy-param")  # compiled (and self-checked) before the patch
    ctrl.qp.check_every = 1
    right = qp_param.CompiledProblem.data

    def wrong(self, p):
        q, A, b = right(self, p)
        return q, A, 0.5 * b

    monkeypatch.setattr(qp_param.CompiledProblem, "data", wrong)
    tr = run_sim(sc.replace(t_max=2.0), backend="daqp").trajectory
    for k in range(len(tr["t"])):
        ctrl.filter(tr["P"][k], tr["Pdot"][k], tr["U_f"][k], true_obstacles(sc, tr["t"][k]))
    assert ctrl.qp.check.solves > 0
    assert ctrl.qp.check.max_du > 1e-3 or ctrl.qp.check.status_mismatches > 0, ctrl.qp.check


def test_an_almost_solved_qp_goes_to_prob_solve(almost_solved):
    """Clarabel's AlmostSolved (reduced tolerances only) is not taken as the answer: the
    same parameters go to CVXPY's prob.solve, whose u matches DAQP."""
    sc = load_scenario("paper-s2")
    new, ref = Controller(sc, backend="cvxpy-param"), Controller(sc, backend="daqp")
    tr = run_sim(sc.replace(t_max=1.0), backend="daqp").trajectory
    for k in range(0, len(tr["t"]), 5):
        args = (tr["P"][k], tr["Pdot"][k], tr["U_f"][k], true_obstacles(sc, tr["t"][k]))
        Ua, _ = new.filter(*args)
        Ub, _ = ref.filter(*args)
        assert np.max(np.abs(Ua - Ub)) < TOL
    assert new.qp.resolved == len(range(0, len(tr["t"]), 5))

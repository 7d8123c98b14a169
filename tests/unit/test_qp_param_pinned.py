"""cvxpy-param with robots pinned through their bounds (lo = hi: an uncontrolled robot's braking).

The backend eliminates a fixed input from the solver's data instead of handing Clarabel
lo = hi (an empty interior): b -= A[:, j] val, A's column j zeroed, q += P[:, j] val, and
u_j = val exactly. It must stay the same QP: DAQP, which takes lo = hi as it is (an active
set), is the reference, at acceptance's 1e-6, on random states of paper-s1 and paper-s2
(most of them need the relaxed problem) and on the rollouts of
test_uncontrolled_planning.py; no answer may need CVXPY's prob.solve.
"""

from types import SimpleNamespace

import clarabel
import numpy as np
import pytest

from common.braking import brake
from common.scenario import load_scenario
from services.controller import qp_param
from services.controller.cbf_rows import Obstacles
from services.controller.core import Controller
from services.controller.qp import DaqpQP

from . import test_uncontrolled_planning as unc
from .conftest import make_scenario
from .test_qp_param import random_state

TOL = 1e-6  # m/s^2, as test_qp_param.py
# prob.solve (the checking path) gets the QP as it is, lo = hi, and is itself the less exact
# one there: up to 2.2e-6 from DAQP on pinned relaxed QPs of paper-s1 where this backend is
# within 6.5e-10 (150 random states, check_every = 1).
CHECK_TOL = 1e-5


def pinned_state(sc, rng, k: int):
    """A random state (as test_qp_param's) with 1 or 2 robots uncontrolled, some of them at rest
    or nearly (lo = hi = 0 or a partial brake -v/dt), some of them as they move (full braking)."""
    P, Pdot, U_f, obs = random_state(sc, rng)
    pinned = np.zeros(sc.n, bool)
    pinned[rng.choice(sc.n, 1 + k % 2, replace=False)] = True
    if k % 3 == 1:
        Pdot[:, pinned] *= rng.choice([0.0, 1e-3, 0.02])
    return P, Pdot, U_f, obs, pinned


@pytest.mark.parametrize("scene", ["paper-s1", "paper-s2"])
def test_pinned_random_states_equal_daqp_without_prob_solve(scene):
    sc = load_scenario(scene)
    new, ref = Controller(sc, backend="cvxpy-param"), Controller(sc, backend="daqp")
    new.qp.check_every = 5
    rng = np.random.default_rng(21)
    relaxed = 0
    for k in range(150):
        P, Pdot, U_f, obs, pinned = pinned_state(sc, rng, k)
        Ua, da = new.filter(P, Pdot, U_f, obs, pinned)
        Ub, db = ref.filter(P, Pdot, U_f, obs, pinned)
        assert da.fallback == db.fallback, (k, da.fallback, db.fallback)
        assert np.max(np.abs(Ua - Ub)) < TOL, (k, pinned, da.fallback, np.max(np.abs(Ua - Ub)))
        if da.fallback == "slack":
            assert da.slack == pytest.approx(db.slack, abs=TOL)
        relaxed += da.fallback == "slack"
    assert relaxed > 50  # the relaxed problem, eliminated the same way, not only the hard one
    assert new.qp.resolved == 0  # no AlmostSolved handed to prob.solve
    chk = new.qp.check  # prob.solve on the QP's own bounds (lo = hi), not on the wide box
    assert chk.solves >= 30 and chk.status_mismatches == 0 and chk.max_du < CHECK_TOL, chk


def test_pinned_entries_are_eliminated_not_bounded_lo_eq_hi(monkeypatch):
    """What Clarabel is handed for a pinned entry: a zero column of A (u_j is out of every
    row, its stored entries kept) and its own bound rows with room, 0 + s = b >= alpha + 1 (the
    wide box in the compiled map, not 0 <= 0); u_j comes back exactly val, u equals DAQP's.
    The backend that handed lo = hi on as it is fails here."""
    sc = load_scenario("paper-s2")
    ctrl = Controller(sc, backend="daqp")  # its rows for both backends
    rows, alpha, n = ctrl.rows, ctrl.alpha, sc.n
    new = qp_param.CvxpyParamQP(rows.M, alpha, sc.cbf.slack_weight)
    handed = {}

    def solver(P, q, A, b, cones, settings):  # the data each persistent solver is built on
        handed[len(q)] = (A.copy(), b.copy())
        return clarabel.DefaultSolver(P, q, A, b, cones, settings)

    for s in (new.hard, new.soft):
        monkeypatch.setattr(s, "_clarabel", SimpleNamespace(DefaultSolver=solver))
    P, Pdot, U_f, obs = random_state(sc, np.random.default_rng(4))
    pinned = np.zeros(n, bool)
    pinned[[1, 3]] = True
    U_pin = brake(Pdot, alpha, sc.dt)
    U_pin[:, 1] = (-alpha[1], 0.5 * alpha[1])  # at the box; inside it
    U_pin[:, 3] = 0.0  # at rest: lo = hi = 0
    idx = np.concatenate((np.flatnonzero(pinned), n + np.flatnonzero(pinned)))  # u entries 1, 3, n+1, n+3
    box = np.concatenate((alpha, alpha))
    lo, hi = -box, box.copy()
    lo[idx] = hi[idx] = U_pin.ravel()[idx]
    A, b, _, _, (c_x, c_y) = rows.build(P, Pdot, obs, pinned)
    u_f = np.where(pinned[None, :], U_pin, U_f).ravel()
    ref = DaqpQP(rows.M, alpha, sc.cbf.slack_weight)
    for q in (new, ref):
        q.set_bounds(lo, hi)
    for solve in ("solve", "solve_slack"):  # each builds its solver, feasible or not
        ra, rb = getattr(new, solve)(u_f, A, b, c_x, c_y), getattr(ref, solve)(u_f, A, b, c_x, c_y)
        assert ra.ok == rb.ok, (solve, ra.status, rb.status)
        if ra.ok:
            assert np.array_equal(ra.u[idx], lo[idx])  # exactly the pinned input
            assert np.max(np.abs(ra.u - rb.u)) < TOL, (solve, np.max(np.abs(ra.u - rb.u)))
    assert ra.ok  # the relaxed problem at least
    model = new.compiled.model
    for s in (new.hard, new.soft):
        A_h, b_h = handed[s.c.P.shape[0]]
        cols = np.concatenate((s.c.var_index[model.ux.id], s.c.var_index[model.uy.id]))
        per_row = np.bincount(A_h.indices, minlength=A_h.shape[0])  # stored entries of each row
        for i in idx:
            j = cols[i]
            run = slice(A_h.indptr[j], A_h.indptr[j + 1])
            assert run.stop > run.start and not np.any(A_h.data[run]), i  # stored, all zero
            own = A_h.indices[run][per_row[A_h.indices[run]] == 1]  # its bound rows: u_j alone
            assert len(own) == 2 and np.all(b_h[own] >= alpha[i % n] + 1.0), (i, b_h[own])
        # and CVXPY's map was handed bounds with an interior for them (lo = hi was the old way)
        lo_p, hi_p = (np.concatenate([s.p[s.c.slices[par.id]] for par in pars])
                      for pars in ((model.lox, model.loy), (model.hix, model.hiy)))
        assert np.all(hi_p[idx] - lo_p[idx] >= 2 * (alpha[idx % n] + 1.0)), hi_p[idx] - lo_p[idx]
    new.set_bounds(None, None)  # unpinned again: the same as DAQP's box
    ref.set_bounds(None, None)
    ra, rb = new.solve_slack(u_f, A, b, c_x, c_y), ref.solve_slack(u_f, A, b, c_x, c_y)
    assert ra.ok and rb.ok and np.max(np.abs(ra.u - rb.u)) < TOL


def rollout_both(P, Pdot, U_f, T):
    """test_uncontrolled_planning's rollout (robot 1 braking on its own) driven by cvxpy-param,
    with DAQP on each tick's state beside it: pair 0-1 distances and max |U - U_daqp| per tick."""
    sc = make_scenario(cbf={"d_min_agent": unc.D_MIN, "d_max": unc.D_MAX})
    new, ref = Controller(sc, backend="cvxpy-param"), Controller(sc, backend="daqp")
    d, du = [], []
    for _ in range(int(T / unc.DT)):
        U, diag = new.filter(P, Pdot, U_f, None, unc.UNCONTROLLED)
        U_ref, diag_ref = ref.filter(P, Pdot, U_f, None, unc.UNCONTROLLED)
        assert diag.fallback == diag_ref.fallback
        du.append(float(np.max(np.abs(U - U_ref))))
        U = U.copy()
        U[:, 1] = brake(Pdot, new.alpha, unc.DT)[:, 1]
        P, Pdot = P + Pdot * unc.DT + 0.5 * U * unc.DT * unc.DT, Pdot + U * unc.DT
        d.append(float(np.hypot(*(P[:, 0] - P[:, 1]))))
    assert new.qp.resolved == 0
    return np.array(d), np.array(du)


def band():
    margin = make_scenario().cbf.margin
    P = np.array([[0.0, unc.D_MIN + margin - 0.001, 1.5], [0.0, 0.0, 4.0]])
    V = np.array([[0.25, 0.0, 0.0], [0.0, 0.0, 0.0]])
    return P, V, np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


@pytest.mark.parametrize("case,T", [("closing", 3.0), ("leaving", 3.0), ("band", 2.0)])
def test_uncontrolled_rollouts_with_cvxpy_param(case, T):
    state = {"closing": unc.closing, "leaving": unc.leaving, "band": band}[case]()
    d, du = rollout_both(*state, T)
    assert du.max() < TOL, (int(du.argmax()), du.max())
    if case == "closing":
        assert d.min() >= unc.D_MIN - 1e-3, d.min()
    elif case == "leaving":
        assert d.max() <= unc.D_MAX + 1e-3, d.max()
    else:
        assert d.min() >= unc.D_MIN - 5e-4, d.min()


def test_an_almost_solved_pinned_qp_goes_to_prob_solve_with_lo_eq_hi(almost_solved):
    """The AlmostSolved path hands prob.solve the QP's own bounds (lo = hi), not the wide
    box the compiled map gets (with which the pinned robot would be a free variable)."""
    sc = load_scenario("paper-s2")
    new, ref = Controller(sc, backend="cvxpy-param"), Controller(sc, backend="daqp")
    rng = np.random.default_rng(8)
    resolved = 0
    for k in range(40):
        P, Pdot, U_f, _, pinned = pinned_state(sc, rng, k)
        Ua, da = new.filter(P, Pdot, U_f, Obstacles.empty(), pinned)
        Ub, _ = ref.filter(P, Pdot, U_f, Obstacles.empty(), pinned)
        assert np.max(np.abs(Ua - Ub)) < CHECK_TOL, (k, da.fallback, np.max(np.abs(Ua - Ub)))
        resolved = new.qp.resolved
    assert resolved >= 10

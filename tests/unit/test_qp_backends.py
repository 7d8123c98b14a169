"""The two QP backends solve the same rows to the same answer (1e-5)."""

import numpy as np
import pytest

from common.config import load_scenario
from services.controller.cbf_rows import Obstacles
from services.controller.core import Controller
from tools.sim import run_sim, true_obstacles


@pytest.mark.parametrize("form", ("sound", "paper"))
def test_backends_agree_on_random_states(form):
    sc = load_scenario("paper-s2")
    a = Controller(sc, backend="cvxpy", form=form)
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
        assert np.max(np.abs(Ua - Ub)) < 1e-5, (da.fallback, db.fallback)
        n_active += bool(db.active)
    assert n_active > 50  # the sample exercises active constraints, not just the box


def test_backends_agree_on_every_tick_of_paper_s1():
    sc = load_scenario("paper-s1")
    res = run_sim(sc, backend="daqp")
    tr = res.trajectory
    cvx = Controller(sc, backend="cvxpy")
    worst = 0.0
    for k in range(len(tr["t"])):
        U, _ = cvx.filter(tr["P"][k], tr["Pdot"][k], tr["U_f"][k], true_obstacles(sc, tr["t"][k]))
        worst = max(worst, float(np.max(np.abs(U - tr["U"][k]))))
    assert worst < 1e-5
    assert int(np.sum(tr["n_active"] > 0)) > 100  # the CBFs were really at work

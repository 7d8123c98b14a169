"""CBF safety filter: each constraint kind, each form, slack and braking fallbacks."""

import numpy as np
import pytest

from common.braking import brake
from common.metrics import polygon_distance
from services.controller.cbf_rows import Obstacles
from services.controller.core import Controller
from services.controller.qp import QPResult

from .conftest import make_scenario

FORMS = ("paper", "sound")
TOL = 1e-3


def run(ctrl, P, Pdot, U_f_fn, obs_fn=lambda t: Obstacles.empty(), T=6.0, dt=0.01):
    """Closed loop of ideal double integrators under the filter; returns the states and diags."""
    Ps, diags = [P.copy()], []
    for k in range(int(T / dt)):
        t = k * dt
        U, d = ctrl.filter(P, Pdot, U_f_fn(P, Pdot, t), obs_fn(t))
        assert np.all(np.isfinite(U)) and np.all(np.abs(U) <= ctrl.alpha[None] + 1e-9)
        P, Pdot = P + Pdot * dt + 0.5 * U * dt * dt, Pdot + U * dt
        Ps.append(P.copy())
        diags.append(d)
    return np.array(Ps), diags


def ctrl_for(form, cbf=True, **cbf_over):
    sc = make_scenario(cbf=cbf_over) if cbf_over else make_scenario()
    return Controller(sc, backend="daqp", form=form, cbf_enabled=cbf)


def static_obstacle(x, y, r=0.6):
    o = Obstacles(np.array([[x], [y]]), np.zeros((2, 1)), np.array([r]))
    return lambda t: o


def push(*rows):
    """A constant nominal input: one (ux, uy) per robot."""
    U = np.array(rows, float).T
    return lambda P, Pdot, t: U


START = np.array([[0.0, 3.0, 1.5], [0.0, 0.0, 2.5]])


@pytest.mark.parametrize("form", FORMS)
def test_agent_agent(form):
    U_f = push((5, 0), (-5, 0), (0, 0))
    d01 = lambda Ps: np.hypot(*(Ps[:, :, 0] - Ps[:, :, 1]).T)  # noqa: E731
    free, _ = run(ctrl_for(form, cbf=False), START, np.zeros((2, 3)), U_f, T=2.0)
    assert d01(free).min() < 1.35 - 0.5
    safe, _ = run(ctrl_for(form), START, np.zeros((2, 3)), U_f, T=2.0)
    assert d01(safe).min() >= 1.35 - TOL


@pytest.mark.parametrize("form", FORMS)
def test_agent_obstacle(form):
    P0 = np.array([[0.0, -1.5, -1.5], [0.0, -1.5, 1.5]])
    U_f = push((5, 0), (0, 0), (0, 0))
    obs = static_obstacle(3.5, 0.0)
    dist = lambda Ps: np.hypot(Ps[:, 0, 0] - 3.5, Ps[:, 1, 0])  # noqa: E731
    free, _ = run(ctrl_for(form, cbf=False), P0, np.zeros((2, 3)), U_f, obs, T=2.0)
    assert dist(free).min() < 0.6
    safe, diags = run(ctrl_for(form), P0, np.zeros((2, 3)), U_f, obs, T=2.0)
    assert dist(safe).min() >= 1.35 - TOL
    assert any(kind == "agent_obstacle" for d in diags for kind, _, _ in d.active)


def moving_obstacle_through_edge():
    """An obstacle crossing the middle of edge 0-1 at 1 m/s: it passes between the robots."""
    def obs(t):
        return Obstacles(np.array([[1.5], [-3.0 + 1.0 * t]]), np.array([[0.0], [1.0]]), np.array([0.6]))
    return obs


@pytest.mark.parametrize("form", FORMS)
def test_virtual_agents_keep_obstacle_out_of_polygon(form):
    obs = moving_obstacle_through_edge()
    hold = push((0, 0), (0, 0), (0, 0))
    # agent-obstacle rows alone: the obstacle slips between robots 0 and 1 into the sheet
    Ps, _ = run(ctrl_for(form, virtual_agents=0), START, np.zeros((2, 3)), hold, obs, T=6.0)
    inside = [polygon_distance(Ps[k], obs(k * 0.01).p[:, 0]) for k in range(len(Ps) - 1)]
    assert min(inside) < 0.6
    Ps, diags = run(ctrl_for(form, virtual_agents=6), START, np.zeros((2, 3)), hold, obs, T=6.0)
    inside = [polygon_distance(Ps[k], obs(k * 0.01).p[:, 0]) for k in range(len(Ps) - 1)]
    assert min(inside) > 0.6  # the obstacle circle never reaches the formation polygon
    assert any(kind == "virtual_obstacle" for d in diags for kind, _, _ in d.active)


@pytest.mark.parametrize("form", FORMS)
def test_overstretch_radial(form):
    U_f = push((-5, 0), (5, 0), (0, 0))
    P0 = np.array([[0.0, 3.0, 1.5], [0.0, 0.0, 1.0]])
    d01 = lambda Ps: np.hypot(*(Ps[:, :, 0] - Ps[:, :, 1]).T)  # noqa: E731
    free, _ = run(ctrl_for(form, cbf=False), P0, np.zeros((2, 3)), U_f, T=2.0)
    assert d01(free).max() > 5.5
    safe, _ = run(ctrl_for(form), P0, np.zeros((2, 3)), U_f, T=2.0)
    assert d01(safe).max() <= 5.0 + TOL


def spinning_pair():
    """Robots 0 and 1 near D_max apart, spinning about their midpoint, coasting."""
    P0 = np.array([[-2.4, 2.4, 0.0], [0.0, 0.0, 1.5]])
    V0 = np.array([[0.0, 0.0, 0.0], [-4.0, 4.0, 0.0]])
    return P0, V0, push((0, 0), (0, 0), (0, 0))


def test_overstretch_under_rotation_paper_breaks():
    """The paper's row (34) drops -v_r v_t^2 of the exact derivative: under rotation it lets
    the pair pass D_max."""
    P0, V0, U_f = spinning_pair()
    d01 = lambda Ps: np.hypot(*(Ps[:, :, 0] - Ps[:, :, 1]).T)  # noqa: E731
    paper, _ = run(ctrl_for("paper"), P0, V0, U_f, T=3.0)
    assert d01(paper).max() > 5.0 + 0.1  # measured: 5.87 m


def _inside_stop_set(ctrl, rng, base):
    """Random P, Pdot inside the sound form's safe set: every pair within [D_min + 0.1,
    D_max - margin] and at rest after the common stop within D_max - margin, every robot
    under the speed cap, every collision barrier positive. P: the polygon `base` shaken;
    Pdot: random under the cap, shrunk until the state is inside."""
    cbf = ctrl.cbf
    n = base.shape[1]
    I, J = np.triu_indices(n, 1)
    cap = cbf.brake_fraction * 5.0 * cbf.stop_time
    while True:
        P = base + rng.normal(0, 0.4, base.shape)
        d = np.hypot(*(P[:, I] - P[:, J]))
        if d.max() >= cbf.d_max - cbf.margin or d.min() <= cbf.d_min_agent + 0.1:
            continue
        V = rng.uniform(-cap, cap, (2, n))
        for _ in range(12):
            E = np.hypot(*((P[:, I] - P[:, J]) + (V[:, I] - V[:, J]) * cbf.stop_time / 2))
            _, _, h, _, _ = ctrl.rows.build(P, V, Obstacles.empty())
            if E.max() < cbf.d_max - cbf.margin and (h[ctrl.rows.slices["agent_agent"]] > 0).all():
                return P, V
            V = V * 0.75


@pytest.mark.parametrize("n", [3, 4, 5, 6])
def test_sound_pairs_stay_in_bounds_from_any_safe_state_whatever_the_push(n):
    """From 15 random states inside the sound form's safe set (spinning, separating, closing),
    a random constant push of up to 8 m/s^2 per axis on every robot: no pair passes D_max or
    D_min, and the hard QP is never infeasible (the common stop meets every pair row at
    once; before it, campaign scene 18's spinning formation went infeasible and 0.16 m past
    D_max)."""
    rng = np.random.default_rng(n)
    base = [[2 * np.cos(a), 2 * np.sin(a)] for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
    sc = make_scenario(robots={"start": base, "alpha": 5.0, "diameter": 0.35},
                       target={"vertices": base, "centroid": [0.0, 0.0]})
    I, J = np.triu_indices(n, 1)
    for _ in range(15):
        ctrl = Controller(sc, backend="daqp", form="sound")
        P, V = _inside_stop_set(ctrl, rng, sc.start)
        U_f = rng.uniform(-8, 8, (2, n))
        Ps, diags = run(ctrl, P, V, lambda *_, U_f=U_f: U_f, T=3.0)
        d = np.hypot(*(Ps[:, :, I] - Ps[:, :, J]).transpose(1, 0, 2))
        assert d.max() <= 5.0 + TOL and d.min() >= 1.35 - TOL
        assert not any(dg.infeasible for dg in diags)


def test_inactive_rows_return_clipped_nominal():
    ctrl = ctrl_for("sound")
    rng = np.random.default_rng(0)
    P = np.array([[0.0, 3.0, 1.5], [0.0, 0.0, 2.5]])
    for _ in range(50):
        U_f = rng.uniform(-8, 8, (2, 3)) * 0.05  # small: nothing comes close to a bound
        U, d = ctrl.filter(P, np.zeros((2, 3)), U_f)
        assert np.allclose(U, np.clip(U_f, -5, 5), atol=1e-7)
        assert d.active == [] and d.fallback == ""
    # beyond the box but along no row's direction of concern (robot 2 pulled away from the rest)
    U, _ = ctrl.filter(P, np.zeros((2, 3)), np.array([[0, 0, 0], [0, 0, 9.0]]))
    assert np.allclose(U, [[0, 0, 0], [0, 0, 5.0]], atol=1e-7)


def test_infeasible_hard_qp_uses_slack():
    """Inside the margin and closing at 3 m/s: no input within the box satisfies the row."""
    ctrl = ctrl_for("sound")
    P = np.array([[0.0, -1.5, -1.5], [0.0, -1.5, 1.5]])
    Pdot = np.array([[3.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    obs = static_obstacle(1.36, 0.0)(0)
    U, d = ctrl.filter(P, Pdot, np.zeros((2, 3)), obs)
    assert d.infeasible and d.fallback == "slack" and d.slack > 0
    assert U[0, 0] == pytest.approx(-5.0, abs=1e-6)  # brakes away from the obstacle at the limit
    assert ctrl.stats["infeasible"] == 1


def test_braking_fallback_when_everything_fails():
    ctrl = ctrl_for("sound")
    fail = QPResult(False, None, "forced failure", 0.0)
    ctrl.qp.solve = lambda *a: fail
    ctrl.qp.solve_slack = lambda *a: fail
    P = START.copy()
    Pdot = np.array([[1.0, -2.0, 0.01], [0.5, 0.0, -3.0]])
    U, d = ctrl.filter(P, Pdot, np.zeros((2, 3)))
    assert d.fallback == "brake"
    assert np.allclose(U, brake(Pdot, ctrl.alpha, ctrl.dt))
    assert not np.allclose(U, 0)  # braking, not coasting


def test_non_finite_input_brakes():
    ctrl = ctrl_for("sound")
    Pdot = np.array([[1.0, -2.0, 0.0], [0.5, 0.0, -3.0]])
    U, d = ctrl.filter(START, Pdot, np.full((2, 3), np.nan))
    assert d.fallback == "brake" and np.all(np.isfinite(U))
    assert np.allclose(U, brake(Pdot, ctrl.alpha, ctrl.dt))

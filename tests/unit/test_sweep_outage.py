"""A robot that stops answering while a moving obstacle comes on (issue 18).

A robot whose driver is killed or frozen, or all of them when the controller is gone, brakes
where it is (common.braking). Kept clear of a moving obstacle only by the braking row against
the obstacle itself, a robot in its path is hit: it would have stepped aside at the last moment.
Kept clear of the capsule the obstacle sweeps in cbf.outage_horizon s (RowBuilder._sweep), it
steps aside early, and an outage of up to that long finds it out of the way.

Scene: the unit triangle holding its pose; an obstacle at 0.7 m/s (paper-s2's speed) along the
line of robots 0 and 1. The outage: 2 s (SIGSTOP's in the chaos matrix), at several phases of
the approach.
"""

import dataclasses

import numpy as np
import pytest

from common.braking import brake
from common.scenario import load_scenario
from services.controller.cbf_rows import Obstacles, RowBuilder
from services.controller.core import Controller
from tools.sim import true_obstacles

from .conftest import make_scenario

DT, D_MIN, OUTAGE_S = 0.02, 1.35, 2.0
Q0, VQ, RADIUS = np.array([-9.0, 0.0]), np.array([0.7, 0.0]), 0.5


def head_on(horizon: float):
    return make_scenario(dt=DT, cbf={"outage_horizon": horizon},
                         obstacles=[{"center": Q0.tolist(), "radius": RADIUS, "velocity": VQ.tolist()}])


def clearance(sc, t0: float, who: list[int], t_end: float) -> float:
    """Smallest robot-obstacle centre distance minus D_min over a flexform-sim-like run of sc
    (its actuation noise included), the robots in who braking on their own for OUTAGE_S from t0
    (all of them: no controller at all)."""
    ctrl, rng = Controller(sc, backend="daqp"), np.random.default_rng(sc.seed)
    P, V, dt = sc.start.astype(float).copy(), np.zeros((2, sc.n)), sc.dt
    worst = np.inf
    for k in range(int(round(t_end / dt))):
        t = k * dt
        out = np.zeros(sc.n, bool)
        out[who] = t0 <= t < t0 + OUTAGE_S
        if out.all():
            U = brake(V, ctrl.alpha, dt)
        else:
            U, _ = ctrl.step(P, V, true_obstacles(sc, t), t, uncontrolled=out if out.any() else None)
            U = U.copy()
            U[:, out] = brake(V, ctrl.alpha, dt)[:, out]
        U += rng.uniform(-1.0, 1.0, size=U.shape) * (sc.noise * sc.alpha)[None, :]
        P, V = P + V * dt + 0.5 * U * dt * dt, V + U * dt
        q = true_obstacles(sc, t + dt).p
        worst = min(worst, float(np.min(np.hypot(P[0][:, None] - q[0], P[1][:, None] - q[1]))))
    return worst - sc.cbf.d_min_obstacle


@pytest.mark.parametrize("who", [[0], [0, 1, 2]], ids=["driver-0", "controller"])
def test_an_outage_in_a_moving_obstacles_path_keeps_d_min(who):
    phases = (9.0, 11.0, 13.0)  # before, at and after the late dodge the old rows leave it
    old = [clearance(head_on(0.0), t0, who, 20.0) for t0 in phases]
    new = [clearance(head_on(2.5), t0, who, 20.0) for t0 in phases]
    assert min(old) < -0.5, old  # hit: it stood in the obstacle's path when it stopped answering
    assert min(new) >= -1e-3, new


def test_static_obstacles_give_the_same_rows_bit_for_bit():
    sc = make_scenario(cbf={"form": "sound"})
    rng = np.random.default_rng(3)
    P, V = sc.start + rng.normal(0, 0.1, (2, 3)), rng.normal(0, 0.5, (2, 3))
    obs = Obstacles(np.array([[5.0, -4.0], [1.0, 6.0]]), np.array([[0.05, 0.0], [-0.05, 0.0]]),
                    np.array([0.5, 0.4]))  # below the sweep's minimum speed: a tracker's noise
    rows = [RowBuilder(dataclasses.replace(sc.cbf, outage_horizon=h), sc.alpha, sc.d_r, 2,
                       dt=sc.dt).build(P, V, obs) for h in (0.0, 2.5)]
    for a, b in zip(rows[0][:4], rows[1][:4], strict=True):
        assert np.array_equal(a, b)


def test_a_robot_ahead_of_a_moving_obstacle_is_held_off_its_capsules_front():
    sc = make_scenario()
    rb = RowBuilder(sc.cbf, sc.alpha, sc.d_r, 1, dt=sc.dt)
    P = np.array([[4.0, 20.0, 20.0], [0.0, 20.0, 23.0]])  # robot 0 3.9 m ahead of it, the others far
    obs = Obstacles(np.array([[0.0], [0.0]]), np.array([[1.0], [0.0]]), np.array([0.5]))
    _, _, h, d, _ = rb.build(P, np.zeros((2, 3)), obs)
    row = rb.labels.index(("agent_obstacle", 0, 0))
    # the capsule reaches 2.5 s x (1.0 - 0.1) m/s = 2.25 m ahead of the centre: 1.75 m to go
    assert d[row] == pytest.approx(4.0 - 2.25)
    # braking against that front point, which closes at the obstacle's 1 m/s
    assert h[row] == pytest.approx(np.sqrt(2 * rb.a_sound[row] * (1.75 - D_MIN - sc.cbf.margin)) - 1.0)


def test_paper_s2_robot_3_frozen_in_obstacle_0s_path():
    """The chaos matrix's paper-s2 failure in flexform sim's setting: robot 3 braking on its own
    for 2 s from t = 7 s (in realtime the kill came at 10 s; here 7 s is where it stood in
    obstacle 0's path), the controller planning around it."""
    def paper_s2(horizon: float):
        sc = load_scenario("paper-s2")
        return sc.replace(cbf=dataclasses.replace(sc.cbf, outage_horizon=horizon))

    assert clearance(paper_s2(0.0), 7.0, [3], 14.0) < -0.3  # measured 443 mm past D_min
    assert clearance(paper_s2(2.5), 7.0, [3], 14.0) >= 0.0

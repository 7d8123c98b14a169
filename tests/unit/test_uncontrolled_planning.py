"""The controller plans around a robot that does not obey (issue 18): its input is its own
watchdog's braking, not a decision variable, and the controlled robots carry every row with it.

Each rollout: robot 1 is uncontrolled and brakes at its limit (what the world does to a robot
without a driver); the others apply the filter's commands. Planned for as if it obeyed (the
old behaviour), the others count on its help and break the bound; planned around, they hold it.
"""

import numpy as np
import pytest

from common.braking import brake
from services.controller.core import Controller

from .conftest import make_scenario

D_MIN, D_MAX, DT = 1.35, 5.0, 0.01
UNCONTROLLED = np.array([False, True, False])


def rollout(P, Pdot, U_f, plan_around: bool, T=3.0):
    """Pair 0-1 distances over the rollout (robot 1 braking on its own, whatever it is told)."""
    ctrl = Controller(make_scenario(cbf={"d_min_agent": D_MIN, "d_max": D_MAX}), backend="daqp")
    d = []
    for _ in range(int(T / DT)):
        U, diag = ctrl.filter(P, Pdot, U_f, None, UNCONTROLLED if plan_around else None)
        assert np.all(np.isfinite(U))
        if plan_around:  # what it says robot 1 will do is what robot 1 does
            assert np.allclose(U[:, 1], brake(Pdot, ctrl.alpha, DT)[:, 1])
        U = U.copy()
        U[:, 1] = brake(Pdot, ctrl.alpha, DT)[:, 1]  # the robot's own watchdog
        P, Pdot = P + Pdot * DT + 0.5 * U * DT * DT, Pdot + U * DT
        d.append(float(np.hypot(*(P[:, 0] - P[:, 1]))))
    return np.array(d)


def closing():
    """Robot 0 at 3.5 m/s toward robot 1, which stands (and stays: it brakes)."""
    P = np.array([[0.0, 3.5, 1.5], [0.0, 0.0, 3.0]])
    V = np.array([[3.5, 0.0, 0.0], [0.0, 0.0, 0.0]])
    return P, V, np.array([[5.0, -5.0, 0.0], [0.0, 0.0, 0.0]])


def leaving():
    """Robot 0 at 3 m/s away from robot 1 near D_max; robot 1 coasting after it, braking."""
    P = np.array([[0.0, -3.6, -1.5], [0.0, 0.0, 1.0]])
    V = np.array([[3.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    return P, V, np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 0.0]])


def test_closing_on_a_braking_robot_keeps_d_min():
    P, V, U_f = closing()
    old = rollout(P, V, U_f, plan_around=False)
    new = rollout(P, V, U_f, plan_around=True)
    assert old.min() < D_MIN - 0.05, old.min()  # counted on robot 1 getting out of the way
    assert new.min() >= D_MIN - 1e-3, new.min()


def test_pulling_away_from_a_stopping_robot_keeps_d_max():
    P, V, U_f = leaving()
    old = rollout(P, V, U_f, plan_around=False)
    new = rollout(P, V, U_f, plan_around=True)
    assert old.max() > D_MAX + 0.05, old.max()  # counted on robot 1 following
    assert new.max() <= D_MAX + 1e-3, new.max()


@pytest.mark.parametrize("backend", ["cvxpy", "daqp"])
def test_both_backends_pin_the_uncontrolled_input(backend):
    sc = make_scenario(cbf={"d_min_agent": D_MIN, "d_max": D_MAX})
    ctrl = Controller(sc, backend=backend)
    P, V, U_f = closing()
    V[:, 0], V[:, 1] = (2.0, 0.0), (-0.04, 0.02)  # robot 1 creeping in, braking within the tick
    U, d = ctrl.filter(P, V, U_f, None, UNCONTROLLED)
    assert d.fallback == ""
    assert np.allclose(U[:, 1], brake(V, ctrl.alpha, DT)[:, 1])
    # the same tick from the other backend: the same answer
    other = Controller(sc, backend="daqp" if backend == "cvxpy" else "cvxpy")
    U2, _ = other.filter(P, V, U_f, None, UNCONTROLLED)
    assert np.allclose(U, U2, atol=1e-5)


def test_entering_the_margin_band_closing_stops_short_of_d_min():
    """paper-s1 with driver-0 frozen (realtime, seeds 1-3): robot 3, following at 0.25 m/s,
    entered the 3 cm margin band of a robot that had stopped; the band's restoring row alone
    slowed it at about (eps + restore_rate) v_r and it ended 3.8 mm past D_min (here: 18 mm).
    The band also brakes against D_min itself, so the pair stops at it at the latest."""
    margin = make_scenario().cbf.margin
    P = np.array([[0.0, D_MIN + margin - 0.001, 1.5], [0.0, 0.0, 4.0]])
    V = np.array([[0.25, 0.0, 0.0], [0.0, 0.0, 0.0]])
    U_f = np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    d = rollout(P, V, U_f, plan_around=True, T=2.0)
    assert d.min() >= D_MIN - 5e-4, d.min()


def test_a_pair_past_d_min_and_closing_stops_closing_at_its_authority():
    """Two hosts, 5 % loss: robot 1's uplink stalled 217 ms, the world's watchdog stopped it,
    and robot 2 (following it at the band's edge) was planned past D_min once the controller
    knew (its bound widened by robot 1's uncertainty). The restoring row alone asked
    (eps + restore_rate) |v_r| ~ 1.2 m/s^2 of its 3 and the pair closed 21 mm past D_min.
    Past the bound, a closing pair now stops closing at its braking authority."""
    sc = make_scenario(cbf={"d_min_agent": D_MIN, "d_max": D_MAX})
    depth, v = 0.01, 0.3
    P = np.array([[0.0, D_MIN - depth, 4.0], [0.0, 0.0, 1.0]])  # robot 0 behind robot 1, 1 cm past D_min
    V = np.array([[v, 0.0, 0.0], [0.0, 0.0, 0.0]])
    U_f = np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # the nominal pushes on
    ctrl = Controller(sc, backend="daqp")
    U, _ = ctrl.filter(P, V, U_f, None, UNCONTROLLED)
    authority = sc.cbf.brake_fraction * float(sc.alpha[0])  # robot 1 is pinned: robot 0's share only
    assert -U[0, 0] >= 0.99 * authority, (U[:, 0], authority)
    d = rollout(P, V, U_f, plan_around=True, T=1.0)
    # it stops within its braking distance at that authority (plus a period's travel), then reopens
    assert d.min() >= D_MIN - depth - v * v / (2 * authority) - v * DT, d.min()
    assert d[-1] > d.min()

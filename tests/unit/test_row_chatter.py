"""The sound rows in discrete time: a pair held at its bound by a nominal input that keeps
pushing past it settles, instead of chattering tick to tick (the collision rows' opening-side
gain a/sqrt(2a gap) is capped at 1/dt, cbf_rows._sound_rows; the overstretch rows have no
such gain, cbf_rows._stop_rows)."""

import numpy as np
import pytest

from services.controller.core import Controller

from .conftest import make_scenario

DT = 0.01


def held_at_the_bound(cap: bool, push):
    """Input changes (max over robots and axes, per tick) of a pair pushed against a bound."""
    ctrl = Controller(make_scenario(), backend="daqp")
    if not cap:
        ctrl.rows._gain_cap = None
    P = np.array([[0.0, 3.0, 1.5], [0.0, 0.0, 2.5]])
    Pdot = np.zeros_like(P)
    U_f, Us, d = push, [], []
    for _ in range(int(4.0 / DT)):
        U, _ = ctrl.filter(P, Pdot, U_f)
        Us.append(U)
        P, Pdot = P + Pdot * DT + 0.5 * U * DT * DT, Pdot + U * DT
        d.append(np.hypot(*(P[:, 0] - P[:, 1])))
    dU = np.abs(np.diff(np.array(Us), axis=0)).max(axis=(1, 2))
    return dU[-200:], np.array(d)  # the last 2 s: at the bound


@pytest.mark.parametrize("push,bound", [
    (np.array([[-5.0, 5.0, 0.0], [0.0, 0.0, 0.0]]), ("max", 5.0)),  # pulled apart: D_max
    (np.array([[5.0, -5.0, 0.0], [0.0, 0.0, 0.0]]), ("min", 1.35)),  # pushed together: D_min
])
def test_a_pair_pushed_against_its_bound_settles(push, bound):
    dU, d = held_at_the_bound(True, push)
    kind, D = bound
    assert (d <= D + 1e-3).all() if kind == "max" else (d >= D - 1e-3).all()
    assert dU.max() < 0.05, dU.max()  # settled: the input barely moves


def input_jumps(cap: bool) -> int:
    """Ticks whose input changes by more than 1 m/s^2, in the first 10 s of `unreachable`
    (its overstretch row holds robots 0 and 2 at D_max against the nominal from t ~ 4 s)."""
    import services.controller.cbf_rows as cbf_rows
    from common.scenario import load_scenario
    from tools.sim import run_sim

    sc = load_scenario("unreachable").replace(t_max=10.0)
    orig = cbf_rows.RowBuilder.__init__

    def no_cap(self, *a, **k):
        orig(self, *a, **k)
        self._gain_cap = None

    if not cap:
        cbf_rows.RowBuilder.__init__ = no_cap
    try:
        U = run_sim(sc, backend="daqp").trajectory["U"]
    finally:
        cbf_rows.RowBuilder.__init__ = orig
    return int((np.abs(np.diff(U, axis=0)).max(axis=(1, 2)) > 1.0).sum())


def test_a_scene_held_at_d_max_does_not_chatter():
    """The sound overstretch rows are the common stop's (cbf_rows._stop_rows): no velocity gain
    that grows near the bound, so nothing to cap. With the pairwise rows they replaced, the
    uncapped run jumped on 833 ticks of 30 s. Measured now: one jump (1.36 m/s^2 at t = 0.08 s,
    the start's transient), cap or not."""
    assert input_jumps(cap=True) <= 1
    assert input_jumps(cap=False) <= 1

"""Sound rows restore: a pair past its bound comes back, at a bounded rate, and a disturbance
within cbf.accel_error never drives it deeper (issue 12: inside the margin the old rows only
stopped the gap from closing further, so small disturbances ratcheted it)."""

import numpy as np
import pytest

from services.controller.core import Controller

from .conftest import make_scenario

D_MIN, D_MAX, W = 1.35, 5.0, 0.3  # bounds [m], the acceleration error per robot [m/s^2]
DT = 0.01
# Stated: back inside the bound within this time. The row drives h = sgn v_r - k depth to 0 at
# rate eps, then depth decays as exp(-k t): from 2 cm past the bound + the 3 cm margin to the
# bound takes ln(5/3)/k = 0.51 s at k = 1/s, after a transient of ~1/eps (1/3 s for collision
# rows, 1 s for overstretch rows: eps_max = 1). Measured: 0.85 s and 1.38 s.
RETURN_S = 2.0


def closed_loop(P0, U_f, sign, accel_error, T=4.0):
    """Robots 0 and 1 under the filter with a worst-case disturbance of norm W per robot along
    the pair's line (sign +1 pushes them together, -1 apart); returns d_01 per tick."""
    sc = make_scenario(cbf={"accel_error": accel_error, "d_min_agent": D_MIN, "d_max": D_MAX})
    ctrl = Controller(sc, backend="daqp")
    P, Pdot = P0.copy(), np.zeros_like(P0)
    d = [float(np.hypot(*(P[:, 0] - P[:, 1])))]
    for _ in range(int(T / DT)):
        U, diag = ctrl.filter(P, Pdot, U_f)
        assert diag.fallback == "", diag.fallback  # the restoring row is feasible: no slack
        n = (P[:, 0] - P[:, 1]) / np.hypot(*(P[:, 0] - P[:, 1]))
        U = U.copy()
        U[:, 0] -= sign * W * n
        U[:, 1] += sign * W * n
        P, Pdot = P + Pdot * DT + 0.5 * U * DT * DT, Pdot + U * DT
        d.append(float(np.hypot(*(P[:, 0] - P[:, 1]))))
    return np.array(d)


def squeezed():
    """Robots 0, 1 2 cm closer than D_min, pushed together at the box limit; robot 2 aside."""
    P0 = np.array([[0.0, D_MIN - 0.02, 0.7], [0.0, 0.0, 2.0]])
    return P0, np.array([[5.0, -5.0, 0.0], [0.0, 0.0, 0.0]])


def stretched():
    """Robots 0, 1 2 cm farther than D_max, pulled apart at the box limit; robot 2 between."""
    P0 = np.array([[0.0, D_MAX + 0.02, 2.5], [0.0, 0.0, 1.0]])
    return P0, np.array([[-5.0, 5.0, 0.0], [0.0, 0.0, 0.0]])


@pytest.mark.parametrize("case,sign,past", [(squeezed, 1.0, lambda d: D_MIN - d),
                                            (stretched, -1.0, lambda d: d - D_MAX)])
def test_a_pair_past_its_bound_returns_and_never_goes_deeper(case, sign, past):
    P0, U_f = case()
    d = closed_loop(P0, U_f, sign, accel_error=W)
    depth = past(d)  # > 0: past the bound
    assert depth[0] == pytest.approx(0.02)
    assert depth.max() <= depth[0] + 1e-9  # never deeper, disturbance and all
    k = int(RETURN_S / DT)
    assert (depth[k:] <= 0.0).all(), f"still {depth[k:].max() * 1e3:.1f} mm past at {RETURN_S} s"
    assert (np.diff(depth[: k // 3]) < 0).all()  # it decays from the first tick, no ratchet


@pytest.mark.parametrize("case,sign,past", [(squeezed, 1.0, lambda d: D_MIN - d),
                                            (stretched, -1.0, lambda d: d - D_MAX)])
def test_without_the_error_bound_the_same_disturbance_deepens_it_first(case, sign, past):
    """accel_error is what makes it robust: planned for no error, the worst case gains at first."""
    P0, U_f = case()
    depth = past(closed_loop(P0, U_f, sign, accel_error=0.0, T=0.5))
    assert depth.max() > depth[0] + 1e-6

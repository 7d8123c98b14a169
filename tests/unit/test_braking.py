"""common.braking: maximum braking inside ||U_i||_inf <= alpha_i, checked on an exact ZOH double integrator."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from common.braking import brake, braking_distance


def simulate_brake(v0, alpha, dt, max_steps=100_000):
    """Brake a double integrator with exact ZOH from (p=0, v0) until v == 0 exactly.

    Returns (p_final, steps, us, vs): p advances by v dt + u dt^2 / 2, v by u dt.
    """
    p = np.zeros_like(np.asarray(v0, float))
    v = np.array(v0, float)
    us, vs = [], [v.copy()]
    for step in range(1, max_steps + 1):
        u = brake(v, alpha, dt)
        p = p + v * dt + 0.5 * u * dt * dt
        v = v + u * dt
        us.append(u)
        vs.append(v.copy())
        if np.all(v == 0):
            return p, step, np.array(us), np.array(vs)
    raise AssertionError(f"not at rest after {max_steps} steps: v={v}")


# ---------------------------------------------------------------- single calls


def test_far_from_rest_brakes_at_the_limit_against_the_velocity():
    u = brake(np.array([3.0, -2.0]), 5.0, 0.01)
    np.testing.assert_array_equal(u, [-5.0, 5.0])


def test_landing_step_stops_exactly():
    v = np.array([0.03, -0.01])
    u = brake(v, 5.0, 0.01)
    np.testing.assert_allclose(u, [-3.0, 1.0])
    np.testing.assert_array_equal(v + u * 0.01, [0.0, 0.0])


def test_at_rest_stays_at_rest():
    np.testing.assert_array_equal(brake(np.zeros(2), 5.0, 0.01), [0.0, 0.0])
    np.testing.assert_array_equal(brake(np.zeros((2, 4)), 5.0, 0.03), np.zeros((2, 4)))


def test_team_uses_each_robots_alpha():
    Pdot = np.array([[1.0, 1.0, -1.0], [0.0, 0.05, 0.0]])
    U = brake(Pdot, np.array([1.0, 2.0, 3.0]), 0.1)
    np.testing.assert_allclose(U, [[-1.0, -2.0, 3.0], [0.0, -0.5, 0.0]])
    U_scalar = brake(Pdot, 2.0, 0.1)
    np.testing.assert_allclose(U_scalar, [[-2.0, -2.0, 2.0], [0.0, -0.5, 0.0]])


def test_non_finite_velocity_brakes_where_the_sign_is_known():
    np.testing.assert_array_equal(brake(np.array([np.inf, np.nan]), 2.0, 0.01), [-2.0, 0.0])
    np.testing.assert_array_equal(brake(np.array([-np.inf, 0.5]), 2.0, 0.01), [2.0, -2.0])
    U = brake(np.array([[np.nan, -np.inf], [np.inf, 0.0]]), np.array([1.0, 3.0]), 0.01)
    np.testing.assert_array_equal(U, [[0.0, 3.0], [-1.0, 0.0]])


@pytest.mark.parametrize("dt", [0.0, -0.01, math.nan, math.inf])
def test_bad_dt_is_refused(dt):
    with pytest.raises(ValueError, match="dt"):
        brake(np.ones(2), 1.0, dt)


@pytest.mark.parametrize("alpha", [-1.0, math.nan, np.array([1.0, 2.0])])
def test_bad_alpha_is_refused(alpha):
    with pytest.raises(ValueError, match="alpha"):
        brake(np.ones((2, 3)), alpha, 0.01)


def test_braking_distance_per_axis_and_norm():
    v = np.array([[1.0, 2.0], [-3.0, 0.0]])
    a = np.array([1.0, 2.0])
    np.testing.assert_allclose(braking_distance(v, a), [[0.5, 1.0], [4.5, 0.0]])
    np.testing.assert_allclose(braking_distance(v, a, norm=True), [math.hypot(0.5, 4.5), 1.0])
    assert braking_distance(2.0, 1.0) == 2.0
    np.testing.assert_array_equal(braking_distance(np.array([1.0, 0.0]), 0.0), [np.inf, 0.0])


# ---------------------------------------------------------------- closed loop


@pytest.mark.parametrize("dt", [0.01, 0.03])
@pytest.mark.parametrize("v0", [[2.0, -0.7], [0.013, 4.99], [-3.3333, 0.0], [1e-9, -1e-9]])
def test_zoh_braking_stops_within_the_braking_distance_without_reversing(v0, dt):
    alpha = 5.0
    v0 = np.array(v0)
    p, steps, us, vs = simulate_brake(v0, alpha, dt)
    assert np.all(np.abs(us) <= alpha)
    assert np.all(vs * v0 >= 0), "velocity changed sign"
    assert np.all(np.diff(np.abs(vs), axis=0) <= 0), "|v| grew"
    # Maximal braking: never shorter than the continuous v^2/(2a); the gentler landing
    # step adds at most a dt^2 / 8 (well inside one step, a dt^2).
    d = braking_distance(v0, alpha)
    assert np.all(p * np.sign(v0) >= d * (1 - 1e-12) - 1e-15)
    assert np.all(np.abs(p) <= d + alpha * dt**2 / 8 + 1e-12)
    assert steps <= math.ceil(np.max(np.abs(v0)) / (alpha * dt)) + 1
    # ... and then it stays put.
    np.testing.assert_array_equal(brake(vs[-1], alpha, dt), [0.0, 0.0])


def test_zoh_braking_of_a_team_with_different_limits():
    alpha = np.array([1.0, 5.0, 10.0])
    V0 = np.array([[2.0, -2.0, 0.5], [1.0, 3.0, -4.0]])
    P, steps, Us, Vs = simulate_brake(V0, alpha, 0.01)
    assert np.all(np.abs(Us) <= alpha[None, None, :])
    assert np.all(Vs * V0 >= 0)
    d = braking_distance(V0, alpha)
    assert np.all(np.abs(P) >= d * (1 - 1e-12))
    assert np.all(np.abs(P) <= d + alpha * 0.01**2 / 8 + 1e-12)
    # The slowest robot (alpha 1, |v| 2) sets the count: 200 saturated steps.
    assert steps == 200


# ---------------------------------------------------------------- properties

finite_v = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
alphas = st.floats(0.1, 20.0)
dts = st.floats(1e-3, 0.1)


@settings(max_examples=400, deadline=None)
@given(v=finite_v, alpha=alphas, dt=dts)
def test_property_one_step(v, alpha, dt):
    u = brake(np.array([v, -v]), alpha, dt)
    assert np.all(np.abs(u) <= alpha)
    v1 = np.array([v, -v]) + u * dt
    assert np.all(np.abs(v1) <= abs(v)), "braking sped the robot up"
    assert np.all(v1 * np.array([v, -v]) >= 0), "braking reversed the robot"
    if abs(v) > alpha * dt * (1 + 1e-12):
        assert np.all(np.abs(u) == alpha)  # far from rest: at the limit
    else:
        # Landing step: exactly 0 unless no double does that; then a few ulp, same sign.
        assert np.all(np.abs(v1) <= 4 * np.spacing(abs(v)))


@settings(max_examples=100, deadline=None)
@given(v=st.floats(-2.0, 2.0, allow_nan=False), alpha=st.floats(0.5, 20.0),
       dt=st.floats(0.005, 0.1))
def test_property_comes_to_rest_without_reversing(v, alpha, dt):
    v0 = np.array([v, 0.5 * v])
    n = math.ceil(abs(v) / (alpha * dt)) + 1  # saturated steps + the landing step
    _, steps, _, vs = simulate_brake(v0, alpha, dt)
    assert np.all(vs * v0 >= 0), "velocity changed sign"
    # After the landing step at most a few ulp remain (none in most cases, see
    # the test below); rounding alone then takes them to exactly 0.
    assert np.all(np.abs(vs[min(n, steps)]) <= 4 * np.spacing(alpha * dt))
    assert steps <= n + 40


@pytest.mark.parametrize("dt", [0.01, 0.03])
def test_typical_velocities_come_to_exact_rest(dt):
    rng = np.random.default_rng(7)
    alpha = 5.0
    # Within reach of one step: lands on exactly 0 in that step, except where no
    # double does (about 1 in 9 at dt 0.01); then a few ulp, same sign, gone next step.
    V0 = rng.uniform(-alpha * dt, alpha * dt, size=(2, 5000))
    V1 = V0 + brake(V0, alpha, dt) * dt
    assert np.mean(V1 == 0) > 0.8
    assert np.all(V1 * V0 >= 0) and np.all(np.abs(V1) <= 4 * np.spacing(np.abs(V0)))
    np.testing.assert_array_equal(V1 + brake(V1, alpha, dt) * dt, np.zeros_like(V1))
    # From afar: the saturated steps, the landing, at most one clean-up step of ulps.
    for v0 in rng.uniform(-3.0, 3.0, size=(100, 2)):
        _, steps, _, vs = simulate_brake(v0, alpha, dt)
        n = math.ceil(np.max(np.abs(v0)) / (alpha * dt))
        assert n <= steps <= n + 1
        assert np.all(np.abs(vs[n]) <= 4 * np.spacing(alpha * dt))


@settings(max_examples=100, deadline=None)
@given(v=st.lists(st.one_of(finite_v, st.just(math.inf), st.just(-math.inf), st.just(math.nan)),
                  min_size=2, max_size=2), alpha=alphas, dt=dts)
def test_property_non_finite_never_exceeds_alpha(v, alpha, dt):
    u = brake(np.array(v), alpha, dt)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= alpha)
    for vi, ui in zip(v, u, strict=True):
        if math.isnan(vi):
            assert ui == 0.0
        elif vi != 0:
            assert ui * vi <= 0  # always against the velocity

"""The controller's handling of stale inputs (DESIGN §5): predict_state, obstacles_from_tracks."""

from __future__ import annotations

import numpy as np
import pytest

from common.braking import braking_distance
from common.messages import Track, Tracks
from services.controller.stale import median_ticks, obstacles_from_tracks, predict_state

DT, ALPHA = 0.01, 5.0


def integrate(p, v, us):
    p, v = np.array(p, float), np.array(v, float)
    for u in us:
        p, v = p + v * DT + 0.5 * u * DT * DT, v + u * DT
    return p, v


def test_held_command_then_braking_like_the_driver_watchdog():
    u = np.array([1.0, -2.0])
    p, v = predict_state([0, 0], [1, 0], u, 10, 4, ALPHA, DT)
    p4, v4 = integrate([0, 0], [1, 0], [u] * 4)
    assert np.allclose(p, predict_state(p4, v4, u, 6, 0, ALPHA, DT)[0])
    assert np.allclose(predict_state([0, 0], [1, 0], u, 3, 3, ALPHA, DT), integrate([0, 0], [1, 0], [u] * 3))


def test_per_tick_commands_are_replayed_and_a_gap_means_braking():
    rng = np.random.default_rng(0)
    us = rng.uniform(-ALPHA, ALPHA, (8, 2))
    assert np.allclose(predict_state([1, 2], [0.5, 0.1], us, 8, 8, ALPHA, DT), integrate([1, 2], [0.5, 0.1], us))
    gap = us.copy()
    gap[5:] = np.nan  # no command sent for those periods: the driver brakes
    p, v = predict_state([1, 2], [0.5, 0.1], gap, 8, 8, ALPHA, DT)
    p5, v5 = integrate([1, 2], [0.5, 0.1], us[:5])
    assert np.allclose((p, v), predict_state(p5, v5, us[0], 3, 0, ALPHA, DT))


def test_a_robot_without_driver_is_predicted_braking_to_rest_within_its_braking_distance():
    v0 = np.array([2.0, -1.5])
    p, v = predict_state([0, 0], v0, np.zeros((0, 2)), 500, 0, ALPHA, DT)
    assert np.allclose(v, 0.0)
    reach = braking_distance(v0, ALPHA) + ALPHA * DT * DT
    assert np.all(np.abs(p) <= reach) and np.all(np.sign(p) == np.sign(v0))


def tracks(v, age=0.0, sigma=0.0):
    cov = np.diag([sigma**2] * 4).ravel().tolist()
    return Tracks(tick=10, t=0.1, tracks=[Track(id=0, p=(1.0, 2.0), v=tuple(v), r=0.6, cov=cov, age=age)])


def test_fresh_tracks_are_taken_as_they_are():
    ob = obstacles_from_tracks(tracks((0.5, 0.0)), 0.0)
    assert np.allclose(ob.p[:, 0], [1.0, 2.0]) and np.allclose(ob.inflate, 0.0) and ob.r[0] == 0.6
    assert obstacles_from_tracks(None, 1.0).m == 0


def test_stale_tracks_are_extrapolated_and_inflated_by_what_they_could_have_moved_unseen():
    ob = obstacles_from_tracks(tracks((0.6, -0.8), age=0.1, sigma=0.01), 0.3)
    assert np.allclose(ob.p[:, 0], [1.0 + 0.18, 2.0 - 0.24])
    assert ob.inflate[0] == pytest.approx(3 * (0.01 + 0.01 * 0.3) + 1.0 * (0.1 + 0.3))
    static = obstacles_from_tracks(tracks((0.0, 0.0), age=0.5), 0.3)
    assert np.allclose(static.inflate, 0.0)  # a still obstacle grows only with its uncertainty
    assert obstacles_from_tracks(tracks((3.0, 0.0)), 60.0).inflate[0] == 2.0  # capped


def test_median_ticks_is_numpys_median_truncated():
    rng = np.random.default_rng(5)
    for n in range(1, 60):
        x = rng.integers(0, 8, n).tolist()
        assert median_ticks(x) == int(np.median(x)), x
    assert median_ticks([0, 3]) == 1 and median_ticks([2]) == 2

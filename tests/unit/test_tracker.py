"""services.tracker.core: constant-velocity Kalman tracking of noisy, missed obstacle detections."""

import math

import numpy as np
import pytest

from services.tracker.core import Track, TrackerCore


def run(tracker, dt, T, truth, sigma, rng, seen=lambda k, t: True, oid=1, r=0.6):
    """Feed detections of `truth(t) -> (p, v)` for T seconds; yield (t, p, v, tracks)."""
    for k in range(int(round(T / dt)) + 1):
        t = k * dt
        p, v = truth(t)
        dets = [(oid, p + rng.normal(0.0, sigma, 2), r)] if seen(k, t) else []
        yield t, p, v, tracker.update(t, dets)


def constant_velocity(p0, v):
    p0, v = np.asarray(p0, float), np.asarray(v, float)
    return lambda t: (p0 + v * t, v)


def assert_spd(cov):
    np.testing.assert_array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0


# ---------------------------------------------------------------- convergence


@pytest.mark.parametrize("dt", [0.01, 0.03])  # 100 Hz and 33 Hz
@pytest.mark.parametrize("sigma", [0.01, 0.02])
@pytest.mark.parametrize("seed", range(4))
def test_constant_velocity_obstacle_is_tracked_within_one_second(dt, sigma, seed):
    rng = np.random.default_rng(seed)
    v = rng.uniform(-0.8, 0.8, 2)
    tr = TrackerCore(dt, sigma_meas=sigma)
    worst_v = worst_p = 0.0
    for t, p, vt, tracks in run(tr, dt, 4.0, constant_velocity(rng.uniform(-5, 5, 2), v), sigma, rng):
        assert len(tracks) == 1
        if t >= 1.0 - 1e-9:
            worst_v = max(worst_v, np.linalg.norm(tracks[0].v - vt))
            worst_p = max(worst_p, np.linalg.norm(tracks[0].p - p))
    assert worst_v < 0.05, f"velocity error {worst_v:.3f} m/s after 1 s"
    assert worst_p < 2.5 * sigma  # filtered: better than a raw 2-D detection
    assert tr.resets == 0  # no false maneuver alarms on a constant-velocity target


def test_filter_really_estimates_velocity():
    """The first track starts at v = 0: an early estimate is far off, a late one is not."""
    rng = np.random.default_rng(3)
    tr = TrackerCore(0.01, sigma_meas=0.02)
    errs = {round(t, 2): np.linalg.norm(tk[0].v - v)
            for t, _, v, tk in run(tr, 0.01, 1.0, constant_velocity([0, 0], [0.6, -0.4]), 0.02, rng)}
    assert errs[0.0] == pytest.approx(math.hypot(0.6, 0.4))
    assert errs[1.0] < 0.05 < errs[0.05]


# ---------------------------------------------------------------- misses and gaps


@pytest.mark.parametrize("dt", [0.01, 0.03])
@pytest.mark.parametrize("seed", range(3))
def test_thirty_percent_misses_are_predicted_through(dt, seed):
    rng = np.random.default_rng(100 + seed)
    miss = np.random.default_rng(200 + seed)
    tr = TrackerCore(dt, sigma_meas=0.02)
    truth = constant_velocity([1.0, -2.0], [0.5, -0.5])
    worst = 0.0
    missed_ticks = 0
    for t, p, v, tracks in run(tr, dt, 4.0, truth, 0.02, rng,
                               seen=lambda k, t: k == 0 or miss.random() > 0.3):
        (tk,) = tracks
        missed_ticks += tk.age > 0
        if t >= 1.0 - 1e-9:
            worst = max(worst, np.linalg.norm(tk.v - v))
            assert np.linalg.norm(tk.p - p) < 0.05
    assert missed_ticks > 0.2 * 4.0 / dt
    assert worst < 0.05


@pytest.mark.parametrize("dt", [0.01, 0.03])
def test_half_second_gap_coasts_grows_covariance_and_recovers(dt):
    rng = np.random.default_rng(5)
    tr = TrackerCore(dt, sigma_meas=0.02)
    truth = constant_velocity([0.0, 0.0], [0.4, 0.3])
    gap = (2.0, 2.5)
    traces = []
    last_seen = 0.0
    for t, p, v, tracks in run(tr, dt, 4.0, truth, 0.02, rng,
                               seen=lambda k, t: not gap[0] <= t < gap[1] - 1e-9):
        (tk,) = tracks
        assert_spd(tk.cov)
        if gap[0] <= t < gap[1] - 1e-9:
            traces.append(np.trace(tk.cov))
            assert tk.age == pytest.approx(t - last_seen, abs=1e-9)
            assert np.linalg.norm(tk.p - p) < 0.05  # coasting along the right line
        else:
            assert tk.age == 0
            last_seen = t
        if t >= gap[1] + 0.2:
            assert np.linalg.norm(tk.v - v) < 0.05
            assert np.linalg.norm(tk.p - p) < 0.04
    assert len(traces) >= round(0.5 / dt) - 1
    assert np.all(np.diff(traces) > 0), "covariance must grow while unseen"
    assert tr.resets == 0  # the predicted track still explains the detection after the gap


# ---------------------------------------------------------------- track life cycle


def test_new_obstacle_mid_run_gets_its_own_track():
    tr = TrackerCore(0.01)
    tr.update(0.0, [(1, np.array([0.0, 0.0]), 0.5)])
    for k in range(1, 100):
        tr.update(k * 0.01, [(1, np.array([0.0, 0.0]), 0.5)])
    tracks = tr.update(1.0, [(1, np.array([0.0, 0.0]), 0.5), (4, np.array([3.0, -1.0]), 0.8)])
    assert [tk.id for tk in tracks] == [1, 4]
    new = tracks[1]
    assert isinstance(new, Track)
    np.testing.assert_array_equal(new.p, [3.0, -1.0])
    np.testing.assert_array_equal(new.v, [0.0, 0.0])
    assert (new.r, new.age, new.hits) == (0.8, 0.0, 1)
    assert new.cov[2, 2] > 100 * tracks[0].cov[2, 2]  # velocity still unknown
    assert tracks[0].hits == 101


def test_track_unseen_for_drop_after_is_dropped():
    dt = 0.03
    tr = TrackerCore(dt, drop_after=0.3)
    tr.update(0.0, [(2, np.array([1.0, 1.0]), 0.5), (3, np.array([5.0, 5.0]), 0.5)])
    kept = []
    for k in range(1, 20):
        tracks = tr.update(k * dt, [(3, np.array([5.0, 5.0]), 0.5)])
        kept.append(2 in [tk.id for tk in tracks])
    # age 0.27 at tick 9 -> kept; age 0.30 at tick 10 -> dropped, and stays dropped.
    assert kept == [True] * 9 + [False] * 10
    assert tr.dropped == 1
    tracks = tr.update(20 * dt, [(2, np.array([9.0, 9.0]), 0.5)])
    back = next(tk for tk in tracks if tk.id == 2)
    assert back.hits == 1
    np.testing.assert_array_equal(back.p, [9.0, 9.0])  # a fresh track, not the old one


def test_every_tick_publishes_predicted_tracks_without_detections():
    tr = TrackerCore(0.01)
    truth = constant_velocity([0.0, 0.0], [1.0, -2.0])
    for k in range(101):  # noise-free detections for 1 s: the velocity has converged
        (seen,) = tr.update(k * 0.01, [(1, truth(k * 0.01)[0], 0.5)])
    np.testing.assert_allclose(seen.v, [1.0, -2.0], atol=0.05)
    (tk,) = tr.update(1.1, [])
    np.testing.assert_allclose(tk.p, seen.p + 0.1 * seen.v, rtol=0, atol=1e-12)  # coasts on its velocity
    np.testing.assert_array_equal(tk.v, seen.v)
    assert tk.age == pytest.approx(0.1) and tk.hits == seen.hits
    assert tk.cov[0, 0] > seen.cov[0, 0]


# ---------------------------------------------------------------- radius and bad input


def test_radius_is_the_running_mean_of_detected_radii():
    tr = TrackerCore(0.01, r_default=0.9)
    p = np.array([1.0, 1.0])
    assert tr.update(0.00, [(1, p, None)])[0].r == 0.9  # none given yet
    assert tr.update(0.01, [(1, p, 0.5)])[0].r == 0.5
    assert tr.update(0.02, [(1, p, 0.7)])[0].r == pytest.approx(0.6)
    assert tr.update(0.03, [(1, p)])[0].r == pytest.approx(0.6)  # 2-tuple: no radius
    assert tr.update(0.04, [(1, p, 0.9)])[0].r == pytest.approx(0.7)


def test_bad_detections_are_ignored_and_counted():
    tr = TrackerCore(0.01)
    good = (7, np.array([1.0, 2.0]), 0.5)
    tracks = tr.update(0.0, [
        (1, np.array([math.nan, 0.0]), 0.5),
        (2, np.array([0.0, math.inf]), 0.5),
        (3, np.array([0.0, 0.0]), math.nan),
        (4, np.array([0.0, 0.0, 0.0]), 0.5),
        (5, np.array([0.0, 0.0]), -0.1),
        (True, np.array([0.0, 0.0]), 0.5),
        ("x", np.array([0.0, 0.0]), 0.5),
        (6, "here", 0.5),
        42,
        good,
    ])
    assert [tk.id for tk in tracks] == [7]
    assert tr.rejected == {"non_finite": 3, "bad_shape": 3, "bad_radius": 1, "bad_id": 2}


def test_late_update_is_ignored():
    tr = TrackerCore(0.01)
    tr.update(0.5, [(1, np.array([0.0, 0.0]), 0.5)])
    before = tr.tracks()[0]
    after = tr.update(0.4, [(1, np.array([9.0, 9.0]), 0.5)])[0]
    np.testing.assert_array_equal(after.p, before.p)
    assert after.hits == 1 and tr.rejected["late_update"] == 1
    assert tr.update(math.nan, [])[0].hits == 1 and tr.rejected["bad_time"] == 1


def test_two_detections_of_one_id_in_a_tick_both_count():
    tr = TrackerCore(0.01, sigma_meas=0.02)
    (tk,) = tr.update(0.0, [(1, np.array([0.0, 0.0]), 0.5), (1, np.array([0.02, 0.0]), 0.7)])
    assert tk.hits == 2 and tk.r == pytest.approx(0.6)
    assert tk.p[0] == pytest.approx(0.01)  # two equal-weight measurements -> their mean
    assert tk.cov[0, 0] == pytest.approx(0.02**2 / 2)


# ---------------------------------------------------------------- maneuvers and robustness


@pytest.mark.parametrize("dt", [0.01, 0.03])
def test_velocity_change_is_followed(dt):
    rng = np.random.default_rng(11)
    v1, v2 = np.array([0.5, -0.5]), np.array([-0.5, 0.3])

    def corner(t):  # a scripted path with one waypoint at t = 3 s
        return (v1 * t, v1) if t < 3.0 else (v1 * 3.0 + v2 * (t - 3.0), v2)

    tr = TrackerCore(dt, sigma_meas=0.02)
    for t, p, v, (tk,) in run(tr, dt, 5.5, corner, 0.02, rng):
        if t >= 3.0 + 1.5:
            assert np.linalg.norm(tk.v - v) < 0.05
        if t >= 3.0:
            assert np.linalg.norm(tk.p - p) < 0.15
    assert tr.resets >= 1


def test_covariance_stays_symmetric_positive_definite_when_badly_conditioned():
    # Near-perfect sensor, huge velocity prior, fast target: the plain P - KHP update
    # loses definiteness here within a few ticks (checked); the Joseph form does not.
    for seed in range(3):
        rng = np.random.default_rng(seed)
        tr = TrackerCore(0.01, sigma_meas=1e-8, accel_psd=1e-6, sigma_v0=100.0)
        truth = constant_velocity([1e3, -1e3], [30.0, -20.0])
        for _, _, _, (tk,) in run(tr, 0.01, 2.0, truth, 1e-8, rng):
            assert_spd(tk.cov)
        assert np.linalg.norm(tk.v - [30.0, -20.0]) < 1e-3


def test_covariance_matches_a_textbook_filter_and_shrinks_on_a_static_obstacle():
    # Predict-only and correct-only calls at the same t expose both halves of each step;
    # each must match a plain numpy Kalman filter, and a correction never adds uncertainty.
    dt, sigma, q, sigma_v0 = 0.01, 0.02, 2e-4, 2.0
    tr = TrackerCore(dt, sigma_meas=sigma, accel_psd=q, sigma_v0=sigma_v0)
    F = np.eye(4) + np.kron([[0.0, dt], [0.0, 0.0]], np.eye(2))
    Q = q * np.kron([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]], np.eye(2))
    H, R = np.eye(2, 4), sigma**2 * np.eye(2)
    P = np.diag([sigma**2] * 2 + [sigma_v0**2] * 2)
    rng = np.random.default_rng(7)
    (tk,) = tr.update(0.0, [(1, rng.normal(0.0, sigma, 2), 0.5)])
    np.testing.assert_array_equal(tk.cov, P)
    first = tk.cov
    for k in range(1, 300):
        (pred,) = tr.update(k * dt, [])
        (post,) = tr.update(k * dt, [(1, rng.normal(0.0, sigma, 2), 0.5)])
        P = F @ P @ F.T + Q
        np.testing.assert_allclose(pred.cov, P, rtol=1e-9, atol=1e-15)
        K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
        P = (np.eye(4) - K @ H) @ P
        np.testing.assert_allclose(post.cov, P, rtol=1e-8, atol=1e-15)
        assert_spd(post.cov)
        assert np.linalg.eigvalsh(pred.cov - post.cov).min() > -1e-15
    assert post.cov[0, 0] < 0.1 * first[0, 0] and post.cov[2, 2] < 1e-4 * first[2, 2]
    assert post.hits == 300 and tr.resets == 0


@pytest.mark.parametrize("kw", [dict(sigma_meas=0.0), dict(accel_psd=-1.0), dict(drop_after=math.nan),
                                dict(r_default=0.0)])
def test_bad_parameters_are_refused(kw):
    with pytest.raises(ValueError):
        TrackerCore(0.01, **kw)

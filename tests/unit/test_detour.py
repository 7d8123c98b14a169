"""The centroid's detour (services/controller/detour.py): the paper's nominal where the
straight line is free, a way around the obstacles where it is not, and the deadlock it
removes (campaign scene 8 of seed 1: stuck in front of two obstacles without it)."""

import tomllib

import numpy as np
import pytest

from common.scene_gen import scene
from services.controller.cbf_rows import Obstacles
from services.controller.core import Controller
from services.controller.detour import Detour, blocked, shortest_way

from .conftest import make_scenario


def test_blocked_segments():
    a, b = np.array([[0.0], [0.0]]), np.array([[10.0], [0.0]])
    assert blocked(a, b, np.array([[5.0], [0.9]]), np.array([1.0]))[0]
    assert not blocked(a, b, np.array([[5.0], [1.1]]), np.array([1.0]))[0]
    assert not blocked(a, b, np.array([[12.0], [0.0]]), np.array([1.5]))[0]  # beyond the end
    assert not blocked(a, b, np.zeros((2, 0)), np.zeros(0))[0]


def _length(g, way):
    pts = [g, *way]
    return sum(np.hypot(*(q - p)) for p, q in zip(pts, pts[1:], strict=False))


@pytest.mark.parametrize("seed", range(20))
def test_the_way_misses_every_disc_and_is_not_much_longer_than_needed(seed):
    rng = np.random.default_rng(seed)
    g, goal = np.zeros(2), np.array([20.0, 0.0])
    m = int(rng.integers(1, 7))
    while True:  # discs that leave both ends out (the detour shrinks any that does not)
        centres = np.vstack((rng.uniform(4, 16, m), rng.uniform(-3, 3, m)))
        radii = rng.uniform(1.0, 3.0, m)
        if np.all(np.hypot(*(centres - g[:, None])) >= radii) and np.all(np.hypot(*(centres - goal[:, None])) >= radii):
            break
    way = shortest_way(g, goal, centres, radii)
    assert np.array_equal(way[-1], goal)
    pts = np.array([g, *way]).T
    assert not blocked(pts[:, :-1], pts[:, 1:], centres, radii).any()
    # around one disc of radius r the shortest way is at most the straight line + pi r
    assert _length(g, way) <= 20.0 + np.pi * radii.sum() * 1.05


def test_a_free_line_is_the_papers_nominal_to_the_bit():
    sc = make_scenario(obstacles=[{"center": [20.0, 20.0], "radius": 0.5}], planner={"detour": True})
    plain = Controller(make_scenario(obstacles=[{"center": [20.0, 20.0], "radius": 0.5}]), backend="daqp")
    det = Controller(sc, backend="daqp")
    rng = np.random.default_rng(1)
    obs = Obstacles(np.array([[20.0], [20.0]]), np.zeros((2, 1)), np.array([0.5]))
    for k in range(20):
        P, V = sc.start + rng.normal(0, 0.1, sc.start.shape), rng.normal(0, 0.3, sc.start.shape)
        U1, _ = plain.step(P, V, obs, 0.01 * k)
        U2, _ = det.step(P, V, obs, 0.01 * k)
        assert np.array_equal(U1, U2)
    assert not det.detour.active


def test_the_goal_keeps_the_pull_and_turns_around_an_obstacle():
    d = Detour(clearance=0.3, replan_s=0.5)
    P = np.array([[-1.0, 1.0, 0.0], [-1.0, -1.0, 1.0]])  # centroid (0, -1/3)
    g_d = np.array([20.0, -1 / 3])
    g_w = d.goal(0.0, P, g_d, np.array([[8.0], [0.0]]), np.array([1.35]))
    assert d.active
    g = P.mean(axis=1)
    assert np.hypot(*(g_w - g)) == pytest.approx(np.hypot(*(g_d - g)))  # the same pull
    assert abs(g_w[1] - g[1]) > 1.0  # aimed past the obstacle, not at it


def _campaign_scene(k, detour):
    data = tomllib.loads(scene(1, k).text)
    data["planner"] = {"detour": detour}
    from common.scenario import parse_scenario

    return parse_scenario(data, f"scene {k}", f"scene-{k}")


def test_without_the_detour_a_deadlock():
    """Campaign scene 8 (seed 1): three robots, two obstacles on the straight line. The
    paper's nominal holds the formation in front of them to t_max (class stuck); with the
    detour it goes round and reaches: tests/scenes/regress/campaign-1-0008-deadlock.toml."""
    from tools.campaign_core import classify
    from tools.sim import run_sim

    stuck = run_sim(_campaign_scene(8, False), backend="daqp", hold_s=1.0)
    assert classify(stuck.summary, stuck.trajectory) == "stuck"

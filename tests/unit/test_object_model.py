"""One object: the world's sheet is the footprint the controller guards (issue 12).

- no particle of the world's sheet lies outside the grasp polygon (or the given outline), for
  random polygons, convex or not;
- virtual agents are affine combinations of the robots that reproduce their points at the start
  and follow the outline under any similarity of the formation;
- a scenario's outline is checked (simple, holding every robot).
"""

import math

import numpy as np
import pytest

from common.object_model import (
    boundary_distance,
    edge_weights,
    first_crossing,
    inside,
    mean_value_weights,
    outline_weights,
    virtual_fractions,
    virtual_weights,
)
from common.scenario import Sheet
from common.toml_fields import ConfigError
from services.world.sheet import build_sheet

from .conftest import make_scenario


def min_corner_deg(F):
    u, w = np.roll(F, 1, axis=0) - F, np.roll(F, -1, axis=0) - F
    return np.degrees(np.arccos(np.clip((u * w).sum(1) / (np.hypot(*u.T) * np.hypot(*w.T)), -1, 1))).min()


def random_star_polygon(rng, n, concave=True, min_deg=15.0):
    """A simple polygon: n vertices at sorted angles, radii random (star-shaped, maybe concave),
    no corner sharper than min_deg (the mesher's stated limit: sharper ones need a finer grid)."""
    while True:
        ang = np.sort(rng.uniform(0, 2 * np.pi * (1 - 1 / n), n))  # + the shift below: < 2 pi
        ang += np.linspace(0, 0.5, n) * (2 * np.pi / n)  # no two angles equal
        r = rng.uniform(0.6, 2.0, n) if concave else np.full(n, rng.uniform(1.0, 2.0))
        P = np.stack([r * np.cos(ang), r * np.sin(ang)]) + rng.uniform(-5, 5, (2, 1))
        if min_corner_deg(P.T) >= min_deg and first_crossing(P.T) is None:  # an angle gap > pi
            return P


def outside_distance(F, X):
    """How far each point of X (K x 2) lies outside the polygon F (M x 2); 0 inside or on it."""
    return np.where(inside(F, X), 0.0, boundary_distance(F, X))


@pytest.mark.parametrize("seed", range(40))
def test_no_particle_outside_the_grasp_polygon(seed):
    rng = np.random.default_rng(seed)
    P = random_star_polygon(rng, int(rng.integers(3, 10)), concave=seed % 2 == 0)
    m = build_sheet(P, Sheet(grid=(int(rng.integers(4, 12)),) * 2), d_max=8.0)
    assert outside_distance(P.T, m.X0).max() <= 1e-9
    assert np.allclose(m.X0[m.grasp], P.T)  # robot i holds the particle at its own position
    cells_c = m.X0[m.cells].mean(axis=1)  # every triangle inside: the footprint is the polygon
    assert outside_distance(P.T, cells_c).max() <= 1e-9
    assert np.all(m.L_slack > 0)


@pytest.mark.parametrize("seed", range(20))
def test_no_particle_outside_a_given_outline(seed):
    rng = np.random.default_rng(100 + seed)
    F = random_star_polygon(rng, int(rng.integers(4, 9)), concave=seed % 2 == 0).T
    # robots hold the outline at a few of its vertices and at points inside it
    cand = rng.uniform(F.min(axis=0), F.max(axis=0), (400, 2))
    cand = cand[inside(F, cand) & (boundary_distance(F, cand) > 0.05)]
    P = np.array([F[0], F[len(F) // 2], cand[0], cand[1]]).T  # two corners, two inside
    m = build_sheet(P, Sheet(outline=tuple(map(tuple, F))), d_max=8.0)
    assert outside_distance(F, m.X0).max() <= 1e-9
    assert np.allclose(m.X0[m.grasp], P.T)
    # the mesh covers the outline: its triangles' area is the outline's
    T = m.X0[m.cells]
    e1, e2 = T[:, 1] - T[:, 0], T[:, 2] - T[:, 0]
    area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    x, y = F[:, 0], F[:, 1]
    assert area == pytest.approx(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)), rel=1e-9)


def test_a_hexagon_sheet_is_the_hexagon_not_its_bounding_box():
    """The bug of issue 12: a grid over the bounding box put corner particles ~1 m outside."""
    P = np.array([[2 * math.cos(a), 2 * math.sin(a)] for a in np.arange(6) * math.pi / 3]).T
    m = build_sheet(P, Sheet(), d_max=8.0)
    assert m.grid is None and outside_distance(P.T, m.X0).max() <= 1e-9
    square = np.array([[-1.0, 1.0, 1.0, -1.0], [-1.0, -1.0, 1.0, 1.0]])
    assert build_sheet(square, Sheet(), d_max=5.0).grid == (9, 9)  # the paper's grid, unchanged


def test_edge_weights_are_the_papers_virtual_agents():
    edges, nu = virtual_fractions(5, 13)
    W = edge_weights(5, 13)
    P = np.random.default_rng(0).normal(size=(2, 5))
    assert np.allclose(P @ W.T, (1 - nu) * P[:, edges] + nu * P[:, (edges + 1) % 5], rtol=0, atol=1e-15)
    # the default: no outline gives exactly those
    assert np.array_equal(virtual_weights(P, None, 13), W)


def similarity(P, s, th, g):
    c, sn = math.cos(th), math.sin(th)
    return s * np.array([[c, -sn], [sn, c]]) @ P + np.asarray(g, float)[:, None]


@pytest.mark.parametrize("seed", range(10))
def test_virtual_agents_follow_the_outline_under_any_similarity(seed):
    rng = np.random.default_rng(seed)
    F = np.array([[-2.0, -1.0], [2.0, -1.0], [2.0, 1.0], [-2.0, 1.0]])
    P0 = np.array([[-1.0, 0.0, 1.0, 1.0, 0.0, -1.0], [-0.5, -0.5, -0.5, 0.5, 0.5, 0.5]])
    W = virtual_weights(P0, F, 24)
    assert np.allclose(W.sum(axis=1), 1.0)
    X0 = (P0 @ W.T).T
    assert outside_distance(F, X0).max() < 1e-9 and boundary_distance(F, X0).max() < 1e-9  # on it
    for corner in F:  # the outline's free corners are guarded
        assert np.hypot(*(X0 - corner).T).min() < 1e-9
    s, th, g = rng.uniform(0.5, 2), rng.uniform(-np.pi, np.pi), rng.uniform(-9, 9, 2)
    P1 = similarity(P0, s, th, g)
    F1 = similarity(F.T, s, th, g).T
    assert np.allclose((P1 @ W.T).T, similarity(X0.T, s, th, g).T, atol=1e-9)
    assert np.allclose((P1 @ outline_weights(P0, F).T).T, F1, atol=1e-9)


def test_mean_value_weights_reproduce_points_inside_and_out():
    rng = np.random.default_rng(3)
    P = random_star_polygon(rng, 7).T
    X = rng.uniform(-8, 8, (200, 2))
    W = mean_value_weights(X, P)
    assert np.allclose(W.sum(axis=1), 1.0) and np.allclose(W @ P, X, atol=1e-8)


BASE_START = [[0.0, 0.0], [3.0, 0.0], [1.5, 2.5]]


@pytest.mark.parametrize("sheet,start,words", [
    ({"outline": [[-1, -1], [4, -1], [4, 3], [-1, 3]]}, [[0.0, 0.0], [3.0, 0.0], [1.5, 4.0]],
     ["sheet.outline", "robot 2", "outside the outline"]),
    ({"outline": [[-1, -1], [4, 3], [4, -1], [-1, 3]]}, BASE_START, ["sheet.outline", "simple polygon"]),
    ({"outline": [[0, 0], [1, 1]]}, BASE_START, ["sheet.outline", "at least 3"]),
    ({}, [[0.0, 0.0], [3.0, 2.5], [3.0, 0.0], [0.0, 2.5]], ["robots.start", "simple polygon", "edge"]),
])
def test_bad_outlines_and_grasp_polygons_are_refused(sheet, start, words):
    target = {"vertices": start, "centroid": [1.0, 1.0]}
    with pytest.raises(ConfigError) as e:
        make_scenario(sheet=sheet, robots={"start": start}, target=target)
    for w in words:
        assert w in str(e.value)
    assert "<test>" in str(e.value)  # names the file

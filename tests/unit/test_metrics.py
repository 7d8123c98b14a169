"""common.metrics: the polygon distance used for object-obstacle bookkeeping."""

import math

import numpy as np

from common.metrics import polygon_distance, polygon_distances


def reference(V: np.ndarray, c: tuple[float, float]) -> float:
    """Plain per-edge point-to-segment distance and even-odd crossing count."""
    n, best, inside = V.shape[1], math.inf, False
    for i in range(n):
        (ax, ay), (bx, by) = V[:, i], V[:, (i + 1) % n]
        dx, dy = bx - ax, by - ay
        L2 = dx * dx + dy * dy
        t = 0.0 if L2 == 0 else min(1.0, max(0.0, ((c[0] - ax) * dx + (c[1] - ay) * dy) / L2))
        best = min(best, math.hypot(ax + t * dx - c[0], ay + t * dy - c[1]))
        if (ay > c[1]) != (by > c[1]) and ax + (c[1] - ay) * dx / dy > c[0]:
            inside = not inside
    return 0.0 if inside else best


def test_unit_square():
    V = np.array([[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0]])
    C = np.array([[0.5, 2.0, -1.0, 0.5], [0.5, 0.5, -1.0, 1.25]])
    assert np.allclose(polygon_distances(V, C), [0.0, 1.0, math.sqrt(2), 0.25])
    assert polygon_distance(V, np.array([3.0, 1.0])) == 2.0


def test_matches_the_per_edge_reference_on_random_polygons_and_points():
    rng = np.random.default_rng(7)
    for _ in range(500):
        V = rng.normal(0, 2, (2, int(rng.integers(3, 9))))
        C = np.concatenate([rng.normal(0, 2, (2, 5)), V[:, :1]], axis=1)  # one point on a vertex
        got = polygon_distances(V, C)
        want = [reference(V, (C[0, j], C[1, j])) for j in range(C.shape[1])]
        assert np.allclose(got, want, atol=1e-12), (V, C)


def test_no_points():
    V = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    assert polygon_distances(V, np.zeros((2, 0))).shape == (0,)

"""common.metrics: the polygon distance used for object-obstacle bookkeeping, batched books."""

import math

import numpy as np
import pytest

from common.metrics import RunMetrics, polygon_distance, polygon_distances
from common.scenario import load_scenario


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


@pytest.mark.parametrize("name", ["paper-s1", "paper-s2"])
@pytest.mark.parametrize("physics", [False, True])
def test_update_many_keeps_the_books_of_one_update_per_tick(name, physics):
    # Random formations close enough to break every bound sometimes; reached with gaps so the
    # final streak starts inside a batch, at a batch boundary, or not at all.
    sc = load_scenario(name)
    rng = np.random.default_rng(7)
    T, M = 700, max(len(sc.obstacles), 1)
    P, Q = rng.normal(0, 2, (T, 2, sc.n)), rng.normal(0, 2, (T, 2, M))
    r = rng.uniform(0.1, 0.5, M)
    reached = rng.random(T) < 0.9
    reached[-40:] = True
    t = np.arange(T) * sc.dt
    pc = {k: rng.integers(0, 3, T) * (rng.random(T) < 0.1)
          for k in ("agent_agent", "agent_obstacle", "object_obstacle")} if physics else None
    one, many = RunMetrics(sc), RunMetrics(sc)
    for k in range(T):
        one.update(t[k], P[k], Q[k], r, bool(reached[k]),
                   None if pc is None else {a: int(v[k]) for a, v in pc.items()})
    for a in range(0, T, 97):
        b = min(a + 97, T)
        many.update_many(t[a:b], P[a:b], Q[a:b], r, reached[a:b],
                         None if pc is None else {k: v[a:b] for k, v in pc.items()})
    assert many.safety() == one.safety()
    assert many.min_dist == one.min_dist and many.ticks == one.ticks == T
    assert many.t_reached == one.t_reached == t[np.flatnonzero(~reached)[-1] + 1]  # the final streak
    assert all(v > 0 for v in one.violations.values())  # the data does exercise every count
    many.update_many(t[:0], P[:0], Q[:0], r, reached[:0])  # an empty batch changes nothing
    assert many.safety() == one.safety()


def test_polygon_distances_broadcast_over_leading_axes():
    rng = np.random.default_rng(2)
    V, C = rng.normal(0, 1, (5, 2, 6)), rng.normal(0, 1, (5, 2, 3))
    got = polygon_distances(V, C)
    assert got.shape == (5, 3)
    assert all(np.array_equal(got[k], polygon_distances(V[k], C[k])) for k in range(5))


def test_the_supervisors_books_batch_truths_without_changing_a_figure():
    from common.messages import Truth
    from deploy.run_summary import Books

    sc = load_scenario("paper-s2")
    rng = np.random.default_rng(5)
    M = len(sc.obstacles)
    book, ref = Books(sc, 1.0), RunMetrics(sc)
    radii = np.array([o.radius for o in sc.obstacles])
    for k in range(2 * Books.BATCH + 31):  # two full batches, one partial, flushed by a read
        m_k = M if k < 300 else M - 1  # an obstacle fewer from tick 300: a batch boundary
        P, Q = rng.normal(0, 2, (2, sc.n)), rng.normal(0, 2, (2, m_k))
        contacts = rng.integers(0, 2, 3) * (rng.random(3) < 0.2)
        book.take(Truth(tick=k, t=k * sc.dt, min_dist_agent_agent=None, min_dist_agent_obstacle=None,
                        max_pair_dist=None, contact_agent_agent=int(contacts[0]),
                        contact_agent_obstacle=int(contacts[1]), contact_object_obstacle=int(contacts[2]),
                        max_strain=0.0, robots=P.T.tolist(), obstacles=Q.T.tolist(), stamp_ns=1, seq=k))
        ref.update(k * sc.dt, P, Q, radii[:m_k], False, physics_contacts=dict(zip(
            ("agent_agent", "agent_obstacle", "object_obstacle"), contacts.tolist(), strict=True)))
        if k == 100:  # a read in between (the status line) sees every truth taken so far
            assert book.metrics.ticks == 101
    assert book.metrics.safety() == ref.safety() and book.metrics.ticks == ref.ticks
    assert sum(ref.contacts.values()) > 0

"""The object: the sheet the world simulates is the object the controller guards.

Its footprint at the start is a polygon F, its outline. By default F is the grasp polygon
itself (robot i to robot i+1, the paper's setting): the robots hold its vertices and the
virtual agents lie on its edges (eq 30). A scenario may give a larger outline
(`[sheet] outline`), held by the robots at their start positions, inside it or on it.

Every point x of the object is tied to the robots by weights w (N, summing to 1) that
reproduce it at the start, x = P(0) w: mean-value coordinates of x in the grasp polygon.
The point then moves as x(t) = P(t) w, an affine combination of the robots, so a row on it
stays linear in U (U_x = U w). The controller guards the outline at such points (virtual
agents); the world pulls each particle of its sheet toward the same combination (the sag,
services/world/sheet.py), so both see one object. On an edge of the grasp polygon the
weights are (1 - nu, nu) on its two robots: the paper's virtual agents.

Pure numpy; positions are 2xN (columns are robots) unless named otherwise.
"""

from __future__ import annotations

import numpy as np

EDGE_TOL = 1e-9  # [m] a point this close to a polygon's edge is on it


def virtual_fractions(n: int, v: int) -> tuple[np.ndarray, np.ndarray]:
    """Edge index and nu of each virtual agent, evenly spread over the N edges.

    Edge e joins robot e and robot (e+1) mod N; with m agents on an edge they sit
    at nu = k/(m+1), k = 1..m (the robots themselves are the endpoints).
    """
    per_edge = np.full(n, v // n)
    per_edge[: v % n] += 1
    edges, nus = [], []
    for e, m in enumerate(per_edge):
        for k in range(1, m + 1):
            edges.append(e)
            nus.append(k / (m + 1))
    return np.array(edges, int), np.array(nus, float)


def edge_weights(n: int, v: int) -> np.ndarray:
    """V x N weights of the paper's virtual agents: (1 - nu) on robot e, nu on robot e + 1."""
    edges, nu = virtual_fractions(n, v)
    W = np.zeros((len(edges), n))
    W[np.arange(len(edges)), edges] += 1.0 - nu
    W[np.arange(len(edges)), (edges + 1) % n] += nu
    return W


def mean_value_weights(X: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Mean-value coordinates (Floater 2003; Hormann & Floater 2006 for any point of the plane)
    of the points X (K x 2) in the polygon P (N x 2): K x N, rows sum to 1, X = W P exactly.

    On a vertex: that vertex alone; on an edge: linear interpolation between its ends.
    """
    K, N = len(X), len(P)
    W = np.zeros((K, N))
    nxt = np.roll(np.arange(N), -1)
    for k, x in enumerate(X):
        d = P - x
        r = np.hypot(d[:, 0], d[:, 1])
        if r.min() < 1e-9:  # on a vertex
            W[k, int(np.argmin(r))] = 1.0
            continue
        cross = d[:, 0] * d[nxt, 1] - d[:, 1] * d[nxt, 0]
        dot = (d * d[nxt]).sum(axis=1)
        alpha = np.arctan2(cross, dot)  # signed angle at x from vertex i to i+1
        on_edge = np.flatnonzero((np.abs(cross) < 1e-12 * r * r[nxt]) & (dot < 0))
        if len(on_edge):  # on edge i -> i+1: linear interpolation
            i = int(on_edge[0])
            j = int(nxt[i])
            nu = r[i] / (r[i] + r[j])
            W[k, i], W[k, j] = 1.0 - nu, nu
            continue
        t = np.tan(alpha / 2)
        w = (np.roll(t, 1) + t) / r
        W[k] = w / w.sum()
    return W


def polygon_area(F: np.ndarray) -> float:
    """Signed area of the polygon F (K x 2), > 0 counter-clockwise (shoelace)."""
    x, y = F[:, 0], F[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def first_crossing(F: np.ndarray) -> tuple[int, int] | None:
    """Two non-adjacent edges of the closed polygon F (K x 2) that meet, or None (simple)."""
    K = len(F)
    A, B = F, np.roll(F, -1, axis=0)

    def orient(p, q, r):
        return (q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0])

    for i in range(K):
        for j in range(i + 1, K):
            if j == i + 1 or (i == 0 and j == K - 1):
                continue
            o1, o2 = orient(A[i], B[i], A[j]), orient(A[i], B[i], B[j])
            o3, o4 = orient(A[j], B[j], A[i]), orient(A[j], B[j], B[i])
            if o1 * o2 <= 0 and o3 * o4 <= 0 and not (o1 == o2 == o3 == o4 == 0
                                                       and _disjoint_collinear(A[i], B[i], A[j], B[j])):
                return i, j
    return None


def _disjoint_collinear(a, b, c, d) -> bool:
    """Two collinear segments ab, cd that do not overlap."""
    axis = 0 if abs(b[0] - a[0]) + abs(d[0] - c[0]) > 0 else 1
    lo1, hi1 = sorted((a[axis], b[axis]))
    lo2, hi2 = sorted((c[axis], d[axis]))
    return hi1 < lo2 or hi2 < lo1


def boundary_distance(F: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Distance from each point X (K x 2) to the boundary of the closed polygon F (M x 2)."""
    A = F[None]
    AB = np.roll(F, -1, axis=0)[None] - A
    AX = X[:, None] - A
    tau = np.clip((AX * AB).sum(-1) / np.maximum((AB * AB).sum(-1), 1e-24), 0.0, 1.0)
    R = AX - tau[..., None] * AB
    return np.hypot(R[..., 0], R[..., 1]).min(axis=1)


def inside(F: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Whether each point X (K x 2) lies strictly inside the polygon F (M x 2), even-odd rule."""
    ya, yb = F[:, 1][None], np.roll(F[:, 1], -1)[None]
    xa, xb = F[:, 0][None], np.roll(F[:, 0], -1)[None]
    cy, cx = X[:, 1, None], X[:, 0, None]
    crosses = (ya > cy) != (yb > cy)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = xa + (cy - ya) * (xb - xa) / (yb - ya)
    return (np.sum(crosses & (x_at > cx), axis=1) % 2) == 1


def outline_points(F: np.ndarray, spacing: float, skip: np.ndarray) -> np.ndarray:
    """Points along the closed polygon F (K x 2): its vertices and points at most `spacing`
    apart on every edge, minus those within EDGE_TOL of a point in skip (S x 2). (V x 2)"""
    pts = []
    for k in range(len(F)):
        a, b = F[k], F[(k + 1) % len(F)]
        m = max(1, int(np.ceil(np.hypot(*(b - a)) / spacing - 1e-9)))
        pts.extend(a + (b - a) * (i / m) for i in range(m))
    pts = np.array(pts)
    if len(skip):
        near = np.hypot(*(pts[:, None] - skip[None]).transpose(2, 0, 1)).min(axis=1) < 1e-6
        pts = pts[~near]
    return pts


def virtual_weights(start: np.ndarray, outline: np.ndarray | None, v: int) -> np.ndarray:
    """V x N weights of the virtual agents (x_k = P w_k) for robots starting at start (2xN).

    No outline: the paper's v agents on the grasp polygon's edges (edge_weights). An outline
    (K x 2): its corners and points spread along its edges about perimeter / v apart, minus
    the points the robots hold (they are guarded as robots), each tied to the robots by its
    mean-value coordinates in the start grasp polygon.
    """
    n = start.shape[1]
    if outline is None:
        return edge_weights(n, v)
    L = np.hypot(*(np.roll(outline, -1, axis=0) - outline).T).sum()
    pts = outline_points(outline, L / max(v, len(outline)), start.T)
    return mean_value_weights(pts, start.T)


def outline_weights(start: np.ndarray, outline: np.ndarray | None) -> np.ndarray:
    """K x N weights of the outline's vertices (the robots themselves without an outline)."""
    if outline is None:
        return np.eye(start.shape[1])
    return mean_value_weights(outline, start.T)


def braking_authority(W: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Per point x = P w: the acceleration a common brake of the robots gives it, w^T alpha
    for convex weights (the paper's (1 - nu) alpha_i + nu alpha_j, eq 38); with a negative
    weight, the smallest alpha among its robots (all of them braking alike move x alike)."""
    a = W @ alpha
    neg = (W < 0).any(axis=1)
    if neg.any():
        held = np.where(np.abs(W) > 0, alpha[None, :], np.inf)
        a = np.where(neg, held.min(axis=1), a)
    return a

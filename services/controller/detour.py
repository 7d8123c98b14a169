"""A detour for the formation's centroid: the way around obstacles, for the nominal to steer by.

The CBF-QP keeps the robots safe but plans nothing: with an obstacle on the straight line to
the target, the nominal (eq 19) pulls the centroid straight at it and the rows hold the
formation still in front of it, a deadlock (campaign class "stuck", docs/campaign.md). With
`[planner] detour = true` the controller steers the centroid along the shortest way around
the obstacles instead, with the same pull: the centroid term -k1g (g - g_d) becomes
-k1g (g - g_w), g_w = g + |g_d - g| u, u the unit direction to the next corner of the way.
Where the straight line is free, g_w = g_d: the paper's nominal, to the bit.

The way: the formation as a disc of radius R (its robots' largest distance from the centroid,
now), each obstacle as a disc of radius D_j + R + clearance (D_j its CBF bound), each disc's
corners on a circumscribed K-gon (so a way along its sides misses the disc), the shortest
path from g to g_d over the corners that see each other (Dijkstra; a few hundred segment
tests). A disc that holds g or g_d shrinks to leave it out (the rows handle what is that
close). Pure numpy, no clock: replanned when the straight line is blocked, at most every
`replan_s` of the controller's time, and between replans the corner it heads for is the
farthest one of the way it sees.
"""

from __future__ import annotations

import heapq
import math

import numpy as np

K_CORNERS = 12  # corners per obstacle disc
SHRINK = 0.98  # a disc holding g or g_d shrinks to this share of its distance to it


def blocked(a: np.ndarray, b: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """For segments a -> b (2 x S each), whether any disc (2 x M centres, M radii) cuts them (S)."""
    ab = b - a  # 2 x S
    L2 = np.maximum(np.sum(ab * ab, axis=0), 1e-18)
    ac = centres[:, None, :] - a[:, :, None]  # 2 x S x M
    t = np.clip(np.sum(ac * ab[:, :, None], axis=0) / L2[:, None], 0.0, 1.0)
    closest = a[:, :, None] + ab[:, :, None] * t[None]
    d2 = np.sum((centres[:, None, :] - closest) ** 2, axis=0)
    return np.any(d2 < (radii[None, :] - 1e-9) ** 2, axis=1)


def shortest_way(g: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> list[np.ndarray]:
    """The corners from g to goal (goal last, g not included) around the discs; [goal] when
    the straight line is free or no way exists."""
    m = centres.shape[1]
    if m == 0 or not blocked(g[:, None], goal[:, None], centres, radii)[0]:
        return [goal]
    ang = 2 * math.pi * np.arange(K_CORNERS) / K_CORNERS
    ring = np.vstack((np.cos(ang), np.sin(ang))) / math.cos(math.pi / K_CORNERS)
    corners = (centres[:, :, None] + radii[None, :, None] * 1.001 * ring[:, None, :]).reshape(2, -1)
    inside = np.any(np.sum((corners[:, :, None] - centres[:, None, :]) ** 2, axis=0) < radii[None, :] ** 2 - 1e-9,
                    axis=1)
    nodes = np.hstack((g[:, None], corners[:, ~inside], goal[:, None]))  # 0 = g, last = goal
    n = nodes.shape[1]
    I, J = np.triu_indices(n, 1)
    free = ~blocked(nodes[:, I], nodes[:, J], centres, radii)
    length = np.hypot(*(nodes[:, I] - nodes[:, J]))
    adj: list[list[tuple[float, int]]] = [[] for _ in range(n)]
    for i, j, w in zip(I[free].tolist(), J[free].tolist(), length[free].tolist(), strict=True):
        adj[i].append((w, j))
        adj[j].append((w, i))
    dist, prev, todo = [math.inf] * n, [-1] * n, [(0.0, 0)]
    dist[0] = 0.0
    while todo:
        d, i = heapq.heappop(todo)
        if i == n - 1 or d > dist[i]:
            if i == n - 1:
                break
            continue
        for w, j in adj[i]:
            if d + w < dist[j]:
                dist[j], prev[j] = d + w, i
                heapq.heappush(todo, (d + w, j))
    if prev[n - 1] < 0:
        return [goal]
    way, i = [], n - 1
    while i > 0:
        way.append(nodes[:, i].copy())
        i = prev[i]
    return way[::-1]


class Detour:
    """The centroid's goal g_w for this tick (see the module docstring)."""

    def __init__(self, clearance: float, replan_s: float):
        self.clearance, self.replan_s = clearance, replan_s
        self.way: list[np.ndarray] = []
        self.t_plan = -math.inf
        self.active = False  # the last goal was not g_d

    def discs(self, g: np.ndarray, goal: np.ndarray, R: float, centres: np.ndarray, D: np.ndarray) -> np.ndarray:
        radii = D + R + self.clearance
        for point in (g, goal):
            dist = np.hypot(*(centres - point[:, None]))
            radii = np.where(dist < radii, SHRINK * dist, radii)
        return radii

    def goal(self, t: float, P: np.ndarray, g_d: np.ndarray, centres: np.ndarray, D: np.ndarray) -> np.ndarray:
        """g_w for robots P (2xN), target centroid g_d, obstacle centres (2xM) and bounds D (M)."""
        g = P.mean(axis=1)
        if centres.shape[1] == 0:
            self.active = False
            return g_d
        R = float(np.max(np.hypot(*(P - g[:, None]))))
        radii = self.discs(g, g_d, R, centres, D)
        if not blocked(g[:, None], g_d[:, None], centres, radii)[0]:
            self.way, self.active = [], False
            return g_d
        if not self.way or t - self.t_plan >= self.replan_s:
            self.way, self.t_plan = shortest_way(g, g_d, centres, radii), t
        seen = ~blocked(np.repeat(g[:, None], len(self.way), axis=1), np.array(self.way).T, centres, radii)
        k = int(np.flatnonzero(seen)[-1]) if seen.any() else 0
        self.way = self.way[k:]
        u = self.way[0] - g
        norm = float(np.hypot(*u))
        if norm < 1e-9:
            self.active = False
            return g_d
        self.active = True
        return g + float(np.hypot(*(g_d - g))) * u / norm

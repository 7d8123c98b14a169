"""Per-tick safety and convergence bookkeeping -> the summary.json fields.

Pure numpy; used by `flexform sim` (ideal double integrators) and by the stack
summary (where contacts come from the physics instead).
"""

from __future__ import annotations

import numpy as np

from common.object_model import outline_weights, virtual_weights
from common.scenario import Scenario

VIOLATION_TOL = 1e-3  # a bound broken by more than 1 mm counts


def polygon_distances(V: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Distance from each point C[..., :, j] (2xM) to the closed polygon V (2xN); 0 inside (even-odd).

    Leading axes (e.g. ticks) broadcast: V (..., 2, N) and C (..., 2, M) give (..., M).
    """
    A = V[..., :, :, None]  # 2 x N x 1: edge starts, against M points
    AB = np.roll(V, -1, axis=-1)[..., :, :, None] - A
    AC = C[..., :, None, :] - A  # 2 x N x M
    t = np.clip(np.sum(AC * AB, axis=-3) / np.maximum(np.sum(AB * AB, axis=-3), 1e-18), 0, 1)
    R = AC - AB * t[..., None, :, :]
    dist = np.min(np.hypot(R[..., 0, :, :], R[..., 1, :, :]), axis=-2)
    # even-odd ray cast to +x
    ya, yb, cy = A[..., 1, :, :], A[..., 1, :, :] + AB[..., 1, :, :], C[..., 1, None, :]
    crosses = (ya > cy) != (yb > cy)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = A[..., 0, :, :] + (cy - ya) * AB[..., 0, :, :] / AB[..., 1, :, :]
    inside = np.sum(crosses & (x_at > C[..., 0, None, :]), axis=-2) % 2 == 1
    return np.where(inside, 0.0, dist)


def polygon_distance(V: np.ndarray, c: np.ndarray) -> float:
    """Distance from point c to the closed polygon V (2xN); 0 when c is inside (even-odd rule)."""
    return float(polygon_distances(V, np.asarray(c, float).reshape(2, 1))[0])


class RunMetrics:
    """Accumulates min distances, violations and contacts tick by tick."""

    def __init__(self, scenario: Scenario):
        self.sc = scenario
        n = scenario.n
        self.I, self.J = np.triu_indices(n, 1)
        outline = scenario.sheet.outline_array
        # the object's points as combinations of the robots (common/object_model.py): the
        # virtual agents the controller guards, and the outline's corners (the robots by default)
        self.Wv = virtual_weights(scenario.start, outline, scenario.cbf.virtual_agents).T.copy()
        self.Wo = None if outline is None else outline_weights(scenario.start, outline).T.copy()
        self.min_dist = {k: float("inf") for k in ("agent_agent", "agent_obstacle", "virtual_obstacle",
                                                    "polygon_obstacle")}
        self.max_pair_dist = 0.0
        self.violations = {k: 0 for k in ("agent_agent", "agent_obstacle", "virtual_obstacle", "overstretch")}
        self.contacts = {k: 0 for k in ("agent_agent", "agent_obstacle", "object_obstacle")}
        self.ticks = 0
        self.t_reached: float | None = None  # start of the final streak of reached ticks

    def obstacle_D(self, r: np.ndarray) -> np.ndarray:
        return np.maximum(self.sc.cbf.d_min_obstacle, r + self.sc.d_r / 2)

    def update(self, t: float, P: np.ndarray, Q: np.ndarray, r: np.ndarray, reached: bool,
               physics_contacts: dict[str, int] | None = None) -> None:
        """One tick: robot positions P (2xN), true obstacle centres Q (2xM) and radii r (M)."""
        self.update_many(np.array([t], float), P[None], Q[None], r, np.array([reached]),
                         None if physics_contacts is None else
                         {k: np.array([v]) for k, v in physics_contacts.items()})

    def update_many(self, t: np.ndarray, P: np.ndarray, Q: np.ndarray, r: np.ndarray,
                    reached: np.ndarray, physics_contacts: dict[str, np.ndarray] | None = None) -> None:
        """T ticks at once, oldest first: times t (T), P (T x 2 x N), Q (T x 2 x M), radii r (M),
        reached (T), physics contact counts per kind (T each). The same books as T update()s
        (the same figures to the bit), for about the price of one: a stack's supervisor keeps
        them for ~400 ticks a second on the cores the control chain needs."""
        sc, cbf = self.sc, self.sc.cbf
        T = len(t)
        if T == 0:
            return
        self.ticks += T

        def ticks_with(hit: np.ndarray) -> int:  # ticks (first axis) where any entry is True
            return int(np.count_nonzero(hit.reshape(T, -1).any(axis=1)))

        dP = P[:, :, self.I] - P[:, :, self.J]
        dpair = np.hypot(dP[:, 0], dP[:, 1])  # T x pairs
        self._min("agent_agent", dpair)
        if dpair.size:
            self.max_pair_dist = max(self.max_pair_dist, float(np.max(dpair)))
        self.violations["agent_agent"] += ticks_with(dpair < cbf.d_min_agent - VIOLATION_TOL)
        self.violations["overstretch"] += ticks_with(dpair > cbf.d_max + VIOLATION_TOL)
        contact_aa = dpair < sc.d_r
        contact_ao = contact_oo = np.zeros((T, 1), bool)
        if Q.shape[2]:
            D = self.obstacle_D(r)
            Qx, Qy = Q[:, 0, None, :], Q[:, 1, None, :]
            dao = np.hypot(P[:, 0, :, None] - Qx, P[:, 1, :, None] - Qy)  # T x N x M
            self._min("agent_obstacle", dao)
            self.violations["agent_obstacle"] += ticks_with(dao < D - VIOLATION_TOL)
            contact_ao = dao < r + sc.d_r / 2
            if self.Wv.shape[1]:
                Pv = P @ self.Wv  # T x 2 x V
                dvo = np.hypot(Pv[:, 0, :, None] - Qx, Pv[:, 1, :, None] - Qy)
                self._min("virtual_obstacle", dvo)
                self.violations["virtual_obstacle"] += ticks_with(dvo < D - VIOLATION_TOL)
            dpoly = polygon_distances(P if self.Wo is None else P @ self.Wo, Q)  # T x M: the object
            self._min("polygon_obstacle", dpoly)
            contact_oo = dpoly < r
        if physics_contacts is not None:
            for k in self.contacts:
                self.contacts[k] += int(np.count_nonzero(np.asarray(physics_contacts.get(k, np.zeros(T))) > 0))
        else:
            self.contacts["agent_agent"] += ticks_with(contact_aa)
            self.contacts["agent_obstacle"] += ticks_with(contact_ao)
            self.contacts["object_obstacle"] += ticks_with(contact_oo)
        not_reached = np.flatnonzero(~np.asarray(reached, bool))
        if not_reached.size == 0:  # the streak goes on (or starts at the first of these ticks)
            if self.t_reached is None:
                self.t_reached = float(t[0])
        elif not_reached[-1] == T - 1:
            self.t_reached = None
        else:  # the final streak starts after the last tick that was not reached
            self.t_reached = float(t[not_reached[-1] + 1])

    def _min(self, key: str, values: np.ndarray) -> None:
        if values.size:
            self.min_dist[key] = min(self.min_dist[key], float(np.min(values)))

    def safety(self) -> dict:
        def fin(x: float) -> float | None:
            return round(x, 6) if np.isfinite(x) else None

        return {
            "min_dist": {k: fin(v) for k, v in self.min_dist.items()},
            "max_pair_dist": fin(self.max_pair_dist),
            "violations": dict(self.violations),
            "contacts": dict(self.contacts),
        }


def tick_stats(ms: list[float] | np.ndarray) -> dict:
    a = np.asarray(ms, float)
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None}
    return {"p50": round(float(np.percentile(a, 50)), 4), "p99": round(float(np.percentile(a, 99)), 4),
            "max": round(float(a.max()), 4)}

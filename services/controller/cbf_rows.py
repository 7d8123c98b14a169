"""CBF rows A u <= b of the QP (35): collisions, virtual agents, overstretch.

The row set is fixed per scenario so the QP compiles once: agent-agent and
overstretch rows for every pair i < j, agent-obstacle rows for every robot and
obstacle slot, virtual-agent-obstacle rows for every virtual agent and slot.
Unused obstacle slots become 0 u <= BIG.

Every row binds a relative body X_r = P M_r^T - Q O_r^T, where M (R x N) holds
e_i - e_j (pairs), e_i (robot-obstacle) or the weights w of a virtual agent x = P w
((1-nu) e_i + nu e_j on edge ij, eq 30; any affine combination on a larger outline,
common/object_model.py); the same M maps the inputs, U_rel = U M^T (W_j = 0 for
obstacles). So A = [c_x * M, c_y * M] over u = [U_x; U_y].

Two forms (cbf.form):
- "paper": h = 2a(d - D) - v_r^2 and h' = 2a(D' - d) - v_r^2 with the rows
  (29)/(34), i.e. (37)-(39), exactly as printed.
- "sound": h = sqrt(2a(d - D)) + v_r (Wang, Ames & Egerstedt 2017) and
  h' = sqrt(2a(D' - d)) - v_r with their exact Lie derivatives (the v_t^2/d
  term the paper drops), bounds tightened by `margin` and a = brake_fraction *
  (alpha_i + alpha_j) so braking capacity is shared with the other rows. Inside
  the margin band or past the bound the row restores: it asks the gap to reopen
  at a bounded rate (restore_rate x depth, at most restore_speed), robust to an
  acceleration error accel_error, so an excursion decays instead of ratcheting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.object_model import braking_authority, edge_weights, virtual_fractions
from common.scenario import CBF

__all__ = ["BIG", "KINDS", "Obstacles", "RowBuilder", "nearest", "virtual_fractions"]

BIG = 1e6  # right-hand side of an unused row
# Below this speed an obstacle sweeps no capsule (RowBuilder._sweep): a static one seen through
# the tracker's noise; the capsule grows from nothing above it, so no row jumps.
SWEEP_MIN_SPEED = 0.1  # m/s
KINDS = ("agent_agent", "agent_obstacle", "virtual_obstacle", "overstretch", "speed")


@dataclass(frozen=True)
class Obstacles:
    """Obstacles as the controller sees them: centres, velocities, radii (M)."""

    p: np.ndarray  # (2, M)
    v: np.ndarray  # (2, M)
    r: np.ndarray  # (M,)
    inflate: np.ndarray | None = None  # (M,) extra clearance for stale tracks [m]

    @staticmethod
    def empty() -> Obstacles:
        return Obstacles(np.zeros((2, 0)), np.zeros((2, 0)), np.zeros(0))

    @property
    def m(self) -> int:
        return self.p.shape[1]


def nearest(obstacles: Obstacles, P: np.ndarray, k: int) -> Obstacles:
    """The k obstacles closest to any robot (more obstacles than the QP has slots for)."""
    d = np.min(np.hypot(P[0][:, None] - obstacles.p[0][None], P[1][:, None] - obstacles.p[1][None]), axis=0)
    keep = np.sort(np.argsort(d - obstacles.r)[:k])
    infl = None if obstacles.inflate is None else obstacles.inflate[keep]
    return Obstacles(obstacles.p[:, keep], obstacles.v[:, keep], obstacles.r[keep], infl)


class RowBuilder:
    """Builds (A, b, h) for the fixed row set of one scenario."""

    def __init__(self, cbf: CBF, alpha: np.ndarray, d_r: float, n_obstacle_slots: int,
                 virtual: np.ndarray | None = None, dt: float | None = None):
        """virtual: V x N weights of the virtual agents, x_k = P w_k (common/object_model.py);
        default: cbf.virtual_agents on the grasp polygon's edges (eq 30). dt: the control
        period, which caps the sound rows' gain on an opening gap (see _sound_rows)."""
        n = len(alpha)
        self.cbf, self.n, self.m = cbf, n, n_obstacle_slots
        self.alpha = np.asarray(alpha, float)
        self.d_r = d_r
        I, J = np.triu_indices(n, 1)
        K = len(I)
        Wv = edge_weights(n, cbf.virtual_agents) if virtual is None else np.asarray(virtual, float)
        if Wv.ndim != 2 or Wv.shape[1] != n or not np.allclose(Wv.sum(axis=1), 1.0, atol=1e-9):
            raise ValueError(f"virtual agent weights must be V x {n} with rows summing to 1")
        V, M = len(Wv), n_obstacle_slots
        self.n_virtual = V
        self.virtual = Wv

        # Row blocks in order: agent_agent (K), agent_obstacle (N*M), virtual_obstacle (V*M),
        # overstretch (K), speed (2N, sound form only: robot i's x then y axis, see _stop_rows)
        self.sound = cbf.form == "sound"
        sizes = [K, n * M, V * M, K, 2 * n if self.sound else 0]
        self.slices = {}
        start = 0
        for kind, size in zip(KINDS, sizes, strict=True):
            self.slices[kind] = slice(start, start + size)
            start += size
        R = start
        self.R = R
        Mx = np.zeros((R, n))  # body/input map
        O = np.zeros((R, M))  # obstacle selector
        labels: list[tuple[str, int, int]] = []
        s = self.slices
        Mx[np.arange(K), I] = 1.0
        Mx[np.arange(K), J] = -1.0
        labels += [("agent_agent", int(i), int(j)) for i, j in zip(I, J, strict=True)]
        ri, ro = np.meshgrid(np.arange(n), np.arange(M), indexing="ij")
        rows = s["agent_obstacle"].start + np.arange(n * M)
        Mx[rows, ri.ravel()] = 1.0
        O[rows, ro.ravel()] = 1.0
        labels += [("agent_obstacle", int(i), int(o)) for i, o in zip(ri.ravel(), ro.ravel(), strict=True)]
        rk, ro = np.meshgrid(np.arange(V), np.arange(M), indexing="ij")
        rows = s["virtual_obstacle"].start + np.arange(V * M)
        Mx[rows] = Wv[rk.ravel()]
        O[rows, ro.ravel()] = 1.0
        labels += [("virtual_obstacle", int(k), int(o)) for k, o in zip(rk.ravel(), ro.ravel(), strict=True)]
        rows = s["overstretch"].start + np.arange(K)
        Mx[rows, I] = 1.0
        Mx[rows, J] = -1.0
        labels += [("overstretch", int(i), int(j)) for i, j in zip(I, J, strict=True)]
        rows = s["speed"].start + np.arange(sizes[4])
        Mx[rows, np.tile(np.arange(n), 2)[: sizes[4]]] = 1.0
        labels += [("speed", int(i), axis) for axis in (0, 1) for i in range(n)][: sizes[4]]
        self.M, self.O, self.labels = Mx, O, labels
        self.obstacle_row = O.any(axis=1)
        self.stretch = np.zeros(R, bool)
        self.stretch[s["overstretch"]] = True

        # a of each row: alpha_i + alpha_j for pairs, alpha_i for obstacles,
        # (1-nu) alpha_i + nu alpha_j for virtual agents (eq 38; object_model.braking_authority).
        self.a_paper = np.abs(Mx) @ self.alpha
        self.a_paper[s["virtual_obstacle"]] = braking_authority(Mx[s["virtual_obstacle"]], self.alpha)
        self.D_pair = np.where(self.stretch, cbf.d_max, np.where(self.obstacle_row, 0.0, cbf.d_min_agent))
        self.sgn = np.where(self.stretch, -1.0, 1.0)  # +1 collision rows, -1 overstretch rows
        self.eps = np.where(self.stretch, cbf.eps_max, cbf.eps)
        self.a_sound = self.a_paper * cbf.brake_fraction
        self.MT, self.OT = Mx.T.copy(), O.T.copy()
        self._A = np.zeros((R, 2 * n))
        self.kind_index = np.repeat(np.arange(len(KINDS)), sizes)
        # the synchronized stop (see _stop_rows): every robot brakes to rest in stop_time
        self.stop_time = cbf.stop_time
        self.v_cap = np.tile(cbf.brake_fraction * self.alpha * cbf.stop_time, 2)  # per speed row
        self.speed_axis = np.repeat([0, 1], n)[: sizes[4]]

        # Per-tick constants and buffers, so a tick allocates and computes only what changes.
        # Each precomputed product has the same operands in the same order as the formula
        # it replaces, so the results are bit for bit those of the plain expressions.
        self._W = np.vstack((self.MT, -self.OT))  # [M^T; -O^T]: X = [P Q] W
        self._Z = np.zeros((4, n + M))  # [P Q; Pdot Qdot]
        self._Dobs = np.zeros(M)
        self._unused = [self.obstacle_row & ~O[:, :k].any(axis=1) for k in range(M)]  # by obstacle count
        self._A3, self._M3 = self._A.reshape(R, 2, n), Mx[:, None, :]  # A as (R, 2, N): [c_x M, c_y M]
        self._neg_sgn = -self.sgn
        self._2a_sgn_paper, self._sgn_a_paper = 2 * self.a_paper * self.sgn, self.sgn * self.a_paper
        self._half_eps = 0.5 * self.eps
        self._2a_sound = 2 * self.a_sound
        # restoring rows: the acceleration error a row's body may see, accel_error per robot
        # weighted like its input (2x for a pair, |w|_1 for a virtual agent)
        self._w_err = cbf.accel_error * np.abs(Mx).sum(axis=1)
        # the opening side's velocity gain a/sqrt(2a gap), at most 1/dt - eps (see _sound_rows)
        self._gain_cap = None if dt is None else np.maximum(1.0 / dt - self.eps, 0.0)
        # moving obstacles as the capsules they sweep in cbf.outage_horizon s (sound form: _sweep)
        self._horizon = cbf.outage_horizon if self.sound else 0.0
        # the rows that also brake against the bound itself inside the margin band (_sound_rows):
        # between robots only. An obstacle row doing so pushes a body ahead of an obstacle that
        # comes at it harder still, and the formation is herded (campaign seed 1, scene 134: not
        # reached; sound, 150 scenes: 147 ok against 148 for pair rows only, both 0 violations)
        self._band_rows = ~self.obstacle_row

    def obstacle_D(self, obstacles: Obstacles) -> np.ndarray:
        """Minimum centre distance per obstacle: the scenario's D_min, never
        less than touching (r_j + d_r/2), plus any inflation for stale tracks."""
        D = np.maximum(self.cbf.d_min_obstacle, obstacles.r + self.d_r / 2)
        if obstacles.inflate is not None:
            D = D + obstacles.inflate
        return D

    def relative(self, P: np.ndarray, Pdot: np.ndarray, obstacles: Obstacles):
        """(X; Xdot) (4 x R: x, y, xdot, ydot of every row's relative body), row D, unused-row
        mask, and the rows beside a capsule's side (``_sweep``; None: no capsule)."""
        if obstacles.m > self.m:
            obstacles = nearest(obstacles, P, self.m)
        m, n = obstacles.m, self.n
        # X = P M^T - Q O^T and Xdot alike as one product [P Q; Pdot Qdot] [M^T; -O^T]
        # (2.1 us against 3.8 us for four products and two differences; the same bits).
        Z, Dobs = self._Z, self._Dobs
        Z[:2, :n], Z[2:, :n] = P, Pdot
        Z[:2, n:n + m], Z[2:, n:n + m] = obstacles.p, obstacles.v
        Dobs[:m] = self.obstacle_D(obstacles)
        if m < self.m:  # unused slots (masked in build): zeros, as a fresh buffer would hold
            Z[:, n + m:], Dobs[m:] = 0.0, 0.0
        D = self.D_pair + self.O @ Dobs  # D_pair is 0 on obstacle rows
        unused = None if m == self.m else self._unused[m]
        XX = Z @ self._W
        side = self._sweep(XX, obstacles.v, m, D) if self._horizon > 0 and m else None
        return XX, D, unused, side

    def planning_discs(self, obstacles: Obstacles) -> tuple[np.ndarray, np.ndarray]:
        """(centres (2 x K), bounds (K)) for the detour (detour.py): every obstacle, and one that
        sweeps a capsule (moving faster than SWEEP_MIN_SPEED) also where it will be in H/2 and
        H s. Planned around where obstacles are only, a formation in front of a moving one
        backed away along its path for the whole run instead of stepping aside (campaign seed
        1, scenes 6, 114, 134, 154, 189, 221, 232, 373: not reached; planned so, reached)."""
        D = self.obstacle_D(obstacles)
        if self._horizon <= 0 or obstacles.m == 0:
            return obstacles.p, D
        moving = np.flatnonzero(np.hypot(obstacles.v[0], obstacles.v[1]) > SWEEP_MIN_SPEED)
        if moving.size == 0:
            return obstacles.p, D
        p, v = obstacles.p[:, moving], obstacles.v[:, moving]
        ahead = [p + v * (f * self._horizon) for f in (0.5, 1.0)]
        return np.hstack([obstacles.p, *ahead]), np.concatenate([D, D[moving], D[moving]])

    def _sweep(self, XX: np.ndarray, v: np.ndarray, m: int, D: np.ndarray) -> np.ndarray | None:
        """Moving obstacles as the capsules they sweep (sound form), in place on XX's obstacle
        rows; returns the rows whose nearest capsule point is on its side (None: no capsule).

        Obstacle o is the segment from its centre to centre + S_o, S_o = v_o/|v_o| H max(|v_o|
        - SWEEP_MIN_SPEED, 0), moving at v_o: a row's relative position is its body minus the
        nearest point of that segment (the row's velocity stays body minus v_o: the capsule
        translates). Why: a robot that stops answering brakes where it is (common.braking),
        and the obstacle comes on. Inside a capsule it would be hit within H s; outside, with
        the braking row against the capsule's nearest point, its own stop keeps it clear: at
        the capsule's front and sides the obstacle closes no faster than that point does; at
        its back the obstacle moves away. Static obstacles (and a tracker's few mm/s of noise
        on one) have no capsule: the same rows, the same bits.

        A body already inside a capsule (within D of it: it was frozen while the capsule came
        on, or the obstacle turned) keeps the row against the obstacle itself:
        restoring against the capsule would let the obstacle close in from behind while the
        body crawls out sideways at restore_speed (measured: 51 mm past D_min). Switching
        there only loosens the row (the centre is a point of the capsule); in the margin band
        the capsule's restoring row still pushes the body out, so a controlled body that grazes
        the band does not lose its capsule.
        """
        speed = np.hypot(v[0, :m], v[1, :m])
        length = self._horizon * np.maximum(speed - SWEEP_MIN_SPEED, 0.0)
        if not np.any(length > 0):
            return None
        S = np.zeros((2, self.m))
        S[:, :m] = v[:, :m] * (length / np.maximum(speed, 1e-12))
        Srow = S @ self.OT  # (2, R): each obstacle row's segment, 0 elsewhere
        s2 = Srow[0] * Srow[0] + Srow[1] * Srow[1]
        moving = s2 > 0
        t = np.zeros(self.R)
        t[moving] = np.clip((XX[0, moving] * Srow[0, moving] + XX[1, moving] * Srow[1, moving]) / s2[moving], 0.0, 1.0)
        Xc = XX[:2] - t * Srow
        inside = np.hypot(Xc[0], Xc[1]) < D  # past the bound, not in the margin band: no chatter
        t[inside] = 0.0
        XX[:2] -= t * Srow
        return moving & (t > 0.0) & (t < 1.0)

    def times(self, c_x: np.ndarray, c_y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """A u without A: (c_x * M) u_x + (c_y * M) u_y, u = [U_x; U_y]."""
        return c_x * (self.M @ u[: self.n]) + c_y * (self.M @ u[self.n:])

    def build(self, P: np.ndarray, Pdot: np.ndarray, obstacles: Obstacles,
              pinned: np.ndarray | None = None, uncertainty: np.ndarray | None = None, *, dense: bool = True):
        """(A (R x 2N), b (R,), h (R,), d (R,), (c_x, c_y)) for the current state.

        dense=False: A is None (a pruned QP builds the rows it keeps from c_x, c_y and M: at
        N = 50 the whole R x 2N A is 0.14 ms of a 0.31 ms build, for ~150 rows of 2950 used).

        pinned (N bools): robots whose input is known, not chosen (an uncontrolled robot
        braking on its own; the QP fixes it through its bounds): each row's braking authority a
        counts only the robots that are not pinned, and a row with none of them is dropped
        (0 u <= BIG: nothing can act on it). uncertainty (N, m): how far each robot may be from
        its given position; a row's bound widens by its robots' share (|M| r: a pair's both).
        """
        if pinned is not None and not np.any(pinned):
            pinned = None
        if pinned is None and uncertainty is None:
            return self._build(P, Pdot, obstacles, None, dense)
        free = np.ones(self.n) if pinned is None else (~np.asarray(pinned, bool)).astype(float)
        a_paper = np.abs(self.M) @ (self.alpha * free)
        v = self.slices["virtual_obstacle"]
        a_paper[v] = braking_authority(self.M[v] * free[None], self.alpha)
        widen = None if uncertainty is None else np.abs(self.M) @ np.asarray(uncertainty, float)
        A, b, h, d, (c_x, c_y) = self._build(P, Pdot, obstacles, (a_paper, widen), dense)
        dead = a_paper <= 0.0  # every robot of the row is pinned
        if dead.any():
            b[dead], h[dead], c_x[dead], c_y[dead] = BIG, np.inf, 0.0, 0.0
            if A is not None:
                A[dead] = 0.0
        return A, b, h, d, (c_x, c_y)

    def _build(self, P, Pdot, obstacles: Obstacles, override, dense: bool = True):
        """build() with override = None (the scenario's rows) or (a_paper (R,), widen (R,) | None)."""
        XXdot, D, unused, side = self.relative(P, Pdot, obstacles)
        if override is not None and override[1] is not None:
            D = D + self.sgn * override[1]  # collision bounds grow, overstretch bounds shrink
        X, Xdot = XXdot[:2], XXdot[2:]
        # Both axes (and X with Xdot) in one call where the formula allows: a numpy call costs
        # ~0.3-0.5 us at this size, whatever it computes (build at paper-s2: 33.7 -> 28.3 us).
        sq = np.square(XXdot)  # x^2, y^2, xdot^2, ydot^2 of every row
        d = np.maximum(np.sqrt(sq[0] + sq[1]), 1e-9)
        nxy = X / d  # unit vectors (n_x; n_y)
        nv = nxy * Xdot
        v_r = nv[0] + nv[1]  # radial relative speed, > 0 separating
        a_paper = None if override is None else override[0]
        if self.cbf.form == "paper":
            c, b, h = self._paper_rows(d, nxy, v_r, D, a_paper)
        else:
            v_t2 = np.maximum(sq[2] + sq[3] - v_r * v_r, 0.0)
            if side is not None:  # beside a capsule the distance is to a line: no curvature
                v_t2[side] = 0.0
            c, b, h = self._sound_rows(d, nxy, v_r, v_t2, D,
                                       None if a_paper is None else a_paper * self.cbf.brake_fraction)
        if self.sound:
            self._stop_rows(X, Xdot, D, c, b, h)
        np.minimum(b, BIG, out=b)
        np.maximum(b, -BIG, out=b)
        if unused is not None:
            c[:, unused], b[unused], h[unused], d[unused] = 0.0, BIG, np.inf, np.nan
        if not dense:
            return None, b, h, d, (c[0], c[1])
        np.multiply(c.T[:, :, None], self._M3, out=self._A3)  # A = [c_x * M, c_y * M]
        return self._A, b, h, d, (c[0], c[1])

    def _stop_rows(self, X, Xdot, D, c, b, h) -> None:
        """The sound form's overstretch and speed rows, in place: safe under one stop for all.

        The synchronized stop: every robot brakes along its own velocity to rest in the same
        time T = stop_time, U_i = -v_i / T. Every pair's relative velocity then falls to zero
        along itself, so the pair comes to rest at E = X + Xdot T/2, and stays on the segment
        from X to E. Overstretch: h = D_max - margin - |E| >= 0, the rest point inside the
        bound; hdot = -n_E^T (Xdot + U_rel T/2) >= -eps h (cbf.eps: at rest, h = 1 m lets a
        pair accelerate apart at 2 eps h / T = 6 m/s^2, so the row binds only near the bound; the
        paper's eps' = 1 would bind at 2 m/s^2 everywhere). Under the stop, E is fixed (hdot
        = 0): one input meets every overstretch row at once, whatever the formation's spin
        (the pairwise braking rows assumed each pair had a share of the robots' authority to
        itself; a fast-spinning formation needs its authority to turn, v_t^2/d of it, and
        those rows went infeasible together: campaign scene 18, docs/campaign.md).
        Speed: |v_i,axis| <= v_cap = brake_fraction alpha_i T, so the stop is inside the box
        (at most brake_fraction alpha_i); h = v_cap - |v|, sign(v) U <= eps h (the stop meets
        it too). Inside the margin band or past the bound the overstretch row restores, as
        the pairwise rows do (hdot >= v_ret).
        """
        st, sp, T = self.slices["overstretch"], self.slices["speed"], self.stop_time
        E = X[:, st] + Xdot[:, st] * (0.5 * T)
        e = np.maximum(np.hypot(E[0], E[1]), 1e-9)
        nE = E / e
        hs = D[st] - self.cbf.margin - e
        v_ret = np.minimum(self.cbf.restore_rate * np.maximum(-hs, 0.0), self.cbf.restore_speed)
        ndot = nE[0] * Xdot[0, st] + nE[1] * Xdot[1, st]
        b[st] = np.where(hs > 0, self.cbf.eps * hs, -v_ret) - ndot - self._w_err[st] * (0.5 * T)
        c[:, st] = nE * (0.5 * T)
        h[st] = hs
        axis = self.speed_axis
        v = np.where(axis == 0, Xdot[0, sp], Xdot[1, sp])
        sgn = np.sign(v)
        hv = self.v_cap - np.abs(v)
        b[sp] = np.maximum(self.eps[sp] * hv, -self.v_cap / T)
        c[0, sp], c[1, sp] = np.where(axis == 0, sgn, 0.0), np.where(axis == 1, sgn, 0.0)
        h[sp] = hv

    def _paper_rows(self, d, nxy, v_r, D, a=None):
        """Rows (29) and (34) as printed (eqs 36-39); sgn = +1 collision, -1 overstretch."""
        Pv = d * v_r  # P_ij^T Pdot_ij
        two_a_sgn, sgn_a = ((self._2a_sgn_paper, self._sgn_a_paper) if a is None
                            else (2 * a * self.sgn, self.sgn * a))
        h = two_a_sgn * (d - D) - v_r * v_r  # eqs 27, 33: 2 a sgn (d - D) - v_r^2
        b = sgn_a * Pv + self._half_eps * d * h  # eqs 37-39: sgn a Pv + 0.5 d eps h
        return Pv * nxy, b, h  # eq 36: (c_x; c_y) = P^T Pdot P^T/||P||

    def _sound_rows(self, d, nxy, v_r, v_t2, D, a=None):
        """Exact-derivative rows of h = sqrt(2a gap) + sgn v_r, with a safety margin.

        collision   (gap = d - D - margin):  -n^T U_rel <= a v_r/sqrt(2a gap) + v_t^2/d + eps h
        overstretch (gap = D - margin - d):   n^T U_rel <= -a v_r/sqrt(2a gap) - v_t^2/d + eps h
        with v_t^2/d the centripetal part of dv_r/dt = n^T U_rel + v_t^2/d.

        Inside the margin band or past the bound (gap <= 0, depth -gap) the row restores:
        h = sgn v_r - v_ret with v_ret = min(restore_rate * depth, restore_speed), the speed at
        which the gap must reopen, and hdot >= -eps h + w with w the body's acceleration error
        (accel_error per robot). So an excursion decays (at restore_rate, 1/s) instead of
        being merely stopped, and a disturbance within w cannot deepen it. h is continuous at
        gap = 0 (both sides give sgn v_r) and is reported as is. Between robots, a row in the
        band (not past the bound) is also the braking row against the bound itself, gap + margin
        in place of gap: whichever b is smaller (see _band_rows).

        Discrete time: near its bound the row's velocity gain eps + a/sqrt(2a gap) grows
        without bound, so each period's correction overshoots and the input chatters tick to
        tick (measured: paper-s1 at 3.6 s, robot 2's input 0.12 -> -0.30 -> 1.21 -> -5.0 ->
        1.90 m/s^2). With dt given, that gain is capped at 1/dt: a closing gap is then stopped
        within one period, an opening one may be closed at most that fast, and the loop on
        v_r no longer flips sign. Cost: within a*dt^2/2 of the margin's edge (0.3 mm at
        a = 6, dt = 10 ms) a closing pair may pass it by up to that much, inside the margin
        band, where the restoring row takes over. The same bits wherever the cap does not bind.
        """
        cbf, sgn, eps = self.cbf, self.sgn, self.eps
        a, two_a = (self.a_sound, self._2a_sound) if a is None else (a, 2 * a)
        gap = sgn * (d - D) - cbf.margin
        outside = gap > 0
        root = np.sqrt(two_a * np.maximum(gap, 0.0))
        svr = sgn * v_r  # d gap / dt
        depth = np.maximum(-gap, 0.0)
        v_ret = np.minimum(cbf.restore_rate * depth, cbf.restore_speed)
        # d v_ret/dt = -restore_rate * svr while v_ret is below its cap
        k_ret = np.where(cbf.restore_rate * depth < cbf.restore_speed, cbf.restore_rate, 0.0)
        h = np.where(outside, svr + root, svr - v_ret)
        b_out = eps * svr + self._braking_term(svr, root, a) + eps * root  # (the old rows' bits)
        b_in = (eps + k_ret) * svr - eps * v_ret - self._w_err
        band = ~outside & (depth < cbf.margin) & self._band_rows  # in the margin band, not yet past the bound
        if band.any():
            # a pair also brakes against the bound itself: the restoring row alone lets a pair
            # that enters the band closing at v_r go on for about v_r / (eps + restore_rate)
            # (paper-s1, driver-0 frozen: robot 3 entered at 0.25 m/s, slowed at 1.1 of its
            # 3 m/s^2, and ended 3.8 mm past D_min). One row, so the stricter b is both rows.
            root_d = np.sqrt(two_a * np.maximum(gap + cbf.margin, 0.0))
            b_d = eps * svr + self._braking_term(svr, root_d, a) + eps * root_d
            b_in = np.where(band, np.minimum(b_in, b_d), b_in)
        past = ~outside & (depth >= cbf.margin) & self._band_rows & (svr < 0.0)
        if past.any():
            # a pair past its bound and still closing stops closing as hard as its authority
            # allows (within a period if it can): the restoring row alone asks (eps + restore_rate)
            # |v_r|, ~1 m/s^2 at 0.3 m/s (two hosts, 5 % loss: one robot stopped by its onboard
            # watchdog, its neighbour following at the band's edge braked at 1.7 of its 3 m/s^2
            # and ended 21 mm past D_min). At v_r = 0 the demand is 0: continuous.
            cap = self._gain_cap if self._gain_cap is not None else eps
            b_stop = np.maximum(-a, cap * svr)
            b_in = np.where(past, np.minimum(b_in, b_stop), b_in)
        b = np.where(outside, b_out, b_in) + sgn * v_t2 / d
        return self._neg_sgn * nxy, b, h  # (c_x; c_y) = -sgn n

    def _braking_term(self, svr, root, a):
        """a v_r / sqrt(2a gap): the braking barrier's velocity term, its gain capped at 1/dt - eps."""
        term = a * svr / np.maximum(root, 1e-12)
        if self._gain_cap is not None:
            gain = np.minimum(a / np.maximum(root, 1e-12), self._gain_cap)
            term = np.where(gain < self._gain_cap, term, self._gain_cap * svr)
        return term

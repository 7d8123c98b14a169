"""The deformable sheet as pure numpy: grid, grasp points, rest lengths, spring law, contacts.

No Pymunk here: `core.World` owns the bodies and calls these vectorised functions each
substep (forces) and each control tick (strain, sheet-obstacle contact).

Spring law (force along the spring, positive = tension), lengths L:
    taut       L > L_rest              k_tension * (L - L_rest) + damping * dL/dt
    slack      L_slack <= L <= L_rest  0 (the sheet sags or folds out of plane)
    pushed in  L < L_slack             k_compression * (L - L_slack) + damping * kc/kt * dL/dt
L_rest is the taut length; L_slack the length at the start formation. With taut_at="start"
they coincide (plain bilinear spring); with taut_at="d_max" the sheet is larger than the start
formation and hangs slack between the two, so a slack sheet puts no force on the robots.
Damping scales with the stiffness (same damping ratio both ways): a folding sheet is as weak
in viscous push-back as in elastic push-back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import eigsh

from common.object_model import (
    EDGE_TOL,
    boundary_distance,
    inside,
    mean_value_weights,
    polygon_area,
)
from common.scenario import Sheet


@dataclass(frozen=True)
class SheetModel:
    """Geometry of the sheet at the start formation (particle k, spring s, robot i)."""

    X0: np.ndarray  # K x 2 start particle positions (grasped particles sit on their robot)
    edges: np.ndarray  # S x 2 particle indices: structural then shear springs
    cells: np.ndarray  # T x 3 particle indices: two triangles per grid cell (the footprint)
    grasp: np.ndarray  # N: particle held by robot i
    L_rest: np.ndarray  # S taut length (strain 0)
    L_slack: np.ndarray  # S length at the start formation (compression acts below it)
    scale: float  # L_rest / L_slack
    W_sag: np.ndarray  # K x N mean-value coordinates of the particles in the start polygon
    grid: tuple[int, int] | None = None  # (nx, ny) of a grid sheet (row-major); None: a mesh

    @property
    def n_particles(self) -> int:
        return self.X0.shape[0]


def grid_edges(nx: int, ny: int) -> np.ndarray:
    """Structural (x, y neighbours) and shear (both cell diagonals) springs of an nx x ny grid.

    Particle index k = j * nx + i for column i, row j.
    """
    idx = np.arange(nx * ny).reshape(ny, nx)
    structural = [
        np.stack([idx[:, :-1].ravel(), idx[:, 1:].ravel()], axis=1),
        np.stack([idx[:-1, :].ravel(), idx[1:, :].ravel()], axis=1),
    ]
    shear = [
        np.stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel()], axis=1),
        np.stack([idx[:-1, 1:].ravel(), idx[1:, :-1].ravel()], axis=1),
    ]
    return np.concatenate(structural + shear).astype(np.intp)


def grid_cells(nx: int, ny: int) -> np.ndarray:
    """Two triangles per grid cell, split along a shear spring so every side is a spring."""
    idx = np.arange(nx * ny).reshape(ny, nx)
    k00, k10 = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    k01, k11 = idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    return np.concatenate([np.stack([k00, k10, k11], axis=1),
                           np.stack([k00, k11, k01], axis=1)]).astype(np.intp)


def grasp_points(X: np.ndarray, nx: int, ny: int, P: np.ndarray) -> np.ndarray:
    """Each robot (P: N x 2) holds its nearest boundary particle; no particle is held twice."""
    i, j = np.meshgrid(np.arange(nx), np.arange(ny))
    boundary = np.flatnonzero(((i == 0) | (i == nx - 1) | (j == 0) | (j == ny - 1)).ravel())
    if len(boundary) < len(P):
        raise ValueError(f"sheet grid {nx}x{ny} has {len(boundary)} boundary particles "
                         f"for {len(P)} robots")
    D = np.linalg.norm(P[:, None, :] - X[None, boundary, :], axis=2)
    grasp = np.full(len(P), -1, dtype=np.intp)
    # Greedy on the globally closest pair: exact for robots on grid nodes, fair otherwise.
    for _ in range(len(P)):
        r, b = np.unravel_index(np.argmin(D), D.shape)
        grasp[r] = boundary[b]
        D[r, :] = np.inf
        D[:, b] = np.inf
    return grasp


def build_sheet(start: np.ndarray, sheet: Sheet, d_max: float) -> SheetModel:
    """The sheet at the start formation (start: 2 x N): its footprint is the object's outline
    (common/object_model.py), the grasp polygon unless sheet.outline gives a larger one.

    A footprint that fills its bounding box (the paper's rectangles) is the grid of
    sheet.grid with structural and shear springs, grasped at its nearest boundary particles;
    any other is meshed as it is (mesh_polygon), so no particle lies outside it.
    """
    P = start.T
    F = sheet.outline_array
    lo, hi = (P if F is None else F).min(axis=0), (P if F is None else F).max(axis=0)
    box = float(np.prod(hi - lo))
    if F is None and abs(abs(polygon_area(P)) - box) <= 1e-9 * max(box, 1.0):
        nx, ny = sheet.grid
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], nx), np.linspace(lo[1], hi[1], ny))
        X0 = np.stack([gx.ravel(), gy.ravel()], axis=1)
        grasp = grasp_points(X0, nx, ny, P)
        X0[grasp] = P  # the grasped particle is the robot's grasp point
        edges, cells, grid = grid_edges(nx, ny), grid_cells(nx, ny), (nx, ny)
    else:
        grid = None
        spacing = float(np.max((hi - lo) / (np.array(sheet.grid) - 1)))
        X0, cells, grasp = mesh_polygon(P if F is None else F, P, spacing)
        edges = cell_edges(cells)
    L_slack = np.linalg.norm(X0[edges[:, 1]] - X0[edges[:, 0]], axis=1)
    if np.any(L_slack <= 0):
        raise ValueError("sheet has a zero-length spring (robots share a grid node?)")
    scale = 1.0
    if sheet.taut_at == "d_max":
        D = np.linalg.norm(P[:, None] - P[None], axis=2)
        d_near = D[np.triu_indices(len(P), 1)].min()
        # Uniform scale: springs on the line of the CLOSEST grasp pair reach rest length when
        # those robots are d_max apart, so no pair's straight chain is taut before d_max (a
        # target shape may spread any two robots up to d_max). Never below 1.
        scale = max(d_max / d_near, 1.0)
    return SheetModel(X0=X0, edges=edges, cells=cells, grasp=grasp,
                      L_rest=scale * L_slack, L_slack=L_slack, scale=scale, W_sag=sag_weights(X0, P),
                      grid=grid)


def mesh_polygon(F: np.ndarray, G: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray,
                                                                          np.ndarray]:
    """Triangle mesh of the simple polygon F (K x 2) holding the grasp points G (N x 2, inside
    F or on its boundary): (X0 (P x 2), triangles (T x 3), grasp (N) indices into X0).

    Vertices: the grasp points, F's corners, points at most spacing / 2 apart along its edges,
    and a triangular lattice of that spacing inside, kept half a spacing from the boundary
    and the grasp points. Triangles: the Delaunay triangulation of those points, minus those
    outside F (a concave F). A boundary segment that is not a Delaunay edge (a sharp corner,
    a grasp point near the boundary) is split until it is, so no triangle straddles the
    boundary and the triangles tile F exactly (checked by area). Every particle lies inside F
    or on it by construction.
    """
    from scipy.spatial import Delaunay

    loop = _boundary_loop(F, G, spacing / 2)  # closed, in order; grasp points on it included
    lo, hi = F.min(axis=0), F.max(axis=0)
    ys = np.arange(lo[1] + spacing / 2, hi[1], spacing * np.sqrt(3) / 2)
    lattice = np.array([(x, y) for r, y in enumerate(ys)
                        for x in np.arange(lo[0] + (r % 2) * spacing / 2, hi[0], spacing)]).reshape(-1, 2)
    if len(lattice):
        keep = inside(F, lattice) & (boundary_distance(F, lattice) > 0.5 * spacing)
        keep &= _nearest(lattice, G) > 0.5 * spacing
        lattice = lattice[keep]
    for _ in range(40):
        free = _nearest(loop, G) > 1e-9  # loop points that are not grasp points
        X0 = np.concatenate([G, loop[free], lattice])
        idx = np.empty(len(loop), np.intp)  # X0 index of each loop point
        idx[free] = len(G) + np.arange(free.sum())
        idx[~free] = np.argmin(np.hypot(*(loop[~free][:, None] - G[None]).transpose(2, 0, 1)), axis=1)
        tri = Delaunay(X0)
        T = tri.simplices
        have = {(min(a, b), max(a, b)) for t in T for a, b in ((t[0], t[1]), (t[1], t[2]), (t[2], t[0]))}
        seg = np.stack([idx, np.roll(idx, -1)], axis=1)
        missing = [k for k, (a, b) in enumerate(seg) if (min(a, b), max(a, b)) not in have]
        if not missing:
            break
        mids = (loop[missing] + np.roll(loop, -1, axis=0)[missing]) / 2
        loop = np.insert(loop, np.array(missing) + 1, mids, axis=0)
    else:
        raise ValueError(f"sheet mesh: the footprint's edges would not become mesh edges (its sharpest "
                         f"corner is {np.degrees(_sharpest_corner(F)):.1f} deg; corners under ~15 deg "
                         "need a finer sheet.grid)")
    c = X0[T].mean(axis=1)
    e1, e2 = X0[T[:, 1]] - X0[T[:, 0]], X0[T[:, 2]] - X0[T[:, 0]]
    a2 = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    T = T[inside(F, c) & (np.abs(a2) > 1e-12 * spacing**2)]
    used = np.unique(T)
    if len(used) != len(X0):
        raise ValueError(f"sheet mesh left {len(X0) - len(used)} points out of its triangles")
    covered = 0.5 * float(np.abs(a2[inside(F, c) & (np.abs(a2) > 1e-12 * spacing**2)]).sum())
    if abs(covered - abs(polygon_area(F))) > 1e-9 * max(abs(polygon_area(F)), 1.0):
        raise ValueError(f"sheet mesh covers {covered:.6g} m^2 of a {abs(polygon_area(F)):.6g} m^2 outline")
    return X0, T.astype(np.intp), np.arange(len(G), dtype=np.intp)


def _sharpest_corner(F: np.ndarray) -> float:
    """The smallest interior angle of the polygon F (K x 2) [rad]."""
    u, w = np.roll(F, 1, axis=0) - F, np.roll(F, -1, axis=0) - F
    ang = np.arccos(np.clip((u * w).sum(1) / (np.hypot(*u.T) * np.hypot(*w.T)), -1.0, 1.0))
    return float(ang.min())


def _nearest(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Distance from each point of X (K x 2) to the nearest point of Y (M x 2)."""
    return np.hypot(*(X[:, None] - Y[None]).transpose(2, 0, 1)).min(axis=1)


def _boundary_loop(F: np.ndarray, G: np.ndarray, step: float) -> np.ndarray:
    """F's boundary as a closed loop of points at most `step` apart (L x 2), in order: its
    corners, even subdivisions of its edges, and the grasp points that lie on it (each in
    place of the subdivision points too close to it)."""
    pts = []
    for k in range(len(F)):
        a, b = F[k], F[(k + 1) % len(F)]
        L = float(np.hypot(*(b - a)))
        m = max(1, int(np.ceil(L / step - 1e-9)))
        ts = np.linspace(0.0, 1.0, m + 1)[:-1]
        on = G[boundary_distance(np.stack([a, b]), G) <= EDGE_TOL]  # grasp points on this edge
        if len(on):
            t_on = np.clip(((on - a) @ (b - a)) / (L * L), 0.0, 1.0)
            far = np.abs(ts[:, None] - t_on[None]).min(axis=1) * L > 0.4 * step
            far[0] = np.abs(t_on).min() * L > 1e-9  # the corner stays unless a robot holds it
            ts = ts[far]
            ts = np.sort(np.concatenate([ts, t_on[t_on < 1.0 - 1e-12]]))  # one at b: next edge's
        pts.extend(a + (b - a) * t for t in ts)
    return np.array(pts).reshape(-1, 2)


def cell_edges(cells: np.ndarray) -> np.ndarray:
    """The springs of a triangle mesh: every side of every triangle, once (S x 2, a < b)."""
    E = np.concatenate([cells[:, [0, 1]], cells[:, [1, 2]], cells[:, [2, 0]]])
    return np.unique(np.sort(E, axis=1), axis=0).astype(np.intp)


def sag_weights(X0: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Weights of each particle (X0: K x 2) in the robot polygon (P: N x 2) at the start:
    K x N, rows sum to 1, X0 = W P (mean-value coordinates, common/object_model.py).

    The sheet's top view sags toward the grasp polygon: each particle is pulled toward the
    same combination of the robots' current positions (see `sag_forces`), the combination
    the controller guards its virtual agents at.
    """
    return mean_value_weights(X0, P)


class SheetForces:
    """Spring and sag forces on every body, once per physics substep.

    Bodies are the physics engine's rows; their state comes interleaved as complex numbers,
    Z = [X_0, V_0, X_1, V_1, ...] (position x + iy, velocity), the engine's batch layout.
    Everything that does not change between substeps is built here once: gather and scatter
    indices, sag weights per row, the spring law's constants, buffers and views into them.
    At these sizes a numpy call costs more than its arithmetic, so a substep is a fixed run of
    ~25 of them and no Python loop (complex numbers: fancy-indexing a 1-D complex array is ~6x
    faster than rows of an n x 2 array); even name lookups count, so every array a substep
    touches is unpacked from one tuple.
    """

    def __init__(self, m: SheetModel, sheet: Sheet, particle_rows: np.ndarray,
                 robot_rows: np.ndarray, n_rows: int):
        if np.any(m.L_rest < m.L_slack):
            raise ValueError("sheet rest lengths below the slack lengths")
        self.n_rows = n_rows
        a, b = particle_rows[m.edges[:, 0]], particle_rows[m.edges[:, 1]]
        S = len(a)
        # One gather gives X_b, V_b, X_a, V_a for every spring s joining bodies a[s], b[s].
        gather = np.concatenate([2 * b, 2 * b + 1, 2 * a, 2 * a + 1])
        G = np.empty(4 * S, np.complex128)
        D = np.empty(2 * S, np.complex128)  # [X_b - X_a, V_b - V_a]
        # Force components [fx_0, fy_0, fx_1, ...] scatter to float slots 2 row, 2 row + 1.
        scatter_a = np.stack([2 * a, 2 * a + 1], axis=1).ravel()
        scatter_b = np.stack([2 * b, 2 * b + 1], axis=1).ravel()
        # The spring law per regime, row 0 taut and row 1 pushed in (module docstring):
        # tension = k (L - L_ref) + c dL/dt; row 1 holds L_slack - L, hence -k_compression.
        # R = [L_rest, L, L_slack]: the lengths go in the middle, and [L, L_slack] - [L_rest, L]
        # is both rows in one call.
        kt, kc, c = sheet.k_tension, sheet.k_compression, sheet.damping
        R = np.concatenate([m.L_rest, np.zeros(S), m.L_slack])
        k = np.repeat([[kt], [-kc]], S, axis=1)  # full size: a broadcast costs 2x here
        c = np.repeat([[c], [c * (kc / kt)]], S, axis=1)
        Q, on, cL = np.empty((2, S)), np.empty((2, S)), np.empty((2, S))
        # Complex with a zero imaginary part: dividing or multiplying a complex array by these
        # is what numpy does with a real one after casting it, without the cast.
        Lm, T = np.zeros(S, np.complex128), np.zeros(S, np.complex128)
        n, f = np.empty(S, np.complex128), np.empty(S, np.complex128)
        eps = np.full(S, 1e-12)  # floor under L (an array: faster than a scalar here)
        N = len(robot_rows)
        robot_gather = np.concatenate([2 * robot_rows, 2 * robot_rows + 1])  # X_r, V_r
        PV = np.empty(2 * N, np.complex128)
        # Sag weights per body row (complex, as numpy would cast them per call). Only free
        # particles feel the sag: robots and obstacles have none, grasped particles are robots.
        W = np.zeros((n_rows, N), np.complex128)
        W[particle_rows] = m.W_sag
        no_sag = np.setdiff1d(np.arange(n_rows), np.setdiff1d(particle_rows, robot_rows))
        sag_k = np.array([[sheet.sag_stiffness], [sheet.sag_damping]], np.complex128)
        sag_k = np.repeat(sag_k, n_rows, axis=1)  # full size, complex: no cast, no broadcast
        E = np.empty((2, n_rows), np.complex128)  # [anchor - X, anchor velocity - V]
        A = np.empty((2, n_rows), np.complex128)  # anchor position, velocity
        sag = np.empty(n_rows, np.complex128)
        # Views made once: ~20 new views a substep cost about as much as three numpy calls.
        self._arrays = (
            gather, G, G[:2 * S], G[2 * S:], D, D[:S], D[S:],
            R[S:2 * S], R[S:].reshape(2, S), R[:2 * S].reshape(2, S), eps, Lm, Lm.real, n, f,
            f.real, Q, Q[0], Q[1], on, k, c, cL, T, T.real, f.view(np.float64), scatter_a,
            scatter_b, 2 * n_rows,
            robot_gather, PV, PV[:N], PV[N:], W, A[0], A[1], E, E[0], E[1], sag_k, sag, no_sag)
        self._z = self._zx = self._zv = None  # the caller's state and its [X], [V] views

    def __call__(self, Z: np.ndarray, base: np.ndarray, out: np.ndarray) -> np.ndarray:
        """out = base + spring + sag force on each body row, complex fx + i fy (n_rows,).

        base is the bodies' own force (the robots' actuation): it must be zero wherever the
        sag acts (free particles), so it takes the sag's place on the other rows.
        """
        (gather, G, Gb, Ga, D, d, dV, L, L_hi, L_lo, eps, Lm, Lm_re, n, f, Ldot, Q, Q0, Q1,
         on, k, c, cL, T, T_re, f_xy, scatter_a, scatter_b, rows2,
         robot_gather, PV, P, Pdot, W, A, Va, E, E0, E1, sag_k, sag, no) = self._arrays
        if Z is not self._z:  # the World passes the same array every substep
            self._z, self._zx, self._zv = Z, Z[0::2], Z[1::2]
        sub, mul, add = np.subtract, np.multiply, np.add
        Z.take(gather, out=G, mode="clip")  # indices in range: no check needed
        sub(Gb, Ga, D)
        np.abs(d, L)
        np.divide(d, np.maximum(L, eps, out=Lm_re), n)  # unit vector a -> b (divisor: Lm)
        mul(np.conjugate(n, f), dV, f)  # real part: dL/dt
        # The law with its regime as a 0/1 factor. At most one row is 1 (L_rest >= L_slack),
        # so the sum over the rows is the law's value to the last bit. A slack spring
        # transmits nothing, damping included: a hanging sheet does not drag.
        sub(L_hi, L_lo, Q)  # [stretch, -squeeze]
        np.greater(Q, 0.0, on)  # heaviside(Q, 0), faster; for a NaN Q the product is NaN anyway
        mul(Q, k, Q)
        add(Q, mul(c, Ldot, cL), Q)
        mul(Q, on, Q)
        add(Q0, Q1, T_re)  # tension
        mul(T, n, f)  # force on end a
        F = np.bincount(scatter_a, f_xy, rows2)
        F -= np.bincount(scatter_b, f_xy, rows2)
        # Sag: the pull of each particle toward its anchor W @ P (see sag_weights). Gravity
        # in the top view: a hanging sheet's projection stays between its grasp points instead
        # of drifting away when its springs are slack. No reaction on the robots (it goes out
        # of plane, into the grasp); grasped particles have a zero pull by construction.
        Z.take(robot_gather, out=PV, mode="clip")
        sub(W.dot(P, A), self._zx, E0)
        sub(W.dot(Pdot, Va), self._zv, E1)
        mul(E, sag_k, E)
        add(E0, E1, sag)
        sag[no] = base[no]
        return add(F.view(np.complex128), sag, out)


def spring_lengths(X: np.ndarray, m: SheetModel) -> np.ndarray:
    """Length of each spring. X: K complex particle positions."""
    return np.abs(X[m.edges[:, 1]] - X[m.edges[:, 0]])


def strains(X: np.ndarray, m: SheetModel) -> np.ndarray:
    """(L - L_rest) / L_rest per spring, positive in tension. X: K complex positions."""
    return (spring_lengths(X, m) - m.L_rest) / m.L_rest


def segment_point_distance(A: np.ndarray, B: np.ndarray, C: np.ndarray) -> np.ndarray:
    """Distance from each segment A[s]-B[s] to each point C[o], all complex: S x M."""
    AB = (B - A)[:, None]
    AC = C[None, :] - A[:, None]
    tau = np.clip((AC * np.conj(AB)).real / np.maximum(np.abs(AB) ** 2, 1e-24), 0.0, 1.0)
    return np.abs(AC - tau * AB)


def points_in_triangles(A: np.ndarray, B: np.ndarray, Cv: np.ndarray,
                        P: np.ndarray) -> np.ndarray:
    """Whether each point P[o] lies in each triangle (A, B, Cv)[t], all complex: T x M.

    Either orientation counts (a folded sheet flips its triangles); degenerate ones hold nothing.
    """
    def cross(u, v):
        return (np.conj(u) * v).imag

    P = P[None, :]
    c1 = cross((B - A)[:, None], P - A[:, None])
    c2 = cross((Cv - B)[:, None], P - B[:, None])
    c3 = cross((A - Cv)[:, None], P - Cv[:, None])
    return ((c1 > 0) & (c2 > 0) & (c3 > 0)) | ((c1 < 0) & (c2 < 0) & (c3 < 0))


@dataclass(frozen=True)
class SheetHits:
    """Sheet-obstacle intersections, each a boolean matrix against the M obstacles."""

    particle: np.ndarray  # K x M: particle centre closer than r_o + particle_radius
    segment: np.ndarray  # S x M: spring segment closer than r_o to the centre
    cell: np.ndarray  # T x M: obstacle centre inside a sheet triangle (the footprint)
    obstacles: np.ndarray  # M: obstacle touches the sheet by any of the three tests


def sheet_obstacle_hits(X: np.ndarray, m: SheetModel, C: np.ndarray, R: np.ndarray,
                        particle_radius: float, L: np.ndarray | None = None) -> SheetHits:
    """Intersections of the sheet (K complex particle positions X) with obstacle circles.

    C: M complex centres, R: their radii; L: the spring lengths if already known. Springs do
    not collide in the physics, so a thin obstacle can slip between particles: the segment
    test catches it on a spring, the cell test while it sits inside the sheet's footprint
    between springs.
    """
    # M x K, obstacle-major: the reductions over particles run along contiguous rows.
    dist = np.abs(C[:, None] - X[None, :])
    particle = dist < (R + particle_radius)[:, None]
    obstacles = particle.any(axis=1)
    segment = np.zeros((len(m.edges), len(C)), dtype=bool)
    cell = np.zeros((len(m.cells), len(C)), dtype=bool)
    if L is None:
        L = spring_lengths(X, m)
    # Any point of a spring or of a triangle (its sides are springs) lies within the longest
    # spring of a particle: obstacles farther than that cannot hit, skip them.
    near = np.flatnonzero(dist.min(axis=1) < R + L.max())
    if len(near):
        A, B = X[m.edges[:, 0]], X[m.edges[:, 1]]
        segment[:, near] = segment_point_distance(A, B, C[near]) < R[near]
        t = m.cells
        cell[:, near] = points_in_triangles(X[t[:, 0]], X[t[:, 1]], X[t[:, 2]], C[near])
        obstacles[near] |= segment[:, near].any(axis=0) | cell[:, near].any(axis=0)
    return SheetHits(particle=particle.T, segment=segment, cell=cell, obstacles=obstacles)


def stability_number(m: SheetModel, sheet: Sheet, h: float) -> float:
    """Symplectic-Euler stability of the taut sheet at substep h: stable while < 4.

    For x'' = -w^2 x - g x' the substep is stable iff w^2 h^2 + 2 g h < 4. Linearised at rest,
    stiffness and damping share one matrix G (sum of n n^T per spring), so with lam = the
    largest eigenvalue of G / m: w^2 = k lam, g = c lam, and the number is lam h (k h + 2 c).
    Taking every particle at the particle mass (robots are heavier) makes it an upper bound for
    the sheet at rest; a strongly deformed sheet can differ (tests drive it hard to check).
    """
    a, b = m.edges[:, 0], m.edges[:, 1]
    n = m.X0[b] - m.X0[a]  # directions only: the same for the taut (scaled) sheet
    n /= np.linalg.norm(n, axis=1)[:, None]
    nn = n[:, :, None] * n[:, None, :]  # S x 2 x 2
    rows, cols, vals = [], [], []
    for p, q, sign in ((a, a, 1.0), (b, b, 1.0), (a, b, -1.0), (b, a, -1.0)):
        for r in range(2):
            for c in range(2):
                rows.append(2 * p + r)
                cols.append(2 * q + c)
                vals.append(sign * nn[:, r, c])
    G = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(2 * m.n_particles, 2 * m.n_particles)).tocsr()
    v0 = np.ones(G.shape[0])  # ARPACK starts from a random vector otherwise
    lam = float(eigsh(G, k=1, which="LA", v0=v0, return_eigenvectors=False)[0])
    lam /= sheet.particle_mass
    return lam * h * (sheet.k_tension * h + 2.0 * sheet.damping)

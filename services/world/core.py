"""World core: the plant. Pymunk robots, spring-mass sheet, obstacles, sensors — no I/O.

Inputs: per control tick the actuation U (2 x N) and which drivers were present.
Outputs: ground truth (`Truth`), odometry, obstacle detections, the sheet state.

One control tick of scenario.dt runs as dt / 1 ms physics substeps (explicit springs need
them, see sheet.stability_number). Spring forces are computed in numpy and written to every
body in one batch call per substep: a Python loop over bodies costs more than the physics.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymunk
import pymunk.batch as pb

from common.config import ConfigError, Scenario

from .sheet import (
    SheetModel,
    build_sheet,
    sag_forces,
    sheet_obstacle_hits,
    spring_forces,
    stability_number,
    strains,
)

SUBSTEP = 1e-3  # physics substep [s]
COLLISION_SLOP = 1e-4  # overlap [m] pymunk leaves unresolved; its default 0.1 is huge here
CAT_ROBOT, CAT_SHEET, CAT_OBSTACLE = 0b001, 0b010, 0b100

_F = pb.BodyFields
_READ = _F.POSITION | _F.VELOCITY


@dataclass(frozen=True)
class Truth:
    """Ground truth after a tick: distances between centres [m], contacts, sheet strain."""

    tick: int
    t: float
    d_min_agent: float  # min robot-robot centre distance
    d_min_obstacle: float  # min robot-obstacle centre distance (inf without obstacles)
    d_max_pair: float  # max robot-robot centre distance
    max_strain: float  # max spring strain in tension, >= 0 (compression is not overstretch)
    robot_robot: tuple[tuple[int, int], ...]  # robot pairs (i < j) overlapping: d < d_r
    robot_obstacle: tuple[tuple[int, int], ...]  # (robot, obstacle): d < r_o + d_r / 2
    object_obstacle: tuple[int, ...]  # obstacles touching the sheet: particle, spring or inside
    particle_hits: int  # (particle, obstacle) pairs with d < r_o + particle_radius
    segment_hits: int  # (spring, obstacle) pairs with segment-centre distance < r_o
    cell_hits: int  # (sheet triangle, obstacle) pairs with the centre inside the triangle
    overstretched: bool  # d_max_pair > cbf.d_max

    @property
    def counts(self) -> dict[str, int]:
        return {"robot_robot": len(self.robot_robot), "robot_obstacle": len(self.robot_obstacle),
                "object_obstacle": len(self.object_obstacle)}

    @property
    def contact(self) -> bool:
        return bool(self.robot_robot or self.robot_obstacle or self.object_obstacle)


class World:
    """The plant for one scenario. Deterministic given the seed (scenario.seed by default)."""

    def __init__(self, scenario: Scenario, seed: int | None = None, substep: float = SUBSTEP,
                 check_stability: bool = True):
        sc = self.scenario = scenario
        self.n, self.dt = sc.n, sc.dt
        self.substeps = max(1, round(sc.dt / substep))
        self.h = sc.dt / self.substeps
        self.alpha = np.asarray(sc.alpha, float)
        self.tick = 0
        # Separate streams: the sensors' draws never shift the actuation noise and back.
        act, sense = np.random.SeedSequence(sc.seed if seed is None else seed).spawn(2)
        self._rng_act, self._rng_sense = np.random.default_rng(act), np.random.default_rng(sense)

        self.sheet: SheetModel = build_sheet(sc.start, sc.sheet, sc.cbf.d_max)
        self.stability = stability_number(self.sheet, sc.sheet, self.h)
        if check_stability and self.stability >= 4.0:
            raise ConfigError(sc.source, "sheet", (
                f"springs unstable at substep {self.h:g} s (stability number "
                f"{self.stability:.2f} >= 4): lower k_tension or damping, or raise particle_mass"))

        self.space = space = pymunk.Space()
        space.gravity = (0.0, 0.0)  # top view
        space.collision_slop = COLLISION_SLOP
        self._robots = [self._add_robot(p) for p in sc.start.T]
        self._obstacles = [self._add_obstacle(o.state(0.0), o.radius) for o in sc.obstacles]
        self._radii = np.array([o.radius for o in sc.obstacles]).reshape(-1)
        held = set(self.sheet.grasp.tolist())
        free = [k for k in range(self.sheet.n_particles) if k not in held]
        particles = {k: self._add_particle(self.sheet.X0[k]) for k in free}

        # Rows = pymunk's native body order, which the batch calls use (checked every tick).
        self._buf = pb.Buffer()
        pb.get_space_bodies(space, _F.BODY_ID, self._buf)
        self._ids = np.frombuffer(self._buf.int_buf(), np.uintp).copy()
        row_of = {bid: r for r, bid in enumerate(self._ids)}
        self._rows = len(row_of)
        self._robot_rows = np.array([row_of[b.id] for b in self._robots], dtype=np.intp)
        self._particle_rows = np.empty(self.sheet.n_particles, dtype=np.intp)
        self._particle_rows[self.sheet.grasp] = self._robot_rows
        for k, body in particles.items():
            self._particle_rows[k] = row_of[body.id]
        self._ea = self._particle_rows[self.sheet.edges[:, 0]]
        self._eb = self._particle_rows[self.sheet.edges[:, 1]]
        # Read records are [x, y, vx, vy]: viewed as complex they are [X, V] per body.
        # pymunk.batch is marked experimental, so its layout is checked, not assumed.
        layout = pb.get_body_layout(_READ)
        if (layout[_F.POSITION], layout[_F.VELOCITY]) != ((0, 2), (2, 2)) \
                or pb.get_body_layout(_F.FORCE).float_stride != 2:
            raise RuntimeError(f"pymunk.batch layout changed: {layout.fields}")
        self._force = np.zeros((self._rows, 2))
        self._force_c = self._force.view(np.complex128)[:, 0]  # writes go to the buffer
        self._force_buf = pb.Buffer()
        self._force_buf.set_float_buf(self._force)
        self._iu, self._ju = np.triu_indices(self.n, 1)

        self.applied = np.zeros((2, self.n))  # actuation the plant got last tick, noise included
        self.contact_ticks = dict.fromkeys(("robot_robot", "robot_obstacle", "object_obstacle"), 0)
        self._read()
        self._detections = self._detect()

    # ------------------------------------------------------------------ building

    def _add_robot(self, p: np.ndarray) -> pymunk.Body:
        body = pymunk.Body(self.scenario.robot_mass, float("inf"))  # non-rotating
        body.position = float(p[0]), float(p[1])
        shape = pymunk.Circle(body, self.scenario.d_r / 2)
        shape.filter = pymunk.ShapeFilter(categories=CAT_ROBOT, mask=CAT_ROBOT | CAT_OBSTACLE)
        self.space.add(body, shape)
        return body

    def _add_obstacle(self, state: tuple[np.ndarray, np.ndarray], radius: float) -> pymunk.Body:
        body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        body.position, body.velocity = tuple(state[0]), tuple(state[1])
        shape = pymunk.Circle(body, radius)
        shape.filter = pymunk.ShapeFilter(categories=CAT_OBSTACLE, mask=CAT_ROBOT | CAT_SHEET)
        self.space.add(body, shape)
        return body

    def _add_particle(self, x: np.ndarray) -> pymunk.Body:
        sheet = self.scenario.sheet
        body = pymunk.Body(sheet.particle_mass, float("inf"))
        body.position = float(x[0]), float(x[1])
        shape = pymunk.Circle(body, sheet.particle_radius)
        # Particles hit obstacles only: not robots (they hold the sheet), not each other (folds).
        shape.filter = pymunk.ShapeFilter(categories=CAT_SHEET, mask=CAT_OBSTACLE)
        self.space.add(body, shape)
        return body

    # ------------------------------------------------------------------ stepping

    @property
    def t(self) -> float:
        return self.tick * self.dt

    def _read(self, check_order: bool = False) -> None:
        """Positions and velocities of every body as complex x + iy, one batch call."""
        self._buf.clear()
        pb.get_space_bodies(self.space, _READ | (_F.BODY_ID if check_order else _F(0)), self._buf)
        if check_order and not np.array_equal(np.frombuffer(self._buf.int_buf(), np.uintp),
                                              self._ids):
            raise RuntimeError("pymunk reordered its bodies: batch rows no longer match")
        Z = np.frombuffer(self._buf.float_buf(), np.complex128).reshape(self._rows, 2)
        self._X, self._V = Z[:, 0].copy(), Z[:, 1].copy()

    def brake(self) -> np.ndarray:
        """The onboard watchdog: per axis at alpha_i toward zero velocity, no overshoot."""
        Pdot = _real(self._V[self._robot_rows]).T
        return np.clip(-Pdot / self.dt, -self.alpha, self.alpha)

    def step(self, U: np.ndarray, present: np.ndarray | None = None) -> Truth:
        """Apply actuation U (2 x N) for one tick; absent or non-finite robots brake."""
        U = np.asarray(U, dtype=float)
        if U.shape != (2, self.n):
            raise ValueError(f"actuation must be 2x{self.n}, got {U.shape}")
        live = np.all(np.isfinite(U), axis=0)
        if present is not None:
            present = np.asarray(present, dtype=bool)
            if present.shape != (self.n,):
                raise ValueError(f"present must have {self.n} entries, got {present.shape}")
            live &= present
        # The actuator saturates at alpha_i; the noise is the plant's, so it hits braking too.
        u = np.where(live, np.clip(np.nan_to_num(U), -self.alpha, self.alpha), self.brake())
        noise = self._rng_act.uniform(-1.0, 1.0, (2, self.n)) * (self.scenario.noise * self.alpha)
        self.applied = u + noise
        base = np.zeros(self._rows, np.complex128)
        base[self._robot_rows] = self.scenario.robot_mass * (self.applied[0]
                                                             + 1j * self.applied[1])

        t0, h = self.t, self.h
        paths = [self._obstacle_path(o, t0) for o in self.scenario.obstacles]
        sheet, space, rows = self.scenario.sheet, self.space, self._rows
        for j in range(self.substeps):
            if j:
                self._read()
            self._force_c[:] = (base + spring_forces(self._X, self._V, self._ea, self._eb,
                                                     self.sheet, sheet, rows)
                                + sag_forces(self._X, self._V, self._robot_rows, self._particle_rows,
                                             self.sheet.W_sag, sheet, rows))
            pb.set_space_bodies(space, _F.FORCE, self._force_buf)
            for body, path in zip(self._obstacles, paths, strict=True):
                body.position, body.velocity = path(t0 + j * h)
            space.step(h)
        self.tick += 1
        for body, o in zip(self._obstacles, self.scenario.obstacles, strict=True):
            p, v = o.state(self.t)
            body.position, body.velocity = (p[0], p[1]), (v[0], v[1])
        self._read(check_order=True)
        self._detections = self._detect()
        truth = self.truth()
        for kind, count in truth.counts.items():
            self.contact_ticks[kind] += count > 0
        return truth

    def _obstacle_path(self, o, t0: float):
        """Obstacle state at substep times of this tick, without a state() call per substep."""
        p0, v0 = o.state(t0)
        p1, _ = o.state(t0 + self.dt)
        if float(np.abs(p0 + v0 * self.dt - p1).max()) <= 1e-12:  # one segment: linear
            vel = (float(v0[0]), float(v0[1]))
            return lambda t: ((float(p0[0] + v0[0] * (t - t0)), float(p0[1] + v0[1] * (t - t0))),
                              vel)

        def exact(t):  # a waypoint falls inside this tick
            p, v = o.state(t)
            return (float(p[0]), float(p[1])), (float(v[0]), float(v[1]))
        return exact

    # ------------------------------------------------------------------ outputs

    def odom(self) -> tuple[np.ndarray, np.ndarray]:
        """True P, Pdot (2 x N) at the current tick."""
        r = self._robot_rows
        return _real(self._X[r]).T.copy(), _real(self._V[r]).T.copy()

    def sheet_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Particle positions (K x 2) and spring strains (S,), positive in tension."""
        X = self._X[self._particle_rows]
        return _real(X), strains(X, self.sheet)

    def detections(self) -> list[tuple[int, np.ndarray, float]]:
        """(obstacle id, noisy centre, radius) of this tick's detections; misses left out."""
        return [(i, p.copy(), r) for i, p, r in self._detections]

    def _detect(self) -> list[tuple[int, np.ndarray, float]]:
        se, out = self.scenario.sensors, []
        for i, o in enumerate(self.scenario.obstacles):
            # Draw both every tick so the stream does not depend on which ones were missed.
            missed = self._rng_sense.random() < se.miss_rate
            err = self._rng_sense.normal(0.0, 1.0, 2) * se.detection_sigma
            if not missed:
                out.append((i, o.state(self.t)[0] + err, o.radius))
        return out

    def truth(self) -> Truth:
        sc = self.scenario
        P = self._X[self._robot_rows]
        iu, ju = self._iu, self._ju
        d = np.abs(P[iu] - P[ju])
        rr = tuple((int(i), int(j)) for i, j in zip(iu[d < sc.d_r], ju[d < sc.d_r], strict=True))
        X = self._X[self._particle_rows]
        strain = strains(X, self.sheet)
        if self._obstacles:
            C = np.array([complex(*b.position) for b in self._obstacles])
            dro = np.abs(P[:, None] - C[None, :])
            ro = tuple((int(i), int(o)) for i, o in np.argwhere(dro < self._radii + sc.d_r / 2))
            hits = sheet_obstacle_hits(X, self.sheet, C, self._radii, sc.sheet.particle_radius)
            oo = tuple(int(o) for o in np.flatnonzero(hits.obstacles))
            d_obs = float(dro.min())
            n_ph, n_sh, n_ch = (int(hits.particle.sum()), int(hits.segment.sum()),
                                int(hits.cell.sum()))
        else:
            ro, oo, d_obs, n_ph, n_sh, n_ch = (), (), float("inf"), 0, 0, 0
        return Truth(tick=self.tick, t=self.t, d_min_agent=float(d.min()), d_min_obstacle=d_obs,
                     d_max_pair=float(d.max()), max_strain=max(float(strain.max()), 0.0),
                     robot_robot=rr, robot_obstacle=ro, object_obstacle=oo, particle_hits=n_ph,
                     segment_hits=n_sh, cell_hits=n_ch, overstretched=bool(d.max() > sc.cbf.d_max))


def _real(z: np.ndarray) -> np.ndarray:
    """Complex x + iy (n,) -> n x 2 real."""
    return np.stack([z.real, z.imag], axis=1)

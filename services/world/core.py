"""World core: the plant. Pymunk robots, spring-mass sheet, obstacles, sensors — no I/O.

Inputs: per control tick the actuation U (2 x N) and which drivers were present.
Outputs: ground truth (`Truth`), odometry, obstacle detections, the sheet state.

One control tick of scenario.dt runs as dt / 1 ms physics substeps (explicit springs need
them, see sheet.stability_number). Each substep reads every body in one batch call, computes
the sheet's forces in numpy (sheet.SheetForces) and writes them in one batch call: a Python
loop over bodies costs more than the physics. Obstacle states come from the scenario once per
tick; inside a tick only moving obstacles are touched. step() = advance() (physics, odometry,
detections: what a lockstep tick waits for) + ground_truth() (for observers, after).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pymunk
import pymunk.batch as pb

from common import messages
from common.braking import ONBOARD_WATCHDOG_PERIODS, brake
from common.scenario import Scenario
from common.toml_fields import ConfigError
from common.verdict import HoldRule

from .sheet import (
    SheetForces,
    SheetModel,
    build_sheet,
    sheet_obstacle_hits,
    spring_lengths,
    stability_number,
    strains,
)

SUBSTEP = 1e-3  # physics substep [s]
COLLISION_SLOP = 1e-4  # overlap [m] pymunk leaves unresolved; its default 0.1 is huge here
CAT_ROBOT, CAT_SHEET, CAT_OBSTACLE = 0b001, 0b010, 0b100

_F = pb.BodyFields
_READ = _F.POSITION | _F.VELOCITY
_READ_IDS = _READ | _F.BODY_ID
_FORCE = _F.FORCE  # enum members are descriptors: look them up once, not per substep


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
        self._noise_scale = sc.noise * self.alpha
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
        # Obstacle states at the current tick: set on the bodies, detected, and the start of
        # the next tick's substep path (one scenario state() call per obstacle and tick).
        self._obstacle_states = [o.state(0.0) for o in sc.obstacles]
        self._obstacles = [self._add_obstacle(st, o.radius)
                           for st, o in zip(self._obstacle_states, sc.obstacles, strict=True)]
        self._C = _centres(self._obstacle_states)
        self._radii = np.array([o.radius for o in sc.obstacles]).reshape(-1)
        self._touch = self._radii + sc.d_r / 2  # robot-obstacle contact distance
        held = set(self.sheet.grasp.tolist())
        free = [k for k in range(self.sheet.n_particles) if k not in held]
        particles = {k: self._add_particle(self.sheet.X0[k]) for k in free}

        # Rows = pymunk's native body order, which the batch calls use (checked every tick).
        self._buf = pb.Buffer()
        pb.get_space_bodies(space, _F.BODY_ID, self._buf)
        self._ids = np.frombuffer(self._buf.int_buf(), np.uintp).copy()
        self._ids_bytes = self._ids.tobytes()
        row_of = {bid: r for r, bid in enumerate(self._ids)}
        self._rows = len(row_of)
        self._robot_rows = np.array([row_of[b.id] for b in self._robots], dtype=np.intp)
        self._particle_rows = np.empty(self.sheet.n_particles, dtype=np.intp)
        self._particle_rows[self.sheet.grasp] = self._robot_rows
        for k, body in particles.items():
            self._particle_rows[k] = row_of[body.id]
        self._forces = SheetForces(self.sheet, sc.sheet, self._particle_rows, self._robot_rows,
                                   self._rows)
        # Read records are [x, y, vx, vy]: viewed as complex they are [X, V] per body, kept in
        # Z = [X_0, V_0, X_1, V_1, ...]; _X and _V are views into it.
        # pymunk.batch is marked experimental, so its layout is checked, not assumed.
        layout = pb.get_body_layout(_READ)
        if (layout[_F.POSITION], layout[_F.VELOCITY]) != ((0, 2), (2, 2)) \
                or pb.get_body_layout(_FORCE).float_stride != 2:
            raise RuntimeError(f"pymunk.batch layout changed: {layout.fields}")
        self._Z = np.zeros(2 * self._rows, np.complex128)
        self._X, self._V = self._Z[0::2], self._Z[1::2]
        self._Zf = self._Z.view(np.float64).reshape(self._rows, 4)  # rows of [x, y, vx, vy]
        self._force = np.zeros((self._rows, 2))
        self._force_c = self._force.view(np.complex128)[:, 0]  # writes go to the buffer
        self._force_buf = pb.Buffer()
        self._force_buf.set_float_buf(self._force)
        self._base = np.zeros(self._rows, np.complex128)  # actuation force, robot rows only
        self._base_xy = self._base.view(np.float64).reshape(self._rows, 2)
        self._alpha_lo = -self.alpha
        self._iu, self._ju = np.triu_indices(self.n, 1)

        self.applied = np.zeros((2, self.n))  # actuation the plant got last tick, noise included
        self.contact_ticks = dict.fromkeys(("robot_robot", "robot_obstacle", "object_obstacle"), 0)
        self._truth_due = False  # a tick was stepped and its truth not yet counted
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
        pb.get_space_bodies(self.space, _READ_IDS if check_order else _READ, self._buf)
        if check_order and bytes(self._buf.int_buf()) != self._ids_bytes:
            raise RuntimeError("pymunk reordered its bodies: batch rows no longer match")
        np.copyto(self._Z, np.frombuffer(self._buf.float_buf(), np.complex128))

    def brake(self) -> np.ndarray:
        """The onboard watchdog: per axis at alpha_i toward zero velocity, no overshoot (the
        one braking law, common/braking.py, that the driver and the controller assume too)."""
        return brake(self._Zf[self._robot_rows, 2:].T, self.alpha, self.dt)

    def step(self, U: np.ndarray, present: np.ndarray | None = None) -> Truth:
        """Apply actuation U (2 x N) for one tick; absent or non-finite robots brake.

        advance() then ground_truth(): the truth after the tick, counted in contact_ticks.
        """
        self.advance(U, present)
        return self.ground_truth()

    def advance(self, U: np.ndarray, present: np.ndarray | None = None) -> None:
        """step() without the ground truth: physics, odometry and detections of the new tick.

        What the lockstep loop waits for, so its truth (for observers) can come after the
        odometry and detections are out: call ground_truth() before the next advance().
        """
        if self._truth_due:  # never skip a tick's contacts (a caller that did not ask)
            self.ground_truth()
        U = np.asarray(U, dtype=float)
        if U.shape != (2, self.n):
            raise ValueError(f"actuation must be 2x{self.n}, got {U.shape}")
        live = np.isfinite(U).all(0)
        if present is not None:
            present = np.asarray(present, dtype=bool)
            if present.shape != (self.n,):
                raise ValueError(f"present must have {self.n} entries, got {present.shape}")
            live &= present
        # The actuator saturates at alpha_i; the noise is the plant's, so it hits braking too.
        # (Non-finite commands only sit in columns that are not live: the brake replaces them.)
        u = np.minimum(np.maximum(U, self._alpha_lo), self.alpha)
        if not live.all():
            u = np.where(live, u, self.brake())
        noise = self._rng_act.uniform(-1.0, 1.0, (2, self.n)) * self._noise_scale
        self.applied = u + noise
        self._base_xy[self._robot_rows] = (self.scenario.robot_mass * self.applied).T

        t0, h = self.t, self.h
        ends = [o.state((self.tick + 1) * self.dt) for o in self.scenario.obstacles]
        moving, exact, still = self._obstacle_paths(t0, ends)
        space, forces, Z, base, F = self.space, self._forces, self._Z, self._base, self._force_c
        force_buf = self._force_buf
        for j in range(self.substeps):
            if j:
                self._read()
                for body, xy in moving:
                    body.position = xy[j]
                for body, o in exact:
                    p, v = o.state(t0 + j * h)
                    body.position, body.velocity = (float(p[0]), float(p[1])), (float(v[0]),
                                                                                float(v[1]))
            forces(Z, base, F)
            pb.set_space_bodies(space, _FORCE, force_buf)
            space.step(h)
        self.tick += 1
        for body, (p, v) in zip(self._obstacles, ends, strict=True):
            if body not in still:
                body.position, body.velocity = (p[0], p[1]), (v[0], v[1])
        self._obstacle_states, self._C = ends, _centres(ends)
        self._read(check_order=True)
        self._detections = self._detect()
        self._truth_due = True

    def ground_truth(self) -> Truth:
        """Truth at the current tick; the first call after a tick counts it in contact_ticks."""
        truth = self.truth()
        if self._truth_due:
            self._truth_due = False
            for kind, count in truth.counts.items():
                self.contact_ticks[kind] += count > 0
        return truth

    def _obstacle_paths(self, t0: float, ends: list) -> tuple[list, list, list]:
        """Which obstacles need setting at this tick's substeps, and to what.

        Bodies hold the state at t0. On one path segment the motion is linear: a kinematic body
        keeps its velocity, so only a moving one gets its substep positions (computed here, no
        state() call per substep). A waypoint inside the tick: the exact state each substep.
        Still: untouched all tick and with the same state at its end.
        """
        moving, exact, still = [], [], []
        tau, dt = None, self.dt
        for body, o, (p0, v0), (p1, v1) in zip(self._obstacles, self.scenario.obstacles,
                                               self._obstacle_states, ends, strict=True):
            (x0, y0), (vx, vy), (x1, y1) = p0.tolist(), v0.tolist(), p1.tolist()
            if max(abs(x0 + vx * dt - x1), abs(y0 + vy * dt - y1)) > 1e-12:  # a waypoint inside
                exact.append((body, o))
            elif vx != 0.0 or vy != 0.0:
                if tau is None:
                    tau = (t0 + np.arange(self.substeps) * self.h) - t0
                moving.append((body, list(zip((p0[0] + v0[0] * tau).tolist(),
                                              (p0[1] + v0[1] * tau).tolist(), strict=True))))
            elif (x1, y1) == (x0, y0) and v1.tolist() == [vx, vy]:
                still.append(body)
        return moving, exact, still

    # ------------------------------------------------------------------ outputs

    def odom(self) -> tuple[np.ndarray, np.ndarray]:
        """True P, Pdot (2 x N) at the current tick."""
        Q = self._Zf[self._robot_rows]
        return Q[:, :2].T.copy(), Q[:, 2:].T.copy()

    def sheet_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Particle positions (K x 2) and spring strains (S,), positive in tension."""
        X = self._X[self._particle_rows]
        return self._Zf[self._particle_rows, :2], strains(X, self.sheet)

    def detections(self) -> list[tuple[int, np.ndarray, float]]:
        """(obstacle id, noisy centre, radius) of this tick's detections; misses left out."""
        return [(i, p.copy(), r) for i, p, r in self._detections]

    def _detect(self) -> list[tuple[int, np.ndarray, float]]:
        se, rng, out = self.scenario.sensors, self._rng_sense, []
        for i, (o, (p, _)) in enumerate(zip(self.scenario.obstacles, self._obstacle_states,
                                            strict=True)):
            # Draw both every tick so the stream does not depend on which ones were missed.
            missed = rng.random() < se.miss_rate
            err = rng.normal(0.0, 1.0, 2) * se.detection_sigma
            if not missed:
                out.append((i, p + err, o.radius))
        return out

    def truth(self) -> Truth:
        sc, m = self.scenario, self.sheet
        P = self._X[self._robot_rows]
        iu, ju = self._iu, self._ju
        d = np.abs(P[iu] - P[ju])
        close = d < sc.d_r
        rr = tuple(zip(iu[close].tolist(), ju[close].tolist(), strict=True)) if close.any() else ()
        d_max = float(d.max())
        X = self._X[self._particle_rows]
        L = spring_lengths(X, m)
        strain_max = float(((L - m.L_rest) / m.L_rest).max())
        if self._obstacles:
            dro = np.abs(P[:, None] - self._C[None, :])
            touch = dro < self._touch
            ro = tuple(map(tuple, np.argwhere(touch).tolist())) if touch.any() else ()
            hits = sheet_obstacle_hits(X, m, self._C, self._radii, sc.sheet.particle_radius, L)
            oo = tuple(np.flatnonzero(hits.obstacles).tolist())
            d_obs = float(dro.min())
            n_ph, n_sh, n_ch = (int(np.count_nonzero(hits.particle)),
                                int(np.count_nonzero(hits.segment)), int(np.count_nonzero(hits.cell)))
        else:
            ro, oo, d_obs, n_ph, n_sh, n_ch = (), (), float("inf"), 0, 0, 0
        return Truth(tick=self.tick, t=self.t, d_min_agent=float(d.min()), d_min_obstacle=d_obs,
                     d_max_pair=d_max, max_strain=max(strain_max, 0.0), robot_robot=rr,
                     robot_obstacle=ro, object_obstacle=oo, particle_hits=n_ph, segment_hits=n_sh,
                     cell_hits=n_ch, overstretched=d_max > sc.cbf.d_max)


def _centres(states: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Obstacle centres as complex x + iy, exactly the positions set on their bodies."""
    C = np.empty(len(states), np.complex128)
    C.real = [p[0] for p, _ in states]
    C.imag = [p[1] for p, _ in states]
    return C


def _finite(x: float) -> float | None:  # JSON has no inf: "undefined" is None
    return float(x) if np.isfinite(x) else None


def truth_message(world: World, tr: Truth) -> messages.Truth:
    """world/truth of this tick: ground truth for observers (the books, the recorder, viewers)."""
    P, _ = world.odom()
    Q = [o.state(world.t)[0].tolist() for o in world.scenario.obstacles]
    return messages.Truth(
        tick=tr.tick, t=tr.t, min_dist_agent_agent=_finite(tr.d_min_agent),
        min_dist_agent_obstacle=_finite(tr.d_min_obstacle), max_pair_dist=_finite(tr.d_max_pair),
        contact_agent_agent=len(tr.robot_robot), contact_agent_obstacle=len(tr.robot_obstacle),
        contact_object_obstacle=len(tr.object_obstacle), max_strain=float(tr.max_strain),
        robots=P.T.tolist(), obstacles=Q)


def sheet_layout(world: World) -> tuple[int, int, list]:
    """(nx, ny, springs) of world/sheet: a grid sheet as nx x ny (its springs implied), a meshed
    one as n x 1 with its springs. The same every tick: computed once."""
    if world.sheet.grid:
        return (*world.sheet.grid, [])
    return world.sheet.n_particles, 1, world.sheet.edges.tolist()


def sheet_message(world: World, layout: tuple[int, int, list]) -> messages.Sheet:
    nx, ny, springs = layout
    X, strain = world.sheet_state()
    return messages.Sheet(tick=world.tick, t=world.t, nx=nx, ny=ny, positions=X.tolist(),
                          strain_max=float(max(strain.max(), 0.0)), strains=strain.tolist(), springs=springs)


def critical_messages(world: World) -> list[tuple[str, object]]:
    """What the tick's critical path waits for, sent first: detections (the tracker) and each
    robot's odometry (its driver). (port, message) in the world node's PORTS."""
    k, t = world.tick, world.t
    P, Pdot = world.odom()
    out: list[tuple[str, object]] = [("detections", messages.Detections(tick=k, t=t, obstacles=[
        messages.Detection(id=j, p=q.tolist(), r=r) for j, q, r in world.detections()]))]
    out += [("odom", messages.Odom(tick=k, t=t, robot=i, p=P[:, i].tolist(), v=Pdot[:, i].tolist()))
            for i in range(world.scenario.n)]
    return out


def observer_messages(world: World, layout: tuple[int, int, list]) -> list[tuple[str, object]]:
    """What observers want of the tick, after the critical path: clock, ground truth, the sheet
    every sheet.publish_every ticks, a contact event."""
    k, t, sc = world.tick, world.t, world.scenario
    tr = world.ground_truth()
    out: list[tuple[str, object]] = [("clock", messages.Clock(tick=k, t=t, dt=sc.dt)),
                                     ("truth", truth_message(world, tr))]
    if k % sc.sheet.publish_every == 0:
        out.append(("sheet", sheet_message(world, layout)))
    if tr.contact:
        out.append(("events", messages.Event(tick=k, t=t, kind="contact", detail=str(tr.counts))))
    return out


class Inputs:
    """What the world takes from the bus (pure: the node hands in the deliveries and the time):
    each robot's newest actuation, the controller's statuses through the hold rule (the
    supervisor's rule, common.verdict.HoldRule), the supervisor's halt; and why the run is over,
    once it is (``end_why``; the first reason wins)."""

    def __init__(self, n: int, hold_s: float):
        self.U = np.zeros((2, n))  # the newest actuation of each robot ...
        self.tick = np.full(n, -1)  # ... its tick
        self.at = np.zeros(n)  # ... when it came (realtime staleness)
        self.hold, self.hold_s = HoldRule(hold_s), hold_s
        self.end_why: str | None = None

    def take(self, deliveries, now: float) -> None:
        """(port, message) pairs in tick order: "actuation", "status" or "halt" (world PORTS)."""
        for port, m in deliveries:
            if port == "actuation" and m.tick >= self.tick[m.robot]:
                self.tick[m.robot], self.U[:, m.robot], self.at[m.robot] = m.tick, m.u, now
            elif port == "status" and self.hold.take(m.t, m.reached):
                self.end(f"target reached at t={self.hold.t_reached:.4g} s and held {self.hold_s:g} s")
            elif port == "halt" and m.kind == "halt":
                self.end(f"halted by the supervisor: {m.detail}")

    def present(self, k: int, now: float | None = None, period: float = 0.0,
                periods: int = ONBOARD_WATCHDOG_PERIODS) -> np.ndarray:
        """Which robots act on their actuation at tick k (the others brake: their onboard watchdog).

        Lockstep (now None): the actuation of tick k itself. Realtime: one that came within
        `periods` control periods of wall time *and* answers one of the last `periods` ticks
        (a driver acts on its newest odometry, so its actuation's tick is the world's tick it
        last heard). Arrival time alone would take a burst of old actuations, queued behind a
        lost link and delivered when it heals, for fresh ones for `periods` periods: each is a
        decision on a world long gone. (It was the lead for the violations of two hosts with
        Linux's 200 ms RTO, 5 % loss and a 2 s partition: 31 ticks, 9 mm past D_min, with
        arrival time alone; with this rule two runs gave 0 and 97 ticks, 38 mm: not the cause,
        issue 14's note.)"""
        if now is None:
            return self.tick >= k
        return ((now - self.at) < periods * period) & (k - self.tick < periods)

    def end(self, why: str) -> None:
        if self.end_why is None:
            self.end_why = why

    def over(self) -> bool:
        return self.end_why is not None

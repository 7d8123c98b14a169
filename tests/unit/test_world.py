"""World core: robots, sheet, obstacles, ground truth and sensors — no Zenoh, no clock."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from common.scenario import Obstacle, load_scenario
from common.toml_fields import ConfigError
from services.world.core import World
from services.world.sheet import (
    SheetForces,
    build_sheet,
    points_in_triangles,
    segment_point_distance,
    sheet_obstacle_hits,
)

S1 = load_scenario("paper-s1")  # dt 0.01, no noise, 2 static obstacles
S2 = load_scenario("paper-s2")  # dt 0.03, +-5 % noise, sensor noise and misses


def with_sheet(sc, **kw):
    return sc.replace(sheet=replace(sc.sheet, **kw))


def outward(sc) -> np.ndarray:
    """Unit vectors (2 x N) from the start centroid to each robot."""
    d = sc.start - sc.start.mean(axis=1, keepdims=True)
    return d / np.linalg.norm(d, axis=0)


def run(world: World, U, ticks: int, present=None) -> list:
    return [world.step(U, present) for _ in range(ticks)]


# ---------------------------------------------------------------- (1) double-integrator fidelity


@pytest.mark.parametrize("base", [S1, S2], ids=["s1", "s2"])
def test_slack_sheet_robots_follow_the_double_integrator(base):
    sc = base.replace(noise=0.0, robot_mass=2.5)  # mass != 1: force must be mass x actuation
    w = World(sc)
    assert w.substeps == round(sc.dt / 1e-3)
    gain = np.linspace(0.1, 0.3, sc.n)  # a different acceleration for every robot
    run(w, 0.3 * outward(sc), round(0.2 / sc.dt))  # start the 1 s with some velocity v0
    P0, V0 = w.odom()
    assert np.linalg.norm(V0, axis=0).min() > 0.01
    U = gain * outward(sc)
    ticks = round(1.0 / sc.dt)
    t = ticks * sc.dt
    truths = run(w, U, ticks)
    P, V = w.odom()
    assert np.abs(P - (P0 + V0 * t + 0.5 * U * t**2)).max() < 1e-3
    assert np.abs(V - (V0 + U * t)).max() < 1e-9
    assert max(tr.max_strain for tr in truths) == 0.0  # the sheet really stayed slack


def test_a_taut_sheet_does_pull_on_the_robots():
    # Same motion with the sheet at rest at the start: the springs load and the robots deviate,
    # so the fidelity test above is not passing because the sheet is disconnected.
    sc = with_sheet(S1, taut_at="start")
    w = World(sc)
    U = 0.2 * outward(sc)
    run(w, U, 100)
    P, _ = w.odom()
    assert np.abs(P - (sc.start + 0.5 * U)).max() > 1e-2


# ---------------------------------------------------------------- (2) strain


def test_paper_start_formations_are_slack():
    for sc in (S1, S2):
        w = World(sc)
        assert w.truth().max_strain == 0.0
        _, strain = w.sheet_state()
        assert strain.max() < -0.3  # every spring hangs slack at the start
        _, strain = World(with_sheet(sc, taut_at="start")).sheet_state()
        assert np.abs(strain).max() < 1e-12


def test_rest_size_is_taut_at_d_max_between_the_closest_pair():
    m = build_sheet(S1.start, S1.sheet, S1.cbf.d_max)
    nx, ny = S1.sheet.grid
    assert nx == ny == 9
    bottom = {(k, k + 1) for k in range(nx - 1)}  # robot 0 -> robot 1, 2 m apart at the start
    on_line = [s for s, e in enumerate(map(tuple, m.edges)) if e in bottom]
    assert len(on_line) == nx - 1
    assert m.L_rest[on_line].sum() == pytest.approx(S1.cbf.d_max)
    # paper-s2: robots 2 and 3 start 1 m apart, and the pentagon spreads them to 1.76 m
    m2 = build_sheet(S2.start, S2.sheet, S2.cbf.d_max)
    assert m2.scale == pytest.approx(S2.cbf.d_max / 1.0)


def test_rest_length_rule_decides_when_strain_appears():
    # 0.1 m outward: slack with the d_max rule, strained with the sheet at rest at the start.
    for taut, lo, hi in (("d_max", 0.0, 0.0), ("start", 2e-4, np.inf)):
        sc = with_sheet(S1, taut_at=taut)
        w = World(sc)
        truths = run(w, 0.8 * outward(sc), 50)
        assert lo <= truths[-1].max_strain <= hi, taut


def test_pulled_past_the_rest_size_shows_strain():
    w = World(S1)
    U = S1.alpha * np.sign(outward(S1))  # full actuation, each axis outward
    side = []  # robots 0-1: the closest start pair, whose chain is taut at d_max
    truths = []
    for _ in range(600):
        truths.append(w.step(U))
        P, _ = w.odom()
        side.append(np.hypot(*(P[:, 0] - P[:, 1])))
    side = np.array(side)
    # the taut sheet snaps the robots back and they pull again: look at every tick past rest
    past = [tr for tr, d in zip(truths, side, strict=True) if d > S1.cbf.d_max + 0.05]
    assert len(past) > 20
    assert all(tr.overstretched and tr.max_strain > 0.01 for tr in past)
    assert all(tr.max_strain == 0.0 for tr in truths if tr.d_max_pair < 0.8 * S1.cbf.d_max)
    _, strain = w.sheet_state()
    assert max(strain.max(), 0.0) == pytest.approx(truths[-1].max_strain)


@pytest.mark.parametrize("base, seed", [(S2, 4), (S2, 5), (S1, 6), (S1, 7)],
                         ids=["s2-4", "s2-5", "s1-6", "s1-7"])
def test_batched_sheet_forces_follow_the_plain_spring_law_in_every_regime(base, seed):
    # The substep's batched kernel against the law written spring by spring (sheet module
    # docstring) on a sheet driven into all three regimes, with sag and the robots' own force.
    w = World(base)
    m, sh, rows = w.sheet, base.sheet, w._particle_rows
    rng = np.random.default_rng(seed)
    X0 = m.X0[:, 0] + 1j * m.X0[:, 1]
    Xp = X0 * rng.uniform(0.3, 8.0, len(X0))  # scale = 5: springs pushed, slack and taut
    Vp = rng.normal(0.0, 1.0, len(X0)) + 1j * rng.normal(0.0, 1.0, len(X0))
    Z = w._Z.copy()
    Z[2 * rows], Z[2 * rows + 1] = Xp, Vp
    own = np.zeros(w._rows, complex)
    own[w._robot_rows] = rng.normal(0.0, 1.0, base.n) + 1j * rng.normal(0.0, 1.0, base.n)

    e0, e1 = m.edges[:, 0], m.edges[:, 1]
    d = Xp[e1] - Xp[e0]
    L = np.abs(d)
    n = d / L
    Ldot = (np.conj(n) * (Vp[e1] - Vp[e0])).real
    taut, pushed = L > m.L_rest, L < m.L_slack
    assert taut.any() and pushed.any() and (~taut & ~pushed).any()
    T = np.where(taut, sh.k_tension * (L - m.L_rest) + sh.damping * Ldot, 0.0)
    T += np.where(pushed, sh.k_compression * (L - m.L_slack)
                  + sh.damping * sh.k_compression / sh.k_tension * Ldot, 0.0)
    F, size = np.zeros(len(X0), complex), np.zeros(len(X0))  # size: sum of |terms| per body
    for k, sign in ((e0, 1.0), (e1, -1.0)):
        np.add.at(F, k, sign * T * n)
        np.add.at(size, k, np.abs(T))
    P, Pdot = Xp[m.grasp], Vp[m.grasp]
    sag = sh.sag_stiffness * (m.W_sag @ P - Xp) + sh.sag_damping * (m.W_sag @ Pdot - Vp)
    sag[m.grasp] = 0.0  # no reaction on the robots
    expect, tol = own.copy(), np.abs(own)
    expect[rows] += F + sag
    tol[rows] += size + np.abs(sag)

    got = w._forces(Z, own, np.empty(w._rows, complex))
    assert np.all(np.abs(got - expect) <= 1e-12 * tol)  # a sum's rounding, body by body
    assert np.count_nonzero(sag) == len(X0) - base.n  # every free particle felt the sag
    # The kernel keeps views of the state it was last given: another array is read, not those.
    Z2 = Z.copy()
    Z2[2 * rows] *= 1.01
    fresh = SheetForces(m, sh, rows, w._robot_rows, w._rows)
    moved = w._forces(Z2, own, np.empty(w._rows, complex))
    assert np.array_equal(moved, fresh(Z2, own, np.empty(w._rows, complex)))
    assert not np.array_equal(moved, got)


# ---------------------------------------------------------------- (3) sheet-obstacle contact


def crossing(radius: float, x: float, speed: float = 2.0) -> Obstacle:
    """An obstacle moving +y along the line x, from y = -3, through the s1 start square."""
    return Obstacle(center=(x, -3.0), radius=radius, path=((0.0, x, -3.0), (6.0 / speed, x, 3.0)))


def test_obstacle_driven_into_the_sheet_is_object_contact():
    sc = S1.replace(obstacles=(crossing(0.3, 0.0),))
    w = World(sc)
    X0, _ = w.sheet_state()
    truths = run(w, np.zeros((2, sc.n)), 150)
    before = [tr for tr in truths if tr.t < (2.0 - 0.3 - 0.05) / 2.0]  # still below the sheet
    assert before and not any(tr.object_obstacle for tr in before)
    assert truths[-1].object_obstacle == (0,) and truths[-1].particle_hits > 0
    X, _ = w.sheet_state()
    assert np.abs(X - X0).max() > 0.2  # particles collide with obstacles: the sheet is pushed


def test_thin_obstacle_between_particles_is_object_contact():
    # Radius 5 mm along x = -0.125, midway between particle columns 0.25 m apart: it touches no
    # particle and collides with nothing, yet it passes through the sheet.
    ob = crossing(0.005, -0.125)
    w = World(S1.replace(obstacles=(ob,)))
    X0, _ = w.sheet_state()
    inside = outside = segment_ticks = 0
    for _ in range(300):
        tr = w.step(np.zeros((2, S1.n)))
        y = ob.state(tr.t)[0][1]
        assert tr.particle_hits == 0
        segment_ticks += tr.segment_hits > 0
        if abs(y) < 0.99:
            inside += 1
            assert tr.object_obstacle == (0,), y
        elif abs(y) > 1.01:
            outside += 1
            assert tr.object_obstacle == (), y
    assert inside > 90 and outside > 150 and segment_ticks > 5
    X, _ = w.sheet_state()
    assert np.abs(X - X0).max() < 1e-12  # it slipped between the particles


def test_segment_and_footprint_geometry():
    A = np.array([0 + 0j, 0 + 0j])
    B = np.array([1 + 0j, 0 + 1j])
    C = np.array([0.5 + 0.3j, 2 + 0j, -1 - 1j])
    expect = [[0.3, 1.0, np.sqrt(2)], [0.5, 2.0, np.sqrt(2)]]
    assert segment_point_distance(A, B, C) == pytest.approx(np.array(expect))
    inside = points_in_triangles(np.array([0j]), np.array([1 + 0j]), np.array([1j]),
                                 np.array([0.2 + 0.2j, 0.6 + 0.6j]))
    assert inside.tolist() == [[True, False]]
    # A spring crossing a thin obstacle whose centre is 0.1 m from both particles.
    m = build_sheet(S1.start, S1.sheet, S1.cbf.d_max)
    X = m.X0[:, 0] + 1j * m.X0[:, 1]
    s = 0  # first structural spring: particles 0 and 1, 0.25 m apart along the edge y = -1
    mid = (X[m.edges[s, 0]] + X[m.edges[s, 1]]) / 2
    r, r_p = np.array([0.005]), S1.sheet.particle_radius
    hits = sheet_obstacle_hits(X, m, np.array([mid - 0.004j]), r, r_p)  # 4 mm below the edge
    assert not hits.particle.any() and hits.segment[s, 0] and hits.obstacles[0]
    assert not sheet_obstacle_hits(X, m, np.array([mid - 0.006j]), r, r_p).obstacles[0]
    hits = sheet_obstacle_hits(X, m, np.array([mid + 0.1j]), r, r_p)  # inside, between springs
    assert not hits.particle.any() and not hits.segment.any() and hits.obstacles[0]


def test_obstacle_bodies_follow_their_paths_tick_by_tick():
    # Waypoints inside ticks, a segment at rest, a straight segment and a static obstacle:
    # after every tick the kinematic bodies sit exactly on the scenario's states.
    path = ((0.0, -0.3, -3.0), (0.4321, -0.3, -3.0), (1.2345, 0.1, -0.4), (2.0071, 0.4, 3.0))
    obstacles = (Obstacle(center=(-0.3, -3.0), radius=0.2, path=path),
                 Obstacle(center=(3.0, 3.0), radius=0.3, velocity=(-0.7, 0.2)),
                 Obstacle(center=(4.6, 5.4), radius=0.6))
    sc = S1.replace(obstacles=obstacles)
    w = World(sc)
    for _ in range(250):
        tr = w.step(np.zeros((2, sc.n)))
        P, _ = w.odom()
        for o, body in zip(sc.obstacles, w._obstacles, strict=True):
            p, v = o.state(w.t)
            assert tuple(body.position) == tuple(p) and tuple(body.velocity) == tuple(v)
        C = np.array([o.state(w.t)[0] for o in sc.obstacles])
        assert tr.d_min_obstacle == pytest.approx(np.linalg.norm(P.T[:, None] - C[None],
                                                                 axis=2).min(), rel=1e-12)


# ---------------------------------------------------------------- (4) robot contacts


def test_robot_robot_contact():
    w = World(S1)
    U = np.zeros((2, S1.n))
    U[0, 0] = 2.0  # robot 0 drives at robot 1, which holds still
    seen = 0
    for _ in range(200):
        tr = w.step(U)
        P, _ = w.odom()
        d01 = np.linalg.norm(P[:, 0] - P[:, 1])
        assert tr.d_min_agent == pytest.approx(min(np.linalg.norm(P[:, i] - P[:, j])
                                                   for i in range(4) for j in range(i)))
        assert ((0, 1) in tr.robot_robot) == (d01 < S1.d_r)
        assert d01 > S1.d_r - 0.01  # the robots are solid: they touch, not pass through
        seen += (0, 1) in tr.robot_robot
        assert tr.counts["robot_robot"] == len(tr.robot_robot)
    assert seen > 10 and w.contact_ticks["robot_robot"] == seen


def test_robot_obstacle_contact():
    hit, miss = Obstacle(center=(-1.0, -2.6), radius=0.6), Obstacle(center=(3.2, -1.0), radius=0.6)
    sc = S1.replace(obstacles=(hit, miss))
    w = World(sc)
    U = np.zeros((2, sc.n))
    U[1, 0] = -3.0  # robot 0 drives down into obstacle 0
    touch = 0.6 + sc.d_r / 2
    seen = 0
    for _ in range(150):
        tr = w.step(U)
        P, _ = w.odom()
        d = np.linalg.norm(P.T[:, None] - np.array([hit.center, miss.center])[None], axis=2)
        assert tr.d_min_obstacle == pytest.approx(d.min())
        assert set(tr.robot_obstacle) == {tuple(ix) for ix in np.argwhere(d < touch)}
        assert d[0, 0] > touch - 0.01  # obstacles are solid for robots
        seen += (0, 0) in tr.robot_obstacle
    assert seen > 10 and all(o == 0 for _, o in tr.robot_obstacle)


def test_advance_then_ground_truth_is_step_and_counts_each_tick_once():
    # The node publishes odometry between the two halves; the plant must not notice.
    U = np.zeros((2, S1.n))
    U[0, 0] = 2.0  # robot 0 drives into robot 1: contacts to count
    whole, split, lazy = World(S1), World(S1), World(S1)
    for k in range(150):
        tr = whole.step(U)
        split.advance(U)
        P, _ = split.odom()
        assert np.array_equal(P, whole.odom()[0]) and split.tick == whole.tick
        assert split.ground_truth() == tr == split.ground_truth()  # asked twice, counted once
        lazy.advance(U)  # its truth never asked for: counted before the next tick anyway
        if k % 3 == 0:
            assert lazy.ground_truth() == tr
    assert whole.contact_ticks["robot_robot"] > 10
    assert split.contact_ticks == whole.contact_ticks
    lazy.ground_truth()
    assert lazy.contact_ticks == whole.contact_ticks


# ---------------------------------------------------------------- (5) determinism


def drive(world: World, ticks: int = 60):
    rng = np.random.default_rng(7)
    out = []
    for _ in range(ticks):
        tr = world.step(rng.uniform(-5, 5, (2, world.n)), rng.random(world.n) > 0.1)
        out.append((tr, *world.odom(), *world.sheet_state(), world.detections()))
    return out


def detections_bytes(dets) -> list:
    return [(i, r, p.tobytes()) for i, p, r in dets]


def test_same_seed_same_run_bit_for_bit():
    a, b = drive(World(S2)), drive(World(S2, seed=S2.seed))
    for ra, rb in zip(a, b, strict=True):
        assert ra[0] == rb[0]
        for xa, xb in zip(ra[1:5], rb[1:5], strict=True):
            assert np.array_equal(xa, xb)
        assert detections_bytes(ra[5]) == detections_bytes(rb[5])


def test_different_seed_different_run():
    a, b = drive(World(S2), 10), drive(World(S2, seed=S2.seed + 1), 10)
    assert not np.array_equal(a[-1][1], b[-1][1])


# ---------------------------------------------------------------- (6) noise and sensors


def test_actuation_noise_is_uniform_within_its_bound():
    w = World(S2)
    bound = S2.noise * S2.alpha[0]
    U = 0.5 * np.sign(outward(S2))
    run(w, 2 * U, 10)  # well into the slack band, where the plant is the bare double integrator
    _, V0 = w.odom()
    w.step(U)
    _, V1 = w.odom()
    assert np.abs((V1 - V0) / S2.dt - w.applied).max() < 1e-9  # drawn once, felt for the tick
    noise = [w.applied - U]
    for _ in range(300):
        w.step(U)
        noise.append(w.applied - U)
    e = np.array(noise)
    assert np.abs(e).max() <= bound and np.abs(e).max() > 0.97 * bound
    assert abs(e.mean()) < 0.05 * bound
    assert e.std() == pytest.approx(bound / np.sqrt(3), rel=0.1)  # uniform, not Gaussian
    w1 = World(S1)
    w1.step(np.full((2, S1.n), 9.0))
    assert np.array_equal(w1.applied, np.full((2, S1.n), 5.0))  # no noise; saturates at alpha


def test_detections_have_configured_noise_and_misses():
    w = World(S2)
    err, misses, ticks = [], 0, 300
    for _ in range(ticks):
        w.step(np.zeros((2, S2.n)))
        dets = w.detections()
        misses += len(S2.obstacles) - len(dets)
        for i, p, r in dets:
            assert r == S2.obstacles[i].radius
            err.append(p - S2.obstacles[i].state(w.t)[0])
    err = np.array(err)
    assert misses / (ticks * len(S2.obstacles)) == pytest.approx(S2.sensors.miss_rate, abs=0.025)
    assert err.std() == pytest.approx(S2.sensors.detection_sigma, rel=0.15)
    w1 = World(S1)
    w1.step(np.zeros((2, S1.n)))
    assert [(i, tuple(p)) for i, p, _ in w1.detections()] == [(0, (4.6, 5.4)), (1, (7.6, 7.0))]


# ---------------------------------------------------------------- (7) stability


@pytest.mark.parametrize("base", [S1, S2], ids=["s1", "s2"])
def test_sheet_stays_finite_under_aggressive_actuation(base):
    sc = with_sheet(base, taut_at="start")  # taut from the first tick: the stiffest case
    w = World(sc)
    assert w.stability < 4.0
    rng = np.random.default_rng(0)
    for k in range(round(3.0 / sc.dt)):
        if k % 5 == 0:
            U = sc.alpha * np.sign(rng.uniform(-1, 1, (2, sc.n)))  # bang-bang, 5 ticks each
        tr = w.step(U)
        assert tr.max_strain < 0.5
    X, strain = w.sheet_state()
    assert np.isfinite(X).all() and np.isfinite(strain).all()
    assert np.abs(w._V).max() < 20.0


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_unstable_sheet_is_refused_and_would_blow_up():
    sc = with_sheet(S1, taut_at="start", damping=5.0)
    with pytest.raises(ConfigError, match="sheet"):
        World(sc)
    w = World(sc, check_stability=False)
    with np.errstate(all="ignore"):
        run(w, S1.alpha * np.sign(outward(S1)), 100)
        X, _ = w.sheet_state()
        assert not (np.abs(X) < 1e3).all()  # the refusal was not a false alarm


# ---------------------------------------------------------------- (8) braking


def test_absent_robots_brake_to_rest_without_overshoot():
    w = World(S1)
    run(w, 1.0 * np.sign(outward(S1)), 30)
    _, V = w.odom()
    absent = np.zeros(S1.n, dtype=bool)
    for _ in range(30):
        w.step(np.full((2, S1.n), 5.0), absent)  # the commands of absent drivers never arrive
        _, V_next = w.odom()
        assert np.all(V_next * V >= -1e-24) and np.all(np.abs(V_next) <= np.abs(V) + 1e-12)
        assert np.all(np.abs(V_next - V) <= S1.alpha * S1.dt + 1e-12)
        V = V_next
    assert np.abs(V).max() < 1e-9


def test_only_the_absent_or_broken_robot_brakes():
    w = World(S1)
    run(w, 1.0 * np.sign(outward(S1)), 20)
    U = 0.5 * np.sign(outward(S1))
    U[:, 2] = np.nan  # a non-finite command is never applied
    present = np.array([False, True, True, True])
    brake = w.brake()
    w.step(U, present)
    assert np.array_equal(w.applied[:, [0, 2]], brake[:, [0, 2]])
    assert np.array_equal(w.applied[:, [1, 3]], U[:, [1, 3]])
    P, _ = w.odom()
    assert np.isfinite(P).all()


def test_braking_with_actuation_noise_settles_within_the_noise():
    w = World(S2)
    run(w, 1.0 * np.sign(outward(S2)), 10)
    run(w, np.zeros((2, S2.n)), 20, present=np.zeros(S2.n, dtype=bool))
    _, V = w.odom()
    assert np.abs(V).max() <= S2.noise * S2.alpha.max() * S2.dt + 1e-9


# ---------------------------------------------------------------- grasp and collision filters


def test_robots_hold_boundary_particles_and_do_not_collide_with_the_sheet():
    assert World(S1).sheet.grasp.tolist() == [0, 8, 80, 72]  # the four corners
    w = World(S2)
    assert w.sheet.grasp.tolist() == [0, 8, 80, 76, 72]  # robot 3 at (0, 1): top middle
    run(w, 0.5 * outward(S2), 20)
    X, _ = w.sheet_state()
    P, _ = w.odom()
    assert np.array_equal(X[w.sheet.grasp], P.T)
    robot, obstacle = next(iter(w._robots[0].shapes)), next(iter(w._obstacles[0].shapes))
    particles = [s for s in w.space.shapes if s.body.mass == S2.sheet.particle_mass]
    particle = particles[0]
    assert robot.filter.rejects_collision(particle.filter)
    assert particle.filter.rejects_collision(particles[1].filter)
    assert not particle.filter.rejects_collision(obstacle.filter)
    assert not robot.filter.rejects_collision(obstacle.filter)


def test_a_late_burst_of_old_actuations_is_not_taken_for_fresh_ones():
    """Realtime: an actuation counts if it came within 3 periods *and* answers one of the last 3
    ticks; lockstep: only tick k's own."""
    from common.messages import Actuation
    from services.world.core import Inputs

    inputs, dt = Inputs(3, hold_s=1.0), 0.01
    act = [("actuation", Actuation(tick=100, t=1.0, robot=0, u=[1.0, 0.0], braking=False)),
           ("actuation", Actuation(tick=99, t=0.99, robot=1, u=[1.0, 0.0], braking=False))]
    inputs.take(act, now=50.0)
    # at tick 101, 5 ms later: robots 0 and 1 are fresh, robot 2 never sent anything
    assert inputs.present(101, 50.005, dt).tolist() == [True, True, False]
    assert inputs.present(102, 50.005, dt).tolist() == [True, False, False]  # robot 1's is 3 ticks old
    # the link healed at tick 300: the queued actuation of tick 120 arrives now, but answers a
    # world 180 ticks old: the robot brakes, as it does when nothing arrives at all
    inputs.take([("actuation", Actuation(tick=120, t=1.2, robot=0, u=[1.0, 0.0], braking=False))], now=52.0)
    assert inputs.present(300, 52.001, dt).tolist() == [False, False, False]
    assert inputs.present(121, 52.001, dt)[0] and not inputs.present(121, 52.031, dt)[0]  # and 30 ms: stale
    assert inputs.present(120).tolist() == [True, False, False]  # lockstep: tick 120's own
    assert inputs.present(121).tolist() == [False, False, False]

"""tools.monitor_log: flexform messages -> the Rerun entities and values the monitor shows."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr

from common.formation import target_configuration
from common.messages import ControllerStatus, Event, Sheet, State, Target, Track, Tracks, Truth
from services.world.sheet import grid_edges
from tools.monitor_log import (
    STRAIN_RED,
    MonitorLog,
    Scene,
    blueprint,
    ellipse,
    rrd_contents,
    strain_colors,
)

SQUARE = [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]
NX, NY = 3, 3
SIGMA = (0.1, 0.2)  # track position std devs x, y [m]


def h(tick: int) -> dict:
    return {"tick": tick, "t": tick * 0.01, "stamp_ns": 1, "seq": tick}


def truth(tick: int, robots=SQUARE) -> Truth:
    return Truth(**h(tick), min_dist_agent_agent=2.0, min_dist_agent_obstacle=3.0, max_pair_dist=2.9,
                 contact_agent_agent=0, contact_agent_obstacle=0, contact_object_obstacle=0, max_strain=0.1,
                 robots=robots, obstacles=[[4.0, 0.0], [0.0, 5.0]])


def sheet(tick: int) -> Sheet:
    X = [[-1.0 + i, -1.0 + j] for j in range(NY) for i in range(NX)]
    S = len(grid_edges(NX, NY))
    strains = [-0.2] * S
    strains[0] = 2 * STRAIN_RED  # spring 0 (particles 0-1) overstretched
    return Sheet(**h(tick), nx=NX, ny=NY, positions=X, strain_max=max(strains), strains=strains)


def tracks(tick: int) -> Tracks:
    cov = np.diag([SIGMA[0] ** 2, SIGMA[1] ** 2, 0.01, 0.01]).ravel().tolist()
    return Tracks(**h(tick), tracks=[Track(id=0, p=[4.1, 0.0], v=[0.0, 0.0], r=0.6, cov=cov, age=0.0),
                                     Track(id=1, p=[0.0, 5.0], v=[0.0, 0.0], r=0.5, cov=cov, age=0.0)])


def status(tick: int, active=(("agent_agent", 0, 1), ("agent_obstacle", 2, 0), ("virtual_obstacle", 1, 1))) -> ControllerStatus:
    return ControllerStatus(**h(tick), gamma=1.5, e_s=-0.25, e_theta=0.125, e_g=[3.0, 4.0], e_g_norm=5.0,
                            min_h={"agent_agent": 0.75, "agent_obstacle": 2.5, "virtual_obstacle": 1e6,
                                   "overstretch": 4.0},
                            qp_ms=0.5, tick_ms=0.9, slack=0.0, fallback="", infeasible=False,
                            active=[list(a) for a in active], reached=False, mode="lockstep")


def target(tick: int) -> Target:
    return Target(**h(tick), P_d=[[9.0, 9.0], [11.0, 9.0], [11.0, 11.0], [9.0, 11.0]], s_d=1.5, theta_d=0.5)


def all_streams(tick: int) -> list:
    return [truth(tick), sheet(tick), tracks(tick), status(tick)]


SCENE = Scene(d_r=0.4, n_virtual=8, obstacle_r=(0.6, 0.5))


@pytest.fixture
def logged(tmp_path):
    """Log through a fresh recording into a tmp .rrd; returns (monitor, reader of the file)."""
    rec = rr.RecordingStream("flexform-test", recording_id=tmp_path.name)
    rec.set_sinks(rr.FileSink(str(tmp_path / "t.rrd")), default_blueprint=blueprint())
    mon = MonitorLog(rec, SCENE)

    def read():
        rec.disconnect()
        return rrd_contents(tmp_path / "t.rrd")

    return mon, read


def rows(ent: dict, col: str) -> list:
    assert col in ent, f"{col} not in {sorted(ent)}"
    return ent[col]


def test_frame_logs_every_stream_at_its_sim_time(logged):
    mon, read = logged
    mon.setup()
    for m in all_streams(7) + [target(8), Event(**h(8), kind="contact", detail="robot 0 - obstacle 1")]:
        mon.take("k", m)
    assert mon.frame() == 6  # truth, sheet, tracks, status, target, one event
    out = read()

    P = np.array(SQUARE)
    robots = out["/world/robots"]
    np.testing.assert_allclose(rows(robots, "Points2D:positions")[0], P)
    assert rows(robots, "Points2D:radii")[0] == pytest.approx([0.2])  # d_r / 2
    assert rows(robots, "sim_time") == [70_000_000]  # 0.07 s in ns

    V = np.array(rows(out["/world/virtual_agents"], "Points2D:positions")[0])
    assert V.shape == (8, 2)  # 2 per edge of the square, at nu = 1/3, 2/3
    np.testing.assert_allclose(V[:2], [[-1 / 3, -1.0], [1 / 3, -1.0]], atol=1e-6)

    strips = rows(out["/world/sheet"], "LineStrips2D:strips")[0]
    edges = grid_edges(NX, NY)
    assert len(strips) == len(edges)
    colors = rows(out["/world/sheet"], "LineStrips2D:colors")[0]
    assert colors[0] != colors[1]  # the overstretched spring is drawn differently
    assert (colors[0] >> 24) & 0xFF > 200 and (colors[0] >> 16) & 0xFF < 20  # red

    true_obs = out["/world/obstacles/true"]
    np.testing.assert_allclose(rows(true_obs, "Points2D:positions")[0], [[4.0, 0.0], [0.0, 5.0]])
    assert rows(true_obs, "Points2D:radii")[0] == pytest.approx([0.6, 0.5])
    tracked = out["/world/obstacles/tracked"]
    np.testing.assert_allclose(rows(tracked, "Ellipses2D:centers")[0], [[4.1, 0.0], [0.0, 5.0]])
    np.testing.assert_allclose(rows(tracked, "Ellipses2D:half_sizes")[0], [[0.6, 0.6], [0.5, 0.5]])
    ell = np.array(rows(out["/world/obstacles/uncertainty"], "LineStrips2D:strips")[0][0])
    # r + 3 sigma along each axis
    assert ell[:, 0].max() - 4.1 == pytest.approx(0.6 + 3 * SIGMA[0], abs=1e-5)
    assert ell[:, 1].max() == pytest.approx(0.6 + 3 * SIGMA[1], abs=1e-3)

    tg = target(8)
    P_T = target_configuration(np.array(tg.P_d).T, tg.s_d, tg.theta_d)
    strip = np.array(rows(out["/world/target"], "LineStrips2D:strips")[-1][0])
    np.testing.assert_allclose(strip, np.concatenate([P_T.T, P_T.T[:1]]), atol=1e-5)

    active = np.array(rows(out["/world/cbf/active"], "LineStrips2D:strips")[0])
    Q = np.array([[4.1, 0.0], [0.0, 5.0]])  # rows bind the tracks the controller saw
    np.testing.assert_allclose(active[0], [P[0], P[1]])
    np.testing.assert_allclose(active[1], [P[2], Q[0]])
    np.testing.assert_allclose(active[2], [SCENE.virtual_positions(P.T)[1], Q[1]], atol=1e-6)

    assert rows(out["/plots/errors"], "Scalars:scalars")[-1] == pytest.approx([1.5, -0.25, 0.125, 5.0])
    assert rows(out["/plots/timing"], "Scalars:scalars")[-1] == pytest.approx([0.5, 0.9])
    assert rows(out["/plots/min_h/agent_agent"], "Scalars:scalars")[-1] == pytest.approx([0.75])
    assert "Scalars:scalars" not in out.get("/plots/min_h/virtual_obstacle", {})  # at the limit = no such rows
    assert "robot 0 - obstacle 1" in rows(out["/events"], "TextLog:text")[0][0]
    assert rows(out["/world"], "Transform3D:scale")[0] == [[1.0, -1.0, 1.0]]  # y up


def test_scenario_target_is_logged_at_setup(logged):
    mon, read = logged
    P_T = np.array([[0.0, 2.0, 1.0], [0.0, 0.0, 2.0]])
    mon.scene = Scene(P_T=P_T)
    mon.setup()
    out = read()
    np.testing.assert_allclose(rows(out["/world/target"], "LineStrips2D:strips")[0][0],
                               [[0, 0], [2, 0], [1, 2], [0, 0]])
    assert rows(out["/world/target"], "sim_time") == [0]


def test_a_frame_logs_only_what_changed_and_keeps_the_newest(logged):
    mon, read = logged
    for m in all_streams(3):
        mon.take("k", m)
    assert mon.frame() == 4
    assert mon.frame() == 0  # nothing new: nothing logged
    moved = [[x + 1.0, y] for x, y in SQUARE]
    mon.take("k", truth(5, moved))
    mon.take("k", truth(4))  # late: older than what is shown
    assert mon.frame() == 1
    out = read()
    pos = rows(out["/world/robots"], "Points2D:positions")
    assert len(pos) == 2 and np.allclose(pos[1], moved)
    assert rows(out["/world/robots"], "sim_time") == [30_000_000, 50_000_000]


def test_robots_from_reported_state_when_there_is_no_truth(logged):
    mon, read = logged
    for i, p in enumerate(SQUARE):
        mon.take("k", State(**h(2), robot=i, p=p, v=[0.0, 0.0]))
    mon.take("k", status(2, active=[("agent_agent", 1, 2)]))
    assert mon.frame() == 2
    out = read()
    np.testing.assert_allclose(rows(out["/world/robots"], "Points2D:positions")[0], SQUARE)
    np.testing.assert_allclose(rows(out["/world/cbf/active"], "LineStrips2D:strips")[0][0], [SQUARE[1], SQUARE[2]])


def test_strain_colors_and_ellipse():
    c = strain_colors(np.array([-0.1, 0.0, STRAIN_RED / 2, STRAIN_RED, 10.0]))
    assert (c[0] == c[1]).all()  # slack, and exactly at rest, look the same
    assert c[2, 1] > c[3, 1] and (c[3] == c[4]).all()  # greener half-way; saturates at STRAIN_RED
    e = ellipse([1.0, 2.0], np.array([[4.0, 0.0], [0.0, 1.0]]), r=0.5)
    np.testing.assert_allclose(e[0], e[-1])  # closed
    assert np.abs(e[:, 0] - 1.0).max() == pytest.approx(0.5 + 3 * 2.0)
    assert np.abs(e[:, 1] - 2.0).max() == pytest.approx(0.5 + 3 * 1.0, abs=1e-2)

"""tools.monitor_log: flexform messages -> the Rerun entities and values the monitor shows."""

from __future__ import annotations

import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb

from common.formation import target_configuration
from common.messages import ControllerStatus, Event, Sheet, State, Target, Track, Tracks, Truth
from common.object_model import edge_weights
from common.scenario import load_scenario
from services.controller.cbf_rows import KINDS
from services.world.sheet import grid_edges
from tools import palette
from tools.monitor import in_sim_time_order
from tools.monitor_log import (
    STRAIN_RED,
    TIMELINE,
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


def status(tick: int, active=(("agent_agent", 0, 1), ("agent_obstacle", 2, 0), ("virtual_obstacle", 1, 1)),
           fallback="", reached=False, uncontrolled=()) -> ControllerStatus:
    return ControllerStatus(**h(tick), gamma=1.5, e_s=-0.25, e_theta=0.125, e_g=[3.0, 4.0], e_g_norm=5.0,
                            min_h={"agent_agent": 0.75, "agent_obstacle": 2.5, "virtual_obstacle": 1e6,
                                   "overstretch": 4.0},
                            qp_ms=0.5, tick_ms=0.9, slack=0.0, fallback=fallback, infeasible=fallback != "",
                            active=[list(a) for a in active], reached=reached, mode="lockstep",
                            uncontrolled=[list(u) for u in uncontrolled])


def target(tick: int) -> Target:
    return Target(**h(tick), P_d=[[9.0, 9.0], [11.0, 9.0], [11.0, 11.0], [9.0, 11.0]], s_d=1.5, theta_d=0.5)


def all_streams(tick: int) -> list:
    return [truth(tick), sheet(tick), tracks(tick), status(tick)]


SCENE = Scene(d_r=0.4, n_virtual=8, obstacle_r=(0.6, 0.5), d_min=(1.35, 1.5))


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


def rgba(c: tuple) -> int:
    """Rerun's packed 0xRRGGBBAA."""
    r, g, b, *a = c
    return (r << 24) | (g << 16) | (b << 8) | (a[0] if a else 255)


def test_draw_logs_every_stream_at_its_sim_time(logged):
    mon, read = logged
    mon.setup()
    for m in all_streams(7) + [target(8), Event(**h(8), kind="contact", detail="robot 0 - obstacle 1")]:
        assert mon.draw(m)
    assert mon.draw(Event(**h(9), kind="restart", detail="driver-2")) and mon.drawn == 7
    out = read()

    P = np.array(SQUARE)
    robots = out["/world/robots"]
    np.testing.assert_allclose(rows(robots, "Points2D:positions")[0], P)
    assert rows(robots, "Points2D:radii")[0] == pytest.approx([0.2])  # d_r / 2
    assert rows(robots, "Points2D:colors")[0] == [rgba(palette.robot(i)) for i in range(4)]  # the report's
    assert rows(robots, "Points2D:labels")[0] == ["0", "1", "2", "3"]
    assert rows(robots, TIMELINE) == [70_000_000]  # 0.07 s in ns

    V = np.array(rows(out["/world/virtual_agents"], "Points2D:positions")[0])
    assert V.shape == (8, 2)  # 2 per edge of the square, at nu = 1/3, 2/3
    np.testing.assert_allclose(V[:2], [[-1 / 3, -1.0], [1 / 3, -1.0]], atol=1e-6)

    strips = rows(out["/world/sheet"], "LineStrips2D:strips")[0]
    edges = grid_edges(NX, NY)
    assert len(strips) == len(edges)
    colors = rows(out["/world/sheet"], "LineStrips2D:colors")[0]
    assert colors[1] == rgba(palette.SHEET)  # slack
    assert (colors[0] >> 24) & 0xFF > 200 and (colors[0] >> 16) & 0xFF < 20  # overstretched: red

    true_obs = out["/world/obstacles/true"]
    np.testing.assert_allclose(rows(true_obs, "Points2D:positions")[0], [[4.0, 0.0], [0.0, 5.0]])
    assert rows(true_obs, "Points2D:radii")[0] == pytest.approx([0.6, 0.5])
    assert rows(true_obs, "Points2D:colors")[0] == [rgba(palette.OBSTACLE)]
    d_min = out["/world/obstacles/d_min"]  # the obstacle rows' bound, around the true centres
    np.testing.assert_allclose(rows(d_min, "Ellipses2D:centers")[0], [[4.0, 0.0], [0.0, 5.0]])
    np.testing.assert_allclose(rows(d_min, "Ellipses2D:half_sizes")[0], [[1.35, 1.35], [1.5, 1.5]])
    assert rows(d_min, "Ellipses2D:colors")[0] == [rgba(palette.OBSTACLE_MARGIN)]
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
    assert rows(out["/world/target"], "LineStrips2D:colors")[-1] == [rgba(palette.TARGET)]

    active = out["/world/cbf/active"]
    segs = np.array(rows(active, "LineStrips2D:strips")[0])
    Q = np.array([[4.1, 0.0], [0.0, 5.0]])  # rows bind the tracks the controller saw
    np.testing.assert_allclose(segs[0], [P[0], P[1]])
    np.testing.assert_allclose(segs[1], [P[2], Q[0]])
    np.testing.assert_allclose(segs[2], [SCENE.virtual_positions(P.T)[1], Q[1]], atol=1e-6)
    assert rows(active, "LineStrips2D:colors")[0] == [
        rgba(palette.ROWS[k]) for k in ("agent_agent", "agent_obstacle", "virtual_obstacle")]

    assert rows(out["/plots/errors"], "Scalars:scalars")[-1] == pytest.approx([1.5, -0.25, 0.125])
    assert rows(out["/plots/e_g"], "Scalars:scalars")[-1] == pytest.approx([5.0])  # its own plot
    assert rows(out["/plots/timing"], "Scalars:scalars")[-1] == pytest.approx([0.5, 0.9])
    assert rows(out["/plots/min_h/agent_agent"], "Scalars:scalars")[-1] == pytest.approx([0.75])
    assert "Scalars:scalars" not in out.get("/plots/min_h/virtual_obstacle", {})  # at the limit = no such rows
    # the active rows' legend: one row of each family active, in KINDS order
    assert rows(out["/plots/active"], "Scalars:scalars")[-1] == [0.0 if k in ("overstretch", "speed") else 1.0 for k in KINDS]
    assert rows(out["/plots/active"], "SeriesLines:names")[0] == list(KINDS)
    assert rows(out["/plots/active"], "SeriesLines:colors")[0] == [rgba(palette.ROWS[k]) for k in KINDS]
    events = out["/events"]
    assert [t[0] for t in rows(events, "TextLog:text")] == ["contact: robot 0 - obstacle 1", "restart: driver-2"]
    assert [lv[0] for lv in rows(events, "TextLog:level")] == ["ERROR", "WARN"]
    assert rows(out["/world"], "Transform3D:scale")[0] == [[1.0, -1.0, 1.0]]  # y up


def test_each_truth_and_sheet_at_its_own_time_in_any_order(logged):
    """Nothing is skipped because another stream (or a newer message) came first."""
    mon, read = logged
    moved = [[x + 1.0, y] for x, y in SQUARE]
    for m in (status(40), truth(5, moved), sheet(30), truth(3), sheet(10), truth(4)):
        mon.draw(m)
    out = read()
    robots = out["/world/robots"]
    assert rows(robots, TIMELINE) == [50_000_000, 30_000_000, 40_000_000]  # as logged, each at its time
    np.testing.assert_allclose(rows(robots, "Points2D:positions")[0], moved)
    assert rows(out["/world/sheet"], TIMELINE) == [300_000_000, 100_000_000]


def test_status_changes_become_events(logged):
    mon, read = logged
    seq = [status(1), status(2, fallback="slack"), status(3, fallback="slack"), status(4),
           status(5, uncontrolled=[(2, "stale")]), status(6, reached=True), status(7, reached=True)]
    for m in seq:
        mon.take(m)  # the live path: every status is noted, only the newest drawn
    assert mon.frame() == 1
    out = read()
    texts = [t[0] for t in rows(out["/events"], "TextLog:text")]
    assert texts[:4] == ["slack: controller fallback slack (QP infeasible)", "fallback_end: controller fallback slack ended",
                         "uncontrolled: robot 2 planned around as uncontrolled (stale)",
                         "controlled: robot 2 controlled again"]
    assert texts[4].startswith("reached: target reached") and len(texts) == 5  # once, not per status
    assert rows(out["/events"], TIMELINE) == [20_000_000, 40_000_000, 50_000_000, 60_000_000, 60_000_000]
    assert rows(out["/plots/errors"], TIMELINE) == [70_000_000]  # the newest status only


def test_scenario_target_is_logged_at_setup(logged):
    mon, read = logged
    P_T = np.array([[0.0, 2.0, 1.0], [0.0, 0.0, 2.0]])
    mon.scene = Scene(P_T=P_T)
    mon.setup()
    out = read()
    np.testing.assert_allclose(rows(out["/world/target"], "LineStrips2D:strips")[0][0],
                               [[0, 0], [2, 0], [1, 2], [0, 0]])
    assert rows(out["/world/target"], "sim_time") == [0]


def test_a_frame_draws_the_newest_taken_and_only_once(logged):
    mon, read = logged
    for m in (tracks(3), status(3)):
        mon.take(m)
    assert mon.frame() == 2
    assert mon.frame() == 0  # nothing new: nothing logged
    mon.take(status(5))
    mon.take(status(4))  # late: older than what is kept
    assert mon.frame() == 1
    out = read()
    assert rows(out["/plots/errors"], TIMELINE) == [30_000_000, 50_000_000]
    assert rows(out["/world/obstacles/tracked"], TIMELINE) == [30_000_000]


def test_robots_from_reported_state_when_there_is_no_truth(logged):
    mon, read = logged
    mon.scene = Scene(d_r=0.4, n_virtual=8, virtual=edge_weights(4, 8))  # a scene that knows N = 4
    for i, p in enumerate(SQUARE[:3]):
        mon.take(State(**h(2), robot=i, p=p, v=[0.0, 0.0]))
    assert mon.frame() == 0  # not every robot has reported yet
    mon.take(State(**h(2), robot=3, p=SQUARE[3], v=[0.0, 0.0]))
    mon.take(status(2, active=[("agent_agent", 1, 2)]))
    assert mon.frame() == 2
    mon.draw(truth(3))  # from now on the world's truth is what the view shows
    mon.take(State(**h(4), robot=0, p=[9.0, 9.0], v=[0.0, 0.0]))
    assert mon.frame() == 0
    out = read()
    np.testing.assert_allclose(rows(out["/world/robots"], "Points2D:positions")[0], SQUARE)
    assert rows(out["/world/robots"], TIMELINE) == [20_000_000, 30_000_000]
    np.testing.assert_allclose(rows(out["/world/cbf/active"], "LineStrips2D:strips")[0][0], [SQUARE[1], SQUARE[2]])


def test_blueprint_opens_on_sim_time_at_the_start_and_shows_the_whole_run(tmp_path):
    bp = blueprint(Scene.from_scenario(load_scenario("paper-s1")))
    # The viewer puts a timeline it plays at its first time, one it follows at its last
    # (rerun 0.41 time_control.rs); the timeline starts at t = 0 (setup logs the target there).
    assert bp.time_panel.timeline == TIMELINE
    assert bp.time_panel.play_state == "playing"
    assert blueprint(live=True).time_panel.play_state == "following"
    bp.save("flexform", tmp_path / "b.rbl")  # what the viewer receives
    from rerun.chunk import RrdReader

    reader = RrdReader(tmp_path / "b.rbl")
    panel, ranges, names = {}, [], []
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        rb = chunk.to_record_batch()
        for col in rb.schema.names:
            if chunk.entity_path == "/time_panel" and col.startswith("TimePanelBlueprint:"):
                panel[col.split(":")[1]] = rb.column(col).to_pylist()[0][0]
            elif col == "VisibleTimeRanges:ranges":
                ranges += rb.column(col).to_pylist()[0]
            elif col == "ViewBlueprint:display_name":
                names += [v[0] for v in rb.column(col).to_pylist()]
    assert panel["timeline"] == TIMELINE and panel["play_state"] == rrb.components.PlayState.Playing.value
    assert len(ranges) == 5 and all(r == {"timeline": TIMELINE, "range": {"start": None, "end": None}}
                                    for r in ranges)  # every plot: the whole run, not a window at the cursor
    assert any(n.startswith("min h [m/s]") for n in names)  # the sound form's unit
    assert any(n.startswith("|e_g| [m]") for n in names)


def test_recordings_are_read_in_sim_time_order_within_the_window():
    """The recorder's log-time order runs streams apart: the reader puts them back in sim time,
    and one later than the window still comes (drawn at its own time), not lost."""
    late = [status(k) for k in (3, 4)] + [truth(k) for k in (1, 2, 5)] + [tracks(0)]  # tracks 0.05 s late
    got = list(in_sim_time_order(iter(late), window=0.015))
    assert [m.tick for m in got] == [1, 2, 3, 0, 4, 5]  # the late tracks as soon as it comes
    assert [m.tick for m in in_sim_time_order(iter(late), window=1.0)] == [0, 1, 2, 3, 4, 5]


def test_scene_from_scenario_has_the_rows_bounds_and_the_view_bounds():
    sc = load_scenario("paper-s1")
    scene = Scene.from_scenario(sc)
    assert scene.d_min == (sc.cbf.d_min_obstacle,) * 2  # 1.35 > r + d_r/2 = 0.775
    x0, x1, y0, y1 = scene.bounds
    assert x0 < -1.0 and y0 < -1.0 and x1 > 10.0 and y1 > 10.0  # start square to target
    assert scene.h_unit == "m/s"


def test_strain_colors_and_ellipse():
    c = strain_colors(np.array([-0.1, 0.0, STRAIN_RED / 2, STRAIN_RED, 10.0]))
    assert (c[0] == c[1]).all() and tuple(c[0]) == palette.SHEET  # slack, and exactly at rest, alike
    assert c[2, 1] > c[3, 1] and (c[3] == c[4]).all()  # greener half-way; saturates at STRAIN_RED
    e = ellipse([1.0, 2.0], np.array([[4.0, 0.0], [0.0, 1.0]]), r=0.5)
    np.testing.assert_allclose(e[0], e[-1])  # closed
    assert np.abs(e[:, 0] - 1.0).max() == pytest.approx(0.5 + 3 * 2.0)
    assert np.abs(e[:, 1] - 2.0).max() == pytest.approx(0.5 + 3 * 1.0, abs=1e-2)

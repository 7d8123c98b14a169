"""tools/report_figures.py on a synthetic recording: a triangle of robots drives along +x at
1 m/s past one static obstacle, on past the run's end (t_end = 8 s) to t = 12 s, as a stack
that idles on after the end would record it."""

import re

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.patches import Circle

from common.messages import ControllerStatus, Sheet, Truth
from tests.unit.conftest import make_scenario
from tools import palette
from tools.report import RunData
from tools.report_figures import figures, snapshot_times, write_figures

DT, T_END, T_REACHED, T_LAST = 0.1, 8.0, 7.0, 12.0
START = np.array([[0.0, 3.0, 1.5], [0.0, 0.0, 2.5]])  # 2 x N
OBSTACLE, RADIUS = (6.5, 4.5), 0.3  # robot 2 (the top vertex) passes 2.0 m below it at t = 5 s
D_MIN = 1.35
T_PASS, GAP_PASS = 5.0, 2.0 - D_MIN
TIME_FIGURES = ("errors", "distances")
METRICS = {"t_end": T_END, "t_reached": T_REACHED}


def positions(t: float) -> np.ndarray:
    return START + np.array([[t], [0.0]])


def make_run() -> RunData:
    sc = make_scenario(dt=DT, t_max=20.0, obstacles=[{"center": list(OBSTACLE), "radius": RADIUS}])
    run = RunData("<synthetic>", {}, sc, 1.0)
    for k, t in enumerate(np.round(np.arange(0, T_LAST + DT / 2, DT), 9)):
        P = positions(t)
        run.truth.append(Truth(tick=k, t=t, min_dist_agent_agent=None, min_dist_agent_obstacle=None,
                               max_pair_dist=None, contact_agent_agent=0, contact_agent_obstacle=0,
                               contact_object_obstacle=0, max_strain=0.0, robots=P.T.tolist(),
                               obstacles=[OBSTACLE]))
        run.status.append(ControllerStatus(
            tick=k, t=t, gamma=np.exp(-t), e_s=0.1 * np.exp(-t), e_theta=-0.2 * np.exp(-t), e_g=(5 - t, 0.0),
            e_g_norm=abs(5 - t) + 0.01, min_h={}, qp_ms=0.05 + 0.001 * k, tick_ms=0.5, slack=0.0, fallback="",
            infeasible=False, active=[], reached=t >= T_REACHED, mode="track"))
        if k % 10 == 0:
            run.sheets.append(Sheet(tick=k, t=t, nx=3, ny=1, positions=P.T.tolist(), strain_max=0.0,
                                    strains=[0.0] * 3, springs=[(0, 1), (1, 2), (2, 0)]))
    return run


@pytest.fixture(scope="module")
def figs():
    out = figures(make_run(), METRICS)
    yield out
    for fig in out.values():
        plt.close(fig)


def _same(c, rgb) -> bool:
    return np.allclose(to_rgb(c), palette.mpl(rgb), atol=1e-3)


def _panel_time(ax) -> float:
    return float(re.match(r"t = ([\d.]+) s", ax.get_title()).group(1))


def _panels(fig):
    return [ax for ax in fig.axes if ax.axison]


def test_every_time_axis_spans_zero_to_t_end(figs):
    for name in TIME_FIGURES:
        for ax in _panels(figs[name]):
            assert ax.get_xlim() == pytest.approx((0.0, T_END)), (name, ax.get_ylabel())


def test_nothing_recorded_after_t_end_is_drawn(figs):
    for name in TIME_FIGURES:
        for ax in _panels(figs[name]):
            for line in ax.get_lines():
                x = np.asarray(line.get_xdata(), float)
                assert x.size == 0 or x.max() <= T_END + 1e-9, (name, line.get_label())
    paths = {ln.get_label(): ln for ln in figs["trajectories"].axes[0].get_lines()}
    for i in range(START.shape[1]):  # the robots drive on to t = 12 s; their paths stop at t_end
        end = np.array([paths[f"robot {i}"].get_xdata()[-1], paths[f"robot {i}"].get_ydata()[-1]])
        assert end == pytest.approx(positions(T_END)[:, i])


def test_t_reached_is_a_vertical_line_on_every_time_axis(figs):
    for name in TIME_FIGURES:
        for ax in _panels(figs[name]):
            marks = [ln for ln in ax.get_lines() if _same(ln.get_color(), palette.REACHED)]
            assert len(marks) == 1, (name, ax.get_ylabel())
            assert np.asarray(marks[0].get_xdata(), float) == pytest.approx([T_REACHED, T_REACHED])


def test_without_t_reached_no_mark_and_the_last_snapshot_is_the_end():
    out = figures(make_run(), {"t_end": T_END, "t_reached": None})
    try:
        for name in TIME_FIGURES:
            for ax in _panels(out[name]):
                assert not [ln for ln in ax.get_lines() if _same(ln.get_color(), palette.REACHED)]
        last = _panels(out["snapshots"])[-1]
        assert _panel_time(last) == pytest.approx(T_END) and "end" in last.get_title()
    finally:
        for fig in out.values():
            plt.close(fig)


def test_snapshots_span_the_run_with_the_obstacle_passage_and_the_arrival(figs):
    panels = _panels(figs["snapshots"])
    times = [_panel_time(ax) for ax in panels]
    assert len(times) == 8 and times == sorted(times)
    assert times[0] == 0.0 and max(times) <= T_END
    assert np.diff([*times, T_END]).max() <= T_END / 4  # spread over the whole run
    titles = {_panel_time(ax): ax.get_title() for ax in panels}
    assert "closest to o0" in titles[T_PASS]
    assert "arrival" in titles[T_REACHED]


def test_snapshot_times_keep_the_key_instants_and_fill_the_widest_gaps():
    plan = snapshot_times(10.0, {3.0: "a", 3.05: "too close to a", 9.0: "b"}, n=6)
    times = [t for t, _ in plan]
    assert times == [0.0, 1.5, 3.0, 4.5, 6.0, 9.0]
    assert dict(plan)[3.0] == "a" and dict(plan)[9.0] == "b"
    assert len(snapshot_times(10.0, {float(t): "" for t in range(1, 10)}, n=6)) == 6
    # the first key wins over a later one next to it (the arrival over an obstacle passage)
    assert dict(snapshot_times(10.0, {9.05: "arrival", 9.0: "closest to o0"}, n=4))[9.05] == "arrival"


def test_snapshot_robots_starts_and_ids_in_palette_colours(figs):
    for ax in _panels(figs["snapshots"]):
        P = positions(_panel_time(ax))
        discs = [p for p in ax.patches if isinstance(p, Circle) and p.get_radius() == pytest.approx(0.175)]
        for i in range(START.shape[1]):
            colour = palette.robot(i)
            assert any(np.allclose(d.center, P[:, i]) and _same(d.get_facecolor(), colour) for d in discs), i
            assert any(t.get_text() == str(i) and _same(t.get_color(), colour) for t in ax.texts), i
            assert any(ln.get_marker() == "s" and np.allclose(ln.get_xydata()[0], START[:, i])
                       and _same(ln.get_markeredgecolor(), colour) for ln in ax.get_lines()), i


def test_snapshots_draw_the_d_min_circle_around_each_obstacle(figs):
    for ax in _panels(figs["snapshots"]):
        rings = [p for p in ax.patches if isinstance(p, Circle) and p.get_radius() == pytest.approx(D_MIN)]
        assert len(rings) == 1 and np.allclose(rings[0].center, OBSTACLE)
        assert rings[0].get_linestyle() == "--" and not rings[0].get_fill()


def test_distances_show_the_30_mm_margin_apart_from_the_bound(figs):
    fig = figs["distances"]
    fig.canvas.draw()
    for ax in _panels(fig):
        y0, y_margin = ax.transData.transform([[0, 0.0], [0, 0.03]])[:, 1]
        assert y_margin - y0 >= 15, ax.get_ylabel()  # pixels: visible, not one line


def test_distances_plot_each_gap_to_its_bound(figs):
    lines = {ln.get_label().split(":")[0]: ln for ax in _panels(figs["distances"]) for ln in ax.get_lines()}
    polygon = lines["formation polygon"]
    k = int(np.argmin(polygon.get_ydata()))
    assert polygon.get_xdata()[k] == pytest.approx(T_PASS)
    assert polygon.get_ydata()[k] == pytest.approx(GAP_PASS)
    pair_min, pair_max = np.hypot(1.5, 2.5), 3.0
    assert np.allclose(lines["robots"].get_ydata(), pair_min - D_MIN)
    assert np.allclose(lines["widest pair"].get_ydata(), 5.0 - pair_max)


def test_qp_histogram_counts_the_statuses_up_to_t_end(figs):
    n = int(round(T_END / DT)) + 1
    bars = figs["qp_time"].axes[0].containers
    assert len(bars) == 2
    for container in bars:
        assert sum(b.get_height() for b in container) == n
    assert f"{n} ticks" in figs["qp_time"].axes[0].get_title()


def _numbered(axis) -> bool:
    """Whether the axis prints its tick values (the inner axes of shared-x panels do not)."""
    p = axis.get_tick_params()
    return p.get("labelbottom", False) or p.get("labeltop", False) or p.get("labelleft", False) \
        or p.get("labelright", False)


def test_every_axis_names_its_unit_and_every_legend_is_well_formed(figs):
    unit = re.compile(r"\[[^\]]+\]")
    for name, fig in figs.items():
        for ax in _panels(fig):
            for axis, label in ((ax.xaxis, ax.get_xlabel()), (ax.yaxis, ax.get_ylabel())):
                if _numbered(axis):
                    assert unit.search(label) and "value" not in label, (name, label)
        for legend in [*fig.legends, *(ax.get_legend() for ax in fig.axes if ax.get_legend())]:
            for text in legend.get_texts():
                s = text.get_text()
                assert s and s.count("|") % 2 == 0 and not s.startswith("|"), (name, s)


def test_write_figures_writes_the_five_pngs(tmp_path):
    paths = write_figures(make_run(), METRICS, tmp_path)
    assert [p.name for p in paths] == ["trajectories.png", "snapshots.png", "errors.png", "distances.png",
                                       "qp_time.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)

"""Scenes checked before they run (issue 12): a start that breaks a CBF bound is refused
(exit 2, before any process starts) unless --allow-unsafe-start; a target the bounds cannot
allow is a warning, a summary field and the reason on the table's reached line."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from common.formation import NominalController
from common.scenario import SCENARIO_DIR, load_scenario
from common.scene_check import check_scene, start_problems, target_positions, target_problems
from deploy.run_summary import Books
from tools.cli import main

PAPER_S1 = (SCENARIO_DIR / "paper-s1.toml").read_text()


def scenario_file(tmp_path, *edits: tuple[str, str], name: str = "scene.toml"):
    text = PAPER_S1
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new, 1)
    path = tmp_path / name
    path.write_text(text)
    return path


SHORT = ("t_max = 45.0", "t_max = 1.0")
# (case, edits of paper-s1, what the one error line must name)
UNSAFE_STARTS = [
    ("pair_too_close", [("[[-1.0, -1.0], [1.0, -1.0]", "[[0.0, -1.0], [1.0, -1.0]")],
     ["robots 0 and 1", "1.000 m", "cbf.d_min_agent = 1.35"]),
    ("robot_on_obstacle", [("center = [4.6, 5.4]", "center = [1.5, -1.0]")],
     ["robot 1", "obstacles[0]", "0.500 m", "cbf.d_min_obstacle = 1.35"]),
    # r + d_r/2 = 2.175 > d_min_obstacle: the controller's bound is touching, so is the check's
    ("robot_touching_large_obstacle", [("center = [4.6, 5.4]\nradius = 0.6", "center = [3.0, -1.0]\nradius = 2.0")],
     ["robot 1", "obstacles[0]", "2.000 m", "obstacles[0].radius + robots.diameter/2 = 2.175"]),
    ("pair_too_far", [("[1.0, 1.0], [-1.0, 1.0]]", "[4.5, 1.0], [-1.0, 1.0]]")],
     ["robots 0 and 2", "5.852 m", "cbf.d_max = 5.0", "and 1 more"]),
]


@pytest.fixture
def no_supervisor(monkeypatch):
    """`up` must be refused before the supervisor (and so any process) exists."""
    import deploy.supervisor

    def refuse(*a, **k):
        raise AssertionError("the supervisor was started for a scene that should be refused")

    monkeypatch.setattr(deploy.supervisor, "Supervisor", refuse)


@pytest.mark.parametrize("command", ["sim", "up"])
@pytest.mark.parametrize("case, edits, needles", UNSAFE_STARTS, ids=[c[0] for c in UNSAFE_STARTS])
def test_unsafe_start_is_refused_with_one_line(tmp_path, capsys, no_supervisor, command, case, edits, needles):
    src = scenario_file(tmp_path, *edits)
    out = tmp_path / "run"
    rc = main([command, str(src), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1, err
    assert str(src) in err[0] and "robots.start" in err[0] and "--allow-unsafe-start" in err[0]
    for needle in needles:
        assert needle in err[0], (needle, err[0])
    assert not out.exists()  # nothing ran, nothing was written


def test_allow_unsafe_start_runs_it_with_a_warning(tmp_path, capsys):
    src = scenario_file(tmp_path, UNSAFE_STARTS[0][1][0], SHORT)
    out = tmp_path / "run"
    rc = main(["sim", str(src), "--allow-unsafe-start", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert "warning" in err and str(src) in err and "robots 0 and 1 start 1.000 m apart" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["controller"]["ticks"] == 101  # it ran, to t_max
    assert s["violations"]["agent_agent"] > 0  # from inside the bound: tick 0 breaks it
    assert rc == 1


def test_unreachable_target_warns_and_is_in_the_summary(tmp_path, capsys):
    # scale 2 about the centroid: the 3 x 1.5 m rectangle becomes 6 x 3 m, diagonals 6.708 m
    src = scenario_file(tmp_path, ("scale = 1.0", "scale = 2.0"), SHORT)
    out = tmp_path / "run"
    rc = main(["sim", str(src), "--out", str(out), "--quiet"])
    cap = capsys.readouterr()
    warn = [ln for ln in cap.err.splitlines() if "warning" in ln]
    assert len(warn) == 1 and str(src) in warn[0]
    assert "target needs robots 0 and 2 6.708 m apart, cbf.d_max is 5.0" in warn[0]
    s = json.loads((out / "summary.json").read_text())
    assert s["target_feasible"] is False
    assert s["target_problems"] == [
        "target needs robots 0 and 2 6.708 m apart, cbf.d_max is 5.0",
        "target needs robots 1 and 3 6.708 m apart, cbf.d_max is 5.0",
        "target needs robots 0 and 1 6.000 m apart, cbf.d_max is 5.0",
        "target needs robots 2 and 3 6.000 m apart, cbf.d_max is 5.0",
    ]
    reached_line = next(ln for ln in cap.out.splitlines() if ln.startswith("reached"))
    assert "not reached: target needs robots 0 and 2 6.708 m apart, cbf.d_max is 5.0" in reached_line
    assert rc == 1


def test_target_closer_than_d_min_agent():
    sc = load_scenario("paper-s1").replace(s_d=0.3)  # 0.9 x 0.45 m
    problems = target_problems(sc)
    assert problems[0] == "target needs robots 0 and 3 0.450 m apart, cbf.d_min_agent is 1.35"
    assert len(problems) == 6  # every pair: the diagonal is 1.006 m
    assert start_problems(sc) == []  # the start is the same as paper-s1's


def test_target_positions_are_the_controllers():
    sc = load_scenario("paper-s2").replace(s_d=1.7, theta_d=math.radians(35.0))
    P_T = NominalController(sc.gains, sc.P_d, sc.s_d, sc.theta_d).P_T
    np.testing.assert_allclose(target_positions(sc), P_T, atol=1e-12)


def test_stack_books_and_table_carry_the_target_verdict():
    from tools.stack_report import summary_table

    sc = load_scenario("paper-s1").replace(s_d=2.0)
    s = {"scenario": sc.name, "mode": "lockstep", "form": "sound", "backend": "cvxpy", "seed": 1,
         "interrupted": False, "failed_service": None, **Books(sc, 1.0).outcome(),
         "stack": {"wall_s": 1.0, "realtime_factor": 1.0, "restarts": 0, "rejected": 0,
                   "state_to_cmd_ms": {"p50": None, "p99": None}}}
    assert s["target_feasible"] is False and len(s["target_problems"]) == 4
    reached_line = next(ln for ln in summary_table(s).splitlines() if ln.startswith("reached"))
    assert "not reached: target needs robots 0 and 2 6.708 m apart, cbf.d_max is 5.0" in reached_line


@pytest.mark.parametrize("name", ["paper-s1", "paper-s2"])
def test_paper_scenarios_pass(name):
    sc = load_scenario(name)
    assert start_problems(sc) == [] and target_problems(sc) == []
    assert check_scene(sc) == []  # no warning either
    assert Books(sc, 1.0).outcome()["target_feasible"] is True


def test_an_allowed_unsafe_start_is_brought_back_by_the_restoring_rows(tmp_path):
    """Robots 0 and 1 start 1.0 m apart against D_min 1.35: the sound rows reopen the gap at
    restore_speed (0.2 m/s) and hold it; by 3 s no pair is inside D_min, and it never closes."""
    import numpy as np

    src = scenario_file(tmp_path, UNSAFE_STARTS[0][1][0], ("t_max = 45.0", "t_max = 5.0"))
    out = tmp_path / "run"
    main(["sim", str(src), "--allow-unsafe-start", "--backend", "daqp", "--out", str(out), "--quiet"])
    tr = np.load(out / "trajectory.npz")
    P, t = tr["P"], tr["t"]
    d01 = np.hypot(*(P[:, :, 0] - P[:, :, 1]).T)
    assert d01[0] == pytest.approx(1.0)
    assert np.all(np.diff(d01[t < 1.5]) > -1e-9)  # it only opens until it is back
    I, J = np.triu_indices(P.shape[2], 1)
    later = np.hypot(*(P[t >= 3.0][:, :, I] - P[t >= 3.0][:, :, J]).transpose(1, 0, 2))
    assert later.min() >= 1.35 - 1e-3

"""True verdicts (issue 12): a held target is reached everywhere, and exit 0 means the same
in every mode (reached, no violation, no contact), `--no-cbf` included."""

from __future__ import annotations

import json

import pytest

from common.messages import ControllerStatus, Event, Truth
from common.scenario import SCENARIO_DIR, load_scenario
from common.verdict import HoldRule, held, run_exit_code
from deploy.run_summary import Books
from tools.cli import main

PAPER_S1 = (SCENARIO_DIR / "paper-s1.toml").read_text()


def status(tick: int, t: float, reached: bool) -> ControllerStatus:
    return ControllerStatus(tick=tick, t=t, stamp_ns=1, seq=tick, gamma=0.0, e_s=0.0, e_theta=0.0,
                            e_g=(0.0, 0.0), e_g_norm=0.0, min_h={}, qp_ms=0.1, tick_ms=0.2, slack=0.0,
                            fallback="", infeasible=False, active=[], reached=reached, mode="qp")


def truth(tick: int, t: float) -> Truth:
    return Truth(tick=tick, t=t, stamp_ns=1, seq=tick, min_dist_agent_agent=3.0, min_dist_agent_obstacle=5.0,
                 max_pair_dist=3.4, contact_agent_agent=0, contact_agent_obstacle=0, contact_object_obstacle=0,
                 max_strain=0.0, robots=[(9.0, 9.0), (11.0, 9.0), (11.0, 11.0), (9.0, 11.0)],
                 obstacles=[(4.6, 5.4), (7.6, 7.0)])


def test_hold_compared_with_a_float_tolerance():
    assert 32.26 - 31.26 < 1.0  # the premise: exact comparison says "not held"
    assert held(32.26, 31.26, 1.0)
    assert not held(32.259, 31.26, 1.0)  # 1 ms short is short
    assert not held(40.0, None, 1.0)  # not reached now


@pytest.mark.parametrize("t_last, expect", [(32.26, True), (32.259, False)])
def test_books_outcome_reached_agrees_with_the_end_of_the_run(t_last, expect):
    ticks = [(3125, 31.25, False), (3126, 31.26, True), (3200, 32.0, True), (3226, t_last, True)]
    rule = HoldRule(1.0)  # the world's: it ends the run on the status that holds the target
    assert [rule.take(t, r) for _, t, r in ticks][-1] is expect
    for world_ends in (True, False):
        book = Books(load_scenario("paper-s1"), 1.0, world_ends=world_ends)
        for tick, t, reached in ticks:
            book.take(truth(tick, t))
            book.take(status(tick, t, reached))
        if world_ends and expect:  # the world says so on the tick the rule held
            book.take(Event(tick=3226, t=t_last, stamp_ns=1, seq=0, kind="end", detail="held"))
        out = book.outcome()
        assert book.over is expect  # the run ended on the hold (the world's end, or the books' own) ...
        assert out["reached"] is expect  # ... and outcome() calls that run reached
        assert out["t_reached"] == 31.26
        assert out["end_tick"] == 3226


def test_books_take_nothing_after_the_worlds_end():
    book = Books(load_scenario("paper-s1"), 1.0)
    book.take(truth(10, 0.1))
    book.take(Event(tick=10, t=0.1, stamp_ns=1, seq=0, kind="end", detail="halted by the supervisor: x"))
    book.take(truth(11, 0.11))
    out = book.outcome()
    assert (out["t_end"], out["end_tick"], out["end_why"]) == (0.1, 10, "halted by the supervisor: x")


@pytest.mark.parametrize("change, code", [
    ({}, 0),
    ({"reached": False}, 1),
    ({"violations": {"agent_agent": 0, "overstretch": 3}}, 1),
    ({"contacts": {"agent_agent": 0, "object_obstacle": 1}}, 1),
    ({"interrupted": True}, 1),
    ({"failed_service": "controller"}, 3),
    ({"failed_service": "stalled", "reached": False}, 3),
])
def test_run_exit_code(change, code):
    s = {"reached": True, "violations": {"agent_agent": 0, "overstretch": 0},
         "contacts": {"agent_agent": 0, "object_obstacle": 0}, "interrupted": False, "failed_service": None}
    assert run_exit_code({**s, **change}) == code


def sim_no_cbf(tmp_path, t_max: float) -> tuple[int, dict]:
    src = tmp_path / "s1.toml"
    src.write_text(PAPER_S1.replace("t_max = 45.0", f"t_max = {t_max}", 1))
    out = tmp_path / "run"
    rc = main(["sim", str(src), "--no-cbf", "--quiet", "--out", str(out)])
    return rc, json.loads((out / "summary.json").read_text())


def test_no_cbf_not_reached_exits_1(tmp_path):
    rc, s = sim_no_cbf(tmp_path, 3.0)
    assert s["form"] == "none" and not s["reached"]
    assert rc == 1


def test_no_cbf_reached_but_unsafe_exits_1(tmp_path):
    # paper-s1 without CBFs reaches its target (at ~22 s) straight through both obstacles
    rc, s = sim_no_cbf(tmp_path, 25.0)
    assert s["reached"]
    assert s["violations"]["agent_obstacle"] > 0 and s["contacts"]["object_obstacle"] > 0
    assert rc == 1

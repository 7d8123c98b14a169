"""deploy.run_summary.Books: ControllerStatus.uncontrolled -> per-robot intervals with the smallest
distance to any other robot during them (issue 18), in summary.json and the console table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from common.messages import ControllerStatus, MessageError, Truth, decode, encode
from common.scenario import load_scenario
from deploy.run_summary import Books
from tools.stack_report import summary_table, uncontrolled_line

DT = 0.01
START = np.array([(9.0, 9.0), (11.0, 9.0), (11.0, 11.0), (9.0, 11.0)])


def status(tick: int, uncontrolled=()) -> ControllerStatus:
    return ControllerStatus(tick=tick, t=tick * DT, stamp_ns=1, seq=tick, gamma=0.5, e_s=0.0, e_theta=0.0,
                            e_g=(1.0, 0.0), e_g_norm=1.0, min_h={}, qp_ms=0.1, tick_ms=0.2, slack=0.0,
                            fallback="", infeasible=False, active=[], reached=False, mode="lockstep",
                            uncontrolled=[list(u) for u in uncontrolled])


def truth(tick: int, P: np.ndarray) -> Truth:
    return Truth(tick=tick, t=tick * DT, stamp_ns=1, seq=tick, min_dist_agent_agent=1.0,
                 min_dist_agent_obstacle=5.0, max_pair_dist=3.0, contact_agent_agent=0, contact_agent_obstacle=0,
                 contact_object_obstacle=0, max_strain=0.0, robots=[tuple(p) for p in P],
                 obstacles=[(4.6, 5.4), (7.6, 7.0)])


def positions(tick: int) -> np.ndarray:
    """Robot 1 drifts towards robot 0 between ticks 100 and 150 (closest 1.2 m at 150), then back;
    robots 2 and 3 come within 0.9 m of each other at tick 400."""
    P = START.copy()
    P[1, 0] -= 0.016 * min(max(tick - 100, 0), 50) - 0.016 * min(max(tick - 150, 0), 50)
    if tick == 400:
        P[3] = (10.1, 11.0)
    return P


def run_books(uncontrolled_at, last: int = 500, truth_first: bool = True) -> Books:
    book = Books(load_scenario("paper-s1"), 1.0)
    for k in range(last + 1):
        msgs = [truth(k, positions(k)), status(k, uncontrolled_at(k))]
        for m in msgs if truth_first else msgs[::-1]:
            book.take(m)
    return book


def test_no_uncontrolled_robot_gives_an_empty_list():
    book = run_books(lambda k: ())
    assert book.outcome()["uncontrolled"] == []


def test_intervals_per_robot_with_reason_and_min_dist():
    def uc(k):
        out = []
        if 120 <= k < 180:
            out.append((1, "no_driver"))
        if 390 <= k < 395:  # robot 3 briefly; closest approach (tick 400) is after it
            out.append((3, "stale_state"))
        if k >= 480:  # still open at the end of the run
            out.append((2, "no_ack"))
        return out

    book = run_books(uc)
    got = book.outcome()["uncontrolled"]
    assert [(iv["robot"], iv["why"], iv["from"], iv["to"]) for iv in got] == [
        (1, "no_driver", 1.2, 1.8), (3, "stale_state", 3.9, 3.95), (2, "no_ack", 4.8, 5.0)]
    # robot 1 was closest to robot 0 at tick 150: 2 - 0.8 = 1.2 m
    assert got[0]["min_dist"] == 1.2
    assert got[1]["min_dist"] == 2.0  # the 0.9 m approach at tick 400 is outside the interval
    assert got[2]["min_dist"] == 2.0
    json.dumps(got)  # summary.json material


def test_the_same_robot_twice_makes_two_intervals_and_order_of_arrival_does_not_matter():
    def uc(k):
        return [(1, "no_driver")] if 100 <= k < 110 or 140 <= k < 160 else []

    a = run_books(uc).outcome()["uncontrolled"]
    b = run_books(uc, truth_first=False).outcome()["uncontrolled"]
    assert a == b
    assert [(iv["from"], iv["to"]) for iv in a] == [(1.0, 1.1), (1.4, 1.6)]
    np.testing.assert_allclose([iv["min_dist"] for iv in a], [2.0 - 0.016 * 10, 1.2])


def test_min_dist_is_null_without_truth_in_the_interval():
    book = Books(load_scenario("paper-s1"), 1.0)
    book.take(status(10, [(0, "no_ack")]))
    book.take(status(11))
    assert book.outcome()["uncontrolled"] == [
        {"robot": 0, "from": 0.1, "to": 0.11, "why": "no_ack", "min_dist": None}]


def test_status_field_round_trips_and_defaults_to_empty():
    m = status(3, [(2, "no_driver")])
    back = decode(ControllerStatus, encode(m), n_robots=4)
    assert back.uncontrolled == [(2, "no_driver")]
    old = json.loads(encode(status(3)))
    del old["uncontrolled"]
    assert decode(ControllerStatus, json.dumps(old).encode()).uncontrolled == []
    with pytest.raises(MessageError, match="outside"):
        decode(ControllerStatus, encode(status(3, [(4, "no_driver")]), check=False), n_robots=4)


def test_console_line():
    assert uncontrolled_line([]) == "none"
    line = uncontrolled_line([{"robot": 2, "from": 10.31, "to": 12.05, "why": "no_driver", "min_dist": 1.02},
                              {"robot": 0, "from": 20.0, "to": 20.5, "why": "no_ack", "min_dist": None}])
    assert line == "robot 2 10.31-12.05 s (no_driver, min dist 1.020 m); robot 0 20.00-20.50 s (no_ack, min dist -)"
    book = run_books(lambda k: [(1, "no_driver")] if 120 <= k < 180 else [])
    s = {"scenario": "paper-s1", "mode": "lockstep", "form": "sound", "backend": "daqp", "seed": 1,
         "interrupted": False, "failed_service": None, **book.outcome(),
         "stack": {"wall_s": 1.0, "realtime_factor": 1.0, "restarts": 1, "rejected": 0,
                   "state_to_cmd_ms": {"p50": None, "p99": None}}}
    row = next(ln for ln in summary_table(s).splitlines() if ln.startswith("uncontrolled"))
    assert row.split(None, 1)[1] == "robot 1 1.20-1.80 s (no_driver, min dist 1.200 m)"

"""The run's account (services/recorder/ledger.py): published against recorded, per key."""

from __future__ import annotations

import io
import json

from common.messages import Clock, encode
from common.verdict import HoldRule
from services.recorder.core import RecorderCore
from services.recorder.ledger import account, read_ledgers, recorded_counts

W, C = "flexform/x/world/clock", "flexform/x/controller/status"


def ledger(service: str, pid: int, **published: int) -> dict:
    keys = {"clock": W, "status": C}
    return {"service": service, "pid": pid, "published": {keys[k]: n for k, n in published.items()}}


def test_everything_recorded_is_complete():
    acc = account([ledger("world", 1, clock=10), ledger("controller", 2, status=10)], {W: 10, C: 10},
                  [("world", 1), ("controller", 2)])
    assert acc["complete"] and acc["missing"] == {} and acc["published"] == acc["recorded"] == 20


def test_a_lost_tail_is_counted_exactly():
    # the recorder saw status 0..6 and nothing after: no gap, but the ledger says 10 were sent
    acc = account([ledger("world", 1, clock=10), ledger("controller", 2, status=10)], {W: 10, C: 7},
                  [("world", 1), ("controller", 2)])
    assert not acc["complete"] and acc["missing"] == {C: 3}


def test_a_restarted_publisher_sums_its_sessions():
    acc = account([ledger("controller", 2, status=4), ledger("controller", 3, status=6)], {C: 10},
                  [("controller", 2), ("controller", 3)])
    assert acc["complete"]
    acc = account([ledger("controller", 2, status=4), ledger("controller", 3, status=6)], {C: 9},
                  [("controller", 2), ("controller", 3)])
    assert acc["missing"] == {C: 1}


def test_a_killed_publisher_makes_its_keys_unchecked_not_complete():
    # pid 2 was killed -9 (no ledger): its status messages cannot be counted against anything
    acc = account([ledger("world", 1, clock=10), ledger("controller", 3, status=6)], {W: 10, C: 9},
                  [("world", 1), ("controller", 2), ("controller", 3)])
    assert not acc["complete"] and acc["missing"] == {}
    assert acc["unchecked"] == {C: 9} and acc["no_ledger"] == ["controller pid 2"]
    assert acc["published"] == 10  # the checked keys only


def test_recorded_keys_nobody_published_are_unchecked_and_more_than_published_is_a_surplus():
    acc = account([ledger("world", 1, clock=10)], {W: 11, C: 3}, [("world", 1)])
    assert not acc["complete"] and acc["unchecked"] == {C: 3} and acc["surplus"] == {W: 1}


def test_ledgers_and_recorded_counts_from_files(tmp_path):
    (tmp_path / "published").mkdir()
    (tmp_path / "published" / "world-1.json").write_text(json.dumps(ledger("world", 1, clock=3)))
    (tmp_path / "published" / "bad-2.json").write_text("{not json")
    assert read_ledgers(tmp_path) == [ledger("world", 1, clock=3)]
    buf = io.BytesIO()
    core = RecorderCore(buf)
    for k in range(3):
        assert core.add(W, encode(Clock(tick=k, t=0.01 * k, dt=0.01, stamp_ns=1, seq=k)), 2 + k)
    core.finish()
    finished = tmp_path / "recording.mcap"
    finished.write_bytes(buf.getvalue())
    cut = tmp_path / "recording-1.mcap"  # a crashed segment: no summary, counted by reading it
    cut.write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])
    assert recorded_counts([finished]) == {W: 3}
    assert recorded_counts([finished, cut]).get(W, 0) in (3, 4, 5, 6)
    assert core.seq_report()["arrival_lag_ms"]["n"] == 3


def test_hold_rule_needs_an_unbroken_streak():
    rule = HoldRule(1.0)
    ts = [0.5 * k for k in range(8)]
    reached = [False, True, True, False, True, True, True, True]
    got = [rule.take(t, r) for t, r in zip(ts, reached, strict=True)]
    # reached at 2.0 again after the break at 1.5: held at 3.0 (not at 1.5 from the first streak)
    assert got == [False, False, False, False, False, False, True, True] and rule.t_reached == 2.0


def test_the_console_line_says_complete_or_what_was_lost():
    from tools.stack_report import recording_line

    acc = account([ledger("controller", 2, status=10)], {C: 7}, [("controller", 2)])
    acc["arrival_lag_ms"] = {"p99": 13.0, "max": 30.5}
    assert recording_line(acc) == "INCOMPLETE: LOST 3 of 10: controller/status 3, lag p99 13 ms (max 30.5)"
    acc = account([ledger("controller", 2, status=10)], {C: 10}, [("controller", 2)])
    assert recording_line(acc) == "complete: 10 messages"
    assert recording_line(None) == "off (--no-record)"

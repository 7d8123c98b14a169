"""`flexform chaos --quick`: the subsets of the fault matrix that run in `make test`.

Lockstep: paper-s1 with 10 % drop and 3 ticks delay on states, commands and tracks (must
be safe, violation-free and reach the target) and a shortened paper-s2 with 30 % and 10
ticks (must be contact-free). Realtime (`--realtime --quick`): a SIGSTOP and a kill -9 of
a driver mid-run. All through the real stack, JSON and markdown out.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(400)
def test_chaos_quick_runs_the_stack_and_writes_the_table(tmp_path):
    out, js, md = tmp_path / "runs", tmp_path / "chaos.json", tmp_path / "chaos.md"
    proc = subprocess.run([sys.executable, "-m", "tools.chaos", "--quick", "--out", str(out), "--json", str(js),
                           "--md", str(md)], cwd=REPO, capture_output=True, text=True, timeout=380)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    records = json.loads(js.read_text())
    assert [(r["scenario"], r["drop"], r["delay_ticks"]) for r in records] == [("paper-s1", 0.1, 3),
                                                                            ("paper-s2", 0.3, 10)]
    for r in records:
        assert {"scenario", "drop", "delay_ticks", "seed", "reached", "contacts", "violations", "dropped",
                "delayed"} <= set(r)
        assert r["contacts"] == 0 and r["dropped"] > 0 and r["delayed"] > 0 and r["as_expected"], r
    mild = records[0]
    assert mild["reached"] and mild["violations"] == 0
    assert md.read_text().startswith("| scenario | drop | delay [ticks] |")
    assert (out / "faults" / "drop0.1-delay3.toml").is_file()


@pytest.mark.timeout(200)
def test_chaos_realtime_quick_sigstop_and_kill_of_a_driver(tmp_path):
    """`flexform chaos --realtime --quick`: SIGSTOP of driver-1 for 2 s in paper-s1 and kill -9
    of driver-2 in paper-s2, 10 s into realtime runs (~85 s together): no contact, no
    violation, the target reached, and the summary shows the robot's uncontrolled interval."""
    out, js, md = tmp_path / "runs", tmp_path / "chaos-rt.json", tmp_path / "chaos-rt.md"
    proc = subprocess.run([sys.executable, "-m", "tools.chaos", "--realtime", "--quick", "--out", str(out),
                           "--json", str(js), "--md", str(md)], cwd=REPO, capture_output=True, text=True,
                          timeout=190)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    records = json.loads(js.read_text())
    assert [(r["scenario"], r["action"]["kind"], r["action"]["service"]) for r in records] == [
        ("paper-s1", "sigstop", "driver-1"), ("paper-s2", "kill9", "driver-2")]
    for r, robot, why in zip(records, (1, 2), ("stale_state", "no_driver"), strict=True):
        a = r["action"]
        assert r["mode"] == "realtime" and "error" not in a and a["pid"] > 0, r
        assert 9.5 <= a["at_s"] <= 11.0, a
        assert r["contacts"] == 0 and r["violations"] == 0 and r["reached"] and r["as_expected"], r
        assert {"uncontrolled", "restarts", "deadline_misses"} <= set(r)
        hit = r["uncontrolled_hit"]
        assert hit["robot"] == robot and hit["why"] == why and hit["from"] >= a["at_s"] - 1.0, r["uncontrolled"]
    stop, kill = records
    assert stop["action"]["resumed_at_s"] - stop["action"]["at_s"] >= 1.9 and stop["restarts"] == 0
    assert kill["restarts"] >= 1 and kill["action"]["restarted_pids"], kill
    text = md.read_text()
    assert text.startswith("| scenario | seed | done (sim t; pid → restarted) |")
    assert "SIGSTOP driver-1" in text and "kill -9 driver-2" in text

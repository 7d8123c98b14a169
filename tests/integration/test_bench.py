"""`flexform bench stack --quick`: the JSON records carry the fields issue 3 asks for.

A smoke test of the tool on 3 s runs of the real stack; the figures themselves are
benchmarks (docs/benchmarks.md), never asserted here.
"""

import json
import subprocess
import sys

import pytest

from .stack_util import ROOT

pytestmark = pytest.mark.timeout(400)


def test_bench_stack_writes_the_fields_the_issue_asks_for(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "tools.cli", "bench", "stack", "--quick", "--json", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=380)
    assert r.returncode == 0, r.stderr[-2000:]
    records = {rec["name"]: rec for rec in json.loads(out.read_text())}
    assert set(records) == {"paper-s1/lockstep", "paper-s1/lockstep-no-recorder", "paper-s1/lockstep-daqp",
                            "paper-s1/realtime"}
    # the default controller (the card's) next to the fast cross-check, same bench
    assert records["paper-s1/lockstep"]["backend"] == "cvxpy-param"
    assert records["paper-s1/lockstep-daqp"]["backend"] == "daqp"
    for rec in records.values():
        assert {"name", "lockstep_rtf", "state_to_cmd_ms_p50", "state_to_cmd_ms_p99", "machine", "sched"} <= set(rec)
        assert rec["reached"] in (True, False) and rec["state_to_cmd_ms_p99"] >= rec["state_to_cmd_ms_p50"] > 0
        assert set(rec["sched"]) >= {"world", "controller", "tracker", "driver-0"}
    for name in ("paper-s1/lockstep", "paper-s1/lockstep-no-recorder", "paper-s1/lockstep-daqp"):
        rec = records[name]
        assert rec["lockstep_rtf"] > 0 and len(rec["lockstep_rtf_runs"]) == 1
        assert set(rec["hops_ms"]) >= {"world->driver", "driver->controller", "controller->driver", "driver->world"}
        cpu = rec["cpu_ms_per_tick"]  # every node's and the supervisor's own CPU (it shares the cores)
        assert {"world", "controller", "supervisor"} <= set(cpu) and all(v > 0 for v in cpu.values())
    tl = records["paper-s1/lockstep"]["tick_timeline_ms"]  # from the recording's stamps
    assert tl["ticks"] > 0
    assert 0 <= tl["odom_last"] < tl["state_last"] < tl["cmd_first"] < tl["act_last"] < tl["next_tick"]
    assert "tick_timeline_ms" not in records["paper-s1/lockstep-no-recorder"]
    assert "recorder" in records["paper-s1/lockstep"]["sched"]
    assert "recorder" not in records["paper-s1/lockstep-no-recorder"]["sched"]
    assert "recorder" in records["paper-s1/lockstep-daqp"]["sched"]
    assert records["paper-s1/realtime"]["lockstep_rtf"] is None
    assert records["paper-s1/realtime"]["tick_start_late_ms"]["n"] > 0
    assert "tick start lateness" in r.stdout
    assert "recorder cost:" in r.stdout


def test_bench_scale_writes_one_line_per_run_with_the_issues_fields(tmp_path):
    out = tmp_path / "scale.json"
    r = subprocess.run([sys.executable, "-m", "tools.cli", "bench", "scale", "--quick", "--json", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=380)
    assert r.returncode == 0, r.stderr[-2000:]
    records = json.loads(out.read_text())
    assert [(x["mode"], x["robots_per_process"]) for x in records] == [("lockstep", 1), ("lockstep", 2),
                                                                         ("realtime", 2)]
    for rec in records:
        assert {"n_robots", "mode", "robots_per_process", "rtf", "state_to_cmd_ms_p50", "state_to_cmd_ms_p99",
                "deadline_misses", "cpu_ms_per_tick", "machine"} <= set(rec)
        assert rec["n_robots"] == 4 and rec["contacts"] == 0 and rec["rtf"] > 0
        cpu = rec["cpu_ms_per_tick"]  # per kind: every driver process counted under "driver"
        assert {"world", "driver", "controller", "tracker", "supervisor"} <= set(cpu), cpu
    assert records[0]["processes"] == records[1]["processes"] + 2  # four drivers in two hosts
    assert records[2]["deadline_misses"] is not None and records[0]["deadline_misses"] is None

"""common.sched.apply_rt_priority: SCHED_RR for a node and every thread it starts, or a
stated refusal; bad values are errors. Each case runs in a child so pytest keeps its policy."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from common.env import ENV_RT_PRIORITY
from common.sched import apply_rt_priority

REPO = Path(__file__).resolve().parents[2]
CHILD = """
import os, sys, threading
from common.sched import apply_rt_priority
got = apply_rt_priority(sys.argv[1])
seen = {}
t = threading.Thread(target=lambda: seen.update(policy=os.sched_getscheduler(0)))
t.start(); t.join()
print(got.split()[0], os.sched_getscheduler(0), seen["policy"], os.sched_getparam(0).sched_priority)
"""


def test_rr_for_the_node_and_its_later_threads_or_a_stated_refusal():
    out = subprocess.run([sys.executable, "-c", CHILD, "7"], cwd=REPO, capture_output=True, text=True,
                         check=True, timeout=60).stdout.split()
    said, main, thread, prio = out[0], int(out[1]), int(out[2]), int(out[3])
    if said == "rr:7":
        assert main == thread == os.SCHED_RR and prio == 7
    else:  # no privilege here: normal priority, and it says so
        assert said == "normal" and main == thread == os.SCHED_OTHER


def test_unset_is_normal():
    assert apply_rt_priority(None) == apply_rt_priority("") == "normal"


@pytest.mark.parametrize("value", ["0", "100", "-3", "high", "10.5"])
def test_bad_values_are_errors(value):
    with pytest.raises(ValueError, match=ENV_RT_PRIORITY):
        apply_rt_priority(value)


def test_a_node_given_a_bad_priority_exits_2_naming_it():
    env = {**os.environ, ENV_RT_PRIORITY: "high"}
    r = subprocess.run([sys.executable, "-m", "services.tracker", "--scenario", "paper-s1"], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert ENV_RT_PRIORITY in r.stderr and "1..99" in r.stderr


def test_an_os_without_real_time_scheduling_runs_normally(monkeypatch):
    monkeypatch.delattr(os, "sched_setscheduler")
    assert apply_rt_priority("10") == "normal (no SCHED_RR on this OS)"

"""kill -9 of a driver mid-run (lockstep paper-s1): the controller flags its robot uncontrolled
from the first tick without the driver's token until the restarted driver acknowledges a
command again, and summary.json shows that one interval (issue 18)."""

from __future__ import annotations

import os
import re
import signal

import pytest

from .stack_util import Up, scenario_variant

pytestmark = pytest.mark.timeout(120)


def test_kill_9_of_a_driver_gives_one_uncontrolled_interval(tmp_path):
    sc = scenario_variant(tmp_path, "paper-s1", t_max=10.0)
    up = Up(str(sc), out=tmp_path / "run", ns="t-uncontrolled")
    try:
        up.wait_log(r"event=ready service=controller", 60)
        t_kill = up.wait_sim_time(2.0, timeout=60)
        os.kill(up.pid("driver-1"), signal.SIGKILL)
        up.wait_log(r"event=restart service=driver-1 pid=(\d+)", 30)
        up.wait_log(r"event=controlled tick=\d+ robot=1", 30, name="controller")
        rc, s = up.wait(90)
    finally:
        up.close()
    assert s["stack"]["services"]["driver-1"]["restarts"] == 1, s["stack"]
    assert not any(s["contacts"].values()), s["contacts"]
    assert not any(s["violations"].values()), s["violations"]  # lockstep: the world waits
    assert s["stack"]["absent_robot_ticks"] > 0  # the world braked robot 1 while it had no driver
    ivs = s["uncontrolled"]
    assert len(ivs) == 1, ivs
    iv = ivs[0]
    assert iv["robot"] == 1 and iv["why"] == "no_driver", iv
    # it began after the kill was decided (sim time at the kill, give or take the stats file's lag)
    # and ended before the run did: the restarted driver acknowledged the controller's commands
    assert t_kill - 0.5 <= iv["from"] < iv["to"] < s["t_end"], (t_kill, iv, s["t_end"])
    assert iv["min_dist"] is not None and iv["min_dist"] > 0.5, iv
    ctl = up.log("controller")
    assert re.search(r"event=uncontrolled tick=\d+ robot=1 why=no_driver", ctl), ctl[-2000:]
    assert "uncontrolled" in up.output and "robot 1 " in up.output  # the console table's line

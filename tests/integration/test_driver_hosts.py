"""Driver hosts (robots_per_process = K): one process serves several robots, each with its own
keys, liveliness token and watchdog; the rest of the stack sees what K single drivers show it."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from common.scenario import load_scenario

from .stack_util import (
    ROOT,
    Up,
    braking_stretches,
    check_braking,
    kill_mid_run,
    run_up,
    scenario_variant,
)

pytestmark = pytest.mark.timeout(300)


def test_hosts_of_three_give_the_one_per_robot_run(tmp_path):
    """hexagon-gap (N = 6) at one seed: one driver per robot, two hosts of three, and two hosts
    of three on a secure stack (each host one login, the ACL its robots' keys only): the same
    state and command streams, tick for tick."""
    sc = scenario_variant(tmp_path, "hexagon-gap", t_max=3.0)
    _, one, _ = run_up(str(sc), "--seed", "5", out=tmp_path / "one", ns="t-host-1")
    _, three, _ = run_up(str(sc), "--seed", "5", "--robots-per-process", "3", out=tmp_path / "three", ns="t-host-3")
    _, sec, _ = run_up(str(sc), "--seed", "5", "--robots-per-process", "3", "--secure", out=tmp_path / "sec",
                       ns="t-host-3s")
    for s in (one, three, sec):
        assert s["t_end"] == pytest.approx(3.0) and not any(s["contacts"].values()), s
        assert s["recording"]["complete"], s["recording"]
    assert one["stack"]["digests"] == three["stack"]["digests"] == sec["stack"]["digests"]
    assert [k for k in three["stack"]["services"] if k.startswith("driver")] == ["drivers-0-2", "drivers-3-5"]
    assert not any(k.startswith("drivers") for k in one["stack"]["services"])
    stats = {p.stem: json.loads(p.read_text()) for p in (tmp_path / "three" / "stats").glob("driver*.json")}
    assert sorted(stats) == ["driver-0", "driver-1", "driver-2", "driver-3", "driver-4", "driver-5",
                             "drivers-0-2", "drivers-3-5"]
    assert stats["driver-4"]["host"] == "drivers-3-5" and stats["drivers-3-5"]["robots"] == [3, 4, 5]
    assert stats["driver-4"]["state_to_cmd_ms"]["n"] > 250  # every tick's command, timed per robot
    creds = (tmp_path / "sec" / "credentials").read_text()
    assert "drivers-0-2:" in creds and "driver-0:" not in creds  # one login per process


def test_kill_9_of_a_host_brakes_its_robots_and_the_run_recovers(tmp_path):
    """paper-s1 at dt = 0.03 s with two hosts of two: kill -9 of drivers-2-3 at t ~ 5 s. Robots 2
    and 3 brake (the world's onboard watchdog: their tokens went with the process) within their
    braking distance, robots 0 and 1 go on, the supervisor restarts the host, the target is
    reached with no contact."""
    scene = scenario_variant(tmp_path, "paper-s1", dt=0.03, t_max=45.0)
    up = Up(str(scene), "--robots-per-process", "2", out=tmp_path / "run", ns="t-host-kill")
    obs, _, s = kill_mid_run(up, "drivers-2-3")
    assert s["stack"]["services"]["drivers-2-3"]["restarts"] == 1
    assert s["stack"]["services"]["drivers-0-1"]["restarts"] == 0
    assert s["reached"] and not any(s["contacts"].values()), s
    assert s["stack"]["absent_robot_ticks"] > 0
    m = re.search(r"event=robots_absent tick=(\d+) robots=\[2, 3\]", up.log("world"))
    assert m, "the world never braked robots 2 and 3 together"
    first = int(m.group(1))
    sc = load_scenario(str(scene))
    last = min(max(obs.P) - 1, round(s["t_end"] / sc.dt))
    for i in (2, 3):
        a, b = braking_stretches(obs, i, first, last)[0]
        assert a == first and b - a > 20, (i, a, b)
        print(check_braking(obs, i, a, b, float(sc.alpha[i]), sc.dt))
    for i in (0, 1):  # their host lived: no stretch longer than the watchdog's timeout
        assert not any(b - a > 6 for a, b in braking_stretches(obs, i, first, first + 20)), i


def test_grid_20_through_the_stack_in_hosts_of_ten(tmp_path):
    """The big scene's first 2 s (the formation's first contact with the bounds comes later:
    the whole run is `flexform bench scale`'s): two hosts of ten, the controller pruning."""
    sc = scenario_variant(tmp_path, "grid-20", t_max=2.0)
    rc, s, _ = run_up(str(sc), "--robots-per-process", "10", out=tmp_path / "run", ns="t-host-grid")
    assert s["n_robots"] == 20 and s["t_end"] == pytest.approx(2.0), s
    assert not any(s["contacts"].values()) and not any(s["violations"].values()), s
    assert [k for k in s["stack"]["services"] if k.startswith("driver")] == ["drivers-0-9", "drivers-10-19"]
    pruning = s["controller"]["pruning"]
    assert pruning and pruning["rows"] > 250 and pruning["rows_solved_mean"] < pruning["rows"], pruning
    assert s["recording"]["complete"], s["recording"]


def test_a_live_fault_policy_is_confirmed_by_every_robot_of_a_host(tmp_path):
    """`flexform faults set` mid-run on a stack of two driver hosts: the hosts write their policy
    under each robot's name (the tokens the tool sees), so the tool confirms all of them, and
    the commands' drops are counted."""
    scene = scenario_variant(tmp_path, "paper-s1", t_max=30.0)  # the tool takes ~1 s: most of the run after it
    run = tmp_path / "run"
    up = Up(str(scene), "--robots-per-process", "2", out=run, ns="t-host-faults")
    try:
        up.wait_log(r"event=ready service=controller", 60)
        cli = subprocess.run([sys.executable, "-m", "tools.cli", "faults", "set", "robot/*/cmd", "drop=0.2",
                              "--run", str(run)], cwd=ROOT, capture_output=True, text=True, timeout=60)
        rc, s = up.wait(300)
    finally:
        up.close()
    assert cli.returncode == 0, cli.stderr
    # the world, the tracker, the controller, the recorder and four robots of two hosts
    assert "applied by 8 services" in cli.stdout, cli.stdout
    assert sorted(p.stem for p in (run / "faults").glob("driver*.json")) == [f"driver-{i}" for i in range(4)]
    assert all(s["faults"]["per_key"][f"robot/{i}/cmd"]["dropped"] > 0 for i in range(4)), s["faults"]
    assert not any(s["contacts"].values()), s

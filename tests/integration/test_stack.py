"""The stack through `flexform up`: separate processes over real Zenoh, lockstep and realtime."""

from __future__ import annotations

import os
import re
import signal
import time

import numpy as np
import pytest

from common.bus import Bus
from common.formation import target_configuration
from common.messages import Target
from common.scenario import load_scenario

from .stack_util import (
    ROOT,
    Up,
    alive,
    braking_stretches,
    check_braking,
    kill_mid_run,
    report_agreement,
    run_up,
    scenario_variant,
)

pytestmark = pytest.mark.timeout(400)


def safe(s: dict) -> bool:
    return not any(s["violations"].values()) and not any(s["contacts"].values())


def test_paper_s1_through_the_stack(tmp_path):
    rc, s, up = run_up("paper-s1", out=tmp_path / "run", ns="t-s1")
    assert s["mode"] == "lockstep" and s["reached"] and safe(s), s
    assert rc == 0
    # recorder, world, 4 drivers, tracker, controller: separate OS processes, each logging its PID
    services = ["recorder", "world", "driver-0", "driver-1", "driver-2", "driver-3", "tracker", "controller"]
    pids = {name: int(re.search(r"event=start pid=(\d+)", up.log(name)).group(1)) for name in services}
    assert len(set(pids.values())) == len(services)
    assert set(s["stack"]["services"]) == set(services)
    assert s["stack"]["restarts"] == 0 and s["stack"]["rejected"] == 0
    # the card's controller by default: CVXPY + Clarabel, as its log and the summary say
    assert s["backend"] == "cvxpy-param" and "backend=cvxpy-param" in up.log("controller")
    # the control chain under SCHED_RR 10 where the OS allows it (else a stated refusal), the
    # recorder under it at 1 (nothing at normal priority can starve it)
    for name, svc in s["stack"]["services"].items():
        want = "rr:1" if name == "recorder" else "rr:10"
        assert svc["sched"] == want or svc["sched"].startswith("normal ("), (name, svc)


def test_paper_s2_through_the_stack(tmp_path):
    """Physics, actuation noise, two moving obstacles seen only through the tracker."""
    rc, s, _ = run_up("paper-s2", out=tmp_path / "run", ns="t-s2")
    assert s["reached"] and safe(s), s
    assert rc == 0
    assert s["recording"]["complete"], s["recording"]
    assert report_agreement(tmp_path / "run")["disagree"] == []


def test_lockstep_is_deterministic(tmp_path):
    """paper-s2 (physics noise, moving obstacles) twice at one seed and once at another.
    (paper-s1's twice-the-same is test_faults_stack's, with faults on top.)"""
    sc2 = scenario_variant(tmp_path, "paper-s2", t_max=1.5)
    _, c, _ = run_up(str(sc2), "--seed", "7", out=tmp_path / "c", ns="t-det-c")
    _, d, _ = run_up(str(sc2), "--seed", "7", out=tmp_path / "d", ns="t-det-d")
    _, e, _ = run_up(str(sc2), "--seed", "8", out=tmp_path / "e", ns="t-det-e")
    assert c["t_end"] == d["t_end"] == pytest.approx(1.5)
    assert c["stack"]["digests"] == d["stack"]["digests"]
    assert c["stack"]["digests"]["state"] != e["stack"]["digests"]["state"]  # the noise differs


def test_realtime_keeps_wall_clock_pace(tmp_path):
    """15 s of paper-s1 in realtime (realtime runs to the target: test_faults_stack's jitter
    run and test_chaos's realtime rows)."""
    sc = scenario_variant(tmp_path, "paper-s1", t_max=15.0)
    rc, s, _ = run_up(str(sc), "--realtime", out=tmp_path / "run", ns="t-rt")
    assert s["mode"] == "realtime" and s["t_end"] == pytest.approx(15.0, abs=0.02) and safe(s), s
    # never ahead of the wall clock; how closely it keeps pace on a loaded machine is a benchmark's
    # figure (flexform bench stack: realtime_factor, tick_start_late_ms), not a test's
    assert s["stack"]["realtime_factor"] <= 1.02 and s["wall_s"] >= 15.0, s["stack"]
    assert s["stack"]["state_to_cmd_ms"]["p50"] is not None
    assert "deadline_misses" in s["stack"]
    late = s["stack"]["tick_start_late_ms"]  # the world's pacing, the whole run
    assert late["n"] > 1400 and 0 <= late["p50"] <= late["p99"] <= late["max"]


@pytest.mark.parametrize("victim", ["driver-2", "controller", "tracker"])
def test_kill_9_mid_run(tmp_path, victim):
    """kill -9 at about t = 5 s: no contact, every robot left without fresh commands brakes to
    rest within its braking distance, the supervisor restarts the process, the target is reached
    (the tracker's run stops at 21 s: its kill leaves no robot without commands). paper-s1 at
    dt = 0.03 s: the same path in a third of the ticks (the kill is the point, not the period).
    Lockstep ticks on while the controller restarts (the robots braking, ~2 ms a tick): its
    restart (~1 s, CVXPY's import and compile) costs ~15 s of sim time, hence t_max 90 s.
    The tracker's run keeps dt = 0.01 s: at 0.03 s its 16 s after the kill took 1.1 s of wall
    time on a fast machine (CI), and the run ended before the restart (0.5-1 s after the exit)."""
    top = {"dt": 0.01 if victim == "tracker" else 0.03,
           "t_max": {"tracker": 21.0, "controller": 90.0}.get(victim, 45.0)}
    scene = scenario_variant(tmp_path, "paper-s1", **top)
    up = Up(str(scene), out=tmp_path / "run", ns=f"t-kill-{victim}")
    obs, k_kill, s = kill_mid_run(up, victim)
    assert s["stack"]["services"][victim]["restarts"] == 1
    assert not any(s["contacts"].values()) and (s["reached"] or victim == "tracker"), s
    if victim == "tracker":
        assert s["t_end"] == pytest.approx(21.0, abs=0.03) and not any(s["violations"].values()), s
    sc = load_scenario(str(scene))
    last = min(max(obs.P) - 1, round(s["t_end"] / sc.dt))  # then the stack stops, controller first
    first = dict.fromkeys(range(4), k_kill)
    if victim == "driver-2":
        # The braking starts where the world stopped getting robot 2's actuations (its log), not
        # where the observer did: under load the observer lags, and what the dead driver still
        # had queued for the observer's link died with it (seen: 60 ticks of commanded motion
        # counted as "braking").
        m = re.search(r"event=robots_absent tick=(\d+) robots=\[[^\]]*\b2\b", up.log("world"))
        assert m, "the world never braked robot 2"
        first[2] = int(m.group(1))
    stretches = {i: braking_stretches(obs, i, first[i], last) for i in range(4)}
    figures = [check_braking(obs, i, a, b, float(sc.alpha[i]), sc.dt) for i in range(4) for a, b in stretches[i]]
    print(victim, "braking:", figures)
    if victim == "driver-2":
        assert s["stack"]["absent_robot_ticks"] > 0  # robot 2 braked on its own while its driver was gone
        a, b = stretches[2][0]  # the world braked it from the first tick without its driver
        assert b - a > 20 and a == first[2], (stretches, figures)
    elif victim == "controller":
        gap = [k for k in range(k_kill, last) if len(obs.cmds.get(k, ())) < 4]
        assert gap, "no tick without commands after the controller was killed"
        for i in range(4):  # every watchdog took over within cmd_timeout (6) ticks of the last command
            a, b = next((a, b) for a, b in stretches[i] if b >= gap[0])
            assert a <= gap[0] + 6 and b - a > 20, (i, gap[0], stretches[i], figures)
    else:  # the tracker: the controller keeps commanding with inflated obstacle radii
        assert not any(b - a > 6 for i in range(4) for a, b in stretches[i]), stretches


def test_ctrl_c_stops_every_child(tmp_path):
    up = Up("paper-s1", out=tmp_path / "run", ns="t-int")
    try:
        up.wait_log(r"event=ready service=controller", 60)
        time.sleep(1.0)
        pids = up.child_pids()
        assert len(pids) == 8  # recorder, world, 4 drivers, tracker, controller
        t0 = time.monotonic()
        up.proc.send_signal(signal.SIGINT)
        rc, s = up.wait(30)
        while any(alive(p) for p in pids) and time.monotonic() - t0 < 15:
            time.sleep(0.05)
        assert not any(alive(p) for p in pids)
        assert time.monotonic() - t0 < 15
    finally:
        up.close()
    assert s["interrupted"] is True and rc != 0


def test_live_target_change(tmp_path):
    sc = scenario_variant(tmp_path, "paper-s1", dt=0.03)
    up = Up(str(sc), out=tmp_path / "run", ns="t-target")
    new_P_d = np.array([[-6.0, -3.0, -3.0, -6.0], [4.0, 4.0, 6.0, 6.0]])  # 3 x 2 at (-4.5, 5), clear of obstacles
    try:
        port = up.port()
        up.wait_log(r"event=ready service=controller", 60)
        with Bus("operator", "t-target", connect=[f"tcp/127.0.0.1:{port}"]) as bus:
            pub = bus.publisher(bus.topics.target(), Target)
            time.sleep(0.5)  # let the publisher's declaration reach the controller
            pub.put(Target(tick=0, t=0.0, P_d=new_P_d.T.tolist(), s_d=1.0, theta_d=0.0))
            up.wait_log(r"event=target", 20, name="controller")
        rc, s = up.wait(300)
    finally:
        up.close()
    assert s["reached"], s
    P = np.array(s["final"]["P"]).T
    assert np.allclose(P, target_configuration(new_P_d, 1.0, 0.0), atol=0.1)


def test_a_stalled_run_fails_instead_of_hanging(tmp_path):
    """SIGSTOP the world mid-run: the clock stops, the supervisor says so after stall_timeout_s,
    stops everything (SIGKILL reaches a stopped process) and exits 3."""
    text = (ROOT / "deploy" / "stacks" / "default.toml").read_text()
    stack = tmp_path / "stall.toml"
    stack.write_text(re.sub(r"(?m)^stall_timeout_s = .*$", "stall_timeout_s = 3.0", text))
    up = Up(str(stack), "--no-record", out=tmp_path / "run", ns="t-stall")
    try:
        up.wait_log(r"event=ready service=controller", 60)
        time.sleep(2.0)
        pids = up.child_pids()
        os.kill(up.pid("world"), signal.SIGSTOP)
        rc, s = up.wait(60)
        assert not any(alive(p) for p in pids)
    finally:
        up.close()
    assert rc == 3 and s["failed_service"] == "stalled" and not s["reached"], s
    assert re.search(r"event=stalled tick=\d+ idle_s=3\.\d", up.log())


def test_ten_starts_never_lose_tick_0(tmp_path):
    """The start-up handshake instead of a settle sleep: 10 starts of a 5-tick run while another
    process keeps a core busy, each with every robot acting from tick 0, every controller tick
    computed from complete inputs, tick 0 in the recording, and the same digests every time.
    (Without the handshake and without the sleep, the second start of this test lost tick 0's
    commands from the recording: measured once, 2026-12-17.)"""
    import subprocess
    import sys

    sc = scenario_variant(tmp_path, "paper-s1", t_max=0.04)
    digests = []
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        runs = [run_up(str(sc), out=tmp_path / f"r{k}", ns=f"t-ten-{k}") for k in range(10)]
    finally:
        busy.kill()
        busy.wait()
    for k, (_, s, up) in enumerate(runs):
        assert s["end_tick"] == 4 and s["stack"]["absent_robot_ticks"] == 0, (k, s["stack"])
        assert s["controller"]["ticks"] == 5 and s["recording"]["complete"], (k, s["controller"], s["recording"])
        for name in ("world", "controller", "driver-0", "driver-1", "driver-2", "driver-3", "tracker"):
            log = up.log(name)
            assert not re.search(r"event=(robots_absent|incomplete_tick|no_cmd|participants_missing)", log), (k, name)
            assert re.search(r"event=heard_by consumers=\d+ unheard=\[\]", log), (k, name)
        digests.append(s["stack"]["digests"])
    assert all(d == digests[0] for d in digests), digests

"""The fault layer in the real stack (`flexform up --faults`), lockstep.

- The same faulty run twice with the same seed gives identical summaries
  (acceptance 2); another seed gives other fault decisions.
- A command outage (acceptance 4): every robot/*/cmd dropped for 1 s of sim time
  while the robots move at speed: no contact, the drivers' watchdogs brake the
  robots to rest, and after the outage the run recovers and reaches the target.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from common.bus import Bus
from common.messages import Truth

from .stack_util import ROOT, Up, report_agreement, run_up, scenario_variant

pytestmark = pytest.mark.timeout(400)

FAULTS = """
[[fault]]
key = "robot/*/state"
drop = 0.1
delay = 3
jitter = 1
burst = { p_enter = 0.01, p_leave = 0.3 }

[[fault]]
key = "robot/*/cmd"
drop = 0.1
delay = 2
jitter = 1
reorder = 0.05

[[fault]]
key = "obstacles/tracks"
drop = 0.2
delay = 3
"""
WALL_CLOCK = {"wall_s", "realtime_factor", "tick_ms", "qp_ms", "pids", "state_to_cmd_ms", "hops_ms", "cpu_s",
              "supervisor_cpu_s", "arrival_lag_ms", "queue_lag_ms", "most_queued", "longest_gap_ms"}


def without_wall_clock(x):
    if isinstance(x, dict):
        return {k: without_wall_clock(v) for k, v in x.items() if k not in WALL_CLOCK}
    if isinstance(x, list):
        return [without_wall_clock(v) for v in x]
    return x


def differing(a, b, path=""):
    """The leaf paths where two summaries differ (what a failed determinism check prints)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [p for k in sorted(set(a) | set(b)) for p in differing(a.get(k), b.get(k), f"{path}.{k}")]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def test_same_faulty_run_twice_same_seed_identical_summaries(tmp_path):
    sc = scenario_variant(tmp_path, "paper-s1", t_max=2.5)
    faults = tmp_path / "faults.toml"
    faults.write_text(FAULTS)
    runs = [run_up(str(sc), "--faults", str(faults), "--seed", seed, out=tmp_path / f"r{k}", ns=f"t-fdet-{k}")[1]
            for k, seed in enumerate(("11", "11", "12"))]
    a, b, c = runs
    assert a["faults"]["dropped"] > 0 and a["faults"]["delayed"] > 0
    assert set(a["faults"]["per_key"]) >= {"robot/0/state", "robot/3/cmd", "obstacles/tracks"}
    assert a["t_end"] == pytest.approx(2.5) and a["stack"]["deadline_misses"] == 0
    diff = differing(without_wall_clock(a), without_wall_clock(b))
    assert not diff, "\n".join(diff[:20])
    assert a["faults"]["per_key"] != c["faults"]["per_key"]  # the seed decides the faults
    assert not any(a["contacts"].values())
    # faults drop on the receive side: the recorder still has every message, and the report
    # recomputes the same verdict from them
    assert a["recording"]["complete"], a["recording"]
    assert report_agreement(tmp_path / "r0")["disagree"] == []


def test_command_outage_brakes_the_robots_then_the_run_recovers(tmp_path):
    """paper-s1 at dt = 0.03 s (the same path in a third of the ticks): every command of ticks
    33..66 (t = 1 s .. 2 s, the robots near top speed, ~2.5 m/s) dropped."""
    sc = scenario_variant(tmp_path, "paper-s1", dt=0.03)
    dt, a, b, end = 0.03, 33, 67, 100  # the outage is ticks [a, b); the observer keeps ticks .. end
    faults = tmp_path / "outage.toml"
    faults.write_text(f'[[fault]]\nkey = "robot/*/cmd"\ndrop = 1.0\nfrom_tick = {a}\nto_tick = {b}\n')
    up = Up(str(sc), "--faults", str(faults), out=tmp_path / "run", ns="t-outage")
    P: dict[int, np.ndarray] = {}
    try:
        port = up.port()
        with Bus("observer", "t-outage", connect=[f"tcp/127.0.0.1:{port}"], fault_layer=False) as bus:
            truth = bus.subscribe(bus.topics.truth(), Truth, n_robots=4)
            bus.announce()
            deadline = time.monotonic() + 240
            while max(P, default=-1) < end and time.monotonic() < deadline:
                for d in truth.recv(timeout=0.5):
                    P[d.msg.tick] = np.array(d.msg.robots)
        rc, s = up.wait(300)
    finally:
        up.close()
    assert all(k in P for k in range(a - 3, end)), f"observer missed ticks (got {min(P, default=None)}..)"
    speed = {k: np.hypot(*(P[k + 1] - P[k]).T).max() / dt for k in range(a - 3, end - 1)}
    assert min(speed[k] for k in range(a - 3, a)) > 1.0  # moving at speed when the outage starts
    # the watchdog brakes after 6 periods without a command; from 2.5 m/s at 5 m/s^2: 17 more
    assert max(speed[k] for k in range(a + 6 + 18, b)) < 0.02  # braked to rest without any command
    assert max(speed[k] for k in range(b + 10, end - 1)) > 0.2  # commands back: moving again
    assert not any(s["contacts"].values()), s["contacts"]
    assert s["reached"], s
    assert s["faults"]["dropped"] == 4 * (b - a) and s["faults"]["delayed"] == 0
    for i in range(4):
        st = json.loads((tmp_path / "run" / "stats" / f"driver-{i}.json").read_text())
        assert st["braking_ticks"] >= b - a - 7, st  # the watchdog, not the controller, stopped it


def test_realtime_jitter_and_drop_then_a_live_policy_change(tmp_path):
    """Realtime, 20 ms +- 10 ms delay and 5 % drop on state and commands: no contact, reached;
    `flexform faults set` mid-run changes the running stack's policy and the summary counts it."""
    faults = tmp_path / "rt.toml"
    faults.write_text("".join(f'[[fault]]\nkey = "robot/*/{k}"\ndrop = 0.05\ndelay = 20\njitter = 10\n\n'
                              for k in ("state", "cmd")))
    run = tmp_path / "run"
    up = Up("paper-s1", "--realtime", "--faults", str(faults), out=run, ns="t-rtfaults")
    try:
        up.wait_log(r"event=ready service=controller", 60)
        up.wait_sim_time(10.0, timeout=60)  # mid-run
        cli = subprocess.run([sys.executable, "-m", "tools.cli", "faults", "set", "obstacles/tracks", "drop=0.3",
                              "--run", str(run)], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert cli.returncode == 0, cli.stderr
        rc, s = up.wait(300)
    finally:
        up.close()
    assert s["mode"] == "realtime" and s["reached"], s
    assert not any(s["contacts"].values()), s["contacts"]
    per_key = s["faults"]["per_key"]
    ticks = round(s["t_end"] / 0.01)
    for i in range(4):
        for kind in ("state", "cmd"):
            c = per_key[f"robot/{i}/{kind}"]
            assert 0.02 * ticks < c["dropped"] < 0.08 * ticks, (i, kind, c, ticks)  # 5 % of what crossed
            assert c["delayed"] > 0.8 * ticks, (i, kind, c, ticks)  # every delivered one waited 10-30 ms
    tracks = per_key["obstacles/tracks"]  # set at t = 10 s: ~30 % of the remaining ticks
    # set once the world's stats said t >= 10 s: it lands at tick 1000 or later (the stats file is
    # a second old at most, the CLI takes a moment): ~30 % of what crossed after it
    assert 0.15 * (ticks - 1500) < tracks["dropped"] < 0.45 * (ticks - 1000), (tracks, ticks)

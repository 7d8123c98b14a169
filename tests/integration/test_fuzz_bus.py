"""Malformed payloads over real Zenoh to a real driver process, and live fault policies.

One driver node (`python -m services.driver`, lockstep) per test, own namespace and
port, killed by PID at the end. Acceptance 5 over the wire: a few hundred
malformed payloads on its odom and cmd keys are all counted as rejected in its
stats file and it keeps answering odom with state. Then `flexform faults`
set/show/clear reach the same running node.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import zenoh

from common.bus import Bus
from common.messages import Cmd, Odom, State
from common.topics import Kind
from tests.fuzz_payloads import ROBOT, encode, malformed, valid
from tools import faults as faults_tool

from .test_bus import free_port, wait_until

pytestmark = pytest.mark.timeout(120)
REPO = Path(__file__).resolve().parents[2]
PER_KEY = 300
WAIT = 20.0


@pytest.fixture
def driver(tmp_path):
    """(bus connected to a running driver-1, its run folder, its Popen)."""
    ns, port = f"t-fz-{uuid.uuid4().hex[:8]}", free_port()
    ep = f"tcp/127.0.0.1:{port}"
    (tmp_path / "logs").mkdir()
    # what `flexform faults --run` reads to find the stack (the supervisor writes this line)
    (tmp_path / "logs" / "supervisor.log").write_text(f"event=start pid=1 port={port} ns={ns} mode=lockstep\n")
    env = {**os.environ, "FLEXFORM_ZENOH_CONNECT": ep, "FLEXFORM_RUN_DIR": str(tmp_path),
           "FLEXFORM_MODE": "lockstep", "FLEXFORM_SEED": "3"}
    env.pop("FLEXFORM_FAULTS", None)
    with Bus("tester", ns, listen=[ep], connect=[], fault_layer=False) as bus:
        err = open(tmp_path / "logs" / "driver-1.log", "w")
        proc = subprocess.Popen([sys.executable, "-m", "services.driver", "--scenario", "paper-s1", "--ns", ns,
                                 "--robot", str(ROBOT), "--deadline", "0.5"],  # no controller: do not wait for one
                                cwd=REPO, env=env, stdout=err, stderr=err)
        try:
            assert bus.watch_alive().wait_for({f"driver-{ROBOT}"}, WAIT), (tmp_path / "logs" / "driver-1.log").read_text()
            yield bus, tmp_path, proc
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()
            err.close()


def stats(run: Path) -> dict:
    try:
        return json.loads((run / "stats" / f"driver-{ROBOT}.json").read_text())
    except (OSError, json.JSONDecodeError):
        return {}


def odom(tick: int, seq: int) -> Odom:
    return Odom(tick=tick, t=tick * 0.01, robot=ROBOT, p=(-1.0 + tick * 1e-3, -1.0), v=(0.1, 0.0),
                stamp_ns=time.time_ns(), seq=seq)


def test_malformed_payloads_over_zenoh_are_counted_and_the_driver_keeps_serving(driver):
    bus, run, proc = driver
    T = bus.topics
    states = bus.subscribe(T.state(ROBOT), State, n_robots=4)
    raw = {k: bus.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
           for k, key in ((Kind.ODOM, T.odom(ROBOT)), (Kind.CMD, T.cmd(ROBOT)))}
    assert wait_until(lambda: raw[Kind.ODOM].matching_status.matching and raw[Kind.CMD].matching_status.matching)

    def state_back(tick: int) -> bool:
        deadline = time.monotonic() + WAIT
        while time.monotonic() < deadline:
            if any(d.msg.tick == tick for d in states.recv(timeout=0.2)):
                return True
        return False

    raw[Kind.ODOM].put(encode(odom(100, 0)))
    assert state_back(100)
    raw[Kind.CMD].put(encode(Cmd(tick=100, t=1.0, robot=ROBOT, u=(0.0, 0.0), stamp_ns=time.time_ns(), seq=0)))
    rng = random.Random(5)
    sent = {}
    for kind in (Kind.ODOM, Kind.CMD):
        cats = []
        for _ in range(PER_KEY):
            cat, payload = malformed(kind, rng, 100)
            raw[kind].put(payload)
            cats.append(cat)
        sent[kind] = len(cats)
        assert len(set(cats)) >= 10
    raw[Kind.ODOM].put(encode(odom(101, 1)))
    assert state_back(101)  # still serving, after 600 bad payloads
    want = {T.odom(ROBOT): sent[Kind.ODOM], T.cmd(ROBOT): sent[Kind.CMD]}
    assert wait_until(lambda: stats(run).get("rejected") == want, WAIT), stats(run)
    assert proc.poll() is None
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=10) == 0
    assert stats(run)["rejected"] == want


def faults_cli(*argv: str) -> int:
    p = argparse.ArgumentParser()
    faults_tool.register(p.add_subparsers(dest="command"))
    args = p.parse_args(["faults", *argv])
    return args.func(args)


def test_faults_set_show_clear_reach_a_running_node(driver, capsys):
    bus, run, _ = driver
    T = bus.topics
    pub = bus.publisher(T.odom(ROBOT), Odom)
    states = bus.subscribe(T.state(ROBOT), State, n_robots=4)
    assert pub.wait_matched(WAIT)
    assert faults_cli("set", "world/robot/*/odom", "drop=1", "from_tick=10", "--run", str(run)) == 0
    policy = json.loads((run / "faults" / f"driver-{ROBOT}.json").read_text())
    assert [(p["key"], p["drop"], p["from_tick"]) for p in policy["policies"]] == [("world/robot/*/odom", 1.0, 10)]
    for k in range(5, 15):  # ticks 10.. are dropped by the driver's fault layer: no state for them
        pub.put(valid(Kind.ODOM, k, seq=k))
    assert wait_until(lambda: stats(run).get("faults", {}).get(f"world/robot/{ROBOT}/odom", {}).get("dropped") == 5)
    got = sorted({d.msg.tick for _ in range(20) for d in states.recv(timeout=0.05)})
    assert got == [5, 6, 7, 8, 9]
    capsys.readouterr()
    assert faults_cli("show", "--run", str(run)) == 0
    out = capsys.readouterr().out
    assert f"driver-{ROBOT}" in out and "drop=1 from_tick=10" in out and "dropped=5" in out
    assert faults_cli("clear", "--run", str(run)) == 0
    assert json.loads((run / "faults" / f"driver-{ROBOT}.json").read_text())["policies"] == []
    assert faults_cli("set", "world/truth", "drop=1", "--run", str(run)) == 2  # never faulted
    assert faults_cli("set", "robot/*/cmd", "drop=2", "--run", str(run)) == 2

"""`flexform monitor` as a process: --from a recording and live on a running stack, into .rrd files."""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.bus import Bus
from common.config import load_scenario
from common.formation import target_configuration
from common.messages import Cmd, Event, Message, encode, schema
from common.topics import Topics
from tests.unit.test_monitor_log import sheet, status, target, tracks, truth
from tools.monitor import register
from tools.monitor_log import rrd_contents

from .stack_util import ROOT, Up, alive, run_up, scenario_variant

pytestmark = pytest.mark.timeout(300)
RERUN = Path(sys.executable).with_name("rerun")
ENTITIES = ["/world/robots", "/world/formation", "/world/virtual_agents", "/world/sheet", "/world/target",
            "/world/obstacles/true", "/world/obstacles/tracked", "/world/obstacles/uncertainty",
            "/world/cbf/active", "/plots/errors", "/plots/timing", "/plots/min_h/agent_agent"]


def monitor(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "tools.monitor", *args], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "RERUN_ANALYTICS": "0"})


def verify(rrd: Path) -> dict:
    """`rerun rrd verify` accepts the file; returns its contents read back with the SDK."""
    res = subprocess.run([str(RERUN), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
    out = rrd_contents(rrd)
    missing = [e for e in ENTITIES if e not in out]
    assert not missing, f"{missing} not in {sorted(out)}"
    return out


def write_mcap(path: Path, ns: str, msgs: list[tuple[str, Message]], scenario_toml: str | None) -> None:
    """A recording in the recorder's format: channel per key, JSON messages, JSON Schema per type."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        if scenario_toml is not None:
            w.add_metadata("flexform", {"scenario": scenario_toml, "seed": "1"})
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        for seq, (key, m) in enumerate(msgs):
            name = type(m).__name__
            if name not in schemas:
                schemas[name] = w.register_schema(name, "jsonschema", json.dumps(schema(type(m))).encode())
            if key not in channels:
                channels[key] = w.register_channel(key, "json", schemas[name])
            data = encode(m) if key != "bogus" else b'{"tick": -1}'
            t_ns = 1_000_000_000 + int(m.t * 1e9)
            w.add_message(channels[key], log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        w.finish()


def synthetic_run(ns: str, ticks: int) -> list[tuple[str, Message]]:
    T = Topics(ns)
    msgs: list[tuple[str, Message]] = []
    for k in range(ticks):
        moved = [[x + 0.01 * k, y] for x, y in [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]]
        msgs += [(T.truth(), truth(k, moved)), (T.tracks(), tracks(k)), (T.status(), status(k))]
        msgs.append((T.cmd(0), Cmd(tick=k, t=k * 0.01, stamp_ns=1, seq=k, robot=0, u=[0.0, 0.0])))
        if k % 10 == 0:
            msgs.append((T.sheet(), sheet(k)))
    msgs.append((T.target(), target(ticks // 2)))
    msgs.append((T.events(), Event(tick=ticks - 1, t=(ticks - 1) * 0.01, stamp_ns=1, seq=0, kind="done",
                                   detail="t_max")))
    msgs.append(("bogus", msgs[0][1]))  # a message that does not decode: counted, skipped
    msgs.sort(key=lambda km: km[1].t)
    return msgs


def test_from_mcap_to_rrd(tmp_path):
    ticks = 200  # 2 s of sim time at dt 0.01
    rec, rrd = tmp_path / "rec.mcap", tmp_path / "y.rrd"
    scenario_toml = (ROOT / "deploy" / "scenarios" / "paper-s1.toml").read_text()
    write_mcap(rec, "t-mon-from", synthetic_run("t-mon-from", ticks), scenario_toml)
    proc = monitor("--from", str(rec), "--save", str(rrd))
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "event=done" in out and "bogus" in out, out
    got = verify(rrd)

    robots = got["/world/robots"]
    n_frames = len(robots["Points2D:positions"])
    assert 55 <= n_frames <= 65, n_frames  # ~30 Hz of sim time over 2 s, not one per tick
    assert robots["Points2D:radii"][0] == pytest.approx([0.175])  # paper-s1 d_r / 2 from the metadata
    assert robots["sim_time"][-1] == pytest.approx((ticks - 1) * 0.01 * 1e9, abs=1e3)
    np.testing.assert_allclose(robots["Points2D:positions"][-1][0], [-1.0 + 0.01 * (ticks - 1), -1.0], atol=1e-5)
    sc = load_scenario("paper-s1")
    P_T = target_configuration(sc.P_d, sc.s_d, sc.theta_d)
    target_rows = got["/world/target"]
    np.testing.assert_allclose(target_rows["LineStrips2D:strips"][0][0][:4], P_T.T, atol=1e-5)
    assert len(target_rows["LineStrips2D:strips"]) == 2  # the scenario's, then the target message's
    assert abs(len(got["/plots/errors"]["Scalars:scalars"]) - n_frames) <= 1  # status lands a message later
    assert len(got["/world/sheet"]["LineStrips2D:strips"]) == ticks // 10  # every sheet message is a change
    assert got["/events"]["TextLog:text"] == [["done: t_max"]]
    assert len(got["/world/cbf/active"]["LineStrips2D:strips"][0]) == 3


def test_register_adds_the_monitor_subcommand():
    p = argparse.ArgumentParser()
    register(p.add_subparsers(dest="command"))
    args = p.parse_args(["monitor", "--web", "9090", "--ns", "lab", "--from", "x.mcap", "--save", "a.rrd"])
    assert (args.web, args.ns, args.from_, args.save, args.spawn) == (9090, "lab", "x.mcap", "a.rrd", False)
    assert callable(args.func)


def test_bad_input_exits_2(tmp_path):
    proc = monitor("--from", str(tmp_path / "missing.mcap"), "--save", str(tmp_path / "z.rrd"))
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "no such file" in out, out


def test_live_monitor_during_a_run(tmp_path):
    ns = "t-mon-live"
    sc = scenario_variant(tmp_path, "paper-s1", t_max=3.0)
    rrd = tmp_path / "x.rrd"
    up = Up(str(sc), out=tmp_path / "run", ns=ns)
    mon = None
    try:
        port = up.port()
        endpoint = f"tcp/127.0.0.1:{port}"
        mon = monitor("--save", str(rrd), "--ns", ns, "--connect", endpoint, "--scenario", str(sc))
        t0 = time.monotonic()
        with Bus("t-mon-watch", ns, connect=[endpoint]) as bus:
            assert bus.watch_alive("monitor").wait_for(["monitor"], timeout=30), "no alive/monitor token"
        rc, summary = up.wait(timeout=180)
        assert summary["t_end"] == pytest.approx(3.0)
        mon.send_signal(signal.SIGINT)
        wall_s = time.monotonic() - t0
        out, _ = mon.communicate(timeout=30)
        assert mon.returncode == 0, out
        assert "event=stop" in out, out
    finally:
        up.close()
        if mon is not None and mon.poll() is None:
            mon.kill()
            mon.wait(timeout=10)
    assert mon is not None and not alive(mon.pid)
    # It joins a run already under way (the world does not wait for it): it sees the end.
    t = check_live_rrd(verify(rrd), t_end=3.0)
    assert len(t) <= 31 * wall_s + 5  # display rate (30 Hz wall), not the 100 Hz tick rate


def check_live_rrd(got: dict, t_end: float) -> np.ndarray:
    robots = got["/world/robots"]
    t = np.array(robots["sim_time"]) / 1e9
    assert t[-1] == pytest.approx(t_end, abs=0.05), t[-5:]  # saw the run to its end
    assert len(t) >= 5 and np.all(np.diff(t) > 0)
    assert robots["Points2D:radii"][0] == pytest.approx([0.175])
    assert len(robots["Points2D:positions"][-1]) == 4
    status_t = np.array(got["/plots/errors"]["sim_time"]) / 1e9
    assert status_t[-1] > t_end - 0.1
    assert len(got["/world/sheet"]["LineStrips2D:strips"][-1]) == 272  # 9x9 grid springs
    assert len(got["/world/virtual_agents"]["Points2D:positions"][-1]) == 16
    return t


def test_monitor_as_a_stack_service_sees_the_whole_run(tmp_path):
    """How `flexform up --monitor` will run it: a node of the stack, which the world waits for."""
    sc = scenario_variant(tmp_path, "paper-s1", t_max=2.0)
    rrd = tmp_path / "s.rrd"
    text = (ROOT / "deploy" / "stacks" / "default.toml").read_text().replace('scenario = "paper-s1"', f'scenario = "{sc}"')
    stack = tmp_path / "with-monitor.toml"
    stack.write_text(text + f'\n[[process]]\nname = "monitor"\nmodule = "tools.monitor"\n'
                            f'args = ["--save", "{rrd}"]\nrestart = "never"\n')
    rc, summary, up = run_up(str(stack), out=tmp_path / "run", ns="t-mon-stack", timeout=180)
    assert summary["t_end"] == pytest.approx(2.0)
    assert re.search(r"event=stopped service=monitor pid=\d+ code=0", up.log()), up.log()
    assert "event=stop frames=" in up.log("monitor"), up.log("monitor")
    got = verify(rrd)
    t = check_live_rrd(got, t_end=2.0)
    assert t[0] < 0.2, t[:5]  # there from the first ticks: robots still at the start formation
    np.testing.assert_allclose(got["/world/robots"]["Points2D:positions"][0], load_scenario(str(sc)).start.T,
                               atol=0.05)

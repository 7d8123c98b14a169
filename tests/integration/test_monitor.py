"""`flexform monitor` as a process: --from a recording and live on a running stack, into .rrd files."""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common.bus import Bus
from common.formation import target_configuration
from common.messages import Cmd, Event, Message, encode, schema
from common.scenario import load_scenario
from common.topics import Topics
from tests.unit.test_monitor_log import sheet, status, target, tracks, truth
from tools.monitor import register
from tools.monitor_log import rrd_contents

from .stack_util import ROOT, Up, alive, run_up, scenario_variant

pytestmark = pytest.mark.timeout(300)
RERUN = Path(sys.executable).with_name("rerun")
ENTITIES = ["/world/robots", "/world/formation", "/world/virtual_agents", "/world/sheet", "/world/target",
            "/world/obstacles/true", "/world/obstacles/tracked", "/world/obstacles/uncertainty",
            "/world/cbf/active", "/plots/errors", "/plots/e_g", "/plots/active", "/plots/timing",
            "/plots/min_h/agent_agent"]
WORLD_LAG_S = 0.75  # the synthetic recorder takes the world's messages this much later (as seen: up to 12 s)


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
    """A recording in the recorder's format: channel per key, JSON messages, JSON Schema per type,
    log time = receive time, the world's streams received WORLD_LAG_S late (a busy recorder)."""
    from mcap.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        if scenario_toml is not None:
            w.add_metadata("flexform", {"scenario": scenario_toml, "seed": "1"})
        schemas: dict[str, int] = {}
        channels: dict[str, int] = {}
        lag = {Topics(ns).truth(): WORLD_LAG_S, Topics(ns).sheet(): WORLD_LAG_S}
        msgs = sorted(msgs, key=lambda km: km[1].t + lag.get(km[0], 0.0))  # in log-time order
        for seq, (key, m) in enumerate(msgs):
            name = type(m).__name__
            if name not in schemas:
                schemas[name] = w.register_schema(name, "jsonschema", json.dumps(schema(type(m))).encode())
            if key not in channels:
                channels[key] = w.register_channel(key, "json", schemas[name])
            data = encode(m) if key != "bogus" else b'{"tick": -1}'
            t_ns = 1_000_000_000 + int(m.t * 1e9)
            w.add_message(channels[key], log_time=t_ns + int(lag.get(key, 0.0) * 1e9), data=data,
                          publish_time=t_ns, sequence=seq)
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


def sim_times(entity: dict) -> list[float]:
    return [t / 1e9 for t in entity["sim_time"]]


def blueprint_of(rrd: Path) -> dict[str, dict]:
    """The blueprint an .rrd carries: {entity path: {column: first value}} (what the viewer opens with)."""
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    out: dict[str, dict] = {}
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        rb = chunk.to_record_batch()
        for col in rb.schema.names:
            if ":" in col:
                out.setdefault(chunk.entity_path, {})[col] = rb.column(col).to_pylist()[0]
    return out


def test_from_mcap_to_rrd(tmp_path):
    ticks = 200  # 2 s of sim time at dt 0.01
    rec, rrd = tmp_path / "rec.mcap", tmp_path / "y.rrd"
    scenario_toml = (ROOT / "deploy" / "scenarios" / "paper-s1.toml").read_text()
    msgs = synthetic_run("t-mon-from", ticks)
    write_mcap(rec, "t-mon-from", msgs, scenario_toml)
    proc = monitor("--from", str(rec), "--save", str(rrd))
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "event=done" in out and "bogus" in out, out
    got = verify(rrd)

    # every truth and every sheet, each at its own sim time, though the recording has the
    # controller's messages WORLD_LAG_S ahead of them in log-time order
    robots = got["/world/robots"]
    truth_t = sorted(m.t for k, m in msgs if k.endswith("world/truth"))
    sheet_t = sorted(m.t for k, m in msgs if k.endswith("world/sheet"))
    assert len(robots["Points2D:positions"]) == len(truth_t) == ticks
    assert sorted(sim_times(robots)) == pytest.approx(truth_t)
    assert sorted(sim_times(got["/world/sheet"])) == pytest.approx(sheet_t) and len(sheet_t) == ticks // 10
    k = sim_times(robots).index(1.0)  # tick 100: the robots of that tick, at that tick
    np.testing.assert_allclose(robots["Points2D:positions"][k][0], [-1.0 + 0.01 * 100, -1.0], atol=1e-5)
    assert robots["Points2D:radii"][0] == pytest.approx([0.175])  # paper-s1 d_r / 2 from the metadata

    n_status = len(got["/plots/errors"]["Scalars:scalars"])
    assert 55 <= n_status <= 65, n_status  # status at 30 Hz of sim time over 2 s, not one per tick
    sc = load_scenario("paper-s1")
    P_T = target_configuration(sc.P_d, sc.s_d, sc.theta_d)
    target_rows = got["/world/target"]
    np.testing.assert_allclose(target_rows["LineStrips2D:strips"][0][0][:4], P_T.T, atol=1e-5)
    assert len(target_rows["LineStrips2D:strips"]) == 2  # the scenario's, then the target message's
    assert got["/events"]["TextLog:text"] == [["done: t_max"]]
    assert len(got["/world/cbf/active"]["LineStrips2D:strips"][0]) == 3
    np.testing.assert_allclose(got["/world/obstacles/d_min"]["Ellipses2D:half_sizes"][0], [[1.35, 1.35]] * 2)  # D_min

    # the view opens on sim_time and plays from its first time, which is 0
    assert min(min(sim_times(e)) for e in got.values() if e.get("sim_time")) == 0.0
    panel = blueprint_of(rrd)["/time_panel"]
    assert panel["TimePanelBlueprint:timeline"] == ["sim_time"]
    assert panel["TimePanelBlueprint:play_state"] == [2]  # Playing (1 paused, 3 following: at the end)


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


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_live_monitor_during_a_run(tmp_path):
    ns = "t-mon-live"
    sc = scenario_variant(tmp_path, "paper-s1", t_max=3.0)
    rrd = tmp_path / "x.rrd"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    # Started first, it connects once the stack listens; `--wait-for monitor` holds tick 0 until
    # it has heard the world (without it, under a busy core the monitor came up after the 3 s
    # run: an .rrd with status plots and no truth). Realtime: a lockstep stack's real-time
    # processes keep an ordinary process off the CPU for most of a run (a few frames in a 3 s
    # run), which is not what this test is about.
    mon = monitor("--save", str(rrd), "--ns", ns, "--connect", endpoint, "--scenario", str(sc))
    up = Up(str(sc), "--realtime", "--port", str(port), "--wait-for", "monitor", out=tmp_path / "run", ns=ns)
    try:
        with Bus("t-mon-watch", ns, connect=[endpoint]) as bus:
            assert bus.watch_alive("monitor").wait_for(["monitor"], timeout=60), "no alive/monitor token"
        t0 = time.monotonic()  # it draws nothing before its token
        rc, summary = up.wait(timeout=180)
        assert summary["t_end"] == pytest.approx(3.0)
        mon.send_signal(signal.SIGINT)
        wall_s = time.monotonic() - t0
        out, _ = mon.communicate(timeout=30)
        assert mon.returncode == 0, out
        assert "event=stop" in out, out
    finally:
        up.close()
        if mon.poll() is None:
            mon.kill()
            mon.wait(timeout=10)
    assert not alive(mon.pid)
    got = verify(rrd)
    t = check_live_rrd(got, t_end=3.0)  # it sees the run to its end
    assert len(t) <= 31 * wall_s + 5  # display rate (30 Hz wall), not the 100 Hz tick rate
    assert blueprint_of(rrd)["/time_panel"]["TimePanelBlueprint:play_state"] == [3]  # live: following


def check_live_rrd(got: dict, t_end: float) -> np.ndarray:
    robots = got["/world/robots"]
    t = np.array(robots["sim_time"]) / 1e9
    assert t[-1] == pytest.approx(t_end, abs=0.05), t[-5:]  # saw the run to its end
    # in order, each truth once; a few frames: in a lockstep run a live monitor at normal
    # priority gets little CPU (seen: 4 frames over a 2 s run in CI), the whole run is --from's
    assert len(t) >= 3 and np.all(np.diff(t) > 0)
    assert robots["Points2D:radii"][0] == pytest.approx([0.175])
    assert len(robots["Points2D:positions"][-1]) == 4
    status_t = np.array(got["/plots/errors"]["sim_time"]) / 1e9
    assert status_t[-1] > t_end - 0.1
    assert len(got["/world/sheet"]["LineStrips2D:strips"][-1]) == 272  # 9x9 grid springs
    assert len(got["/world/virtual_agents"]["Points2D:positions"][-1]) == 16
    return t


def test_monitor_as_a_stack_service_sees_the_whole_run(tmp_path):
    """How `flexform up --monitor` will run it: a node of the stack, which the world waits for.
    Then the run's recording through --from: its .rrd holds every truth and sheet recorded."""
    sc = scenario_variant(tmp_path, "paper-s1", t_max=2.0)
    rrd = tmp_path / "s.rrd"
    text = (ROOT / "deploy" / "stacks" / "default.toml").read_text().replace('scenario = "paper-s1"', f'scenario = "{sc}"')
    stack = tmp_path / "with-monitor.toml"
    stack.write_text(text + f'\n[[process]]\nname = "monitor"\nmodule = "tools.monitor"\n'
                            f'args = ["--save", "{rrd}"]\nrestart = "never"\n'
                            # like the recorder: below the chain, above what else runs (a normal-
                            # priority monitor gets ~5 % of the CPU in a lockstep run: seen in CI,
                            # its first frame at 0.28 s sim)
                            f'rt_priority = 1\n')
    rc, summary, up = run_up(str(stack), out=tmp_path / "run", ns="t-mon-stack", timeout=180)
    assert summary["t_end"] == pytest.approx(2.0)
    assert re.search(r"event=stopped service=monitor pid=\d+ code=0", up.log()), up.log()
    assert "event=stop frames=" in up.log("monitor"), up.log("monitor")
    got = verify(rrd)
    t = check_live_rrd(got, t_end=2.0)
    assert t[0] < 0.2, t[:5]  # there from the first ticks: robots still at the start formation,
    # as far as they can have moved from rest by then (|u| <= alpha per axis: alpha t^2 / 2)
    scene = load_scenario(str(sc))
    reach = 0.5 * float(np.max(scene.alpha)) * t[0] ** 2 + 1e-3
    np.testing.assert_allclose(got["/world/robots"]["Points2D:positions"][0], scene.start.T, atol=reach)

    from mcap.reader import make_reader

    recorded = {"world/truth": [], "world/sheet": []}
    with open(tmp_path / "run" / "recording.mcap", "rb") as f:
        for _, channel, m in make_reader(f).iter_messages():
            for key, times in recorded.items():
                if channel.topic.endswith(key):
                    times.append(json.loads(m.data)["t"])
    assert len(recorded["world/truth"]) >= 200 and recorded["world/sheet"], {k: len(v) for k, v in recorded.items()}
    from_rrd = tmp_path / "from.rrd"
    proc = monitor("--from", str(tmp_path / "run"), "--save", str(from_rrd))
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    got = verify(from_rrd)
    assert sorted(sim_times(got["/world/robots"])) == pytest.approx(sorted(recorded["world/truth"]))
    assert sorted(sim_times(got["/world/sheet"])) == pytest.approx(sorted(recorded["world/sheet"]))

"""Helpers for the stack tests: real `flexform up` processes over real Zenoh."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import tomllib
from pathlib import Path

import numpy as np

from common.braking import braking_distance
from common.bus import Bus
from common.messages import Actuation, Cmd, Truth

ROOT = Path(__file__).resolve().parents[2]


def scenario_variant(tmp_path: Path, base: str, **top) -> Path:
    """A copy of deploy/scenarios/<base>.toml with top-level fields replaced (e.g. t_max)."""
    text = (ROOT / "deploy" / "scenarios" / f"{base}.toml").read_text()
    for k, v in top.items():
        text, n = re.subn(rf"(?m)^{k}\s*=.*$", f"{k} = {v!r}".replace("'", '"'), text)
        assert n == 1, k
    tomllib.loads(text)
    path = tmp_path / f"{base}-{'-'.join(f'{k}{v}' for k, v in top.items())}.toml"
    path.write_text(text)
    return path


class Up:
    """`flexform up` in the background; every process it started is checked gone at close."""

    def __init__(self, *args: str, out: Path, ns: str):
        self.out, self.ns = out, ns
        self.proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "up", *args, "--out", str(out),
                                      "--ns", ns, "--quiet"], cwd=ROOT, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)

    def log(self, name: str = "supervisor") -> str:
        p = self.out / "logs" / f"{name}.log"
        return p.read_text() if p.exists() else ""

    def wait_log(self, pattern: str, timeout: float, name: str = "supervisor") -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = re.search(pattern, self.log(name))
            if m:
                return m
            if self.proc.poll() is not None:
                raise AssertionError(f"flexform up exited ({self.proc.returncode}) before {pattern!r}:\n"
                                     f"{self.proc.stdout.read()}\n{self.log()}")
            time.sleep(0.05)
        raise AssertionError(f"no {pattern!r} in {name}.log within {timeout} s:\n{self.log(name)}")

    def wait_sim_time(self, t: float, timeout: float = 120) -> float:
        """Until the world's stats file (rewritten each second) says sim time >= t; the time it
        said (AssertionError if the run made no such progress within timeout s)."""
        stats, seen = self.out / "stats" / "world.json", None
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                if (seen := json.loads(stats.read_text())["t"]) >= t:
                    return seen
            except (OSError, ValueError, KeyError):
                pass  # not written yet, or being replaced
            time.sleep(0.05)
        raise AssertionError(f"the run reached no t >= {t} s within {timeout} s (last seen {seen})")

    def port(self) -> int:
        return int(self.wait_log(r"port=(\d+)", 30).group(1))

    def pid(self, service: str) -> int:
        pids = re.findall(rf"service={re.escape(service)} pid=(\d+)", self.log())
        assert pids, service
        return int(pids[-1])

    def child_pids(self) -> list[int]:
        return sorted({int(p) for p in re.findall(r"event=(?:spawn|restart) service=\S+ pid=(\d+)", self.log())})

    def wait(self, timeout: float) -> tuple[int, dict]:
        try:
            out, _ = self.proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.close()
            raise
        self.output = out
        s = json.loads((self.out / "summary.json").read_text())
        return self.proc.returncode, s

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        for pid in self.child_pids():  # never leave a child behind, even on failure
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


def report_agreement(run_dir: Path) -> dict:
    """`flexform report --no-figures` on a run folder: its agreement.json (fields, disagree)."""
    out = run_dir / "report"
    r = subprocess.run([sys.executable, "-m", "tools.report", str(run_dir), "--out", str(out), "--no-figures"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode in (0, 1), r.stdout + r.stderr  # 1: it disagrees (said in agreement.json)
    return json.loads((out / "agreement.json").read_text())


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is gone for our purposes
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def run_up(*args: str, out: Path, ns: str, timeout: float = 240) -> tuple[int, dict, Up]:
    up = Up(*args, out=out, ns=ns)
    try:
        rc, s = up.wait(timeout)
    finally:
        up.close()
    return rc, s, up


class Observer:
    """Ground truth and actuation of a running stack, recorded per tick from a side Bus thread.

    ``P[tick]``: robot positions (N x 2) from world/truth; ``acting[tick]``: {robot: braking}
    for each robot/actuation that reached the world's key for that tick (a missing robot had
    no driver). Stop with ``close()``; ``stop_tick`` ends recording early.
    """

    def __init__(self, up: Up, n: int, stop_tick: int | None = None):
        self.cmds: dict[int, set[int]] = {}
        self.P: dict[int, object] = {}
        self.acting: dict[int, dict[int, bool]] = {}
        self.n, self.stop_tick = n, stop_tick
        self._bus = Bus("observer", up.ns, connect=[f"tcp/127.0.0.1:{up.port()}"], fault_layer=False)
        self._truth = self._bus.subscribe(self._bus.topics.truth(), Truth, n_robots=n)
        self._act = self._bus.subscribe(self._bus.topics.actuation(), Actuation, n_robots=n)
        self._cmd = self._bus.subscribe(self._bus.topics.cmd(), Cmd, n_robots=n)
        self._bus.announce()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._bus.stopping:
            for _, m in self._bus.recv(timeout=0.2):
                if isinstance(m, Truth):
                    self.P[m.tick] = np.array(m.robots)
                elif isinstance(m, Cmd):
                    self.cmds.setdefault(m.tick, set()).add(m.robot)
                else:
                    self.acting.setdefault(m.tick, {})[m.robot] = m.braking
            if self.stop_tick is not None and max(self.P, default=-1) >= self.stop_tick:
                break

    def close(self) -> None:
        self._bus.request_stop()
        self._thread.join(10)
        self._bus.close()


def braking_stretches(obs: Observer, robot: int, first: int, last: int) -> list[tuple[int, int]]:
    """Maximal [a, b] tick ranges in [first, last] in which robot had no fresh command:
    its driver was gone (no actuation) or its driver's watchdog was braking."""
    out, start = [], None
    for k in range(first, last + 1):
        without = obs.acting.get(k, {}).get(robot, True)  # missing = no driver = the world brakes
        if without and start is None:
            start = k
        elif not without and start is not None:
            out.append((start, k - 1))
            start = None
    if start is not None:
        out.append((start, last))
    return out


def check_braking(obs: Observer, robot: int, a: int, b: int, alpha: float, dt: float) -> dict:
    """Robot without fresh commands over ticks [a, b]: it must brake from tick a on and, if the
    stretch is long enough, come to rest within its braking distance. Returns the figures;
    AssertionError says what failed."""
    P = obs.P
    assert all(k in P for k in range(a - 1, b + 2)), f"observer missed ticks in {a - 1}..{b + 1}"
    vel = {k: (P[k + 1][robot] - P[k][robot]) / dt for k in range(a - 1, b + 1)}
    v0 = float(np.hypot(*vel[a - 1]))  # speed when the commands stopped
    allowed = float(braking_distance(vel[a - 1], alpha, norm=True)) + v0 * dt + 0.01
    t_stop = int(np.ceil(v0 / (alpha * dt))) + 2  # ticks a limit brake needs, plus the ZOH landing
    travelled, rest = 0.0, None
    for k in range(a, b + 1):
        travelled += float(np.hypot(*(P[k + 1][robot] - P[k][robot])))
        if rest is None and np.hypot(*vel[k]) < 1e-3:
            rest = k
            break
    figures = {"robot": robot, "ticks": (a, b), "v0": v0, "travelled": travelled, "allowed": allowed,
               "rest_tick": rest}
    assert travelled <= allowed, f"robot {robot} travelled {travelled:.3f} m > braking distance {allowed:.3f} m: {figures}"
    if b - a >= t_stop:
        assert rest is not None and rest - a <= t_stop, f"robot {robot} not at rest within {t_stop} ticks: {figures}"
    return figures


def kill_mid_run(up: Up, process: str, at_s: float = 5.0, n: int = 4) -> tuple[Observer, int, dict]:
    """kill -9 of ``process`` once the run's sim time passes at_s, watched by an Observer; waits
    for its restart and the run's end, then closes both. (observer, the newest tick it had seen
    at the kill, summary)."""
    obs = None
    try:
        obs = Observer(up, n=n)
        up.wait_log(r"event=ready service=controller", 60)
        up.wait_sim_time(at_s)
        k_kill = max(obs.P)
        os.kill(up.pid(process), signal.SIGKILL)
        up.wait_log(rf"event=restart service={re.escape(process)} pid=(\d+)", 30)
        _, s = up.wait(300)
    finally:
        if obs is not None:
            obs.close()
        up.close()
    return obs, k_kill, s

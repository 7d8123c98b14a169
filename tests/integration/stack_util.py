"""Helpers for the stack tests: real `flexform up` processes over real Zenoh."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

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

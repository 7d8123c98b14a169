"""What a recording says about its run: the "flexform" metadata record (scenario and stack
files, seed, mode, versions, git commit, host), written into every segment by the recorder."""

from __future__ import annotations

import importlib.metadata
import json
import os
import socket
import subprocess
import time
from pathlib import Path

from common.env import ENV_STACK_FILE
from common.scenario import resolve_scenario_path

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("flexform", "eclipse-zenoh", "cvxpy", "numpy", "pymunk", "mcap", "msgspec")


def package_versions() -> dict[str, str]:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def git_commit() -> str:
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=5)
        commit = r.stdout.strip()
        if r.returncode != 0 or not commit:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return commit + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _read_text(path: str | Path | None) -> str:
    try:
        return Path(path).read_text() if path else ""
    except OSError:
        return ""


def run_metadata(args, seed: int, segment: int, path: Path) -> dict[str, str]:
    """The "flexform" metadata record: everything needed to rerun or re-judge this run (args: the
    node's command line: scenario, realtime, ns)."""
    scenario_path = resolve_scenario_path(args.scenario)
    stack_path = os.environ.get(ENV_STACK_FILE, "")
    return {
        "scenario_path": str(scenario_path), "scenario_toml": _read_text(scenario_path),
        "stack_path": stack_path, "stack_toml": _read_text(stack_path),
        "seed": str(seed), "mode": "realtime" if args.realtime else "lockstep", "ns": args.ns,
        "versions": json.dumps(package_versions()), "git_commit": git_commit(),
        "segment": str(segment), "file": path.name, "host": socket.gethostname(),
        "pid": str(os.getpid()), "started_ns": str(time.time_ns()),
    }

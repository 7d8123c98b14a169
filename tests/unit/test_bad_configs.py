"""Broken scenario, stack and fault files (issue 5, acceptance 6), table-driven.

Each file is paper-s1 (or the default stack, or a good faults file) with one thing
broken. Through the real command line (`python -m tools.cli sim FILE`, `up FILE`,
`up paper-s1 --faults FILE`, all started at once): exit code 2, exactly one line
on stderr naming the file and the field, and no process of the attempted run left
behind (each `up` gets its own namespace, looked for in every process's cmdline).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCENARIO = (REPO / "deploy" / "scenarios" / "paper-s1.toml").read_text()
STACK = (REPO / "deploy" / "stacks" / "default.toml").read_text()
FAULTS = '[[fault]]\nkey = "robot/*/state"\ndrop = 0.1\ndelay = 3\n'


def edit(base: str, *pairs: tuple[str, str]) -> str:
    for old, new in pairs:
        assert old in base, old
        base = base.replace(old, new, 1)
    return base


# (name, file text or None for "no such file" / bytes for binary / "DIR" for a folder, field named)
SCENARIOS = [
    ("missing_dt", edit(SCENARIO, ("dt = 0.01", "")), "dt"),
    ("dt_wrong_type", edit(SCENARIO, ("dt = 0.01", 'dt = "fast"')), "dt"),
    ("n_mismatch_start_target", edit(SCENARIO, ("[1.5, 0.75], [-1.5, 0.75]]", "[1.5, 0.75]]")),
     "target.vertices"),
    ("negative_gain", edit(SCENARIO, ("k1H = 4.0", "k1H = -4.0")), "gains.k1H"),
    ("negative_alpha", edit(SCENARIO, ("alpha = 5.0", "alpha = -5.0")), "robots.alpha"),
    ("alpha_list_wrong_length", edit(SCENARIO, ("alpha = 5.0", "alpha = [5.0, 5.0]")), "robots.alpha"),
    ("dmin_ge_dmax", edit(SCENARIO, ("d_min_agent = 1.35", "d_min_agent = 5.0")), "cbf.d_min_agent"),
    ("dmin_below_diameter", edit(SCENARIO, ("d_min_agent = 1.35", "d_min_agent = 0.3")), "cbf.d_min_agent"),
    ("unknown_cbf_form", edit(SCENARIO, ('form = "sound"', 'form = "magic"')), "cbf.form"),
    ("negative_dmax", edit(SCENARIO, ("d_max = 5.0", "d_max = -5.0")), "cbf.d_max"),
    ("unknown_field", edit(SCENARIO, ("diameter = 0.35", "diameter = 0.35\ncolour = \"red\"")), "robots.colour"),
    ("missing_robots_table", edit(SCENARIO, ("[robots]", "[robotz]")), "robots"),
    ("negative_obstacle_radius", edit(SCENARIO, ("radius = 0.6", "radius = -0.6")), "obstacles[0].radius"),
    ("start_point_not_xy", edit(SCENARIO, ("[[-1.0, -1.0], [1.0, -1.0]", "[[-1.0], [1.0, -1.0]")),
     "robots.start[0]"),
    ("zero_t_max", edit(SCENARIO, ("t_max = 45.0", "t_max = 0.0")), "t_max"),
    ("actuation_noise_above_one", edit(SCENARIO, ("actuation = 0.0", "actuation = 1.5")), "noise.actuation"),
    ("not_toml", "dt = = 0.01\n", "(file)"),
    ("not_utf8", b"dt = 0.01\n\xff\xfe\n", "(file)"),
    ("unreadable_folder", "DIR", "(file)"),
    ("no_such_file", None, "(file)"),
]


def process_index(text: str, marker: str) -> int:
    """Index of the [[process]] table of the stack file holding marker."""
    return text[: text.index(marker)].count("[[process]]") - 1


STACKS = [
    ("unknown_restart_policy", 'restart = "never"', 'restart = "sometimes"', "restart"),
    ("process_without_module", 'module = "services.world"\n', "", "module"),
    ("duplicate_service", 'name = "tracker"', 'name = "world"', "name"),
    ("bad_count", 'count = "robots"', "count = 3", "count"),
    ("rt_priority_above_99", "rt_priority = 10", "rt_priority = 100", "rt_priority"),
    ("rt_priority_not_a_number", "rt_priority = 10", 'rt_priority = "high"', "rt_priority"),
    ("zero_robots_per_process", 'count = "robots"', 'count = "robots"\nrobots_per_process = 0', "robots_per_process"),
    ("robots_per_process_without_count", 'name = "tracker"', 'name = "tracker"\nrobots_per_process = 2',
     "robots_per_process"),
]
STACKS = [(name, edit(STACK, (old, new)), f"process[{process_index(STACK, old)}].{fld}")
          for name, old, new, fld in STACKS]
STACKS.append(("negative_readiness_timeout", edit(STACK, ("readiness_timeout = 60.0", "readiness_timeout = -1.0")),
               "readiness_timeout"))
STACKS.append(("negative_cpu_latency", edit(STACK, ("cpu_latency_us = 0", "cpu_latency_us = -5")), "cpu_latency_us"))
STACKS.append(("unknown_security", edit(STACK, ("cpu_latency_us = 0", 'cpu_latency_us = 0\nsecurity = "tls-ish"')),
               "security"))
STACKS.append(("mtls_without_keys", edit(STACK, ("cpu_latency_us = 0", 'cpu_latency_us = 0\nsecurity = "mtls"')),
               "keys"))
STACKS.append(("cpu_latency_as_text", edit(STACK, ("cpu_latency_us = 0", 'cpu_latency_us = "low"')),
               "cpu_latency_us"))
FAULT_FILES = [
    ("drop_above_one", edit(FAULTS, ("drop = 0.1", "drop = 1.5")), "fault[0].drop"),
    ("negative_delay", edit(FAULTS, ("delay = 3", "delay = -3")), "fault[0].delay"),
    ("unknown_fault_field", edit(FAULTS, ("delay = 3", "latency = 3")), "fault[0].latency"),
    ("ground_truth_key", edit(FAULTS, ('"robot/*/state"', '"world/truth"')), "fault[0].key"),
    ("window_backwards", FAULTS + "from_tick = 50\nto_tick = 20\n", "fault[0].to_tick"),
    ("faults_not_toml", "[[fault]\n", "(file)"),
    ("no_such_faults_file", None, "--faults"),
]


def write(tmp_path: Path, name: str, text) -> Path:
    path = tmp_path / f"{name}.toml"
    if text == "DIR":
        path.mkdir()
    elif isinstance(text, bytes):
        path.write_bytes(text)
    elif text is not None:
        path.write_text(text)
    return path


def cases(tmp_path: Path):
    """(label, argv, path that must be named, field, ns or None)."""
    out = []
    for name, text, field in SCENARIOS:
        path = write(tmp_path, name, text)
        out.append((f"sim:{name}", ["sim", str(path), "--out", str(tmp_path / f"sim-{name}")], path, field, None))
        ns = f"t-bad-{uuid.uuid4().hex[:8]}"
        out.append((f"up:{name}", ["up", str(path), "--ns", ns, "--out", str(tmp_path / f"up-{name}")],
                    path, field, ns))
    for name, text, field in STACKS:
        path = write(tmp_path, name, text)
        ns = f"t-bad-{uuid.uuid4().hex[:8]}"
        out.append((f"stack:{name}", ["up", str(path), "--ns", ns, "--out", str(tmp_path / f"up-{name}")],
                    path, field, ns))
    for name, text, field in FAULT_FILES:
        path = write(tmp_path, name, text)
        ns = f"t-bad-{uuid.uuid4().hex[:8]}"
        out.append((f"faults:{name}", ["up", "paper-s1", "--faults", str(path), "--ns", ns,
                                       "--out", str(tmp_path / f"up-{name}")], path, field, ns))
    ns = f"t-bad-{uuid.uuid4().hex[:8]}"
    out.append(("up:wait_for_bad_name", ["up", "paper-s1", "--wait-for", "monitor,bad name", "--ns", ns,
                                         "--out", str(tmp_path / "up-wait-for")],
                REPO / "deploy" / "stacks" / "default.toml", "--wait-for", ns))
    ns = f"t-bad-{uuid.uuid4().hex[:8]}"
    out.append(("up:keys_folder_without_keys", ["up", "paper-s1", "--keys", str(tmp_path / "no-keys"), "--ns", ns,
                                                "--out", str(tmp_path / "up-no-keys")],
                REPO / "deploy" / "stacks" / "default.toml", "keys", ns))
    # up --join: another host's share of a run (the run's own options come from its stack.json)
    run_info = {"ns": "t-bad-join", "connect": "tcp/127.0.0.1:1", "seed": 1, "mode": "lockstep",
                "scenario": "paper-s1", "security": "usrpwd"}
    for name, info, extra in [("join_an_open_run", {"security": "none"}, ["--only", "world,driver"]),
                              ("join_without_only", {}, []),
                              ("join_with_own_ns", {}, ["--only", "world", "--ns", "mine"]),
                              ("join_another_scenario", {"scenario": "paper-s2"}, ["--only", "world"]),
                              ("join_not_a_run", ["a list"], ["--only", "world"]),
                              ("join_without_credentials", None, ["--only", "world"])]:
        run = tmp_path / name
        run.mkdir()
        (run / "stack.json").write_text(json.dumps(info if isinstance(info, list) else {**run_info, **(info or {})}))
        if info is not None:  # a usrpwd run has its credentials file (the last case: none)
            (run / "credentials").write_text("world:pw\n")
            (run / "credentials").chmod(0o600)
        out.append((f"up:{name}", ["up", "paper-s1", "--join", str(run), *extra], run / "stack.json", "--join", None))
    return out


def processes_with(ns: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit() and int(d.name) != os.getpid():
            try:
                if ns.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                continue
    return pids


def test_at_least_fifteen_broken_files():
    assert len(SCENARIOS) + len(STACKS) + len(FAULT_FILES) >= 15


def check(label: str, rc: int, err: str, path: Path, field: str, ns: str | None) -> list[str]:
    lines = err.strip().splitlines()
    out = []
    if rc != 2 or len(lines) != 1 or str(path) not in lines[0] or f": {field}: " not in lines[0]:
        out.append(f"{label}: rc={rc} stderr={err!r} (want {path} and {field})")
    if ns is not None and (left := processes_with(ns)):
        out.append(f"{label}: processes left running {left}")
    return out


@pytest.mark.timeout(180)
def test_every_broken_file_is_one_line_naming_file_and_field_and_exit_2(tmp_path, capsys, monkeypatch):
    """Every case through the CLI's entry point (tools.cli.main, in this process: one Python
    start-up for all of them instead of one each, which cost a minute of the test suite)."""
    from tools.cli import main

    for k in [k for k in os.environ if k.startswith("FLEXFORM_")]:
        monkeypatch.delenv(k)
    capsys.readouterr()
    failures = []
    for label, argv, path, field, ns in cases(tmp_path):
        try:
            rc = main(argv)
        except SystemExit as e:  # argparse
            rc = e.code
        failures += check(label, rc, capsys.readouterr().err, path, field, ns)
    assert not failures, "\n".join(failures)


@pytest.mark.timeout(180)
def test_broken_files_through_the_real_command_line(tmp_path):
    """One case of each kind (sim, up, a stack, a fault file) as people type it: `python -m
    tools.cli ...`, all started at once."""
    todo = [c for c in cases(tmp_path) if c[0] in ("sim:dt_wrong_type", "up:negative_alpha", "up:not_toml",
                                                    "stack:bad_count", "faults:drop_above_one")]
    assert len(todo) == 5
    env = {k: v for k, v in os.environ.items() if not k.startswith("FLEXFORM_")}
    procs = [(c, subprocess.Popen([sys.executable, "-m", "tools.cli", *c[1]], cwd=REPO, env=env, text=True,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE)) for c in todo]
    failures = []
    for (label, _argv, path, field, ns), proc in procs:
        try:
            _out, err = proc.communicate(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            failures.append(f"{label}: still running after 120 s (a run started?)")
            continue
        failures += check(label, proc.returncode, err, path, field, ns)
    assert not failures, "\n".join(failures)

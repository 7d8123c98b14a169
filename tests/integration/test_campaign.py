"""`flexform campaign` on real Dask: a local cluster, and a `dask scheduler` + `dask worker`
started here on loopback, give the same records; Ctrl-C leaves a consistent file that
--resume completes to the same records; bad input is one line and exit 2, fast."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tools.campaign import read_results, task_key
from tools.campaign_core import without_wall
from tools.replay import free_port

BIN = Path(sys.executable).parent
ARGS = ["--scenes", "2", "--seed", "11", "--forms", "sound,none", "--quiet"]


def campaign(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tools.cli", "campaign", *args], capture_output=True,
                          text=True, timeout=timeout)


def records(out: Path) -> dict:
    return {task_key(r): without_wall(r) for r in read_results(out / "results.jsonl")}


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("campaign") / "local"
    p = campaign(*ARGS, "--workers", "2", "--out", str(out))
    assert p.returncode in (0, 1), p.stderr  # 1: some sound run failed (a finding, not an error)
    return out


@pytest.fixture
def dask_cluster():
    """`dask scheduler` and one `dask worker` process on loopback, stopped by their PIDs."""
    port = free_port()
    addr = f"tcp://127.0.0.1:{port}"
    procs = [subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                               "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True)]
    procs.append(subprocess.Popen([str(BIN / "dask"), "worker", addr, "--nworkers", "2", "--nthreads", "1",
                                   "--no-dashboard"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                  start_new_session=True))
    try:
        yield addr
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)


def test_a_local_campaign_writes_scenes_records_report_and_figure(local_run):
    recs = read_results(local_run / "results.jsonl")
    assert sorted((r["scene"], r["form"]) for r in recs) == [(k, f) for k in range(2) for f in ("none", "sound")]
    for k in range(2):
        assert (local_run / "scenes" / f"{k:04d}.toml").is_file()
    report = (local_run / "report.md").read_text()
    assert "| sound | 2 |" in report and "| none | 2 |" in report
    assert (local_run / "success.png").stat().st_size > 10_000
    assert all(r["class"] != "error" for r in recs), [r.get("error") for r in recs]


def test_a_dask_scheduler_and_workers_give_the_same_records(local_run, dask_cluster, tmp_path):
    out = tmp_path / "remote"
    p = campaign(*ARGS, "--scheduler", dask_cluster, "--out", str(out))
    assert p.returncode in (0, 1), p.stderr
    assert records(out) == records(local_run)


def test_ctrl_c_leaves_a_consistent_file_and_resume_completes_it(local_run, tmp_path):
    out = tmp_path / "interrupted"
    proc = subprocess.Popen([sys.executable, "-m", "tools.cli", "campaign", *ARGS, "--workers", "1",
                             "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    results = out / "results.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not results.exists() or results.read_text().count("\n") < 1):
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "--resume" in err
    partial = records(out)
    assert 1 <= len(partial) < 4
    assert all(partial[k] == v for k, v in records(local_run).items() if k in partial)
    p = campaign(*ARGS, "--workers", "2", "--out", str(out))
    assert p.returncode == 2 and "--resume" in p.stderr  # nothing is overwritten without --resume
    p = campaign(*ARGS, "--workers", "2", "--out", str(out), "--resume")
    assert p.returncode in (0, 1), p.stderr
    assert records(out) == records(local_run)
    assert len(read_results(results)) == 4  # nothing run twice


@pytest.mark.parametrize("args, says", [
    (["--scenes", "0"], "--scenes: expected at least 1 scene"),
    (["--seed", "-3"], "--seed: expected a seed >= 0"),
    (["--forms", "sound,bogus"], "--forms: unknown form 'bogus'"),
    (["--workers", "0"], "--workers: expected at least 1 worker"),
    (["--sample", "3"], "--sample: only with --through stack"),
])
def test_bad_arguments_are_one_line_and_exit_2(args, says, tmp_path):
    p = campaign(*args, "--out", str(tmp_path / "c"), timeout=30)
    assert p.returncode == 2
    assert says in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr
    assert not (tmp_path / "c").exists()


def test_an_unreachable_scheduler_is_one_line_and_exit_2_within_10_s(tmp_path):
    t0 = time.monotonic()
    p = campaign("--scenes", "2", "--scheduler", f"tcp://127.0.0.1:{free_port()}", "--out", str(tmp_path / "c"),
                 timeout=30)
    assert time.monotonic() - t0 < 10
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "no Dask scheduler answers" in lines[0], p.stderr

"""`flexform sim` on the paper's scenarios: the acceptance runs of the core issue."""

import json
import subprocess
import sys

import pytest

from tools.cli import main


def sim(tmp_path, *args):
    out = tmp_path / "run"
    rc = main(["sim", *args, "--out", str(out), "--quiet"])
    return rc, json.loads((out / "summary.json").read_text())


def test_no_cbf_reaches_but_obstacle_enters_the_formation(tmp_path):
    rc, s = sim(tmp_path, "paper-s1", "--no-cbf")
    assert s["reached"]
    assert s["contacts"]["object_obstacle"] > 0  # as in the paper's Fig. 2 left
    assert rc == 1  # reached, but not safe: exit 0 means reached, no violation, no contact


@pytest.mark.parametrize("scenario", ["paper-s1", "paper-s2"])
@pytest.mark.parametrize("backend", ["cvxpy-param", "daqp"])
def test_sound_form_safe_and_reached(tmp_path, scenario, backend):
    rc, s = sim(tmp_path, scenario, "--backend", backend)
    assert s["form"] == "sound" and s["backend"] == backend and s["mode"] == "sim"
    assert s["reached"] and s["t_reached"] < s["t_max"]
    assert not any(s["violations"].values()), s["violations"]
    assert not any(s["contacts"].values()), s["contacts"]
    assert s["controller"]["infeasible"] <= 0.01 * s["controller"]["ticks"]
    assert rc == 0


@pytest.mark.parametrize("scenario", ["paper-s1", "paper-s2"])
def test_paper_form_runs_to_the_end(tmp_path, scenario):
    rc, s = sim(tmp_path, scenario, "--form", "paper", "--backend", "daqp")
    assert s["form"] == "paper"
    assert s["controller"]["ticks"] == round(s["t_max"] / s["dt"]) + 1
    assert rc in (0, 1)


def test_trajectory_file(tmp_path):
    import numpy as np

    main(["sim", "paper-s2", "--backend", "daqp", "--out", str(tmp_path), "--quiet", "--seed", "5"])
    tr = np.load(tmp_path / "trajectory.npz")
    n = len(tr["t"])
    assert tr["P"].shape == (n, 2, 5) and tr["U"].shape == (n, 2, 5) and tr["U_f"].shape == (n, 2, 5)
    assert np.all(np.abs(tr["U"]) <= 5.0 + 1e-9)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["seed"] == 5 and s["schema_version"] == 1


def test_same_seed_same_run_different_seed_differs(tmp_path):
    _, a = sim(tmp_path / "a", "paper-s2", "--backend", "daqp", "--seed", "3")
    _, b = sim(tmp_path / "b", "paper-s2", "--backend", "daqp", "--seed", "3")
    _, c = sim(tmp_path / "c", "paper-s2", "--backend", "daqp", "--seed", "4")
    strip = lambda s: {k: v for k, v in s.items() if k not in ("wall_s", "controller")}  # noqa: E731
    assert strip(a) == strip(b)
    assert strip(a)["min_dist"] != strip(c)["min_dist"]


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "tools.cli", *args], capture_output=True, text=True, timeout=60)


def test_help():
    r = run_cli("sim", "--help")
    assert r.returncode == 0 and "--backend" in r.stdout and "--no-cbf" in r.stdout


@pytest.mark.parametrize("args, needle", [
    (["sim", "no-such-scenario"], "no such scenario file"),
    (["sim", "paper-s1", "--backend", "gurobi"], "--backend"),
    (["sim", "paper-s1", "--form", "nice"], "--form"),
    (["sim", "paper-s1", "--seed", "x"], "--seed"),
])
def test_bad_arguments_one_line_exit_2(args, needle):
    r = run_cli(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], r.stderr


def test_broken_field_one_line_exit_2(tmp_path):
    src = (tmp_path / "bad.toml")
    text = open("deploy/scenarios/paper-s1.toml").read().replace("d_max = 5.0", 'd_max = "far"')
    src.write_text(text)
    r = run_cli("sim", str(src))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "bad.toml" in lines[0] and "cbf.d_max" in lines[0], r.stderr

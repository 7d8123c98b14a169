"""Campaign bookkeeping without Dask: classes, the Wilson interval, the results file, the
report, and that a scene file replays to its campaign record."""

import json
import subprocess
import sys

import numpy as np
import pytest

from common.scene_gen import scene
from tools.campaign import Results, read_results
from tools.campaign_core import classify, record, run_task, stuck, without_wall
from tools.campaign_report import report_text, wilson


def _summary(**kw):
    s = {"reached": True, "target_feasible": True,
         "violations": {"agent_agent": 0, "agent_obstacle": 0, "virtual_obstacle": 0, "overstretch": 0},
         "contacts": {"agent_agent": 0, "agent_obstacle": 0, "object_obstacle": 0}}
    s.update(kw)
    return s


def _traj(gamma, active, dt=0.1):
    t = np.arange(len(gamma)) * dt
    return {"t": t, "gamma": np.asarray(gamma, float), "e_g": np.ones((len(t), 2)),
            "obstacle_active": np.asarray(active, bool)}


def test_classes_worst_first():
    v = {"agent_agent": 3, "agent_obstacle": 0, "virtual_obstacle": 0, "overstretch": 0}
    c = {"agent_agent": 0, "agent_obstacle": 2, "object_obstacle": 0}
    assert classify(_summary(), None) == "ok"
    assert classify(_summary(violations=v), None) == "bound broken"
    assert classify(_summary(violations=v, contacts=c), None) == "collision"
    assert classify(_summary(reached=False, target_feasible=False), None) == "unreachable"
    assert classify(_summary(reached=False), None) == "timeout"


def test_stuck_means_no_progress_against_active_obstacle_rows():
    n = 600  # 60 s at 0.1 s
    flat = np.r_[np.linspace(1.0, 0.3, 300), np.full(300, 0.3)]
    falling = np.linspace(1.0, 0.01, n)
    assert stuck(_traj(flat, np.ones(n)))
    assert not stuck(_traj(flat, np.zeros(n)))  # nothing in the way: a timeout, not a stall
    # e_g flat too in _traj: progress on gamma alone is not enough ("gamma or |e_g| stopped")
    assert stuck(_traj(falling, np.ones(n)))
    tr = _traj(falling, np.ones(n))
    tr["e_g"] = np.linspace(5, 0.1, n)[:, None] * np.ones((1, 2))
    assert not stuck(tr)
    assert classify(_summary(reached=False), _traj(flat, np.ones(n))) == "stuck"


def test_wilson_interval():
    lo, hi = wilson(95, 100)
    assert lo == pytest.approx(0.8882, abs=1e-4) and hi == pytest.approx(0.9785, abs=1e-4)
    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0
    lo, hi = wilson(500, 500)
    assert hi == 1.0 and lo == pytest.approx(0.99239, abs=1e-4)  # 0 failures in 500: >= 99.2 %
    assert wilson(0, 0) == (0.0, 1.0)


def test_the_results_file_drops_a_torn_line(tmp_path):
    p = tmp_path / "results.jsonl"
    res = Results(p)
    res.add({"scene": 0, "form": "sound", "through": "sim"})
    res.add({"scene": 1, "form": "sound", "through": "sim"})
    res.close()
    whole = p.read_bytes()
    p.write_bytes(whole + b'{"scene": 2, "form": "so')  # killed mid-write
    recs = read_results(p)
    assert [r["scene"] for r in recs] == [0, 1]
    assert p.read_bytes() == whole  # the torn tail is cut, the rest kept
    p.write_bytes(whole + b'{"scene": 2, "form": "sound", "through": "sim"}')  # no newline: torn too
    assert len(read_results(p)) == 2
    with p.open("a") as f:  # a run that raised: dropped on reopening, so --resume runs it again
        f.write(json.dumps({"scene": 3, "form": "paper", "through": "sim", "class": "error"}) + "\n")
    again = Results(p)
    again.close()
    assert (3, "paper", "sim") not in again.done and len(read_results(p)) == 2


def _rec(scene_k, form, cls, n=4, obstacles=2, t=20.0):
    s = _summary(reached=cls in ("ok", "bound broken"), t_reached=t, min_dist={"agent_agent": 1.5},
                 max_pair_dist=4.0, controller={"infeasible": 0, "fallbacks": 0, "brakes": 0, "ticks": 100},
                 backend="daqp", wall_s=1.0)
    if cls == "bound broken":
        s["violations"] = {**s["violations"], "overstretch": 5}
    meta = {"scene": scene_k, "name": f"s{scene_k}", "n_robots": n, "n_obstacles": obstacles, "n_moving": 0,
            "dt": 0.01, "noise": 0.0, "distance": 10.0}
    return record(meta, form, "sim", s, cls)


def test_the_report_counts_what_the_records_say():
    recs = [_rec(k, "sound", "ok") for k in range(9)] + [_rec(9, "sound", "bound broken")]
    recs += [_rec(k, "none", "ok", t=10.0) for k in range(10)]
    text = report_text(recs)
    assert "| sound | 10 | 90.0 % [59.6, 98.2] |" in text
    assert "| none | 10 | 100.0 % [72.2, 100.0] |" in text
    assert "2.00 (10)" in text  # t_reached 20 s against 10 s without CBF (reached, broken or not)
    assert "| 9 | 4 | 2 (0) | 0.01 | bound broken | overstretch 5 ticks" in text
    assert "--form sound --backend daqp --hold 1" in text


def test_a_scene_file_replays_to_its_campaign_record(tmp_path):
    """`flexform sim DIR/scenes/<k>.toml --form F --backend B --hold 1` gives the summary the
    campaign recorded (the README's replay command)."""
    s = next(scene(1, k) for k in range(50) if scene(1, k).dt == 0.03)
    meta = {"scene": s.index, "name": s.name, "n_robots": s.n_robots, "n_obstacles": s.n_obstacles,
            "n_moving": s.n_moving, "dt": s.dt, "noise": s.noise, "distance": s.distance}
    rec = run_task(meta, s.text, "sound", "daqp")
    path = tmp_path / "scene.toml"
    path.write_text(s.text)
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "tools.cli", "sim", str(path), "--form", "sound", "--backend", "daqp",
                        "--hold", "1", "--quiet", "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert p.returncode in (0, 1), p.stderr
    again = record(meta, "sound", "sim", json.loads((out / "summary.json").read_text()), rec["class"])
    assert without_wall(again) == without_wall(rec)

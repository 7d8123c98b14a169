"""The scenes of issue 12 (deploy/scenarios/), through `flexform sim` with both QP backends and
through the stack in lockstep: safe on any formation and target, not just the paper's two.

Safe = 0 violations and 0 contacts of any kind; in the stack the contacts are the world's
ground truth over every sheet particle, spring and triangle. Reachable scenes end reached
(exit 0); the unreachable one stops short safely, exits 1 and says why.
"""

import json

import pytest

from tools.cli import main

from .stack_util import run_up, scenario_variant

REACHABLE = {"hexagon-gap": True, "octagon-4": True, "turn-scale": True, "held-rectangle": True,
             "unreachable": False}


def check(s: dict, scene: str, rc: int) -> None:
    assert not any(s["violations"].values()), (scene, s["violations"], s["min_dist"])
    assert not any(s["contacts"].values()), (scene, s["contacts"], s["min_dist"])
    if REACHABLE[scene]:
        assert s["reached"] and s["target_feasible"] and rc == 0, (scene, s["final"], rc)
    else:
        assert not s["reached"] and rc == 1
        assert not s["target_feasible"] and "d_max" in s["target_problems"][0]


# Every scene through DAQP; through CVXPY only the quick one: on the same states the two agree
# to 5e-8 m/s^2 and their closed-loop runs to 1.3e-5 m (tests/unit/test_qp_backends.py,
# docs/reproduction.md "Backend agreement"), and the CVXPY runs cost ~90 s of make test. The
# whole matrix, both backends: docs/reproduction.md "The scenes of issue 12".
SIM_RUNS = [(scene, "daqp") for scene in REACHABLE] + [("unreachable", "cvxpy")]


@pytest.mark.parametrize("scene,backend", SIM_RUNS)
def test_scene_through_sim(tmp_path, capsys, scene, backend):
    out = tmp_path / "run"
    rc = main(["sim", scene, "--backend", backend, "--out", str(out), "--quiet"])
    s = json.loads((out / "summary.json").read_text())
    check(s, scene, rc)
    if not REACHABLE[scene]:  # the table and the warning say why
        cap = capsys.readouterr()
        assert "not reached: target needs robots" in cap.out
        assert "warning:" in cap.err and "unreachable.toml: target needs robots 0 and 2" in cap.err


# Through the stack: the meshed polygon (hexagon-gap), the outline (held-rectangle) and the
# stop short (unreachable); octagon-4 and turn-scale pass the stack too (docs/reproduction.md)
# but cost ~45 s more of make test for what the sim tests already check. The two at dt = 0.01
# run at 0.03 here: the same scene in a third of the ticks (the sim tests run them as they are).
STACK_RUNS = {"hexagon-gap": 0.03, "held-rectangle": 0.03, "unreachable": None}


@pytest.mark.parametrize("scene", STACK_RUNS)
def test_scene_through_the_stack(tmp_path, scene):
    dt = STACK_RUNS[scene]
    path = scene if dt is None else str(scenario_variant(tmp_path, scene, dt=dt))
    rc, s, _ = run_up(path, "--no-record", out=tmp_path / "run", ns=f"t-scene-{scene}", timeout=300)
    assert s["mode"] == "lockstep" and s["failed_service"] is None
    check(s, scene, rc)

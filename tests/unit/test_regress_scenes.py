"""Every scene a campaign once failed (tests/scenes/regress/, each file says what it showed
and what fixed it) runs in `flexform sim`'s setting with the sound form, ended as the
campaign ends a run, and must give the class its `# expect:` line names."""

import re
from pathlib import Path

import pytest

from common.scenario import load_scenario
from tools.campaign_core import HOLD_S, classify
from tools.sim import run_sim

REGRESS = Path(__file__).resolve().parent.parent / "scenes" / "regress"
SCENES = sorted(REGRESS.glob("*.toml"))


def test_there_are_regression_scenes():
    assert len(SCENES) >= 5


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_a_scene_that_once_failed_now_gives_its_expected_class(path):
    expect = re.search(r"^# expect: (\S+)$", path.read_text(), re.M)
    assert expect, f"{path.name}: no '# expect: <class>' line"
    res = run_sim(load_scenario(path), backend="daqp", form="sound", hold_s=HOLD_S)
    s = res.summary
    got = classify(s, res.trajectory)
    assert got == expect.group(1), (path.name, got, s["violations"], s["contacts"], s["max_pair_dist"])
    assert s["controller"]["infeasible"] == 0

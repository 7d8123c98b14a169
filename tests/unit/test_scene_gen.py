"""The campaign's scene generator (common/scene_gen.py): every scene is a valid scenario
whose start passes the start checks with margin and whose target its bounds allow; the
distribution is the documented one; the same seed gives the same scenes."""

import math
import tomllib

import numpy as np
import pytest

from common.metrics import polygon_distance
from common.scenario import parse_scenario
from common.scene_check import start_problems, target_positions, target_problems
from common.scene_gen import DISTRIBUTION as D
from common.scene_gen import scene, scene_data, toml_dumps


def _pairs(P):
    I, J = np.triu_indices(P.shape[1], 1)
    return np.hypot(*(P[:, I] - P[:, J]))


@pytest.mark.parametrize("seed", [1, 7])
def test_every_scene_passes_the_checks_and_the_distribution(seed):
    for k in range(40):
        s = scene(seed, k)
        sc = s.scenario()
        assert start_problems(sc) == [] and target_problems(sc) == [], s.name
        c = sc.cbf
        d0 = _pairs(sc.start)
        assert d0.min() >= c.d_min_agent + D["start_margin"] - 2e-4, s.name  # 4-decimal rounding
        assert d0.max() <= c.d_max - D["start_margin"] + 2e-4, s.name
        assert D["n_robots"][0] <= sc.n <= D["n_robots"][1]
        assert D["scale"][0] <= sc.s_d <= D["scale"][1]
        assert D["d_min_agent"][0] <= c.d_min_agent <= D["d_min_agent"][1]
        assert D["d_max"][0] <= c.d_max <= D["d_max"][1]
        assert -math.pi <= sc.theta_d <= math.pi
        assert D["distance"][0] - 1e-3 <= s.distance <= D["distance"][1] + 1e-3
        assert len(sc.obstacles) <= D["obstacles"][1]
        assert sc.dt in D["dt"] and D["noise"][0] <= sc.noise <= D["noise"][1]
        target = target_positions(sc)
        for o in sc.obstacles:
            need = max(c.d_min_obstacle, o.radius + sc.d_r / 2)
            assert np.hypot(*o.velocity) <= D["speed"][1] + 1e-3
            assert polygon_distance(sc.start, o.state(0.0)[0]) >= need, s.name  # clear of the start
            for t in np.linspace(0, sc.t_max, 61):  # and of the target, all run long
                assert polygon_distance(target, o.state(t)[0]) >= need - 1e-3, (s.name, t)


def test_the_same_seed_gives_the_same_scenes_whatever_the_count():
    a = [scene(3, k).text for k in range(10)]
    b = [scene(3, k).text for k in range(10)]
    assert a == b
    assert scene(3, 7).text == scene(3, 7).text  # scene k alone, without 0..6 first
    assert scene(4, 0).text != a[0]
    assert len(set(a)) == 10


def test_a_good_share_of_obstacles_sits_across_the_path():
    """docs/campaign.md: about DISTRIBUTION["on_path"] of the obstacles are placed across
    the straight start -> target path (within path_offset of it)."""
    near, total = 0, 0
    for k in range(60):
        sc = scene(1, k).scenario()
        g0, g1 = sc.start.mean(axis=1), sc.g_d
        for o in sc.obstacles:
            total += 1
            near += polygon_distance(np.stack([g0, g1, g1 + 1e-6], axis=1), o.state(0.0)[0]) <= D["path_offset"][1] + 1e-6
    assert total > 100
    assert 0.5 <= near / total <= 0.9


def test_the_toml_text_round_trips():
    data = scene_data(1, 5)
    text = toml_dumps(data)
    assert tomllib.loads(text) == data
    sc = parse_scenario(tomllib.loads(text), "<t>", "t")
    assert sc.n == len(data["robots"]["start"])
    with pytest.raises(ValueError):
        toml_dumps({"x": float("nan")})

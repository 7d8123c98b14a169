"""The bench's random scenes are valid scenarios (the robots' polygon is simple, as the sheet
needs): `flexform bench controller` once stopped on them when that check came in."""

import pytest

from common.scenario import parse_scenario
from tools.bench import random_scenario


@pytest.mark.parametrize("n", [4, 5, 10, 20, 50])
def test_random_bench_scenes_parse(n):
    sc = parse_scenario(random_scenario(n, seed=n, t_max=0.5), f"<random n={n}>")
    assert sc.n == n

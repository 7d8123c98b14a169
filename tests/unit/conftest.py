import copy

import pytest

from common.scenario import parse_scenario

BASE = {
    "name": "unit",
    "dt": 0.01,
    "t_max": 10.0,
    "robots": {"start": [[0.0, 0.0], [3.0, 0.0], [1.5, 2.5]], "alpha": 5.0, "diameter": 0.35},
    "target": {"vertices": [[0.0, 0.0], [3.0, 0.0], [1.5, 2.5]], "centroid": [1.5, 0.8333333333]},
    "cbf": {"d_min_agent": 1.35, "d_min_obstacle": 1.35, "d_max": 5.0, "virtual_agents": 6},
}


def make_scenario(**over):
    """A small valid scenario; keyword args replace top-level tables/fields (dicts merge)."""
    data = copy.deepcopy(BASE)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(data.get(k), dict):
            data[k].update(v)
        else:
            data[k] = v
    return parse_scenario(data, "<test>")


@pytest.fixture
def scenario_factory():
    return make_scenario


@pytest.fixture
def almost_solved(monkeypatch):
    """cvxpy-param's Clarabel answers "almost solved" (a wrong x) wherever it solved: what it
    does with such an answer is then what a test sees."""
    from services.controller import qp_param

    real = qp_param._Solver.solve

    def almost(self):
        status, x = real(self)
        return ("optimal_inaccurate", None if x is None else x + 0.1) if status == "optimal" else (status, x)

    monkeypatch.setattr(qp_param._Solver, "solve", almost)

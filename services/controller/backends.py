"""The controller's QP backends by name (services/controller/qp.py, qp_param.py), default first."""

from __future__ import annotations

import numpy as np

# Each backend's module is imported when it is made: the supervisor and the CLI read the names
# and the default without paying for scipy, CVXPY or DAQP (+87 ms on the supervisor's start).


def _cvxpy(M: np.ndarray, alpha: np.ndarray, slack_weight: float):
    from services.controller.qp import CvxpyQP

    return CvxpyQP(M, alpha, slack_weight)


def _cvxpy_param(M: np.ndarray, alpha: np.ndarray, slack_weight: float):
    from services.controller.qp_param import CvxpyParamQP  # CVXPY's compile: only when chosen

    return CvxpyParamQP(M, alpha, slack_weight)


def _daqp(M: np.ndarray, alpha: np.ndarray, slack_weight: float):
    from services.controller.qp import DaqpQP

    return DaqpQP(M, alpha, slack_weight)


BACKENDS = {"cvxpy": _cvxpy, "cvxpy-param": _cvxpy_param, "daqp": _daqp}
DEFAULT_BACKEND = "cvxpy-param"  # the card's: CVXPY-parameterized, Clarabel-solved


# the row sets a pruned backend is built for (prune.py): DAQP's set-up is cheap, so the exact
# set; a CVXPY compile is not, so a wider set that lasts (5 sets in 1200 ticks at N = 50)
COVER = {"cvxpy": 1.5, "cvxpy-param": 1.5, "daqp": 1.0}


def make_backend(name: str, M: np.ndarray, alpha: np.ndarray, slack_weight: float, prune: bool | None = None):
    """The backend `name` for the rows M; prune: solve only the rows that can bind each tick
    (prune.py; None: when there are more than PRUNE_ABOVE_ROWS rows)."""
    from services.controller.prune import PRUNE_ABOVE_ROWS, PrunedQP

    try:
        cls = BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown QP backend {name!r}; expected one of {', '.join(BACKENDS)}") from None
    if prune is None:
        prune = len(M) > PRUNE_ABOVE_ROWS
    if not prune:
        return cls(M, alpha, slack_weight)
    return PrunedQP(lambda rows: cls(rows, alpha, slack_weight), M, alpha, cover=COVER[name])

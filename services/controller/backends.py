"""The controller's QP backends by name (services/controller/qp.py, qp_param.py), default first."""

from __future__ import annotations

import numpy as np

from services.controller.qp import CvxpyQP, DaqpQP


def _cvxpy_param(M: np.ndarray, alpha: np.ndarray, slack_weight: float):
    from services.controller.qp_param import CvxpyParamQP  # CVXPY's compile: only when chosen

    return CvxpyParamQP(M, alpha, slack_weight)


BACKENDS = {"cvxpy": CvxpyQP, "cvxpy-param": _cvxpy_param, "daqp": DaqpQP}
DEFAULT_BACKEND = "cvxpy-param"  # the card's: CVXPY-parameterized, Clarabel-solved


def make_backend(name: str, M: np.ndarray, alpha: np.ndarray, slack_weight: float):
    try:
        cls = BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown QP backend {name!r}; expected one of {', '.join(BACKENDS)}") from None
    return cls(M, alpha, slack_weight)

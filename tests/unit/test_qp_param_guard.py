"""Tripwire for the private CVXPY (and Clarabel) structures the cvxpy-param backend reads.

services/controller/qp_param.py reads CVXPY internals that carry no stability promise:
ParamConeProg (q, reduced_A.reduced_mat / problem_data_index, reduced_P, param_id_to_col,
lb_tensor ...), canonInterface.get_parameter_vector's layout, CLARABEL.STATUS_MAP and
dims_to_solver_cones, and SolvingChain.invert. Each compile checks itself against CVXPY
(compile_problem raises CompileCheckError); these tests make an upgrade fail here, by name,
rather than in a controller. After a CVXPY upgrade: run this file, then
tests/unit/test_qp_param.py, and only then widen VERIFIED (and the pin in pyproject.toml).
"""

import inspect
import re
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp

from services.controller import qp_param
from services.controller.qp_param import CompileCheckError, compile_problem

VERIFIED = ("1.9",)  # CVXPY minor versions whose internals this backend was checked against


def test_cvxpy_is_a_verified_version_and_the_pin_agrees():
    minor = ".".join(cp.__version__.split(".")[:2])
    assert minor in VERIFIED, (f"cvxpy {cp.__version__}: qp_param reads private CVXPY structures verified "
                               f"only for {VERIFIED}; run this file and test_qp_param.py, then widen VERIFIED")
    pyproject = (Path(__file__).resolve().parents[2] / "pyproject.toml").read_text()
    pin = re.search(r'"cvxpy([^"]*)"', pyproject)
    assert pin and "<" in pin.group(1), "pyproject.toml must pin cvxpy below the next minor version"


def test_the_private_names_exist_with_the_fields_read():
    cv = qp_param._cvxpy_internals()
    params = inspect.signature(cv.canonInterface.get_parameter_vector).parameters
    assert list(params)[:4] == ["param_size", "param_id_to_col", "param_id_to_size", "param_id_to_value_fn"]
    assert cv.CONSTANT_ID == -1
    assert {"Solved", "AlmostSolved", "PrimalInfeasible"} <= set(cv.CLARABEL.STATUS_MAP)
    assert cv.CLARABEL.STATUS_MAP["Solved"] == "optimal"
    x, p = cp.Variable(2), cp.Parameter(2)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(x) - p @ x), [x <= 1])
    p.value = np.ones(2)
    data, chain, inverse = prob.get_problem_data(cp.CLARABEL, solver_opts={})
    pp = data[cv.s.PARAM_PROB]
    assert isinstance(pp, cv.ParamConeProg) and pp.formatted
    for name in ("q", "x", "reduced_A", "reduced_P", "param_id_to_col", "param_id_to_size", "total_param_size",
                 "lb_tensor", "ub_tensor", "lower_bounds", "upper_bounds", "cone_dims"):
        assert hasattr(pp, name), f"ParamConeProg.{name} is gone"
    pp.reduced_A.cache()
    assert sp.issparse(pp.reduced_A.reduced_mat)
    indices, indptr, shape = pp.reduced_A.problem_data_index  # (CSC indices, indptr, shape) of [A b]
    assert tuple(shape) == (pp.constr_size, pp.x.size + 1) and len(indptr) == pp.x.size + 2
    for key in (cv.s.A, cv.s.B, cv.s.C, cv.s.P, cv.CLARABEL.DIMS):
        assert key in data, f"get_problem_data no longer returns {key!r}"
    assert hasattr(chain, "invert") and len(inverse) == len(chain.reductions)


def small_problem(nonneg=True):
    """A problem shaped like the controller's: parameters in the rows, the linear term, the bounds."""
    R, N = 7, 3
    rng = np.random.default_rng(2)
    M = sp.csr_array(rng.integers(-1, 2, (R, N)).astype(float))
    ux, uy = cp.Variable(N), cp.Variable(N)
    s = cp.Variable(R, nonneg=nonneg) if nonneg else cp.Variable(R, nonpos=True)
    cx, cy, b, uf, lo = cp.Parameter(R), cp.Parameter(R), cp.Parameter(R), cp.Parameter(N), cp.Parameter(N)
    lhs = cp.multiply(cx, M @ ux) + cp.multiply(cy, M @ uy)
    obj = cp.sum_squares(ux) + cp.sum_squares(uy) - 2 * uf @ ux + 10 * cp.sum_squares(s) + cp.sum(s)
    prob = cp.Problem(cp.Minimize(obj), [lhs <= b + s, ux >= lo, uy >= lo, ux <= 4, uy <= 4])
    return prob, (ux, uy, s)


def test_compiled_map_equals_cvxpys_own_data_and_solution():
    """The map p -> (q, A, b) against CVXPY's get_problem_data on fresh values, and x -> u
    against CVXPY's prob.solve (solution retrieval through the inverse chain)."""
    import clarabel

    prob, (ux, uy, s) = small_problem()
    c = compile_problem(prob, (ux, uy, s))  # raises CompileCheckError on any mismatch
    rng = np.random.default_rng(9)
    cv = qp_param._cvxpy_internals()
    for _ in range(5):
        for par in prob.parameters():
            par.value = rng.uniform(-2, 2, par.shape)
        p = c.parameter_vector({par.id: par.value for par in prob.parameters()})
        q, A, b = c.data(p)
        data, _, _ = prob.get_problem_data(cp.CLARABEL, solver_opts={})
        assert np.allclose(q, data[cv.s.C], rtol=0, atol=1e-14)
        assert np.allclose(A, sp.csc_array(data[cv.s.A]).data, rtol=0, atol=1e-14)
        assert np.allclose(b, data[cv.s.B], rtol=0, atol=1e-14)
        st = clarabel.DefaultSettings()
        st.verbose, st.presolve_enable = False, False
        A_csc = sp.csc_array((A, c.A_pattern.indices, c.A_pattern.indptr), shape=c.A_pattern.shape)
        sol = clarabel.DefaultSolver(c.P, q, A_csc, b, c.cones, st).solve()
        x = np.asarray(sol.x)
        prob.solve(solver=cp.CLARABEL)
        for var in (ux, uy):
            assert np.allclose(x[c.var_index[var.id]], var.value, atol=1e-7)
        assert np.allclose(qp_param.recover(s, x[c.var_index[s.id]]), s.value, atol=1e-7)


def test_compile_refuses_what_it_cannot_map():
    """The guard can fail: a variable CVXPY recovers through another attribute (nonpos) is refused."""
    prob, variables = small_problem(nonneg=False)
    with pytest.raises(CompileCheckError, match="nonpos|selection"):
        compile_problem(prob, variables)


def test_clarabel_updates_in_place():
    """What the persistent solver relies on: update(q=, A=, b=) with A as its nonzero values
    gives the solve a fresh solver gives (without equilibration, which update() keeps from
    the first data: the backend turns it off)."""
    import clarabel

    prob, variables = small_problem()
    c = compile_problem(prob, variables)
    st = clarabel.DefaultSettings()
    for k, v in {**qp_param.HARD_SETTINGS, **qp_param._FIXED_SETTINGS}.items():
        setattr(st, k, v)
    p = np.ones(c.p_size)
    q, A, b = c.data(p)
    A_csc = sp.csc_array((A, c.A_pattern.indices, c.A_pattern.indptr), shape=c.A_pattern.shape)
    solver = clarabel.DefaultSolver(c.P, q, A_csc, b, c.cones, st)
    assert solver.is_data_update_allowed()
    first = np.asarray(solver.solve().x)
    p2 = np.random.default_rng(4).uniform(-1, 1, c.p_size)
    p2[c.const_col] = 1.0
    q2, A2, b2 = c.data(p2)
    solver.update(q=q2, A=A2, b=b2)
    updated = np.asarray(solver.solve().x)
    fresh = np.asarray(clarabel.DefaultSolver(
        c.P, q2, sp.csc_array((A2, c.A_pattern.indices, c.A_pattern.indptr), shape=c.A_pattern.shape), b2,
        c.cones, st).solve().x)
    assert np.allclose(updated, fresh, rtol=0, atol=1e-12) and not np.allclose(updated, first, atol=1e-3)


def test_the_cli_offers_the_backends_with_the_default_first():
    from services.controller.backends import BACKENDS, DEFAULT_BACKEND
    from tools.cli import BACKEND_NAMES

    assert set(BACKEND_NAMES) == set(BACKENDS) and BACKEND_NAMES[0] == DEFAULT_BACKEND

"""The QP (35) through CVXPY's compiled parameter map, solved by one persistent Clarabel.

`CvxpyQP` (qp.py) hands every tick to `prob.solve`, which re-runs CVXPY's
`apply_parameters` (~0.9 ms at N = 5) and builds a new Clarabel solver. This backend
compiles the same two DPP problems once and keeps, per problem, what CVXPY compiled:

    p = [parameter values; 1]                      (canonInterface.get_parameter_vector's layout)
    (A values, b) = reduced_A.reduced_mat @ p      (ParamConeProg.reduced_A, CSC pattern fixed)
    q = ParamConeProg.q @ p,  P constant           (reduced_P: asserted free of parameters)

Per tick it writes p, applies that map (two sparse mat-vecs), hands the solver data
to a persistent `clarabel.DefaultSolver` with `update(q=, A=, b=)` (presolve off,
structural zeros kept, so the pattern never changes), solves, and reads u (and the slack)
out of Clarabel's x with index arrays found by running CVXPY's own inverse chain
(`SolvingChain.invert`) on probe vectors. Every compile checks itself against CVXPY:
the map against `get_problem_data` on random parameter values, the index arrays
against `invert` on a second probe; a CVXPY upgrade that changes these private
structures fails at construction, loudly (tests/unit/test_qp_param_guard.py).

A robot pinned through its bounds (lo = hi: core.py fixes an uncontrolled robot's input
at its braking) is not handed to Clarabel as lo = hi, two bound rows with no interior
between them: the fixed entries are eliminated from the solver's data instead
(`_Solver.fix`, `_Solver.solve`). Their bounds in the compiled map are a wide box,
b -= A[:, j] val_j, A's column j is zeroed (its stored entries kept: the pattern never
changes), q += P[:, j] val_j off the diagonal, and u_j = val_j exactly. It is the same QP.
Measured at 300 instances each, the three runs interleaved (Clarabel iterations, hard plus
relaxed on the ticks that need it): paper-s2's run states, one robot pinned, mean 15.1 ->
14.4, p99 35 -> 31; random states (most relaxed) 28.3 -> 25.7, p99 40 -> 34; from DAQP
7.8e-11 -> 5.7e-11 and 2.3e-9 -> 8.7e-10. Not more: pinned at its own optimum, lo = hi
costs nothing (10.80 iterations, unpinned 10.79); the pinned ticks' extra iterations
(unpinned: 10.8) are their QPs' own, more of them relaxed (13 of 300 run states, 0 unpinned).
AlmostSolved stays rare either way (relaxed QPs; 4 before, 1 after in 6000 pinned states).

Compiles are cached per row set (the body map M and the slack weight: what the
compiled map depends on), so every Controller of a scene after the first costs only
its own solvers. `check_every = k` re-solves every k-th QP with CVXPY's `prob.solve`
and records the difference (`check`).
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass, field, replace
from types import SimpleNamespace

import numpy as np
import scipy.sparse as sp

from services.controller.qp import CvxpyQP, QPResult

# Clarabel settings; the measurements behind them are in docs/benchmarks.md ("cvxpy-param:
# tolerances", python -m tools.bench tolerances: every tick's QP of six scenes and random states
# against DAQP). Hard: a duality gap two decades inside the first AlmostSolved. Equilibration
# off: update() keeps the scaling of the data the solver was built on, which is then arbitrary
# (with it, tighter gaps gave AlmostSolved and errors ~1e-4); without it no result depends on
# which tick built the solver. Iterative refinement off: no worse agreement, less time.
HARD_SETTINGS = dict(tol_gap_abs=1e-13, tol_gap_rel=1e-13, tol_feas=1e-12, tol_ktratio=1e-8, max_iter=200,
                     equilibrate_enable=False, iterative_refinement_enable=False)
# The relaxed problem (w s^2 dominates its objective) gets one decade more: it runs only on
# ticks the hard QP cannot solve, where the extra iteration is cheap and its u less accurate.
SOFT_SETTINGS = {**HARD_SETTINGS, "tol_gap_abs": 1e-14, "tol_gap_rel": 1e-14}
# update() needs both: presolve would change the problem's shape, dropped zeros its pattern
_FIXED_SETTINGS = dict(presolve_enable=False, input_sparse_dropzeros=False, chordal_decomposition_enable=False,
                       verbose=False)
OK = ("optimal", "optimal_inaccurate")  # what CvxpyQP accepts too


class CompileCheckError(RuntimeError):
    """CVXPY's private structures no longer give what this backend expects."""


@dataclass(frozen=True)
class CompiledProblem:
    """One DPP problem compiled for Clarabel: p -> (P, q, A, b), and x -> variables."""

    prob: object  # the cp.Problem (for the checking path)
    slices: dict[int, slice]  # parameter id -> its columns of p
    p_size: int  # len(p), the constant 1 included
    const_col: int
    q_map: sp.csr_array  # (n_x, p): the linear term
    A_map: sp.csr_array  # (nnz(A) + nnz(b), p): A's values (CSC order) then b's
    nnz_A: int
    b_rows: np.ndarray  # rows of b that the map fills (the rest are 0)
    P: sp.csc_array  # upper triangle, constant
    A_pattern: sp.csc_array  # the solver's A (values of the compile's parameters)
    cones: list
    m: int
    var_index: dict[int, np.ndarray]  # variable id -> its entries of Clarabel's x
    status_map: dict[str, str]
    compile_ms: float

    def parameter_vector(self, values: dict[int, np.ndarray]) -> np.ndarray:
        p = np.zeros(self.p_size)
        p[self.const_col] = 1.0
        for pid, sl in self.slices.items():
            p[sl] = np.asarray(values[pid], float).ravel(order="F")
        return p

    def data(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, A values in the solver's CSC order, b) for the parameter vector p."""
        vals = self.A_map @ p
        b = np.zeros(self.m)
        b[self.b_rows] = vals[self.nnz_A:]
        # ConicSolver.apply hands the solver -A (CVXPY's rows read A x + b in the cone)
        return self.q_map @ p, -vals[: self.nnz_A], b


def _cvxpy_internals():
    """The private CVXPY names this backend reads, in one place (tests/unit/test_qp_param_guard.py)."""
    from cvxpy import settings as s
    from cvxpy.cvxcore.python import canonInterface
    from cvxpy.lin_ops import lin_op
    from cvxpy.reductions.dcp2cone.cone_matrix_stuffing import ParamConeProg
    from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL, dims_to_solver_cones

    return SimpleNamespace(s=s, canonInterface=canonInterface, CONSTANT_ID=lin_op.CONSTANT_ID,
                           ParamConeProg=ParamConeProg, CLARABEL=CLARABEL,
                           dims_to_solver_cones=dims_to_solver_cones)


def compile_problem(prob, variables, rng: np.random.Generator | None = None) -> CompiledProblem:
    """Compile a DPP problem for Clarabel once and check the map and the inverse against CVXPY."""
    import cvxpy as cp

    t0 = time.perf_counter()
    cv = _cvxpy_internals()
    s = cv.s
    rng = np.random.default_rng(0) if rng is None else rng
    params = prob.parameters()
    for par in params:  # any values: DPP compiles the map, not the values
        par.value = rng.uniform(-1.0, 1.0, par.shape)
    data, chain, inverse = prob.get_problem_data(cp.CLARABEL, solver_opts={})
    pp = data[s.PARAM_PROB]
    if not isinstance(pp, cv.ParamConeProg) or not pp.formatted:
        raise CompileCheckError(f"data[PARAM_PROB] is {type(pp).__name__} (formatted={getattr(pp, 'formatted', None)}), "
                                "expected a formatted ParamConeProg")
    ids = {par.id for par in params}
    if set(pp.param_id_to_col) != ids | {cv.CONSTANT_ID}:
        raise CompileCheckError(f"ParamConeProg parameters {sorted(pp.param_id_to_col)} are not the problem's "
                                f"{sorted(ids)} plus the constant {cv.CONSTANT_ID}")
    if pp.lb_tensor is not None or pp.ub_tensor is not None or pp.lower_bounds is not None \
            or pp.upper_bounds is not None:
        raise CompileCheckError("the compiled problem has variable bounds; this backend maps only P, q, A, b")
    slices = {pid: slice(col, col + pp.param_id_to_size[pid]) for pid, col in pp.param_id_to_col.items()
              if pid != cv.CONSTANT_ID}
    p_size = pp.total_param_size + 1
    const_col = pp.param_id_to_col[cv.CONSTANT_ID]
    n_x = pp.x.size
    # q: rows 0..n_x-1 the linear term, row n_x the objective's constant offset
    q_map = sp.csr_array(pp.q)[:n_x]
    pp.reduced_A.cache()
    A_map = sp.csr_array(pp.reduced_A.reduced_mat)
    indices, indptr, shape = pp.reduced_A.problem_data_index
    m = int(shape[0])
    if int(shape[1]) != n_x + 1:
        raise CompileCheckError(f"reduced_A has {shape[1]} columns, expected n_x + 1 = {n_x + 1}")
    nnz_A = int(indptr[n_x])
    b_rows = np.asarray(indices[nnz_A:indptr[n_x + 1]], dtype=np.intp)
    # P must not depend on the parameters: every nonzero of its map in the constant column
    pp.reduced_P.cache()
    Pm = sp.csr_array(pp.reduced_P.reduced_mat)
    if Pm.nnz and np.any(Pm.tocoo().col != const_col):
        raise CompileCheckError("P depends on parameters; this backend updates only q, A and b")
    P = sp.triu(sp.csc_array(data[s.P])).tocsc()
    A0 = sp.csc_array(data[s.A])
    cones = cv.dims_to_solver_cones(data[cv.CLARABEL.DIMS])
    compiled = CompiledProblem(
        prob=prob, slices=slices, p_size=p_size, const_col=const_col, q_map=q_map, A_map=A_map, nnz_A=nnz_A,
        b_rows=b_rows, P=P, A_pattern=A0, cones=cones, m=m,
        var_index=_variable_index(chain, inverse, n_x, m, variables), status_map=dict(cv.CLARABEL.STATUS_MAP),
        compile_ms=0.0)
    _check_against_cvxpy(compiled, prob, params, rng, cv)
    return replace(compiled, compile_ms=(time.perf_counter() - t0) * 1e3)


def _variable_index(chain, inverse, n_x: int, m: int, variables) -> dict[int, np.ndarray]:
    """Which entries of the solver's x are each variable, read off CVXPY's inverse chain.

    The chain is run on a probe x = 0, 1, ..., n_x - 1: each variable must come back as
    a selection of x (integers); a second, random probe must then come back as
    recover(var, x[index]) exactly (x[index], or its projection max(., 0) for a nonneg
    variable, as CVXPY's CvxAttr2Constr does), or this backend cannot use the inverse."""

    def invert(x):
        fake = SimpleNamespace(status="Solved", x=x, z=np.zeros(m), s=np.zeros(m), obj_val=0.0,
                               solve_time=0.0, iterations=0)
        return chain.invert(fake, inverse).primal_vars

    probe = invert(np.arange(n_x, dtype=float))
    index = {}
    for var in variables:
        got = np.asarray(probe.get(var.id), float).ravel(order="F")
        if got.size != var.size or not np.array_equal(got, np.round(got)):
            raise CompileCheckError(f"CVXPY's inverse of variable {var.name()} is not a selection of x")
        index[var.id] = got.astype(np.intp)
    x = np.random.default_rng(1).normal(size=n_x)
    back = invert(x)
    for var in variables:
        if not np.array_equal(np.asarray(back[var.id]).ravel(order="F"), recover(var, x[index[var.id]])):
            raise CompileCheckError(f"CVXPY's inverse of variable {var.name()} is not recover(x[index])")
    return index


def recover(var, x: np.ndarray) -> np.ndarray:
    """A variable's value from its entries of the solver's x (CVXPY projects onto its attributes)."""
    attrs = [k for k, v in var.attributes.items() if v and k != "nonneg"]
    if attrs:
        raise CompileCheckError(f"variable {var.name()} has attributes {attrs}; only nonneg is mapped")
    return np.maximum(x, 0.0) if var.attributes["nonneg"] else x


def _check_against_cvxpy(c: CompiledProblem, prob, params, rng, cv) -> None:
    """The map on fresh random values against CVXPY's own data for them (get_problem_data)."""
    import cvxpy as cp

    s = cv.s
    for par in params:
        par.value = rng.uniform(-2.0, 2.0, par.shape)
    values = {par.id: np.asarray(par.value) for par in params}
    p = c.parameter_vector(values)
    p_cvx = cv.canonInterface.get_parameter_vector(
        c.p_size - 1, {**{pid: sl.start for pid, sl in c.slices.items()}, cv.CONSTANT_ID: c.const_col},
        {pid: sl.stop - sl.start for pid, sl in c.slices.items()}, values.__getitem__)
    if not np.array_equal(p, p_cvx):
        raise CompileCheckError("the parameter vector differs from canonInterface.get_parameter_vector's")
    data, _, _ = prob.get_problem_data(cp.CLARABEL, solver_opts={})
    q, A, b = c.data(p)
    A_ref = sp.csc_array(data[s.A])
    same_pattern = (np.array_equal(A_ref.indptr, c.A_pattern.indptr)
                    and np.array_equal(A_ref.indices, c.A_pattern.indices))
    if not same_pattern:
        raise CompileCheckError("the solver's A changed its sparsity pattern with the parameter values")
    for name, mine, ref in (("q", q, data[s.C]), ("A", A, A_ref.data), ("b", b, data[s.B])):
        ref = np.asarray(ref, float).ravel()
        if mine.shape != ref.shape or not np.allclose(mine, ref, rtol=1e-14, atol=1e-14):
            raise CompileCheckError(f"the compiled map's {name} differs from CVXPY's get_problem_data")
    if (sp.triu(sp.csc_array(data[s.P])).tocsc() != c.P).nnz:
        raise CompileCheckError("P changed with the parameter values")


@dataclass
class _Compiled:
    """Both problems of one row set, compiled (shared by every backend of that row set)."""

    model: CvxpyQP
    hard: CompiledProblem
    soft: CompiledProblem


_CACHE: dict[tuple, _Compiled] = {}


def compiled_for(M: np.ndarray, slack_weight: float) -> _Compiled:
    """The compiled problems for a row set (M, slack weight), compiled on first use."""
    M = np.ascontiguousarray(M, dtype=float)
    key = (M.shape, hashlib.sha1(M.tobytes()).hexdigest(), float(slack_weight))
    if key not in _CACHE:
        model = CvxpyQP(M, np.ones(M.shape[1]), slack_weight)
        hard = compile_problem(model.hard, (model.ux, model.uy))
        soft = compile_problem(model.soft, (model.ux, model.uy, model.s))
        _CACHE[key] = _Compiled(model, hard, soft)
    return _CACHE[key]


@dataclass
class CheckStats:
    """What the checking path (prob.solve beside the compiled one) has seen."""

    solves: int = 0
    max_du: float = 0.0
    status_mismatches: int = 0
    worst: dict = field(default_factory=dict)


class _Solver:
    """One compiled problem with its own persistent Clarabel solver and parameter vector.

    u_cols: the entries of Clarabel's x that are u = [U_x; U_y], in u's order; any of them
    can be fixed (`fix`) and is then eliminated from the data each solve hands the solver."""

    def __init__(self, c: CompiledProblem, settings: dict, u_cols: np.ndarray):
        import clarabel

        self.c = c
        self.p = np.zeros(c.p_size)
        self.p[c.const_col] = 1.0
        st = clarabel.DefaultSettings()
        for k, v in {**settings, **_FIXED_SETTINGS}.items():
            setattr(st, k, v)
        self.settings = st
        self._clarabel = clarabel
        self.solver = None  # built on the first solve, from that tick's data
        self.iterations = 0
        # Each u column of the solver's A and of the full (symmetric) P, once: its stored
        # entries of A (one contiguous run of A's values, CSC) and their rows, its entries of
        # P off the diagonal (the coupling to the other variables, none in (35) as written).
        # An eliminated entry keeps only its own objective term: it must be strictly convex.
        u_cols = np.asarray(u_cols, np.intp)
        diag = c.P.diagonal()[u_cols]
        if not np.all(diag > 0):
            raise CompileCheckError(f"P's diagonal at u is {diag}: a fixed u entry would be left free")
        ptr, ind = c.A_pattern.indptr, c.A_pattern.indices
        self._a_pos = [np.arange(ptr[j], ptr[j + 1]) for j in u_cols]
        self._a_rows = [ind[ptr[j]:ptr[j + 1]] for j in u_cols]
        P_full = sp.csc_array(c.P + c.P.T - sp.diags_array(c.P.diagonal()))
        cols = [P_full[:, [j]].tocoo() for j in u_cols]
        self._p_rows = [k.row[k.row != j].astype(np.intp) for k, j in zip(cols, u_cols, strict=True)]
        self._p_vals = [k.data[k.row != j] for k, j in zip(cols, u_cols, strict=True)]
        self._fix_cache: dict[bytes, tuple] = {}
        self._elim = None  # (A positions, their rows, val per position, P rows, P values) or None

    def fix(self, idx: np.ndarray | None, val: np.ndarray | None) -> None:
        """Fix u[idx] = val in the next solves (None: nothing fixed).

        Called every tick while a robot is pinned (its braking changes): the index arrays
        depend only on which entries are fixed, so they are kept per set; only the values
        are repeated here."""
        if idx is None or not len(idx):
            self._elim = None
            return
        key = idx.tobytes()
        if key not in self._fix_cache:
            a_n = np.array([len(self._a_pos[i]) for i in idx])
            p_n = np.array([len(self._p_rows[i]) for i in idx])
            self._fix_cache[key] = (
                np.concatenate([self._a_pos[i] for i in idx]), np.concatenate([self._a_rows[i] for i in idx]), a_n,
                np.concatenate([self._p_rows[i] for i in idx]), np.concatenate([self._p_vals[i] for i in idx]), p_n)
        a_pos, a_rows, a_n, p_rows, p_vals, p_n = self._fix_cache[key]
        p_val = p_vals * np.repeat(val, p_n) if len(p_rows) else p_vals
        self._elim = (a_pos, a_rows, np.repeat(val, a_n), p_rows, p_val)

    def solve(self) -> tuple[str, np.ndarray | None]:
        """(CVXPY's status name, Clarabel's x or None) for the current p (fixed entries eliminated)."""
        c = self.c
        q, A, b = c.data(self.p)
        if self._elim is not None:
            # x_j = val_j moves A[:, j] val_j to the right-hand side (A x + s = b) and
            # P[:, j] val_j into the linear term; the zeroed column leaves x_j only its own
            # objective term and its (wide) bound rows 0 + s = b > 0: in the interior, discarded.
            # The ux and uy entries of a robot share rows: subtract.at, not b[rows] -= ...
            a_pos, a_rows, a_val, p_rows, p_val = self._elim
            np.subtract.at(b, a_rows, A[a_pos] * a_val)
            A[a_pos] = 0.0
            if len(p_rows):
                np.add.at(q, p_rows, p_val)
            # q_j is kept: x_j sits at its own optimum -q_j / P_jj (u_f = val: core.py), so both
            # costs keep the constant the lo = hi QP had, which Clarabel's relative gap is measured
            # against. q_j = 0 (x_j = 0) measured no better: 2 AlmostSolved against 1 in the same
            # 6000 pinned states, +0.2 iterations mean.
        if self.solver is None:
            pattern = sp.csc_array((A, c.A_pattern.indices, c.A_pattern.indptr), shape=c.A_pattern.shape)
            self.solver = self._clarabel.DefaultSolver(c.P, q, pattern, b, c.cones, self.settings)
        else:
            # lists, not arrays: Clarabel's binding reads an array element by element, a list
            # several times faster (docs/benchmarks.md)
            self.solver.update(q=q.tolist(), A=A.tolist(), b=b.tolist())
        sol = self.solver.solve()
        self.iterations = sol.iterations
        status = c.status_map.get(str(sol.status), "solver_error")
        return status, (np.asarray(sol.x) if status in OK else None)


class CvxpyParamQP:
    """CvxpyQP's problems, solved through CVXPY's compiled map by persistent Clarabel solvers.

    check_every = k > 0: every k-th solve is repeated with CVXPY's prob.solve (the same
    parameter values) and the difference recorded in `check` (tests, debugging: ~2 ms each).
    """

    name = "cvxpy-param"

    def __init__(self, M: np.ndarray, alpha: np.ndarray, slack_weight: float, *, check_every: int = 0,
                 hard_settings: dict | None = None, soft_settings: dict | None = None):
        self.compiled = compiled_for(M, slack_weight)
        model = self.compiled.model
        self.alpha = np.asarray(alpha, float)
        self._box = np.concatenate((self.alpha, self.alpha))
        hard, soft = self.compiled.hard, self.compiled.soft
        self.hard = _Solver(hard, HARD_SETTINGS if hard_settings is None else hard_settings, self._u_cols(hard))
        self.soft = _Solver(soft, SOFT_SETTINGS if soft_settings is None else soft_settings, self._u_cols(soft))
        # u_f, c_x, c_y, b in the order solve() receives them; the bounds set_bounds writes
        self._tick_params = (model.ufx, model.ufy, model.cx, model.cy, model.b)
        self._bound_params = (model.lox, model.loy, model.hix, model.hiy)
        # their entries of each solver's p in [lo; hi]'s order: one write per solver a tick
        # (a pinned robot's bounds change every tick: set_bounds took ~30 us with 16 slice
        # writes, ~15 us with these two, both on a loaded 2-core machine)
        self._bound_pos = [np.concatenate([np.arange(s.c.slices[par.id].start, s.c.slices[par.id].stop)
                                           for par in self._bound_params]) for s in (self.hard, self.soft)]
        self.check_every = check_every
        self.check = CheckStats()
        self.resolved = 0  # solves handed to prob.solve because Clarabel was only "almost" there
        self._solves = 0
        self.set_bounds(None, None)

    def _u_cols(self, c: CompiledProblem) -> np.ndarray:
        """The entries of c's x that are u = [U_x; U_y]."""
        model = self.compiled.model
        return np.concatenate((c.var_index[model.ux.id], c.var_index[model.uy.id]))

    def set_bounds(self, lo: np.ndarray | None, hi: np.ndarray | None) -> None:
        """Bounds of u = [U_x; U_y] (2N each) for the next solves; None: the box.

        An entry with lo == hi is fixed there: the solvers eliminate it (`_Solver.fix`), and
        the compiled map gets a wide box ±(|val| + alpha + 1) for it instead, so none of its
        bound rows is 0 <= 0 (the eliminated rows read 0 + s = b with b >= alpha + 1)."""
        lo = -self._box if lo is None else np.array(lo, float)
        hi = self._box if hi is None else np.array(hi, float)
        self._lo, self._hi = lo, hi  # the QP's own bounds: what prob.solve is handed
        lohi = np.concatenate((lo, hi))
        fixed = np.flatnonzero(lo == hi)
        self._fixed = (fixed, lo[fixed]) if len(fixed) else None
        if self._fixed is not None:
            wide = np.abs(lo[fixed]) + self._box[fixed] + 1.0
            lohi[fixed], lohi[len(lo) + fixed] = -wide, wide
        for s, pos in zip((self.hard, self.soft), self._bound_pos, strict=True):
            s.p[pos] = lohi
            s.fix(*(self._fixed or (None, None)))

    def solve(self, u_f, A, b, c_x, c_y) -> QPResult:
        return self._run(self.hard, u_f, c_x, c_y, b, slack=False)

    def solve_slack(self, u_f, A, b, c_x, c_y) -> QPResult:
        return self._run(self.soft, u_f, c_x, c_y, b, slack=True)

    def _run(self, s: _Solver, u_f, c_x, c_y, b, slack: bool) -> QPResult:
        t0 = time.perf_counter()
        n = len(u_f) // 2
        for par, val in zip(self._tick_params, (u_f[:n], u_f[n:], c_x, c_y, b), strict=True):
            s.p[s.c.slices[par.id]] = val
        status, x = s.solve()
        if status == "optimal_inaccurate":
            # Clarabel met only its reduced tolerances: u may be off by far more than the full
            # ones give (seen: 8e-2 m/s^2 on a random state); CVXPY's fresh, equilibrated solver
            # decides instead (rare: never on the scenes' ticks at these tolerances).
            self.resolved += 1
            status, u, sl = self._by_prob_solve(s, slack)
        elif x is None or not np.isfinite(x).all():
            u = sl = None
        else:
            idx, model = s.c.var_index, self.compiled.model
            u = np.concatenate((x[idx[model.ux.id]], x[idx[model.uy.id]]))
            sl = recover(model.s, x[idx[model.s.id]]) if slack else None
        if u is not None and self._fixed is not None:
            u[self._fixed[0]] = self._fixed[1]  # eliminated (or prob.solve's ~val): exactly val
        ms = (time.perf_counter() - t0) * 1e3
        res = QPResult(u is not None, u, status, ms, sl)
        self._solves += 1
        if self.check_every and self._solves % self.check_every == 0:
            self._check(s, res, slack)
        return res

    def _by_prob_solve(self, s: _Solver, slack: bool):
        """(status, u, slack) from CVXPY's own prob.solve on the current parameter values.

        With the QP's own bounds (lo = hi where fixed), not the wide box the compiled map gets:
        prob.solve knows nothing of the elimination, and it is the reference."""
        import cvxpy as cp

        model = self.compiled.model
        prob = s.c.prob
        for par in prob.parameters():
            par.value = s.p[s.c.slices[par.id]]
        n = len(self.alpha)
        lo, hi = self._lo, self._hi
        for par, val in zip(self._bound_params, (lo[:n], lo[n:], hi[:n], hi[n:]), strict=True):
            par.value = val
        try:
            prob.solve(**(model.opts_soft if slack else model.opts))
            status = prob.status
        except cp.error.SolverError as e:
            return f"solver_error: {e}", None, None
        if status not in OK or model.ux.value is None:
            return status, None, None
        u = np.concatenate((model.ux.value, model.uy.value))
        return status, u, (model.s.value.copy() if slack else None)

    def _check(self, s: _Solver, res: QPResult, slack: bool) -> None:
        """Solve the same parameters with prob.solve and record the difference."""
        status, u, _ = self._by_prob_solve(s, slack)
        self.check.solves += 1
        if (u is not None) != res.ok:
            self.check.status_mismatches += 1
            self.check.worst.setdefault("status", (self._solves, res.status, status))
        elif u is not None:
            du = float(np.max(np.abs(u - res.u)))
            if du > self.check.max_du:
                self.check.max_du = du
                self.check.worst["du"] = (self._solves, du, slack)

"""A scenario's start and target against its own CBF bounds, before anything runs.

Pure: a `common.scenario.Scenario` in, sentences out (no Zenoh, no clock). The bounds
are the controller's: every robot pair at least `cbf.d_min_agent` and at most
`cbf.d_max` apart, every robot at least max(`cbf.d_min_obstacle`, r + d_r/2) from an
obstacle's centre (`RowBuilder.obstacle_D`: never less than touching).

- a START that breaks a bound is refused (exit 2) unless the operator asks for it
  (`--allow-unsafe-start`, for recovery experiments): the CBFs guard a safe set the
  robots are not in;
- a TARGET the bounds cannot allow only warns: the run still runs (and cannot reach it).

Robot indices are 0-based, in the order of `robots.start`.
"""

from __future__ import annotations

import numpy as np

from common.formation import target_configuration
from common.scenario import Scenario
from common.toml_fields import ConfigError

# Float noise only: a pair placed exactly on a bound (1.35 m apart, d_min_agent = 1.35) is fine.
TOL = 1e-9


def _bound(x: float) -> str:
    return repr(float(x))  # as the TOML file spells it: 5.0, 1.35


def _pairs(P: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """I, J (i < j) and the distance of every robot pair of P (2xN)."""
    I, J = np.triu_indices(P.shape[1], 1)
    d = np.hypot(*(P[:, I] - P[:, J]))
    return I, J, d


def _worst_first(found: list[tuple[float, str]]) -> list[str]:
    """Sentences ordered by how far their bound is broken (stable for ties)."""
    return [text for _, text in sorted(found, key=lambda x: -x[0])]


def target_positions(sc: Scenario) -> np.ndarray:
    """The desired robot positions (2xN): P_d scaled by s_d about its centroid and rotated by
    theta_d (eq 2), as the controller's NominalController defines them."""
    return target_configuration(sc.P_d, sc.s_d, sc.theta_d)


def start_problems(sc: Scenario) -> list[str]:
    """What of P(0) breaks a CBF bound, worst first per bound: pairs closer than d_min_agent,
    robots inside an obstacle's bound at t = 0, pairs farther than d_max."""
    cbf, P = sc.cbf, sc.start
    I, J, d = _pairs(P)
    close = [(cbf.d_min_agent - dij, f"robots {i} and {j} start {dij:.3f} m apart, closer than "
                                     f"cbf.d_min_agent = {_bound(cbf.d_min_agent)}")
             for i, j, dij in zip(I, J, d, strict=True) if dij < cbf.d_min_agent - TOL]
    on_obstacle = []
    for k, o in enumerate(sc.obstacles):
        q = o.state(0.0)[0]
        touch = o.radius + sc.d_r / 2
        D = max(cbf.d_min_obstacle, touch)  # RowBuilder.obstacle_D
        name = (f"cbf.d_min_obstacle = {_bound(cbf.d_min_obstacle)}" if cbf.d_min_obstacle >= touch else
                f"obstacles[{k}].radius + robots.diameter/2 = {touch:g} (touching)")
        for i, dik in enumerate(np.hypot(*(P - q[:, None]))):
            if dik < D - TOL:
                on_obstacle.append((D - dik, f"robot {i} starts {dik:.3f} m from the centre of "
                                             f"obstacles[{k}], closer than {name}"))
    far = [(dij - cbf.d_max, f"robots {i} and {j} start {dij:.3f} m apart, farther than "
                             f"cbf.d_max = {_bound(cbf.d_max)}")
           for i, j, dij in zip(I, J, d, strict=True) if dij > cbf.d_max + TOL]
    return _worst_first(close) + _worst_first(on_obstacle) + _worst_first(far)


def target_problems(sc: Scenario) -> list[str]:
    """Target pair distances the pair bounds cannot allow, worst first per bound (over d_max,
    then under d_min_agent); empty when the target is feasible."""
    cbf = sc.cbf
    I, J, d = _pairs(target_positions(sc))
    far = [(dij - cbf.d_max, f"target needs robots {i} and {j} {dij:.3f} m apart, "
                             f"cbf.d_max is {_bound(cbf.d_max)}")
           for i, j, dij in zip(I, J, d, strict=True) if dij > cbf.d_max + TOL]
    close = [(cbf.d_min_agent - dij, f"target needs robots {i} and {j} {dij:.3f} m apart, "
                                     f"cbf.d_min_agent is {_bound(cbf.d_min_agent)}")
             for i, j, dij in zip(I, J, d, strict=True) if dij < cbf.d_min_agent - TOL]
    return _worst_first(far) + _worst_first(close)


def _more(n: int, what: str) -> str:
    return "" if n <= 1 else f" (and {n - 1} more {what}{'s' if n > 2 else ''})"


def check_scene(sc: Scenario, allow_unsafe_start: bool = False) -> list[str]:
    """The warnings to print before a run (one line each, naming the file).

    Raises ConfigError (the CLI's exit 2) for a start that breaks a bound, unless
    allow_unsafe_start, when the start problems become warnings too."""
    warnings = []
    start = start_problems(sc)
    if start and not allow_unsafe_start:
        raise ConfigError(sc.source, "robots.start", f"{start[0]}{_more(len(start), 'start problem')}; "
                                                     f"pass --allow-unsafe-start to run it anyway")
    warnings += [f"{sc.source}: robots.start: {p}; running anyway (--allow-unsafe-start)" for p in start]
    target = target_problems(sc)
    if target:
        warnings.append(f"{sc.source}: {target[0]}{_more(len(target), 'target pair')}; "
                        f"the run goes on but cannot reach it")
    return warnings

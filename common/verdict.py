"""A run's verdict: when a reached target counts as held, the exit code of a run, and
why a run table says it was not reached.

One place for both, so `flexform sim`, `flexform up` (the supervisor's books) and
`flexform report` cannot disagree: a run that ended because the target was held
must also be reported as reached, and exit 0 means the same in every mode.
"""

from __future__ import annotations

EXIT_OK, EXIT_UNSAFE, EXIT_BAD_INPUT, EXIT_SERVICE_FAILED = 0, 1, 2, 3
# Sim times are sums and products of floats (32.26 - 31.26 = 0.99999999999999645):
# a hold shorter than the asked one by less than this still counts as held.
HOLD_TOL_S = 1e-9


def held(t_now: float, t_reached: float | None, hold_s: float) -> bool:
    """The target, reached since t_reached (None: not reached now), has been held hold_s by t_now."""
    return t_reached is not None and t_now - t_reached >= hold_s - HOLD_TOL_S


class HoldRule:
    """When a run is over by its target: fed every controller status in tick order, says
    on which one the target, reached without a break since t_reached, has been held hold_s.
    The world ends the run with it and the supervisor's books judge with it: one rule."""

    def __init__(self, hold_s: float):
        self.hold_s = hold_s
        self.t_reached: float | None = None

    def take(self, t: float, reached: bool) -> bool:
        if not reached:
            self.t_reached = None
        elif self.t_reached is None:
            self.t_reached = t
        return held(t, self.t_reached, self.hold_s)


def run_exit_code(summary: dict) -> int:
    """0: reached, no violation, no contact, not interrupted (in every mode, --no-cbf too);
    3: a service failed past its restart budget (or the run stalled); 1: anything else."""
    if summary.get("failed_service"):
        return EXIT_SERVICE_FAILED
    ok = (bool(summary["reached"]) and not any(summary["violations"].values())
          and not any(summary["contacts"].values()) and not summary.get("interrupted", False))
    return EXIT_OK if ok else EXIT_UNSAFE


def why_not_reached(summary: dict) -> str:
    """For the reached line of a run table: "  not reached: <why>" when the scenario's target
    was infeasible from the start (summary.json target_problems), else ""."""
    problems = summary.get("target_problems") or []
    if summary["reached"] or summary.get("target_feasible", True) or not problems:
        return ""
    return f"  not reached: {problems[0]}"

"""Driver core: one robot's state report and command watchdog (pure; no bus, no clock).

Inputs: odometry from the world (`on_odom`), commands from the controller
(`on_cmd`). Outputs: the state report to publish, and the acceleration to apply
this tick (`actuation`). DESIGN §5: no fresh command for `cmd_timeout` -> brake at
the robot's limit until at rest; stale or out-of-order commands are ignored.

Freshness rule. Command age is measured on one clock whose unit the caller picks
when building the core:

- lockstep (default): the clock is the tick counter and a command's time is its
  own tick. The command for tick k is fresh for ticks k .. k+cmd_timeout_ticks-1
  and re-used (held) on the ticks without a newer one; at tick k+cmd_timeout_ticks
  the robot brakes. With the default 3 it holds through 2 missed commands and
  brakes on the 3rd.
- realtime (`realtime=True`): the clock is the node's monotonic wall time in
  seconds and a command's time is when it was received (`on_cmd(..., now=...)`),
  so host clock skew does not matter. Timeout = cmd_timeout_ticks * dt seconds;
  fresh while now - t_received < timeout.

In both modes a command is also checked against the robot's own tick (from the
newest odometry): one for a tick the robot has not reached is implausible
("future"), and one computed from a state cmd_timeout_ticks or more ticks old
can never be fresh ("expired").

Acknowledgement. `applied_tick` is the tick of the command the newest actuation
applied, -1 when it braked on the watchdog (or before any actuation). The node
sends it in every state report (State.cmd_tick), so the controller knows whether
its commands are being applied (services/controller/control_status.py).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from numbers import Integral

import numpy as np

from common.braking import brake

# Reasons `on_cmd` gives; "ok"/"saturated" are acceptances, the rest rejections.
ACCEPT_REASONS = ("ok", "saturated")
REJECT_REASONS = ("bad_header", "bad_shape", "non_finite", "no_odom", "future",
                  "duplicate", "stale", "expired")


@dataclass(frozen=True)
class StateReport:
    """What the driver publishes on robot/<i>/state for tick `tick`."""

    robot: int
    tick: int
    t: float
    p: tuple[float, float]  # position [m]
    v: tuple[float, float]  # velocity [m/s]


_SEQUENCES = (tuple, list)


def _vec2(x) -> tuple[float, float] | None:
    """x as two floats, or None if it is not two numbers (numpy's conversion rules)."""
    # Fast path for what the bus delivers (msgspec decodes a Vec2 to a tuple of floats):
    # per tick, numpy on a 2-vector costs more than the rest of the driver's work.
    if type(x) in _SEQUENCES and len(x) == 2:
        a, b = x
        if type(a) is float and type(b) is float:
            return a, b
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        return None
    return (float(a[0]), float(a[1])) if a.shape == (2,) else None


def _finite2(a: tuple[float, float]) -> bool:
    return math.isfinite(a[0]) and math.isfinite(a[1])


def _is_int(x) -> bool:
    """An integer, bools excluded (numpy integers count)."""
    return type(x) is int or (not isinstance(x, bool) and isinstance(x, Integral))


class DriverCore:
    """Watchdog and state report for robot `robot` with limit `alpha` [m/s^2]."""

    def __init__(self, robot: int, alpha: float, dt: float, cmd_timeout_ticks: int = 3,
                 *, realtime: bool = False):
        if not (math.isfinite(alpha) and alpha > 0):
            raise ValueError(f"driver {robot}: alpha must be > 0, got {alpha!r}")
        if not (math.isfinite(dt) and dt > 0):
            raise ValueError(f"driver {robot}: dt must be > 0, got {dt!r}")
        if isinstance(cmd_timeout_ticks, bool) or not isinstance(cmd_timeout_ticks, Integral) \
                or cmd_timeout_ticks < 1:
            raise ValueError(f"driver {robot}: cmd_timeout_ticks must be an integer >= 1, "
                             f"got {cmd_timeout_ticks!r}")
        self.robot, self.alpha, self.dt = int(robot), float(alpha), float(dt)
        self.cmd_timeout_ticks = int(cmd_timeout_ticks)
        self.realtime = bool(realtime)
        # The watchdog timeout in the unit of `now`: ticks (lockstep) or seconds (realtime).
        self.cmd_timeout = self.cmd_timeout_ticks * self.dt if realtime else self.cmd_timeout_ticks

        self.odom: StateReport | None = None  # newest odometry
        self.cmd_key: tuple[int, int] | None = None  # (tick, seq) of the last accepted command
        self.cmd_u: tuple[float, float] | None = None  # its saturated acceleration
        self.cmd_stamp: float | None = None  # its time on the watchdog clock
        self.applied_tick = -1  # tick of the command the newest actuation applied; -1: braked / none

        self.accepted = 0
        self.saturated = 0
        self.rejected: Counter[str] = Counter()
        self.odom_rejected: Counter[str] = Counter()
        self.braking_ticks = 0  # actuations that braked

    # ------------------------------------------------------------------ inputs

    def on_odom(self, tick: int, t: float, p, v) -> StateReport | None:
        """Store odometry if it is the newest; return the state report to publish, or None.

        Older or repeated ticks and non-finite readings are dropped (counted): the
        controller then treats this robot's state as missing for the tick, which
        is safer than feeding it a wrong one.
        """
        p2, v2 = _vec2(p), _vec2(v)
        if p2 is None or v2 is None:
            self.odom_rejected["bad_shape"] += 1
            return None
        if not (_finite2(p2) and _finite2(v2) and math.isfinite(t)):
            self.odom_rejected["non_finite"] += 1
            return None
        if self.odom is not None and tick <= self.odom.tick:
            self.odom_rejected["stale"] += 1
            return None
        self.odom = StateReport(self.robot, int(tick), float(t), p2, v2)
        return self.odom

    def on_cmd(self, tick: int, seq: int, u, now: float | None = None) -> tuple[bool, str]:
        """Check a command for tick `tick`; keep it if valid. Returns (accepted, reason).

        Valid: two finite numbers; (tick, seq) newer than the last accepted one
        (tick first, so a restarted controller whose seq starts again at 0 is
        still accepted on its next tick); tick reached by the robot but not
        expired. Accepted values are clipped to +-alpha per axis (reason
        "saturated" if that changed them). `now`: receive time in seconds, required
        in realtime mode, ignored in lockstep.
        """
        if self.realtime and now is None:
            raise ValueError(f"driver {self.robot}: realtime on_cmd needs now= (receive time, s)")
        reason, u2 = self._check_cmd(tick, seq, u)
        if reason is not None:
            self.rejected[reason] += 1
            return False, reason
        alpha = self.alpha
        us = (min(max(u2[0], -alpha), alpha), min(max(u2[1], -alpha), alpha))
        self.cmd_key = (int(tick), int(seq))
        self.cmd_u = us
        self.cmd_stamp = float(now) if self.realtime else int(tick)
        self.accepted += 1
        if us == u2:
            return True, "ok"
        self.saturated += 1
        return True, "saturated"

    def _check_cmd(self, tick, seq, u) -> tuple[str | None, tuple[float, float] | None]:
        """(rejection reason or None, u as two floats once its shape is known good)."""
        if not (_is_int(tick) and _is_int(seq)):
            return "bad_header", None
        u2 = _vec2(u)
        if u2 is None:
            return "bad_shape", None
        if not _finite2(u2):
            return "non_finite", u2
        if self.odom is None:
            return "no_odom", u2  # nothing to check plausibility against; brake instead
        if tick > self.odom.tick:
            return "future", u2
        key = (int(tick), int(seq))
        if self.cmd_key is not None and key <= self.cmd_key:
            return ("duplicate" if key == self.cmd_key else "stale"), u2
        if self.odom.tick - tick >= self.cmd_timeout_ticks:
            return "expired", u2
        return None, u2

    # ------------------------------------------------------------------ output

    def fresh(self, now: float) -> bool:
        """Whether the last accepted command may still be applied at `now`."""
        if self.cmd_u is None:
            return False
        age = now - self.cmd_stamp
        return 0 <= age < self.cmd_timeout

    def actuation(self, now: float) -> tuple[np.ndarray, bool]:
        """Acceleration to apply now -> (u (2,), braking).

        `now` is the tick (lockstep) or wall time in seconds (realtime). A fresh
        command is held (its tick becomes `applied_tick`); otherwise the robot brakes
        at alpha from its newest odometry velocity (common.braking.brake), which lands
        it at rest and keeps it there (`applied_tick` -1). Before any odometry the
        velocity is unknown and u = 0.
        """
        if self.fresh(now):
            self.applied_tick = self.cmd_key[0]
            return np.array(self.cmd_u), False  # a fresh array: the caller may change it
        self.applied_tick = -1
        self.braking_ticks += 1
        v = self.odom.v if self.odom is not None else np.full(2, np.nan)
        return brake(v, self.alpha, self.dt), True

    def stats(self) -> dict[str, int]:
        """Counters for the node's status line / summary (flat, key=value friendly)."""
        out = {"accepted": self.accepted, "saturated": self.saturated,
               "braking_ticks": self.braking_ticks}
        out.update({f"rejected_{k}": n for k, n in sorted(self.rejected.items())})
        out.update({f"odom_rejected_{k}": n for k, n in sorted(self.odom_rejected.items())})
        return out

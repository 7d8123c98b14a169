"""The controller's view of late inputs (DESIGN §5): stale robot states moved forward, obstacle
tracks extrapolated with inflated radii, and the command latency they are planned for.

Pure: the node (services/controller/node.py) hands in what arrived and what it sent.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from common.braking import brake
from common.messages import State, Tracks
from services.controller.cbf_rows import Obstacles

HISTORY = 256  # ticks of sent commands kept, to predict stale states
MAX_UNCERTAINTY = 2.0  # [m] a long-lost robot's uncertainty, capped (as stale tracks' inflation)


def predict_state(p, v, u_last, ticks: int, hold: int, alpha: float, dt: float):
    """A stale state moved forward `ticks` periods with the double-integrator model (DESIGN §5).

    u_last is either the (2,) command held for the first `hold` periods, or an (m, 2)
    array of the command of each stale period, oldest first (row k for period k, used
    while k < min(m, hold)); past those, and on a non-finite row, the robot brakes at
    alpha as its driver's watchdog would. Zero-order hold: p += v dt + u dt^2 / 2.
    """
    p, v = np.array(p, float), np.array(v, float)
    u_in = np.asarray(u_last, float)
    per_tick = u_in.ndim == 2
    used = min(hold, len(u_in)) if per_tick else hold
    for k in range(min(ticks, 10_000)):
        u = (u_in[k] if per_tick else u_in) if k < used else None
        if u is None or not np.all(np.isfinite(u)):
            u = brake(v, alpha, dt)
        p, v = p + v * dt + 0.5 * u * dt * dt, v + u * dt
    return p, v


def median_ticks(ticks) -> int:
    """int(np.median(ticks)) for non-negative integers, without numpy's ~40 us per call
    (a fifth of the controller's own CPU per tick when it was np.median)."""
    s = sorted(ticks)
    n = len(s)
    return s[n // 2] if n % 2 else (s[n // 2 - 1] + s[n // 2]) // 2


def largest_eigenvalue_2x2(a, b, c):
    """Largest eigenvalue of the symmetric [[a, b], [b, c]], elementwise (closed form).

    (a + c)/2 + sqrt(((a - c)/2)^2 + b^2), with hypot against overflow. Equals
    np.linalg.eigvalsh(...)[..., -1] to an ulp or two (tests/unit/test_controller_fast.py);
    both blocks of 3 tracks in 2.3 us, against 8.4 us for the two eigvalsh calls.
    """
    return 0.5 * (a + c) + np.hypot(0.5 * (a - c), b)


def obstacles_from_tracks(msg: Tracks | None, extra_s: float) -> Obstacles:
    """Tracks as the controller should see them `extra_s` seconds after the message's tick.

    Centres: extrapolated at the tracked velocity (exact for constant velocity).
    Radii are inflated by 3 sigma of that extrapolation (position and velocity
    covariance) plus the distance the obstacle could have moved unseen, |v| times
    the time since its last detection (the track's age + extra_s): that covers an
    obstacle that stopped, or turned by up to 60 degrees, while nobody saw it.
    Capped at 2 m so a long-dead tracker cannot make the world unpassable.
    """
    if msg is None or not msg.tracks:
        return Obstacles.empty()
    extra_s = max(float(extra_s), 0.0)
    # One pass over the tracks into one C-ordered 12 x M array (a ufunc on its rows costs
    # ~0.3 us, ~0.7 us on the strided rows of the bare transpose). Of each 4x4 row-major cov,
    # the lower triangle of the position and velocity blocks, as eigvalsh would read them:
    # a = (cov[0], cov[10]), b = (cov[4], cov[14]), c = (cov[5], cov[15]). paper-s2: 22.0 -> 13.7 us.
    T = np.array([(*tr.p, *tr.v, tr.r, tr.age, tr.cov[0], tr.cov[10], tr.cov[4], tr.cov[14], tr.cov[5], tr.cov[15])
                  for tr in msg.tracks], float).T.copy()
    p, v, r, age = T[0:2], T[2:4], T[4], T[5]
    sigma_p, sigma_v = np.sqrt(np.maximum(largest_eigenvalue_2x2(T[6:8], T[8:10], T[10:12]), 0.0))
    unseen = age + extra_s
    inflate = 3.0 * (sigma_p + sigma_v * extra_s) + np.hypot(v[0], v[1]) * unseen
    return Obstacles(p + v * extra_s, v, r, np.minimum(inflate, 2.0))


class CommandHistory:
    """The commands (2 x n) sent for the last HISTORY ticks, oldest first."""

    def __init__(self):
        self._U: dict[int, np.ndarray] = {}

    def add(self, tick: int, U: np.ndarray) -> None:
        self._U[tick] = U
        while (oldest := next(iter(self._U))) <= tick - HISTORY:  # keys in insertion (tick) order
            del self._U[oldest]

    def robot(self, i: int, ticks: range) -> np.ndarray:
        """(len(ticks), 2): robot i's command of each tick, NaN where none was sent (or kept)."""
        nan = np.full(2, np.nan)
        return np.array([self._U[k][:, i] if k in self._U else nan for k in ticks]).reshape(-1, 2)


def current_states(states, K: int, L: int, sent: CommandHistory, uncontrolled, alpha, dt: float,
                   cmd_timeout: int, accel_error: float):
    """(P, Pdot, uncertainty) of every robot at tick K + L from its newest state (states[i]).

    A stale state (older than K + L) is predicted forward with the commands sent meanwhile (the
    commands of tick j act at j + L). Two stories since its last state: it applied the commands
    sent (up to its driver's watchdog), or it has been braking on its own. An uncontrolled robot
    (no driver, frozen, commands not applied) is planned as braking, a controlled one as
    obeying; either way the other story's distance from it is its uncertainty, with what the
    acceleration error adds over the time (an uncontrolled one obeyed at most its driver's
    watchdog's worth of them). uncertainty is None when every state is current.
    """
    n = len(states)
    PPdot = np.array([(*states[i].p, *states[i].v) for i in range(n)], float).T.copy()  # one call
    P, Pdot = PPdot[:2], PPdot[2:]
    uncertainty = None
    for i in range(n):
        s = states[i]
        if s.tick >= K + L:
            continue
        u = sent.robot(i, range(s.tick - L, min(K + L, s.tick + HISTORY) - L))
        ahead, a_i = K + L - s.tick, float(alpha[i])
        obeys = predict_state(s.p, s.v, u, ahead, min(len(u), cmd_timeout) if uncontrolled[i] else len(u), a_i, dt)
        brakes = predict_state(s.p, s.v, u, ahead, 0, a_i, dt)
        P[:, i], Pdot[:, i] = brakes if uncontrolled[i] else obeys
        tau = ahead * dt
        r = float(np.hypot(*(obeys[0] - brakes[0]))) + 0.5 * accel_error * tau * tau
        if r > 0.0:
            if uncertainty is None:
                uncertainty = np.zeros(n)
            uncertainty[i] = min(r, MAX_UNCERTAINTY)
    return P, Pdot, uncertainty


class Inputs:
    """What the controller holds between ticks: the newest state of each robot, the newest
    tracks, and K, the newest tick whose state crossed Zenoh (delivered, or withheld by the
    fault layer: so a lockstep tick never waits for a withheld message)."""

    def __init__(self, start: np.ndarray):
        self.start, self.n = start, start.shape[1]
        self.states: dict[int, State] = {}
        self.tracks: Tracks | None = None
        self.K = -1
        self._latency: deque[int] = deque(maxlen=50)  # ticks between K and the freshest state, per tick

    def take(self, port: str, m) -> None:
        """A state or tracks message (a repeated or older one changes nothing)."""
        if port == "state":
            if m.robot not in self.states or m.tick > self.states[m.robot].tick:
                self.states[m.robot] = m
        elif self.tracks is None or m.tick >= self.tracks.tick:
            self.tracks = m

    def new_tick(self, heard: list[int]) -> bool:
        """K = the newest tick heard, if newer; True then. At a start from tick 0 every robot
        not heard from yet is at rest at its start."""
        newest = max(heard)
        if newest <= self.K:
            return False
        if self.K < 0 and newest == 0:
            for i in range(self.n):
                self.states.setdefault(i, State(tick=0, t=0.0, robot=i, p=tuple(self.start[:, i]), v=(0.0, 0.0)))
        self.K = newest
        return True

    @property
    def every_robot(self) -> bool:
        return len(self.states) == self.n

    def command_latency(self, cap: int) -> int:
        """L, the command latency in ticks, estimated as the state latency (a symmetric network):
        a command computed now acts L ticks later, so the controller plans for the state at K + L."""
        self._latency.append(self.K - max(s.tick for s in self.states.values()))
        return min(median_ticks(self._latency), cap)

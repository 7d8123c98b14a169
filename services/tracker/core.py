"""Tracker core: a constant-velocity Kalman filter per obstacle id (pure; no bus, no clock).

Input per tick: the sim time t and that tick's detections [(id, p (2,), r)], maybe
none. Output: one Track per live obstacle, predicted to t whether or not it was
seen (DESIGN §3: the tracker publishes every tick). State x = [x, y, vx, vy];
model: white-noise acceleration with power spectral density `accel_psd`
(Bar-Shalom's continuous-time CV model); measurement: position with std
`sigma_meas` per axis.

A track starts at its first detection with velocity 0 and a large velocity
variance, coasts on prediction through missed detections, and is dropped once
unseen for `drop_after` seconds. An innovation far outside what the filter
expects (NIS > `maneuver_gate`) means the obstacle changed velocity: the track
restarts from that detection, keeping its velocity only as a loose prior, so a
filter tuned quiet for constant velocity still follows a path corner.

F, Q, H, R and P0 all act on x and y alike and never couple them, so the 4x4
covariance stays kron([[a, b], [b, c]], I2): both axes share one 2x2 covariance
over (position, velocity), and the gain is K = [k1, k2] per axis. Each track
keeps its four state numbers and (a, b, c) as plain floats and is stepped in
closed form: with the one to three obstacles of a scenario, per-call numpy
overhead would cost several times the arithmetic. The measurement update uses
the Joseph form, written out for the 2x2 block.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from numbers import Integral

import numpy as np


@dataclass(frozen=True)
class Track:
    """One obstacle's estimate at the tracker's time."""

    id: int
    p: np.ndarray  # (2,) position [m]
    v: np.ndarray  # (2,) velocity [m/s]
    r: float  # radius [m]: mean of the detected radii (r_default if none given)
    cov: np.ndarray  # (4, 4) covariance over x, y, vx, vy
    age: float  # seconds since the last detection (0 when seen this tick)
    hits: int  # detections used so far


@dataclass(slots=True, eq=False)
class _Filter:
    """One obstacle's filter: state [x, y, vx, vy], per-axis covariance [[a, b], [b, c]]."""

    x: float
    y: float
    vx: float
    vy: float
    a: float  # var(position), each axis
    b: float  # cov(position, velocity), each axis
    c: float  # var(velocity), each axis
    t_seen: float
    r_sum: float = 0.0
    r_n: int = 0
    hits: int = 0


class TrackerCore:
    """Constant-velocity Kalman filters, one per obstacle id, stepped once per tick."""

    def __init__(self, dt: float, *, sigma_meas: float = 0.02, accel_psd: float = 2e-4,
                 drop_after: float = 1.0, r_default: float = 0.5, sigma_v0: float = 2.0,
                 maneuver_gate: float = 27.6):
        for name, x in (("dt", dt), ("sigma_meas", sigma_meas), ("accel_psd", accel_psd),
                        ("drop_after", drop_after), ("r_default", r_default),
                        ("sigma_v0", sigma_v0), ("maneuver_gate", maneuver_gate)):
            if not (math.isfinite(x) and x > 0):
                raise ValueError(f"tracker: {name} must be a positive finite number, got {x!r}")
        self.dt = float(dt)  # nominal tick; the filter itself uses the actual time steps
        # Quiet by default (q = 2e-4 m^2/s^3): at sigma 0.02 m and 33 Hz the steady
        # velocity error is ~0.01 m/s (q = 0.5 gives ~0.2); the gate handles corners.
        self.q = float(accel_psd)
        self.r_meas = float(sigma_meas) ** 2  # R = r_meas I2
        self.a0, self.c0 = self.r_meas, float(sigma_v0) ** 2  # P0 = diag(a0, a0, c0, c0)
        self.drop_after, self.r_default = float(drop_after), float(r_default)
        self.gate = float(maneuver_gate)  # chi2(2) exceeds 27.6 with p = 1e-6
        # Tolerance for float tick times (ages are differences of sums of dt).
        self._drop_age = self.drop_after - 1e-6 * self.dt
        self._h = math.nan  # step of the cached Q entries; the tick is constant in practice
        self._Q = (0.0, 0.0, 0.0)

        self.t: float | None = None
        self._filters: dict[int, _Filter] = {}  # by id, kept in id order

        self.rejected: Counter[str] = Counter()  # detections / updates ignored, by reason
        self.resets = 0  # maneuver restarts
        self.dropped = 0

    # ------------------------------------------------------------------ model

    def _predict(self, h: float) -> None:
        """x <- F x, P <- F P F^T + Q over h seconds; F = [[1, h], [0, 1]] per axis."""
        if h <= 0 or not self._filters:
            return
        if h != self._h:  # Q = q [[h^3/3, h^2/2], [h^2/2, h]] per axis (white acceleration)
            self._h, self._Q = h, (self.q * (h**3 / 3), self.q * (h**2 / 2), self.q * h)
        q_a, q_b, q_c = self._Q
        for f in self._filters.values():
            f.x += h * f.vx
            f.y += h * f.vy
            b = f.b + h * f.c  # (F P)[0, 1]
            f.a = f.a + h * f.b + h * b + q_a
            f.b = b + q_b
            f.c += q_c

    def _correct(self, f: _Filter, zx: float, zy: float) -> None:
        """Measurement update with position (zx, zy): S = (a + r) I2, so NIS and K are scalar."""
        r = self.r_meas
        s = f.a + r
        ex, ey = zx - f.x, zy - f.y
        if (ex * ex + ey * ey) / s > self.gate:
            # Restart from the detection; the old velocity stays as the mean of a loose prior.
            f.x, f.y, f.a, f.b, f.c = zx, zy, self.a0, 0.0, self.c0
            self.resets += 1
            return
        a, b, c = f.a, f.b, f.c
        k1, k2 = a / s, b / s  # K = P H^T S^-1
        f.x += k1 * ex
        f.y += k1 * ey
        f.vx += k2 * ex
        f.vy += k2 * ey
        # Joseph form P <- (I - KH) P (I - KH)^T + K R K^T with I - KH = [[u, 0], [-k2, 1]];
        # (I - KH) P = [[u a, u b], [w, c - k2 b]].
        u = 1.0 - k1
        w = b - k2 * a
        f.a = u * a * u + k1 * r * k1
        f.b = u * w + k1 * r * k2
        f.c = c - k2 * b - w * k2 + k2 * r * k2

    # ------------------------------------------------------------------ input

    def _clean(self, detections) -> list[tuple[int, float, float, float]]:
        """Valid detections as (id, x, y, r); r = nan when none was given. Counts the rest."""
        out = []
        for d in detections:
            try:
                oid, p, r = d if len(d) == 3 else (*d, None)
            except (TypeError, ValueError):
                self.rejected["bad_shape"] += 1
                continue
            if type(oid) is not int and (isinstance(oid, bool) or not isinstance(oid, Integral)):
                self.rejected["bad_id"] += 1
                continue
            given = r is not None
            try:
                p = np.asarray(p, dtype=float)
                r = float(r) if given else math.nan
            except (TypeError, ValueError):
                self.rejected["bad_shape"] += 1
                continue
            if p.shape != (2,):
                self.rejected["bad_shape"] += 1
                continue
            x, y = p.tolist()
            if not (math.isfinite(x) and math.isfinite(y) and (math.isfinite(r) or not given)):
                self.rejected["non_finite"] += 1
            elif given and r <= 0:
                self.rejected["bad_radius"] += 1
            else:
                out.append((int(oid), x, y, r))
        return out

    def update(self, t: float, detections) -> list[Track]:
        """One tick: predict every track to t, correct the detected, create, drop.

        A call with t older than the last one (a late message) is ignored and
        counted; the current tracks are returned unchanged.
        """
        if not math.isfinite(t):
            self.rejected["bad_time"] += 1
            return self.tracks()
        t = float(t)
        if self.t is not None and t < self.t:
            self.rejected["late_update"] += 1
            return self.tracks()
        if self.t is not None:
            self._predict(t - self.t)
        self.t = t

        # Several detections of one id in a tick are applied one after another
        # (independent measurements at the same time).
        filters, born = self._filters, False
        for oid, x, y, r in self._clean(detections):
            f = filters.get(oid)
            if f is None:
                f = filters[oid] = _Filter(x, y, 0.0, 0.0, self.a0, 0.0, self.c0, t)
                born = True
            else:
                self._correct(f, x, y)
            if not math.isnan(r):  # a radius was given
                f.r_sum += r
                f.r_n += 1
            f.hits += 1
            f.t_seen = t
        if born:
            self._filters = dict(sorted(filters.items()))
        self._drop()
        return self.tracks()

    def _drop(self) -> None:
        gone = [oid for oid, f in self._filters.items() if self.t - f.t_seen >= self._drop_age]
        for oid in gone:
            del self._filters[oid]
        self.dropped += len(gone)

    # ------------------------------------------------------------------ output

    def tracks(self) -> list[Track]:
        """The live tracks at the filter time, sorted by id (fresh arrays)."""
        out = []
        for oid, f in self._filters.items():
            a, b, c = f.a, f.b, f.c
            cov = np.array([a, 0.0, b, 0.0, 0.0, a, 0.0, b, b, 0.0, c, 0.0, 0.0, b, 0.0, c]).reshape(4, 4)
            out.append(Track(id=oid, p=np.array([f.x, f.y]), v=np.array([f.vx, f.vy]),
                             r=f.r_sum / f.r_n if f.r_n else self.r_default, cov=cov,
                             age=self.t - f.t_seen, hits=f.hits))
        return out

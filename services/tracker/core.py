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

All tracks share the filter time, so prediction and correction run on stacked
(n, 4) states and (n, 4, 4) covariances; covariance updates use the Joseph form
and are symmetrised.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass
from numbers import Integral

import numpy as np

_H = np.hstack([np.eye(2), np.zeros((2, 2))])  # position is measured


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
        self.R = np.eye(2) * sigma_meas**2
        self.P0 = np.diag([sigma_meas**2] * 2 + [sigma_v0**2] * 2)
        self.drop_after, self.r_default = float(drop_after), float(r_default)
        self.gate = float(maneuver_gate)  # chi2(2) exceeds 27.6 with p = 1e-6

        self.t: float | None = None
        self.ids: list[int] = []
        self.X = np.zeros((0, 4))
        self.P = np.zeros((0, 4, 4))
        self.t_seen = np.zeros(0)
        self.r_sum = np.zeros(0)
        self.r_n = np.zeros(0, dtype=int)
        self.hits = np.zeros(0, dtype=int)

        self.rejected: Counter[str] = Counter()  # detections / updates ignored, by reason
        self.resets = 0  # maneuver restarts
        self.dropped = 0

    # ------------------------------------------------------------------ model

    def _FQ(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Transition and process noise for a step of h seconds (CV, white acceleration)."""
        I2 = np.eye(2)
        F = np.block([[I2, h * I2], [np.zeros((2, 2)), I2]])
        Q = self.q * np.block([[h**3 / 3 * I2, h**2 / 2 * I2], [h**2 / 2 * I2, h * I2]])
        return F, Q

    def _predict(self, h: float) -> None:
        if h <= 0 or not self.ids:
            return
        F, Q = self._FQ(h)
        self.X = self.X @ F.T
        P = F @ self.P @ F.T + Q
        self.P = 0.5 * (P + P.transpose(0, 2, 1))

    def _correct(self, idx: np.ndarray, Z: np.ndarray) -> None:
        """Measurement update of tracks idx with positions Z (m, 2); Joseph form."""
        P = self.P[idx]
        y = Z - self.X[idx, :2]
        S = P[:, :2, :2] + self.R
        nis = np.einsum("ni,ni->n", y, np.linalg.solve(S, y[..., None])[..., 0])
        jump = nis > self.gate
        if np.any(jump):
            # Restart from the detection; the old velocity stays as the mean of a loose prior.
            j = idx[jump]
            self.X[j, :2] = Z[jump]
            self.P[j] = self.P0
            self.resets += int(jump.sum())
        keep = ~jump
        idx, P, y, S = idx[keep], P[keep], y[keep], S[keep]
        if idx.size == 0:
            return
        PHt = P[:, :, :2]  # P H^T
        K = np.linalg.solve(S, PHt.transpose(0, 2, 1)).transpose(0, 2, 1)  # (m, 4, 2); S symmetric
        self.X[idx] += (K @ y[..., None])[..., 0]
        IKH = np.eye(4) - K @ _H
        P = IKH @ P @ IKH.transpose(0, 2, 1) + K @ self.R @ K.transpose(0, 2, 1)
        self.P[idx] = 0.5 * (P + P.transpose(0, 2, 1))

    # ------------------------------------------------------------------ input

    def _clean(self, detections) -> list[tuple[int, np.ndarray, float]]:
        """Valid detections as (id, p, r); r = nan when none was given. Counts the rest."""
        out = []
        for d in detections:
            try:
                oid, p, r = d if len(d) == 3 else (*d, None)
            except (TypeError, ValueError):
                self.rejected["bad_shape"] += 1
                continue
            if isinstance(oid, bool) or not isinstance(oid, Integral):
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
            elif not (np.all(np.isfinite(p)) and (math.isfinite(r) or not given)):
                self.rejected["non_finite"] += 1
            elif given and r <= 0:
                self.rejected["bad_radius"] += 1
            else:
                out.append((int(oid), p.copy(), r))
        return out

    def update(self, t: float, detections) -> list[Track]:
        """One tick: predict every track to t, correct the detected, create, drop.

        A call with t older than the last one (a late message) is ignored and
        counted; the current tracks are returned unchanged.
        """
        if not math.isfinite(t):
            self.rejected["bad_time"] += 1
            return self.tracks()
        if self.t is not None and t < self.t:
            self.rejected["late_update"] += 1
            return self.tracks()
        if self.t is not None:
            self._predict(t - self.t)
        self.t = float(t)

        # Several detections of one id in a tick are applied one after another
        # (independent measurements at the same time): round k holds each id's k-th.
        rounds: list[dict[int, tuple[np.ndarray, float]]] = []
        for oid, p, r in self._clean(detections):
            k = sum(oid in rd for rd in rounds)
            if k == len(rounds):
                rounds.append({})
            rounds[k][oid] = (p, r)
        for rd in rounds:
            self._apply(rd)
        self._drop()
        return self.tracks()

    def _apply(self, dets: dict[int, tuple[np.ndarray, float]]) -> None:
        pos = {oid: k for k, oid in enumerate(self.ids)}
        new = [oid for oid in dets if oid not in pos]
        if new:
            m = len(new)
            self.ids += new
            self.X = np.vstack([self.X, np.hstack([[dets[o][0] for o in new], np.zeros((m, 2))])])
            self.P = np.concatenate([self.P, np.repeat(self.P0[None], m, axis=0)])
            self.t_seen = np.concatenate([self.t_seen, np.full(m, self.t)])
            self.r_sum = np.concatenate([self.r_sum, np.zeros(m)])
            self.r_n = np.concatenate([self.r_n, np.zeros(m, dtype=int)])
            self.hits = np.concatenate([self.hits, np.zeros(m, dtype=int)])
        old = [oid for oid in dets if oid in pos]
        if old:
            idx = np.array([pos[o] for o in old])
            self._correct(idx, np.array([dets[o][0] for o in old]))
        idx = np.array([self.ids.index(o) for o in dets])
        r = np.array([dets[o][1] for o in dets])
        has_r = ~np.isnan(r)
        np.add.at(self.r_sum, idx[has_r], r[has_r])
        np.add.at(self.r_n, idx[has_r], 1)
        self.hits[idx] += 1
        self.t_seen[idx] = self.t

    def _drop(self) -> None:
        # Tolerance for float tick times (ages are differences of sums of dt).
        gone = (self.t - self.t_seen) >= self.drop_after - 1e-6 * self.dt
        if not np.any(gone):
            return
        keep = ~gone
        self.dropped += int(gone.sum())
        self.ids = [oid for oid, k in zip(self.ids, keep, strict=True) if k]
        self.X, self.P, self.t_seen = self.X[keep], self.P[keep], self.t_seen[keep]
        self.r_sum, self.r_n, self.hits = self.r_sum[keep], self.r_n[keep], self.hits[keep]

    # ------------------------------------------------------------------ output

    def tracks(self) -> list[Track]:
        """The live tracks at the filter time, sorted by id (copies)."""
        out = []
        for k in sorted(range(len(self.ids)), key=lambda k: self.ids[k]):
            r = self.r_sum[k] / self.r_n[k] if self.r_n[k] else self.r_default
            out.append(Track(id=self.ids[k], p=self.X[k, :2].copy(), v=self.X[k, 2:].copy(),
                             r=float(r), cov=self.P[k].copy(), age=float(self.t - self.t_seen[k]),
                             hits=int(self.hits[k])))
        return out

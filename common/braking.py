"""Maximum braking inside the input box ||U_i||_inf <= alpha_i (the paper's limit).

For a double integrator zero acceleration is a coast, never a stop: the only way
to stop is to push against the velocity, at most alpha_i on each axis. `brake`
does that until the robot is at rest and then holds it there (u = 0 at v = 0).
It is the one safe fallback of the driver watchdog, the world's onboard watchdog
and the controller when its QP fails.

Shapes: a single robot is a 2-vector `Pdot` with scalar `alpha`; a team is a 2xN
array (columns are robots, as everywhere in flexform) with an N-vector or a
scalar `alpha`. Pure numpy, vectorised, no state.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ONBOARD_WATCHDOG_PERIODS", "brake", "braking_distance"]

# A robot that gets no actuation for this many control periods brakes on its own (the
# world's onboard watchdog in realtime).
ONBOARD_WATCHDOG_PERIODS = 3


def _alpha_like(alpha, shape: tuple[int, ...]) -> np.ndarray:
    """alpha_i broadcast onto an array of `shape` (one alpha per column/robot)."""
    a = np.asarray(alpha, dtype=float)
    if a.ndim == 1 and len(shape) == 2:
        a = a[None, :]  # N-vector alpha -> one per column of the 2xN array
    try:
        a = np.broadcast_to(a, shape)
    except ValueError:
        raise ValueError(f"alpha of shape {np.shape(alpha)} does not fit velocities of shape "
                         f"{shape} (expected a scalar or one alpha per robot)") from None
    if not np.all(np.isfinite(a)) or np.any(a < 0):
        raise ValueError(f"alpha must be finite and >= 0, got {alpha!r}")
    return a


def brake(Pdot, alpha, dt: float) -> np.ndarray:
    """Acceleration that stops the robot(s) fastest: u = clip(-v/dt, -alpha, alpha) per axis.

    While |v| > alpha*dt the robot decelerates at its limit; in the last step the
    input is just what lands the velocity at 0 under zero-order hold
    (v+ = v + u*dt), so it stops without overshoot and never reverses. The
    landing u is nudged by an ulp where rounding would flip the sign of v+; in
    the rare cases where no double lands exactly on 0 the remainder is a few ulp
    of v with v's own sign, removed on the next call.

    Non-finite velocity components: +-inf -> full braking against the sign,
    NaN -> 0 (direction unknown; pushing blindly could speed the robot up).
    """
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    v = np.asarray(Pdot, dtype=float)
    a = _alpha_like(alpha, v.shape)
    with np.errstate(invalid="ignore", over="ignore"):
        u = np.clip(-v / dt, -a, a)
    u = np.where(np.isnan(v), 0.0, u)

    # The landing step (|u| < alpha): make sure the integrator's v + u*dt keeps v's
    # sign. Lowering |u| by one ulp lowers |u*dt| by at most about one ulp of v.
    land = np.isfinite(v) & (np.abs(u) < a)
    if np.any(land):
        for _ in range(4):
            over = land & (np.abs(u * dt) > np.abs(v))
            if not np.any(over):
                break
            u = np.where(over, np.nextafter(u, 0.0), u)
        # One ulp more braking can sometimes hit 0 exactly; take it only if it does.
        up = np.nextafter(u, np.copysign(np.inf, -v))
        exact = land & (u * dt != -v) & (up * dt == -v) & (np.abs(up) <= a)
        u = np.where(exact, up, u)
    return u if u.ndim else u[()]


def braking_distance(v, alpha, *, norm: bool = False) -> np.ndarray:
    """Distance covered while braking at alpha from velocity v: v^2 / (2 alpha) per axis.

    Under box braking each axis stops on its own, so the stop point is offset by
    this vector (with v's signs); `norm=True` gives its Euclidean length (axis 0),
    i.e. one number per robot. In discrete time with ZOH the robot travels at
    most alpha*dt^2/8 further (the gentler landing step). alpha = 0 with v != 0
    gives inf.
    """
    v = np.asarray(v, dtype=float)
    a = _alpha_like(alpha, v.shape)
    v2 = v * v
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(v2 == 0.0, 0.0, v2 / (2.0 * a))
    if norm:
        return np.sqrt(np.sum(d * d, axis=0))
    return d if d.ndim else d[()]

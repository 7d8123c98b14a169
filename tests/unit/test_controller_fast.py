"""The controller's per-tick shortcuts against the plain formulas they replace.

- largest_eigenvalue_2x2 (closed form) against np.linalg.eigvalsh;
- obstacles_from_tracks against the eigvalsh version it replaced;
- RowBuilder.build (one stacked product, reused buffers) against every row computed
  on its own from its label, over ticks whose obstacle count goes up and down.
"""

from dataclasses import replace

import numpy as np
import pytest

from common.messages import Track, Tracks
from common.scenario import load_scenario
from services.controller.cbf_rows import BIG, SWEEP_MIN_SPEED, Obstacles, RowBuilder
from services.controller.core import Controller
from services.controller.stale import largest_eigenvalue_2x2, obstacles_from_tracks


def eig_max(C):
    return np.linalg.eigvalsh(C)[..., -1]


def closed_form(C):
    return largest_eigenvalue_2x2(C[..., 0, 0], C[..., 1, 0], C[..., 1, 1])


def test_closed_form_largest_eigenvalue_matches_eigvalsh_on_random_spd():
    rng = np.random.default_rng(0)
    L = rng.normal(size=(20000, 2, 2)) * np.exp(rng.uniform(-12, 6, (20000, 1, 1)))
    C = L @ L.transpose(0, 2, 1)
    ref = eig_max(C)
    assert np.all(np.abs(closed_form(C) - ref) <= 1e-12 * ref)


def test_closed_form_largest_eigenvalue_on_degenerate_covariances():
    a = np.array([1e-6, 3.0, 0.0, 2.0, 1e-300, 4.0])
    C = np.zeros((len(a) + 4, 2, 2))
    C[: len(a), 0, 0], C[: len(a), 1, 1] = a, a[::-1]  # diagonal, one of them zero
    C[len(a)] = 0.0  # no uncertainty at all
    C[len(a) + 1] = [[1.0, 0.0], [0.0, 1.0 + 1e-15]]  # nearly equal eigenvalues
    C[len(a) + 2] = [[2.5, 1e-9], [1e-9, 2.5]]
    C[len(a) + 3] = [[1.0, 2.0], [2.0, 4.0]]  # rank one: eigenvalues 0 and 5
    ref, got = eig_max(C), closed_form(C)
    assert np.all(np.abs(got - ref) <= 1e-12 * np.abs(ref))
    assert got[len(a)] == 0.0 and got[len(a) + 3] == pytest.approx(5.0, rel=1e-15)
    # the tracker's kron([[a, b], [b, c]], I2): each block is a multiple of I, exact
    assert np.array_equal(closed_form(np.eye(2) * np.array([0.3, 7e-5])[:, None, None]), [0.3, 7e-5])


def old_obstacles_from_tracks(msg, extra_s):
    """The eigvalsh version obstacles_from_tracks replaced (reference)."""
    extra_s = max(float(extra_s), 0.0)
    p = np.array([tr.p for tr in msg.tracks], float).T
    v = np.array([tr.v for tr in msg.tracks], float).T
    r = np.array([tr.r for tr in msg.tracks], float)
    age = np.array([tr.age for tr in msg.tracks], float)
    cov = np.array([tr.cov for tr in msg.tracks], float).reshape(-1, 4, 4)
    sigma_p = np.sqrt(np.maximum(eig_max(cov[:, :2, :2]), 0.0))
    sigma_v = np.sqrt(np.maximum(eig_max(cov[:, 2:, 2:]), 0.0))
    inflate = 3.0 * (sigma_p + sigma_v * extra_s) + np.hypot(v[0], v[1]) * (age + extra_s)
    return Obstacles(p + v * extra_s, v, r, np.minimum(inflate, 2.0))


@pytest.mark.parametrize("m", [1, 3, 17])
def test_obstacles_from_tracks_matches_the_eigvalsh_version(m):
    rng = np.random.default_rng(m)
    for _ in range(50):
        L = rng.normal(size=(m, 4, 4)) * 0.05
        cov = L @ L.transpose(0, 2, 1)
        cov[: m // 2, 1, 0] += 1e-4  # not symmetric: both read the lower triangle
        msg = Tracks(tick=3, t=0.03, tracks=[
            Track(id=j, p=tuple(rng.uniform(-10, 10, 2)), v=tuple(rng.normal(0, 1, 2)),
                  r=float(rng.uniform(0.1, 1)), cov=cov[j].ravel().tolist(), age=float(rng.uniform(0, 0.5)))
            for j in range(m)])
        extra = float(rng.choice([0.0, 0.03, 0.4]))
        new, old = obstacles_from_tracks(msg, extra), old_obstacles_from_tracks(msg, extra)
        assert np.array_equal(new.p, old.p) and np.array_equal(new.v, old.v) and np.array_equal(new.r, old.r)
        assert np.allclose(new.inflate, old.inflate, rtol=1e-12, atol=0.0)


def reference_rows(rb: RowBuilder, P, Pdot, ob: Obstacles, dt: float):
    """Every row's (c_x, c_y, b, h) from its label and the formulas of cbf_rows, one row at a time."""
    cbf, alpha = rb.cbf, rb.alpha
    D_obs = np.maximum(cbf.d_min_obstacle, ob.r + rb.d_r / 2) + (0.0 if ob.inflate is None else ob.inflate)
    rows = []
    for kind, i, j in rb.labels:
        if kind == "speed":  # |v_i,axis| <= v_cap = brake_fraction alpha_i T: sign(v) U <= eps h
            v, T = Pdot[j, i], cbf.stop_time
            cap = cbf.brake_fraction * alpha[i] * T
            c = np.zeros(2)
            c[j] = np.sign(v)
            rows.append((c[0], c[1], max(cbf.eps * (cap - abs(v)), -cap / T), cap - abs(v)))
            continue
        if kind == "overstretch" and cbf.form == "sound":  # the rest point of the common stop
            x, xd, T = P[:, i] - P[:, j], Pdot[:, i] - Pdot[:, j], cbf.stop_time
            E = x + xd * T / 2
            nE = E / max(np.hypot(*E), 1e-9)
            h = cbf.d_max - cbf.margin - np.hypot(*E)
            v_ret = min(cbf.restore_rate * max(-h, 0.0), cbf.restore_speed)
            # hdot = -nE^T (xd + U_rel T/2) >= -eps h (or >= v_ret inside the band), w: noise
            b = (cbf.eps * h if h > 0 else -v_ret) - nE @ xd - 2 * cbf.accel_error * T / 2
            rows.append((nE[0] * T / 2, nE[1] * T / 2, b, h))
            continue
        if kind in ("agent_agent", "overstretch"):
            x, xd, a = P[:, i] - P[:, j], Pdot[:, i] - Pdot[:, j], alpha[i] + alpha[j]
            D = cbf.d_max if kind == "overstretch" else cbf.d_min_agent
        else:
            if j >= ob.m:
                rows.append((0.0, 0.0, BIG, np.inf))  # an unused obstacle slot
                continue
            if kind == "agent_obstacle":
                x, xd, a = P[:, i], Pdot[:, i], alpha[i]
            else:  # virtual agent i: x = P w (on edge e, w = (1 - nu) e_e + nu e_(e+1), eq 30)
                w = rb.virtual[i]
                x, xd = P @ w, Pdot @ w
                a = w @ alpha if (w >= 0).all() else alpha[w != 0].min()
            x, xd, D = x - ob.p[:, j], xd - ob.v[:, j], D_obs[j]
            # sound form: a moving obstacle is the capsule it sweeps in outage_horizon s, unless
            # the body is already past D of that capsule
            speed = np.hypot(*ob.v[:, j])
            length = cbf.outage_horizon * max(speed - SWEEP_MIN_SPEED, 0.0) if cbf.form == "sound" else 0.0
            side = False
            if length > 0:
                S = ob.v[:, j] / speed * length
                t = min(max((x @ S) / (S @ S), 0.0), 1.0)
                if np.hypot(*(x - t * S)) >= D:
                    x, side = x - t * S, 0.0 < t < 1.0
        sgn, eps = (-1.0, cbf.eps_max) if kind == "overstretch" else (1.0, cbf.eps)
        d = max(np.hypot(*x), 1e-9)
        n = x / d
        v_r = n @ xd
        if cbf.form == "paper":
            h = 2 * a * sgn * (d - D) - v_r**2
            c, b = d * v_r * n, sgn * a * d * v_r + 0.5 * d * eps * h
        else:
            a = a * cbf.brake_fraction
            v_t2 = 0.0 if kind in ("agent_obstacle", "virtual_obstacle") and side else max(xd @ xd - v_r**2, 0.0)
            gap = sgn * (d - D) - cbf.margin
            if gap > 0:  # h = sqrt(2 a gap) + sgn v_r
                root = np.sqrt(2 * a * gap)
                h = sgn * v_r + root
                b = eps * sgn * v_r + sgn * v_t2 / d + a * sgn * v_r / root + eps * root
            else:  # restoring: h = sgn v_r - min(k depth, v_cap), hdot >= -eps h + w
                k, cap = cbf.restore_rate, cbf.restore_speed
                v_ret = min(k * -gap, cap)
                h = sgn * v_r - v_ret
                dv_ret = -k * sgn * v_r if k * -gap < cap else 0.0
                w = cbf.accel_error * (1.0 if kind == "agent_obstacle" else
                                       2.0 if kind != "virtual_obstacle" else np.abs(rb.virtual[i]).sum())
                # hdot = sgn (n^T U + v_t^2/d) - dv_ret >= -eps h + w
                b = sgn * v_t2 / d - dv_ret + eps * h - w
                if -gap < cbf.margin and kind == "agent_agent":  # band: also braking against D
                    root = np.sqrt(2 * a * (gap + cbf.margin))
                    b = min(b, eps * sgn * v_r + sgn * v_t2 / d + a * sgn * v_r / root + eps * root)
                elif kind == "agent_agent" and sgn * v_r < 0:  # past D, closing: stop closing
                    gain = max(1.0 / dt - eps, 0.0)  # within a period, at most at a
                    b = min(b, max(-a, gain * sgn * v_r) + sgn * v_t2 / d)
            c = -sgn * n
        rows.append((c[0], c[1], min(max(b, -BIG), BIG), h))
    return np.array(rows).T


@pytest.mark.parametrize("form", ["sound", "paper"])
@pytest.mark.parametrize("scenario,accel_error", [("paper-s1", 0.0), ("paper-s2", 0.0), ("paper-s2", 0.3)])
def test_build_matches_each_row_on_its_own_as_obstacles_come_and_go(scenario, accel_error, form):
    sc = load_scenario(scenario)
    sc = sc.replace(cbf=replace(sc.cbf, accel_error=accel_error))
    ctrl = Controller(sc, backend="daqp", form=form, obstacle_slots=3)
    rb, n = ctrl.rows, sc.n
    rng = np.random.default_rng(11)
    for m in [3, 1, 0, 2, 5, 3, 0, 4, 1]:  # fewer, as many as and more obstacles than slots
        g = rng.uniform(2, 12, 2)
        P, Pdot = g[:, None] + rng.normal(0, 1.2, (2, n)), rng.normal(0, 1.5, (2, n))
        ob = Obstacles(g[:, None] + rng.normal(0, 2.0, (2, m)), rng.normal(0, 0.5, (2, m)),
                       rng.uniform(0.3, 0.8, m), rng.uniform(0, 0.2, m))
        A, b, h, d, (c_x, c_y) = rb.build(P, Pdot, ob)
        if m > rb.m:  # the QP sees the nearest ones only
            from services.controller.cbf_rows import nearest
            ob = nearest(ob, P, rb.m)
        ref_cx, ref_cy, ref_b, ref_h = reference_rows(rb, P, Pdot, ob, sc.dt)
        for got, ref in ((c_x, ref_cx), (c_y, ref_cy), (b, ref_b), (h, ref_h)):
            assert np.allclose(got, ref, rtol=1e-10, atol=1e-10), (m, np.max(np.abs(got - ref)))
        assert np.array_equal(A, np.hstack((c_x[:, None] * rb.M, c_y[:, None] * rb.M)))
        assert np.isnan(d).sum() == (n + rb.n_virtual) * max(rb.m - m, 0)  # unused rows have no distance

"""The paper's formation math (eqs 2-22) checked numerically."""

import math

import numpy as np
import pytest

from common.formation import (
    H_matrix,
    NominalController,
    alignment,
    centred,
    hurwitz_poles,
    rot,
    scale_orientation,
    shape_cost,
    target_configuration,
    wrap_angle,
)
from common.scenario import Gains, load_scenario


def random_shape(rng, n):
    """A random non-degenerate polygon-ish shape (2xN), centred."""
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    r = rng.uniform(0.8, 2.0, n)
    P = np.vstack((r * np.cos(ang), r * np.sin(ang)))
    return centred(P)


@pytest.mark.parametrize("seed", range(20))
def test_alignment_recovers_similarity_transform(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 9))
    Pdb = random_shape(rng, n)
    s, th = rng.uniform(0.3, 3.0), rng.uniform(-math.pi + 1e-3, math.pi)
    g = rng.uniform(-20, 20, 2)
    P = s * rot(th) @ Pdb + g[:, None]
    h1, h2 = alignment(centred(P), Pdb)
    s_est, th_est = scale_orientation(h1, h2)
    assert s_est == pytest.approx(s, rel=1e-12)
    assert wrap_angle(th_est - th) == pytest.approx(0.0, abs=1e-12)
    assert shape_cost(centred(P), H_matrix(h1, h2), Pdb) == pytest.approx(0.0, abs=1e-18)
    # a perturbed shape has a positive cost
    Pn = P + rng.normal(0, 0.1, P.shape)
    h1, h2 = alignment(centred(Pn), Pdb)
    assert shape_cost(centred(Pn), H_matrix(h1, h2), Pdb) > 1e-6


def test_target_configuration_eq2():
    P_d = np.array([[0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 1.0, 1.0]]) + 5.0
    P_T = target_configuration(P_d, 2.0, math.pi / 2)
    assert np.allclose(P_T.mean(axis=1), P_d.mean(axis=1))
    nc = NominalController(Gains(), P_d, 2.0, math.pi / 2)
    e = nc.errors(P_T)
    assert e.gamma == pytest.approx(0, abs=1e-20) and e.e_s == pytest.approx(0, abs=1e-12)
    assert e.e_theta == pytest.approx(0, abs=1e-12) and np.allclose(e.e_g, 0)


@pytest.mark.parametrize("seed", range(10))
def test_U_gamma_keeps_g_s_theta_from_rest(seed):
    """Eqs 16-21: under U_gamma alone, from rest, H (so s, theta) and g stay fixed."""
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(3, 8))
    nc = NominalController(Gains(), random_shape(rng, n) + 10.0, 1.0, 0.0)
    P = random_shape(rng, n) * 1.5 + rng.uniform(-5, 5, 2)[:, None]
    Pdot = np.zeros_like(P)
    e0 = nc.errors(P)
    dt = 1e-3
    gammas = []
    for _ in range(3000):
        U = nc.U_gamma(P, Pdot)
        P, Pdot = P + Pdot * dt + 0.5 * U * dt**2, Pdot + U * dt
        gammas.append(nc.errors(P).gamma)
    e1 = nc.errors(P)
    assert e1.s == pytest.approx(e0.s, rel=1e-9)
    assert e1.theta == pytest.approx(e0.theta, abs=1e-9)
    assert np.allclose(e1.e_g, e0.e_g, atol=1e-9)
    # and the shape itself converged
    assert gammas[-1] < 1e-3 * max(e0.gamma, 1e-9) + 1e-9


def test_paper_gains_make_A_hurwitz_eq15():
    for name in ("paper-s1", "paper-s2"):
        sc = load_scenario(name)
        nc = NominalController(sc.gains, sc.P_d, sc.s_d, sc.theta_d)
        poles = hurwitz_poles(sc.gains, nc.Pdb)
        assert np.all(poles.real < 0), poles
    # a gain set that is not Hurwitz is detected
    bad = Gains(k1H=-4.0, alpha_G=0.0)
    assert np.any(hurwitz_poles(bad, nc.Pdb).real > 0)


@pytest.mark.parametrize("seed", range(12))
def test_random_targets_reached_from_rest(seed):
    """No obstacles, no CBF: U_f drives the double integrators to P_T."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 7))
    P_d = random_shape(rng, n) + rng.uniform(-10, 10, 2)[:, None]
    s_d = rng.uniform(0.6, 1.6)
    th_d = rng.uniform(-math.radians(179), math.radians(179))
    # start: the target shape, rotated by up to 179 deg, rescaled and moved
    start = rot(rng.uniform(-3.1, 3.1)) @ (centred(P_d) * rng.uniform(0.5, 1.5)) + rng.uniform(-10, 10, 2)[:, None]
    start += rng.normal(0, 0.2, start.shape)
    nc = NominalController(Gains(), P_d, s_d, th_d)
    P, Pdot, dt = start, np.zeros_like(start), 0.01
    for _ in range(int(60 / dt)):
        U, e = nc(P, Pdot)
        P, Pdot = P + Pdot * dt + 0.5 * U * dt**2, Pdot + U * dt
    e = nc.errors(P)
    assert e.gamma < 1e-3 and abs(e.e_s) < 0.01 and abs(e.e_theta) < 0.01 and np.hypot(*e.e_g) < 0.05
    assert np.allclose(P, target_configuration(P_d, s_d, th_d), atol=0.05)


@pytest.mark.parametrize("seed", range(10))
def test_collected_U_f_equals_the_sum_of_its_equations(seed):
    rng = np.random.default_rng(500 + seed)
    n = int(rng.integers(3, 9))
    nc = NominalController(Gains(k1g=0.3, k2s=1.5), random_shape(rng, n) + 4.0, rng.uniform(0.5, 2), rng.uniform(-3, 3))
    P = random_shape(rng, n) * 2 + rng.uniform(-9, 9, 2)[:, None]
    Pdot = rng.normal(0, 1, P.shape)
    U_f, e = nc(P, Pdot)
    ref = sum(nc.terms(P, Pdot).values())
    assert np.allclose(U_f, ref, atol=1e-10)
    assert e.gamma == pytest.approx(shape_cost(centred(P), H_matrix(*alignment(centred(P), nc.Pdb)), nc.Pdb))

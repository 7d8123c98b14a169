"""The paper's formation math (eqs 2-7, 8-10, 17-22), pure numpy.

Conventions: positions are 2xN arrays (column i = robot i), the paper's symbols
are kept (P, Pb, Pdb, H, U_gamma ...). Nothing here does I/O or keeps a clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.scenario import Gains

# S = [(0, 1)^T, (-1, 0)^T]: rotation by +90 degrees (eq 7).
S = np.array([[0.0, -1.0], [1.0, 0.0]])


def rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def wrap_angle(a: float) -> float:
    """Wrap to (-pi, pi]."""
    a = math.fmod(a + math.pi, 2.0 * math.pi)
    if a <= 0.0:
        a += 2.0 * math.pi
    return a - math.pi


def target_configuration(P_d: np.ndarray, s_d: float, theta_d: float) -> np.ndarray:
    """P_T = s_d R(theta_d) (P_d - g_d 1^T) + g_d 1^T (eq 2)."""
    g_d = P_d.mean(axis=1, keepdims=True)
    return s_d * rot(theta_d) @ (P_d - g_d) + g_d


def centred(P: np.ndarray) -> np.ndarray:
    """P_b = P - g 1^T (eq 4, and eq 5 for P_d)."""
    return P - P.mean(axis=1, keepdims=True)


def alignment(Pb: np.ndarray, Pdb: np.ndarray) -> tuple[float, float]:
    """h1, h2 of the optimal similarity H aligning Pdb onto Pb (eq 7)."""
    tr = float(np.sum(Pdb * Pdb))  # tr(Pdb Pdb^T)
    h1 = float(np.sum(Pb * Pdb)) / tr  # tr(Pb Pdb^T)
    h2 = float(np.sum(Pb * (S @ Pdb))) / tr  # tr(Pb (S Pdb)^T)
    return h1, h2


def H_matrix(h1: float, h2: float) -> np.ndarray:
    """H = [[h1, -h2], [h2, h1]] (eq 6)."""
    return np.array([[h1, -h2], [h2, h1]])


def scale_orientation(h1: float, h2: float) -> tuple[float, float]:
    """s = sqrt(|H|), theta = atan2(h2, h1) (text after eq 7)."""
    return math.hypot(h1, h2), math.atan2(h2, h1)


def shape_cost(Pb: np.ndarray, H: np.ndarray, Pdb: np.ndarray) -> float:
    """gamma = 1/2 ||Pb - H Pdb||_F^2 (eq 3)."""
    E = Pb - H @ Pdb
    return 0.5 * float(np.sum(E * E))


def right_pinv_projector(Pdb: np.ndarray) -> np.ndarray:
    """Pdb^+ Pdb (NxN), with Pdb^+ the right Moore-Penrose pseudoinverse (eq 9)."""
    return Pdb.T @ np.linalg.solve(Pdb @ Pdb.T, Pdb)


def hurwitz_poles(gains: Gains, Pdb: np.ndarray) -> np.ndarray:
    """Roots of A for each agent i (eqs 11-15): shape (N, 2), complex."""
    g = gains
    pi = np.diag(right_pinv_projector(Pdb))  # (Pdb^+ Pdb)_ii
    a21 = -g.alpha_H * g.k1H + g.alpha_G * g.k1G * (pi - 1.0)  # eq 12
    a22 = -g.alpha_H * g.k2H + g.alpha_G * g.k2G * (pi - 1.0)  # eq 13
    return np.array([np.roots([1.0, -b, -a]) for a, b in zip(a21, a22, strict=True)])


@dataclass
class FormationErrors:
    gamma: float
    e_s: float
    e_theta: float
    e_g: np.ndarray  # (2,)
    s: float
    theta: float


class NominalController:
    """U_f = U_gamma + U_s + U_g + U_theta (eqs 8-10, 17-22) for one target.

    The target-dependent constants (Pdb, its projector, tr(Pdb Pdb^T)) are
    computed once; `set_target` replaces them when the target changes live.
    """

    def __init__(self, gains: Gains, P_d: np.ndarray, s_d: float, theta_d: float):
        self.gains = gains
        self.set_target(P_d, s_d, theta_d)

    def set_target(self, P_d: np.ndarray, s_d: float, theta_d: float) -> None:
        P_d = np.asarray(P_d, float)
        self.P_d, self.s_d, self.theta_d = P_d, float(s_d), float(theta_d)
        self.g_d = P_d.mean(axis=1)
        self.Pdb = P_d - self.g_d[:, None]
        self.SPdb = S @ self.Pdb
        self.Pdb_flat, self.SPdb_flat = self.Pdb.ravel().copy(), self.SPdb.ravel().copy()
        self.tr_dd = float(np.sum(self.Pdb * self.Pdb))
        self.Pi = right_pinv_projector(self.Pdb)  # Pdb^+ Pdb
        self.P_T = target_configuration(P_d, s_d, theta_d)

    def errors(self, P: np.ndarray) -> FormationErrors:
        g = P.mean(axis=1)
        Pb = P - g[:, None]
        h1 = float(np.sum(Pb * self.Pdb)) / self.tr_dd
        h2 = float(np.sum(Pb * self.SPdb)) / self.tr_dd
        s, theta = math.hypot(h1, h2), math.atan2(h2, h1)
        HPdb = h1 * self.Pdb + h2 * self.SPdb
        E = Pb - HPdb
        return FormationErrors(0.5 * float(np.sum(E * E)), s - self.s_d,
                               wrap_angle(theta - self.theta_d), g - self.g_d, s, theta)

    def __call__(self, P: np.ndarray, Pdot: np.ndarray) -> tuple[np.ndarray, FormationErrors]:
        """U_f (eq 22) and the errors, with the terms of eqs 8-10, 17, 19, 20 collected.

        Collecting is exact algebra, done for speed (this runs every tick); `terms`
        computes each equation on its own and a test checks the two agree.
          H Pdb = h1 Pdb + h2 S Pdb,  S H Pdb = h1 S Pdb - h2 Pdb,
          Pb Pdb^+ Pdb = P Pdb^+ Pdb  (as Pdb 1 = 0; the same for the velocities).
        """
        k = self.gains
        n_inv = 1.0 / P.shape[1]
        g = P.sum(axis=1) * n_inv
        Pb = P - g[:, None]  # eq 4
        Pdot_b = Pdot - (Pdot.sum(axis=1) * n_inv)[:, None]
        pdb, spdb = self.Pdb_flat, self.SPdb_flat
        h1 = float(pdb @ Pb.ravel()) / self.tr_dd  # eq 7
        h2 = float(spdb @ Pb.ravel()) / self.tr_dd
        h1dot = float(pdb @ Pdot_b.ravel()) / self.tr_dd  # H-dot from Pb-dot
        h2dot = float(spdb @ Pdot_b.ravel()) / self.tr_dd
        s, theta = math.hypot(h1, h2), math.atan2(h2, h1)
        e_s = s - self.s_d
        e_theta = wrap_angle(theta - self.theta_d)
        e_g = g - self.g_d
        aH, aG = k.alpha_H, k.alpha_G
        ks = k.k1s * e_s / s
        kt = k.k1theta * e_theta
        c_Pdb = aH * (k.k1H * h1 + k.k2H * h1dot) - ks * h1 + kt * h2  # eqs 8, 17, 20
        c_SPdb = aH * (k.k1H * h2 + k.k2H * h2dot) - ks * h2 - kt * h1
        c_Pb = aH * k.k1H + aG * k.k1G  # eqs 8, 9
        c_Pdot_b = aH * k.k2H + aG * k.k2G + k.k2s + k.k2theta  # eqs 8, 9, 17, 20
        U_f = (c_Pdb * self.Pdb + c_SPdb * self.SPdb
               + (aG * k.k1G * P + aG * k.k2G * Pdot) @ self.Pi  # eq 9
               - c_Pb * Pb - c_Pdot_b * Pdot_b
               - k.k2g * Pdot - k.k1g * e_g[:, None])  # eq 19
        E = Pb.ravel() - h1 * pdb - h2 * spdb
        err = FormationErrors(0.5 * float(E @ E), e_s, e_theta, e_g, s, theta)
        return U_f, err

    def terms(self, P: np.ndarray, Pdot: np.ndarray) -> dict[str, np.ndarray]:
        """Each term of U_f computed from its own equation (reference for tests)."""
        k = self.gains
        Pb, Pdot_b = centred(P), centred(Pdot)
        h1, h2 = alignment(Pb, self.Pdb)
        h1dot, h2dot = alignment(Pdot_b, self.Pdb)
        H, Hdot = H_matrix(h1, h2), H_matrix(h1dot, h2dot)
        s, theta = scale_orientation(h1, h2)
        e_s, e_theta = s - self.s_d, wrap_angle(theta - self.theta_d)
        e_g = P.mean(axis=1) - self.g_d
        U_H = k.k1H * (H @ self.Pdb - Pb) + k.k2H * (Hdot @ self.Pdb - Pdot_b)  # eq 8
        U_G = k.k1G * (Pb @ self.Pi - Pb) + k.k2G * (Pdot_b @ self.Pi - Pdot_b)  # eq 9
        return {
            "U_gamma": k.alpha_H * U_H + k.alpha_G * U_G,  # eq 10
            "U_s": -k.k1s * e_s * (1.0 / s) * H @ self.Pdb - k.k2s * Pdot_b,  # eq 17
            "U_g": -k.k1g * e_g[:, None] - k.k2g * Pdot,  # eq 19
            "U_theta": -k.k1theta * e_theta * S @ H @ self.Pdb - k.k2theta * Pdot_b,  # eq 20
        }

    def U_gamma(self, P: np.ndarray, Pdot: np.ndarray) -> np.ndarray:
        """The shape term alone (eq 10), for the invariance checks of eqs 16-21."""
        return self.terms(P, Pdot)["U_gamma"]

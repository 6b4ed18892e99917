"""The controller's model of the quadrotor with a cable-suspended payload (corrected).

This is the paper's model (its eqs. (6)-(19)) with every erratum fixed; see
docs/model.md for the derivation and the list of errata with their evidence.

State ``[x, xd, z, zd, theta, thetad, alpha, alphad]``, paper frame (x forward,
z up, theta positive when it tilts the thrust toward +x), payload at
``(x - l sin alpha, z - l cos alpha)``.  In the paper's affine form::

    xdd     = g_x(theta, alpha) u1 + f_x(alpha, alphad)
    zdd     = g_z(theta, alpha) u1 + f_z(alpha, alphad)
    thetadd = g_theta tau                  (g_theta = 1 / I_theta)
    alphadd = g_alpha(theta, alpha) u1

The scalar functions take the parameter array ``PhysicalParams.as_array()`` so
that the controller kernels can use them compiled or in plain Python.
"""

from __future__ import annotations

import math

import numpy as np

from slungload.jit import njit
from slungload.params import P_G, P_I, P_L, P_M, P_MC, PhysicalParams


@njit
def g_x(theta, alpha, p):
    M = p[P_M]
    mc = p[P_MC]
    return ((M + mc) * math.sin(theta) - mc * math.sin(alpha) * math.cos(theta - alpha)) / (M * (M + mc))


@njit
def f_x(alpha, alphad, p):
    mc = p[P_MC]
    return -mc * p[P_L] * alphad * alphad * math.sin(alpha) / (p[P_M] + mc)


@njit
def g_z(theta, alpha, p):
    M = p[P_M]
    mc = p[P_MC]
    return ((M + mc) * math.cos(theta) - mc * math.cos(alpha) * math.cos(theta - alpha)) / (M * (M + mc))


@njit
def f_z(alpha, alphad, p):
    mc = p[P_MC]
    return -mc * p[P_L] * alphad * alphad * math.cos(alpha) / (p[P_M] + mc) - p[P_G]


@njit
def g_theta(p):
    return 1.0 / p[P_I]


@njit
def g_alpha(theta, alpha, p):
    return math.sin(theta - alpha) / (p[P_M] * p[P_L])


def accelerations(state, u1: float, tau: float, params: PhysicalParams) -> np.ndarray:
    """(xdd, zdd, thetadd, alphadd) of the corrected affine model (10)-(13)."""
    p = params.as_array()
    _, _, _, _, th, _, al, ald = state
    return np.array([
        g_x(th, al, p) * u1 + f_x(al, ald, p),
        g_z(th, al, p) * u1 + f_z(al, ald, p),
        g_theta(p) * tau,
        g_alpha(th, al, p) * u1,
    ])


def state_derivative(state, u1: float, tau: float, params: PhysicalParams) -> np.ndarray:
    xdd, zdd, thdd, aldd = accelerations(state, u1, tau, params)
    s = np.asarray(state, dtype=float)
    return np.array([s[1], xdd, s[3], zdd, s[5], thdd, s[7], aldd])


def linearization(params: PhysicalParams) -> tuple[np.ndarray, np.ndarray]:
    """A (8x8), B (8x2) at hover, u = [u1 - (M + m_c) g, tau] (corrected eqs. (23), (24))."""
    M, mc, l, g, I = params.M, params.m_c, params.l, params.g, params.I_theta
    A = np.zeros((8, 8))
    A[0, 1] = A[2, 3] = A[4, 5] = A[6, 7] = 1.0
    A[1, 4] = g * (M + mc) / M
    A[1, 6] = -g * mc / M
    A[7, 4] = g * (M + mc) / (M * l)
    A[7, 6] = -g * (M + mc) / (M * l)
    B = np.zeros((8, 2))
    B[3, 0] = 1.0 / (M + mc)
    B[5, 1] = 1.0 / I
    return A, B


def controllability_matrix(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The paper's C = [b1 A b1 ... A^(n-1) b1  b2 ... A^(n-1) b2] (n x n m, not square)."""
    n = A.shape[0]
    cols = []
    for j in range(B.shape[1]):
        v = B[:, j]
        for _ in range(n):
            cols.append(v)
            v = A @ v
    return np.column_stack(cols)


def kronecker_indices(A: np.ndarray, B: np.ndarray, tol: float = 1e-9) -> tuple[int, ...]:
    """Controllability (Kronecker) indices: scan b1, b2, A b1, A b2, ... keeping independent columns."""
    n, m = B.shape
    kept: list[np.ndarray] = []
    indices = [0] * m
    blocked = [False] * m
    powers = [B[:, j].copy() for j in range(m)]
    for _ in range(n):
        for j in range(m):
            if blocked[j]:
                continue
            trial = np.column_stack(kept + [powers[j]])
            if np.linalg.matrix_rank(trial, tol=tol * max(1.0, np.abs(trial).max())) == len(kept) + 1:
                kept.append(powers[j])
                indices[j] += 1
            else:
                blocked[j] = True
            powers[j] = A @ powers[j]
    return tuple(indices)


def flat_output_rows(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Rows of the flat outputs (what the paper's eq. (25) meant).

    The square matrix is the one built from the Kronecker indices,
    ``Cbar = [b1 .. A^(k1-1) b1  b2 .. A^(k2-1) b2]``; the flat outputs are rows
    k1 and k1 + k2 of its inverse (eq. (25) "inverts" the 8 x 16 matrix C).
    """
    ks = kronecker_indices(A, B)
    cols = []
    for j, k in enumerate(ks):
        v = B[:, j]
        for _ in range(k):
            cols.append(v)
            v = A @ v
    Cbar_inv = np.linalg.inv(np.column_stack(cols))
    ends = np.cumsum(ks) - 1
    return Cbar_inv[ends, :]

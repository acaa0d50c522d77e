"""Random processes the world's errors are made of, and the simulator's own segment geometry."""

from __future__ import annotations

import numpy as np


def gauss_markov(n: int, dt: float, tau: float, rng: np.random.Generator, dims: int = 2) -> np.ndarray:
    """Unit-variance first-order Gauss–Markov sequence(s), started in steady state."""
    phi = np.exp(-dt / tau)
    w = rng.normal(0, 1, (n, dims)) * np.sqrt(1 - phi * phi)
    x = np.empty((n, dims))
    x[0] = rng.normal(0, 1, dims)
    for k in range(1, n):
        x[k] = phi * x[k - 1] + w[k]
    return x


def crossings(p: np.ndarray, q: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(..., w) bool: does the segment p→q (points (..., 2)) cross each wall segment (w, 4)?"""
    p = p[..., None, :]
    q = q[..., None, :]
    a, b = segs[:, :2], segs[:, 2:]

    def orient(u, v, w):
        return (v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1]) - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0])

    d1, d2 = orient(a, b, p), orient(a, b, q)
    d3, d4 = orient(p, q, a), orient(p, q, b)
    return (d1 * d2 < 0) & (d3 * d4 < 0)

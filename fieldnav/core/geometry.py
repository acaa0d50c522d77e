"""Plane geometry the map and the UWB models share."""

from __future__ import annotations

import numpy as np


def count_crossings(p: np.ndarray, q: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """How many wall segments (w, 4: x1, y1, x2, y2) each segment p->q crosses; p, q (..., 2)."""
    if len(walls) == 0:
        return np.zeros(np.shape(p)[:-1], int)
    p = np.asarray(p)[..., None, :]
    q = np.asarray(q)[..., None, :]
    s, e = walls[:, :2], walls[:, 2:]

    def orient(a, b, c):
        return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])

    hit = (orient(p, q, s) * orient(p, q, e) < 0) & (orient(s, e, p) * orient(s, e, q) < 0)
    return hit.sum(-1)

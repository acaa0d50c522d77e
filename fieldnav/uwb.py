"""UWB: the range model the filters couple tightly to, and a robust trilateration node.

NLOS makes a range *longer* than the line of sight, never shorter (bar noise), so the robust
loss here is asymmetric: residuals where the measured range is too long are down-weighted
harder (Cauchy) than ones where it is too short (Huber). A plain χ² gate with LOS noise would
throw most NLOS ranges away and then trust the remaining geometry blindly (DESIGN.md §5).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fieldnav.messages import UwbPosition, UwbRanges


@dataclass
class UwbConfig:
    tag_height: float = 1.3  # m above the site's height datum (chest)
    sigma: float = 0.12  # m, LOS range noise + anchor bias the filters assume
    huber: float = 1.5  # short-side threshold (in sigmas)
    cauchy: float = 2.0  # long-side (NLOS) scale (in sigmas)
    max_residual: float = 5.0  # m: a range this far from the prediction is an outlier
    min_anchors: int = 3


def predict_ranges(e: float, n: float, anchors: np.ndarray, tag_height: float) -> tuple[np.ndarray, np.ndarray]:
    """Predicted 3-D ranges from a horizontal position to anchors (k, 3), and their e/n Jacobian."""
    dx = e - anchors[:, 0]
    dy = n - anchors[:, 1]
    dz = tag_height - anchors[:, 2]
    r = np.sqrt(dx * dx + dy * dy + dz * dz)
    r_safe = np.maximum(r, 1e-3)
    jac = np.stack([dx / r_safe, dy / r_safe], -1)
    return r, jac


def robust_weights(residual: np.ndarray, sigma: np.ndarray | float, cfg: UwbConfig) -> np.ndarray:
    """IRLS weights for range residuals (measured − predicted), asymmetric for NLOS."""
    u = residual / sigma
    w = np.ones_like(u)
    long = u > 0
    w[long] = 1.0 / (1.0 + (u[long] / cfg.cauchy) ** 2)
    short = (~long) & (np.abs(u) > cfg.huber)
    w[short] = cfg.huber / np.abs(u[short])
    return w


def match_anchors(msg: UwbRanges, anchor_index: dict[str, int], anchors: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Ranges of a message that belong to surveyed anchors: (ranges, anchor xyz, ids)."""
    rs, xyz, ids = [], [], []
    for r in msg.ranges:
        i = anchor_index.get(r.anchor_id)
        if i is None or not math.isfinite(r.range) or r.range <= 0.0:
            continue
        rs.append(r.range)
        xyz.append(anchors[i])
        ids.append(r.anchor_id)
    return np.array(rs, dtype=float), np.array(xyz, dtype=float).reshape(-1, 3), ids


class Trilateration:
    """Ranges -> horizontal position with an NLOS-robust loss (the paper's 'trilateration node')."""

    def __init__(self, anchor_ids: list[str], anchors: np.ndarray, cfg: UwbConfig | None = None) -> None:
        self.cfg = cfg or UwbConfig()
        self.anchors = np.asarray(anchors, dtype=float).reshape(-1, 3)
        self.index = {a: i for i, a in enumerate(anchor_ids)}
        self.last: tuple[float, float] | None = None
        self.rejected = 0

    def solve(self, msg: UwbRanges, robust: bool = True) -> UwbPosition | None:
        r, a, _ = match_anchors(msg, self.index, self.anchors)
        if len(r) < self.cfg.min_anchors:
            self.rejected += 1
            return None
        x0 = self.last if self.last is not None else tuple(a[:, :2].mean(axis=0))
        sol = solve_position(r, a, self.cfg, x0, robust)
        if sol is None:
            self.rejected += 1
            return None
        e, n, sigma, q = sol
        self.last = (e, n)
        return UwbPosition(msg.t, e, n, self.cfg.tag_height, quality=q, sigma=sigma, source="trilateration")


def solve_position(
    r: np.ndarray, a: np.ndarray, cfg: UwbConfig, x0: tuple[float, float], robust: bool = True, iters: int = 8
) -> tuple[float, float, float, int] | None:
    """Gauss–Newton / IRLS for a horizontal position from ≥3 ranges. Returns (e, n, sigma, quality)."""
    x = np.array(x0, dtype=float)
    w = np.ones(len(r))
    for _ in range(iters):
        pred, jac = predict_ranges(x[0], x[1], a, cfg.tag_height)
        res = r - pred
        if robust:
            w = robust_weights(res, cfg.sigma, cfg)
        jw = jac * w[:, None]
        h = jac.T @ jw + 1e-6 * np.eye(2)
        dx = np.linalg.solve(h, jw.T @ res)
        x += dx
        if not np.all(np.isfinite(x)):
            return None
        if float(dx @ dx) < 1e-8:
            break
    pred, jac = predict_ranges(x[0], x[1], a, cfg.tag_height)
    res = r - pred
    if robust:
        w = robust_weights(res, cfg.sigma, cfg)
    try:
        cov = np.linalg.inv(jac.T @ (jac * w[:, None])) * cfg.sigma**2
    except np.linalg.LinAlgError:
        return None
    sigma = math.sqrt(max(float(np.trace(cov)) / 2, 0.0))
    if not math.isfinite(sigma) or sigma > 10.0 or np.median(np.abs(res)) > cfg.max_residual:
        return None
    quality = int(np.clip(100 * np.mean(w), 0, 100))
    return float(x[0]), float(x[1]), sigma, quality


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

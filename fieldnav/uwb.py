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
    # s an NLOS excess lasts: the reflected path changes only as the walker moves a metre or so.
    # Ranges through a wall (or the wearer) closer together than this share one error.
    nlos_tau: float = 1.0


def behind_wearer(e: float, n: float, psi: float, anchors: np.ndarray) -> list[bool]:
    """Anchors behind a chest-worn tag: more than 90° off the walking direction ``psi``
    (clockwise from north). The torso is in their way, and what it does to a range lasts as long
    as the wearer faces away, so like NLOS those ranges count by time (:func:`nlos_temper`).
    Without a heading yet (``psi`` NaN) none is."""
    if not math.isfinite(psi):
        return [False] * len(anchors)
    # Behind: the anchor's direction has a negative component along the heading. Plain floats
    # for a tag's ≤ 8 anchors (numpy's per-call overhead was 3x the cost; this runs at 10 Hz).
    s, c = math.sin(psi), math.cos(psi)
    return [(ae - e) * s + (an - n) * c < 0.0 for ae, an in anchors[:, :2].tolist()]


def lasting(e: float, n: float, psi: float, anchors: np.ndarray, walls: np.ndarray) -> list[bool]:
    """Which ranges have an error that lasts, and so count by time (:func:`nlos_temper`): those
    through a wall (``walls``, per anchor) and those to an anchor behind the wearer."""
    return [w > 0 or back for w, back in zip(walls.tolist(), behind_wearer(e, n, psi, anchors))]


def nlos_temper(dt: float, cfg: UwbConfig, clear: float) -> float:
    """How much one range whose error lasts counts, ``dt`` s after the tag's previous range set.

    Its NLOS excess lasts about ``nlos_tau``, so a tag ranging at 10 Hz hears the same error ten
    times: together they are one measurement, each a tenth of one. Never more than a clear
    range counts (``clear``, the back-end's temper for line-of-sight ranges).
    """
    return min(max(dt, 1e-3) / cfg.nlos_tau, clear)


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
    """IRLS weights for range residuals (measured − predicted), asymmetric for NLOS:
    :func:`range_weight` on arrays."""
    u = residual / sigma
    au = np.abs(u)
    return np.where(u > 0, 1.0 / (1.0 + (u / cfg.cauchy) ** 2), np.where(au > cfg.huber, cfg.huber / np.maximum(au, 1e-12), 1.0))


def range_weight(u: float, cfg: UwbConfig) -> float:
    """IRLS weight of one normalised range residual u: Cauchy on the long (NLOS) side, Huber on
    the short side."""
    if u > 0:
        return 1.0 / (1.0 + (u / cfg.cauchy) ** 2)
    return cfg.huber / -u if -u > cfg.huber else 1.0


@dataclass(frozen=True)
class RangeUpdate:
    """Result of :func:`robust_range_update`."""

    x: np.ndarray
    P: np.ndarray
    used: np.ndarray  # bool per range: inside the gate
    weights: np.ndarray  # robust weight per range (last iteration)
    nis: float


def robust_range_update(x: np.ndarray, P: np.ndarray, r: np.ndarray, a: np.ndarray, sigma: np.ndarray,
                        cfg: UwbConfig, gate: np.ndarray, iterations: int = 2) -> RangeUpdate | None:
    """Tightly coupled, NLOS-robust Kalman update with a set of ranges, for any state whose first
    two components are the horizontal position (the ESKF's six, the FGO's two-state bridge).

    Iterated (relinearised at the updated position) with IRLS weights from the innovation
    sigma, so a long NLOS range is down-weighted rather than trusted or thrown away; ranges
    farther than ``gate`` (m, per range) from the prediction are left out.

    Ranges observe only the position, so the update runs in information form on 2×2 blocks
    (push-through identity: Jᵀ(J P Jᵀ + R)⁻¹ = (I + A P)⁻¹ JᵀR⁻¹ with A = JᵀR⁻¹J) — no m×m
    inverse — and, for the ≤ 4 ranges of a DWM1001 tag, in plain floats: numpy's per-call
    overhead on arrays this small cost four times as much (this runs at 10 Hz per back-end).
    Returns None when every range is outside its gate.
    """
    x0 = np.asarray(x, float)
    e0, n0 = float(x0[0]), float(x0[1])
    p00, p01, p11 = float(P[0, 0]), float(P[0, 1]), float(P[1, 1])
    Pcol = P[:, :2]
    rows = list(zip(a[:, 0].tolist(), a[:, 1].tolist(), ((cfg.tag_height - a[:, 2]) ** 2).tolist(),
                    np.asarray(r, float).tolist(), np.asarray(sigma, float).tolist(), np.asarray(gate, float).tolist()))
    e, n = e0, n0
    used, weights = [False] * len(rows), [1.0] * len(rows)
    for _ in range(max(1, iterations)):
        a00 = a01 = a11 = b0 = b1 = q = 0.0
        for i, (ae, an, dz2, ri, si, gi) in enumerate(rows):
            de, dn = e - ae, n - an
            pred = math.sqrt(de * de + dn * dn + dz2)
            je, jn = de / max(pred, 1e-3), dn / max(pred, 1e-3)
            res = ri - pred
            s_inn = math.sqrt(je * je * p00 + 2.0 * je * jn * p01 + jn * jn * p11 + si * si)
            weights[i] = w = range_weight(res / s_inn, cfg)
            used[i] = abs(res) < gi
            if used[i]:
                iw = max(w, 1e-3) / (si * si)  # R⁻¹
                nu = res - je * (e0 - e) - jn * (n0 - n)  # linearised at (e, n)
                a00 += iw * je * je
                a01 += iw * je * jn
                a11 += iw * jn * jn
                b0 += iw * je * nu
                b1 += iw * jn * nu
                q += iw * nu * nu
        if not any(used):
            return None
        m00, m01 = 1.0 + a00 * p00 + a01 * p01, a00 * p01 + a01 * p11  # I + A·P
        m10, m11 = a01 * p00 + a11 * p01, 1.0 + a01 * p01 + a11 * p11
        det = m00 * m11 - m01 * m10
        i00, i01, i10, i11 = m11 / det, -m01 / det, -m10 / det, m00 / det
        g0, g1 = i00 * b0 + i01 * b1, i10 * b0 + i11 * b1
        xi = x0 + Pcol @ np.array([g0, g1])
        e, n = float(xi[0]), float(xi[1])
    C = np.array([[i00 * a00 + i01 * a01, i00 * a01 + i01 * a11], [i10 * a00 + i11 * a01, i10 * a01 + i11 * a11]])
    P_new = P - Pcol @ C @ Pcol.T
    nis = q - (b0 * (p00 * g0 + p01 * g1) + b1 * (p01 * g0 + p11 * g1))
    return RangeUpdate(xi, 0.5 * (P_new + P_new.T), np.array(used), np.array(weights), float(nis))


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


class WallCrossings:
    """How many walls lie between a position and each anchor, on a 0.25 m grid, cached.

    Every back-end asks this at 10 Hz and the walker covers a cell in a fifth of a second, so
    one instance is shared by all the back-ends of a pipeline (the answers are read-only).
    """

    def __init__(self, walls: np.ndarray | None = None, max_cells: int = 50_000) -> None:
        self.walls = np.zeros((0, 4)) if walls is None else np.asarray(walls, float).reshape(-1, 4)
        self.max_cells = max_cells
        self._cache: dict[tuple, np.ndarray] = {}

    def count(self, e: float, n: float, anchors: np.ndarray) -> np.ndarray:
        i, j = round(e * 4), round(n * 4)
        key = (i, j, anchors.tobytes())
        hit = self._cache.get(key)
        if hit is None:
            if len(self._cache) > self.max_cells:
                self._cache.clear()
            # Counted from the cell's centre, so the answer does not depend on who asked first.
            here = np.broadcast_to(np.array([i / 4, j / 4]), (len(anchors), 2))
            hit = count_crossings(here, anchors[:, :2], self.walls)
            hit.flags.writeable = False
            self._cache[key] = hit
        return hit

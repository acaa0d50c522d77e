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

from fieldnav.core.geometry import count_crossings
from fieldnav.core.messages import UwbPosition, UwbRanges


@dataclass
class UwbConfig:
    tag_height: float = 1.3  # m above the site's height datum (chest)
    sigma: float = 0.12  # m, LOS range noise + anchor bias the filters assume
    huber: float = 1.5  # short-side threshold (in sigmas)
    cauchy: float = 2.0  # long-side (NLOS) scale (in sigmas)
    max_residual: float = 5.0  # m: a range this far from the prediction is an outlier
    min_anchors: int = 3
    # Single-epoch trilateration (solve_position): soft-L1 on the short side, Cauchy on the long
    # (NLOS) side, which redescends so a range metres too long stops pulling the fix at all.
    # Measured on synthetic and real-noise (DWM1001 LOS) epochs: scales of 0.2-0.4 m all beat a
    # plain soft-L1 by 30-45 % with NLOS; a long side of 0.3 m was 1 % worse than it on the LOS
    # ranges alone (it down-weights their own +0.2 m bias at 20-30 m), 0.4 m 2 % better.
    fix_scale: float = 0.3  # m, soft-L1 scale of ranges shorter than the fix predicts
    fix_nlos_scale: float = 0.4  # m, Cauchy scale of ranges longer than the fix predicts
    fix_agree: float = 0.5  # m: a range this close to the fix confirms it; a fix needs three
    max_hdop: float = 8.0  # a fix with a worse horizontal dilution of precision is refused
    # s an NLOS excess lasts: the reflected path changes only as the walker moves a metre or so.
    # Ranges through a wall (or the wearer) closer together than this share one error.
    nlos_tau: float = 1.0
    # s over which each anchor's range noise is learned from its residuals (RangeNoise): long
    # enough to average a walker's sway, short enough to follow a room's NLOS as one walks on.
    learn_tau: float = 5.0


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


class RangeNoise:
    """Each anchor's range variance learned online from its residuals (covariance matching).

    The site's walls say which ranges are NLOS only where the map has the walls; shelving,
    pillars, passers-by and walls the map lacks make ranges long that the wall count calls
    clear. So each anchor keeps a running mean, over ``learn_tau`` seconds, of its squared
    residual at its range set's own robust trilateration (not at the state, whose own error
    would show in every residual), and a range counts with its sigma grown to that (never
    shrunk below the model's).

    A residual at the set's own fix is smaller than the range's error: the fix took up two of
    the set's degrees of freedom, a share ``h`` (the range's leverage in the fix's weighted fit:
    near 0 for a range the robust fit all but ignores, near 1 for one it rests on) of this
    range's error variance. Divided by ``1 − h`` it is the error's own (the textbook
    correction); that one (``var_floor``) sets the floor of the covariance a back-end reports.
    The weights keep the uncorrected one: on the development worlds weights from the corrected
    one cost 4 % seamless, while the report's NEES indoors fell from 2.8 to 1.9 either way
    (docs/RESULTS.md).
    """

    MIN_FREE = 0.25  # least 1 − h: a range the fix hangs on alone counts at most 4× its residual²

    def __init__(self, n_anchors: int, cfg: UwbConfig) -> None:
        self.cfg = cfg
        self.var = np.full(n_anchors, cfg.sigma**2)
        self.var_floor = self.var.copy()
        self.t = np.full(n_anchors, -math.inf)

    def inflation(self, idx: list[int] | np.ndarray, sigma: np.ndarray, floor: bool = False) -> np.ndarray:
        """Factor (≥ 1) on the model sigmas of the ranges to anchors ``idx``; ``floor``: of the
        leverage-corrected variances (for the reported covariance)."""
        var = self.var_floor if floor else self.var
        return np.sqrt(np.maximum(var[idx] / np.square(sigma), 1.0))

    def learn(self, t: float, idx: list[int] | np.ndarray, res: np.ndarray, gate: np.ndarray,
              leverage: np.ndarray) -> None:
        """Residuals (measured − predicted, m) of one set at its own trilateration and their
        leverages there; a residual beyond its gate (a gross outlier) counts as the gate."""
        idx = np.asarray(idx, int)
        g2 = np.square(gate)
        z = np.minimum(np.square(res), g2)
        own = np.minimum(np.square(res) / np.maximum(1.0 - leverage, self.MIN_FREE), g2)
        a = 1.0 - np.exp(-np.maximum(t - self.t[idx], 0.0) / self.cfg.learn_tau)
        self.var[idx] += a * (z - self.var[idx])
        self.var_floor[idx] += a * (own - self.var_floor[idx])
        self.t[idx] = t


def leverages(jac: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Each range's leverage in a weighted least-squares fix: the diagonal of the hat matrix
    W J (JᵀWJ)⁻¹ Jᵀ of the ranges' horizontal Jacobian (k, 2) and weights (k,). They sum to 2.
    A singular geometry (the HDOP test refuses such fixes before) gives ones: every residual
    then counts at the bound (``RangeNoise.MIN_FREE``), the conservative side."""
    wj = jac * weights[:, None]
    info = jac.T @ wj
    det = float(info[0, 0] * info[1, 1] - info[0, 1] * info[1, 0])
    if abs(det) < 1e-12:
        return np.ones(len(jac))
    inv = np.array([[info[1, 1], -info[0, 1]], [-info[1, 0], info[0, 0]]]) / det
    return np.einsum("ij,jk,ik->i", wj, inv, jac)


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
                        cfg: UwbConfig, gate: np.ndarray, iterations: int = 2,
                        bound: np.ndarray | None = None, short: np.ndarray | None = None,
                        excess: np.ndarray | None = None) -> RangeUpdate | None:
    """Tightly coupled, NLOS-robust Kalman update with a set of ranges, for any state whose first
    two components are the horizontal position (the ESKF's six, the FGO's two-state bridge).

    Iterated (relinearised at the updated position) with IRLS weights from the innovation
    sigma, so a long NLOS range is down-weighted rather than trusted or thrown away; ranges
    farther than ``gate`` (m, per range) from the prediction are left out. A range flagged in
    ``bound`` only bounds the distance from above: longer than predicted, it has no weight. A
    wall makes a range long, never short: ``excess`` (m, per range; default 0) is the NLOS
    excess a range is expected to carry, ``short`` (m, per range; default ``sigma``) the sigma
    of a range shorter than predicted. A range longer than predicted by more than its excess
    has the rest as its residual, with ``sigma``; one shorter than predicted has its shortfall,
    with ``short``; one in between has a zero residual, still with ``sigma``'s information: a
    Kalman update needs a Gaussian, and the one nearest a flat top a few decimetres wide on
    shoulders of ``sigma`` is about that wide. (The FGO's factor,
    :func:`fieldnav.estimators.factors.range_split_error`, is flat there: its solver needs no
    Gaussian.)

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
    bound = np.zeros(len(r), bool) if bound is None else np.asarray(bound, bool)
    sigma = np.asarray(sigma, float)
    short = sigma if short is None else np.asarray(short, float)
    excess = np.zeros(len(r)) if excess is None else np.asarray(excess, float)
    rows = list(zip(a[:, 0].tolist(), a[:, 1].tolist(), ((cfg.tag_height - a[:, 2]) ** 2).tolist(),
                    np.asarray(r, float).tolist(), sigma.tolist(), short.tolist(), excess.tolist(),
                    np.asarray(gate, float).tolist(), bound.tolist()))
    e, n = e0, n0
    used, weights = [False] * len(rows), [1.0] * len(rows)
    for _ in range(max(1, iterations)):
        a00, a01, a11, b0, b1, q = _range_information(rows, (e, n), (e0, n0), (p00, p01, p11), cfg, used, weights)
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


def wall_range_update(x: np.ndarray, P: np.ndarray, r: np.ndarray, a: np.ndarray, sig: np.ndarray,
                      short: np.ndarray, excess: np.ndarray, cfg: UwbConfig, gate: np.ndarray,
                      iterations: int, outside: bool) -> RangeUpdate | None:
    """:func:`robust_range_update` of a set whose ranges cross walls the map knows of: ``sig``
    the wall-widened sigmas, ``short`` the line-of-sight ones, ``excess`` what the walls are
    expected to add (m, per range). Inside the allowed building a wall makes a range long,
    never short: short of the prediction a range has its line-of-sight sigma, and up to its
    excess beyond it no residual. From the street (``outside``: every range crosses the
    envelope and is used one-sided) the few short ones are mostly gross outliers, which the
    state's wide sigma there cannot tell apart: they keep the wall's sigma, with the excess
    taken off the range."""
    if outside:
        return robust_range_update(x, P, r - excess, a, sig, cfg, gate, iterations, np.ones(len(r), bool))
    return robust_range_update(x, P, r, a, sig, cfg, gate, iterations, None, short, excess)


def _range_information(rows: list, at: tuple[float, float], x0: tuple[float, float],
                       p: tuple[float, float, float], cfg: UwbConfig, used: list, weights: list) -> tuple:
    """One IRLS pass of :func:`robust_range_update`: the ranges linearised at ``at`` (the prior
    mean ``x0``, position covariance ``p`` = p00, p01, p11) as information A = JᵀR⁻¹J (a00,
    a01, a11), b = JᵀR⁻¹ν and νᵀR⁻¹ν; ``used`` and ``weights`` filled in per range."""
    e, n = at
    e0, n0 = x0
    p00, p01, p11 = p
    a00 = a01 = a11 = b0 = b1 = q = 0.0
    for i, (ae, an, dz2, ri, sl, ss, xi, gi, bi) in enumerate(rows):
        de, dn = e - ae, n - an
        pred = math.sqrt(de * de + dn * dn + dz2)
        je, jn = de / max(pred, 1e-3), dn / max(pred, 1e-3)
        res = ri - pred
        res, si = (res, ss) if res <= 0.0 else (max(res - xi, 0.0), sl)
        s_inn = math.sqrt(je * je * p00 + 2.0 * je * jn * p01 + jn * jn * p11 + si * si)
        weights[i] = w = 0.0 if bi and res > 0.0 else range_weight(res / s_inn, cfg)
        used[i] = abs(res) < gi
        if used[i] and w > 0.0:
            iw = max(w, 1e-3) / (si * si)  # R⁻¹
            nu = res - je * (e0 - e) - jn * (n0 - n)  # linearised at (e, n)
            a00 += iw * je * je
            a01 += iw * je * jn
            a11 += iw * jn * jn
            b0 += iw * je * nu
            b1 += iw * jn * nu
            q += iw * nu * nu
    return a00, a01, a11, b0, b1, q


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


@dataclass(frozen=True)
class RangeFix:
    """Result of :func:`trilaterate`: the robust single-epoch fix and what it rests on."""

    e: float
    n: float
    cov: np.ndarray  # 2×2, m²: residual spread (floored at cfg.sigma) through the weighted geometry
    residuals: np.ndarray  # measured − predicted per range, m
    weights: np.ndarray  # robust weight per range at the fix
    leverages: np.ndarray  # share of each range's error the fix took up (:func:`leverages`)
    agree: int  # ranges within cfg.fix_agree of the fix
    hdop: float  # unweighted horizontal dilution of precision of the ranges used
    cost: float  # robust cost at the fix


def _linear_start(rows: list[tuple[float, float, float, float]]) -> tuple[float, float] | None:
    """Closed-form position from ≥3 ranges: squared horizontal ranges (r² − Δz²) differenced
    against their mean are linear in the position. No start guess, so nothing to be trapped by;
    None for collinear anchors."""
    m = len(rows)
    if m < 3:
        return None
    me = sum(row[0] for row in rows) / m
    mn = sum(row[1] for row in rows) / m
    q = [(ae - me, an - mn, r * r - dz2 - (ae - me) ** 2 - (an - mn) ** 2) for ae, an, dz2, r in rows]
    qm = sum(c for _, _, c in q) / m
    s00 = s01 = s11 = b0 = b1 = 0.0
    for u, v, c in q:
        y = 0.5 * (qm - c)  # (a − ā)·(p − ā) = −(c − c̄)/2
        s00 += u * u
        s01 += u * v
        s11 += v * v
        b0 += u * y
        b1 += v * y
    det = s00 * s11 - s01 * s01
    if not det > 1e-9 * (s00 + s11) ** 2:
        return None
    return me + (s11 * b0 - s01 * b1) / det, mn + (s00 * b1 - s01 * b0) / det


def _range_at(e: float, n: float, ae: float, an: float, dz2: float) -> tuple[float, float, float]:
    """Predicted 3-D range from (e, n) to an anchor and its unit e/n Jacobian, in plain floats."""
    de, dn = e - ae, n - an
    pred = math.sqrt(de * de + dn * dn + dz2)
    ps = max(pred, 1e-3)
    return pred, de / ps, dn / ps


def _normal_equations(rows: list[tuple[float, float, float, float]], e: float, n: float, f: float, c: float
                      ) -> tuple[float, float, float, float, float, float]:
    """Robust cost at (e, n) and the IRLS normal equations there: (cost, a00, a01, a11, b0, b1).
    Short side soft-L1 ρ = f²(√(1+(r/f)²) − 1), long side Cauchy ρ = c²/2·ln(1+(r/c)²); both
    have ρ'(r)/r as the weight, so the IRLS step is a descent direction of this cost."""
    cost = a00 = a01 = a11 = b0 = b1 = 0.0
    for ae, an, dz2, r in rows:
        pred, je, jn = _range_at(e, n, ae, an, dz2)
        res = r - pred
        if res > 0.0:
            u2 = (res / c) ** 2
            cost += 0.5 * c * c * math.log1p(u2)
            w = 1.0 / (1.0 + u2)
        else:
            root = math.sqrt(1.0 + (res / f) ** 2)
            cost += f * f * (root - 1.0)
            w = 1.0 / root
        a00 += w * je * je
        a01 += w * je * jn
        a11 += w * jn * jn
        b0 += w * je * res
        b1 += w * jn * res
    return cost, a00, a01, a11, b0, b1


def _refine(rows: list[tuple[float, float, float, float]], e: float, n: float, f: float, c: float,
            iters: int, tol2: float) -> tuple[float, float, float]:
    """IRLS / Gauss–Newton from (e, n) with step halving, so a step never raises the cost (the
    plain undamped iteration diverged from starts outside the anchors' hull), until a step is
    shorter than √tol2 m. (e, n, cost)."""
    cost, a00, a01, a11, b0, b1 = _normal_equations(rows, e, n, f, c)
    for _ in range(iters):
        a00 += 1e-9
        a11 += 1e-9
        det = a00 * a11 - a01 * a01
        if not det > 0.0:
            break
        de, dn = (a11 * b0 - a01 * b1) / det, (a00 * b1 - a01 * b0) / det
        step = 1.0
        for _half in range(8):
            trial = _normal_equations(rows, e + step * de, n + step * dn, f, c)
            if trial[0] <= cost:
                break
            step *= 0.5
        else:
            break  # no step lowers the cost: at the minimum (to rounding)
        e, n = e + step * de, n + step * dn
        cost, a00, a01, a11, b0, b1 = trial
        if (de * de + dn * dn) * step * step < tol2:
            break
    return e, n, cost


def trilaterate(r: np.ndarray, a: np.ndarray, cfg: UwbConfig, x0: tuple[float, float] | None = None,
                iters: int = 20) -> RangeFix | None:
    """Robust horizontal fix from ≥3 ranges to anchors ``a`` (k, 3), the tag at ``cfg.tag_height``.

    Several starts — ``x0`` (the previous fix), the closed-form solution of all ranges and of
    each leave-one-out subset (one NLOS or gross range does not bend those), the anchors'
    centroid — each refined by :func:`_refine`; the lowest robust cost wins. A bad previous fix
    therefore cannot trap the solution, and the redescending long side, non-convex, gets a start
    in the right basin. When every range agrees with the first fix there is nothing better to
    find and the other starts are skipped: most epochs (this runs at 10 Hz), and with anchors
    near a line, whose mirror fix fits as well, the previous fix keeps its side. Plain floats:
    for ≤ 8 ranges numpy's per-call overhead was most of the cost. None with fewer than 3
    ranges or a degenerate geometry; nothing is refused for quality here (:func:`solve_position`).
    """
    rows = list(zip(a[:, 0].tolist(), a[:, 1].tolist(), ((cfg.tag_height - a[:, 2]) ** 2).tolist(),
                    np.asarray(r, float).tolist()))
    m = len(rows)
    if m < 3:
        return None
    best = _best_basin(rows, x0, cfg)
    if best is None:
        return None
    f, c = cfg.fix_scale, cfg.fix_nlos_scale
    e, n, cost = _refine(rows, best[0], best[1], f, c, iters, 1e-8)
    # At the fix, in plain floats: residuals, weights, the weighted and the bare geometry.
    res, wts, jac = [], [], []
    g00 = g01 = g11 = h00 = h01 = h11 = wrr = 0.0
    for ae, an, dz2, rr in rows:
        pred, je, jn = _range_at(e, n, ae, an, dz2)
        u = rr - pred
        w = 1.0 / (1.0 + (u / c) ** 2) if u > 0.0 else 1.0 / math.sqrt(1.0 + (u / f) ** 2)
        res.append(u)
        wts.append(w)
        jac.append((je, jn))
        g00 += je * je
        g01 += je * jn
        g11 += jn * jn
        h00 += w * je * je
        h01 += w * je * jn
        h11 += w * jn * jn
        wrr += w * u * u
    gdet, hdet = g00 * g11 - g01 * g01, h00 * h11 - h01 * h01
    if not (gdet > 1e-12 and hdet > 1e-12):
        return None
    # The residuals' own weighted spread when there is redundancy to see it, never below the
    # LOS sigma: a fix whose ranges disagree says so in its covariance.
    s2 = max(cfg.sigma**2, wrr / max(len(rows) - 2, 1)) / hdet
    cov = np.array([[h11 * s2, -h01 * s2], [-h01 * s2, h00 * s2]])
    hdop = math.sqrt((g00 + g11) / gdet)
    agree = sum(abs(u) <= cfg.fix_agree for u in res)
    w = np.array(wts)
    return RangeFix(e, n, cov, np.array(res), w, leverages(np.array(jac), w), agree, hdop, cost)


def _best_basin(rows: list, x0: tuple[float, float] | None, cfg: UwbConfig) -> tuple[float, float, float] | None:
    """The start whose coarse refinement has the lowest robust cost (see :func:`trilaterate`)."""
    m = len(rows)
    starts = [] if x0 is None else [(float(x0[0]), float(x0[1]))]
    starts.append(_linear_start(rows))
    if m >= 4:
        starts += [_linear_start(rows[:k] + rows[k + 1:]) for k in range(m)]
    starts.append((sum(row[0] for row in rows) / m, sum(row[1] for row in rows) / m))
    f, c = cfg.fix_scale, cfg.fix_nlos_scale
    best: tuple[float, float, float] | None = None
    tried: list[tuple[float, float]] = []
    for s in starts:
        if s is None or not (math.isfinite(s[0]) and math.isfinite(s[1])):
            continue
        if any((s[0] - t0) ** 2 + (s[1] - t1) ** 2 < 0.01 for t0, t1 in tried):
            continue  # within 0.1 m of a start already refined: the same basin
        tried.append(s)
        sol = _refine(rows, s[0], s[1], f, c, 6, 1e-4)  # to ~1 cm: enough to rank the basins
        if math.isfinite(sol[2]) and (best is None or sol[2] < best[2]):
            best = sol
        if len(tried) == 1 and all(abs(rr - math.sqrt((sol[0] - ae) ** 2 + (sol[1] - an) ** 2 + dz2)) <= cfg.fix_agree
                                   for ae, an, dz2, rr in rows):
            break  # every range agrees with the first fix: no better basin to find
    return best


def solve_position(
    r: np.ndarray, a: np.ndarray, cfg: UwbConfig, x0: tuple[float, float], robust: bool = True, iters: int = 8
) -> tuple[float, float, float, int] | None:
    """Horizontal position from ≥3 ranges. Returns (e, n, sigma, quality 0-100) or None.

    ``robust``: :func:`trilaterate` (its own starts; ``x0`` is one of them), refused when fewer
    than three ranges agree with the fix (any two always do: nothing checks them), when the
    geometry is poor (HDOP above ``cfg.max_hdop``) or the ranges are wild. ``robust=False``:
    the plain Gauss–Newton from ``x0`` (``iters`` steps) that trusts every range, as the
    DWM1001's own position does.
    """
    if robust:
        fix = trilaterate(r, a, cfg, x0)
        if fix is None or fix.agree < 3 or fix.hdop > cfg.max_hdop:
            return None
        sigma = math.sqrt(max(0.5 * (float(fix.cov[0, 0]) + float(fix.cov[1, 1])), 0.0))
        wild = sorted(abs(u) for u in fix.residuals.tolist())[len(fix.residuals) // 2] > cfg.max_residual
        if not math.isfinite(sigma) or sigma > 10.0 or wild:
            return None
        return fix.e, fix.n, sigma, min(100, max(0, int(100 * sum(fix.weights.tolist()) / len(fix.weights))))
    x = np.array(x0, dtype=float)
    for _ in range(iters):
        pred, jac = predict_ranges(x[0], x[1], a, cfg.tag_height)
        res = r - pred
        h = jac.T @ jac + 1e-6 * np.eye(2)
        dx = np.linalg.solve(h, jac.T @ res)
        x += dx
        if not np.all(np.isfinite(x)):
            return None
        if float(dx @ dx) < 1e-8:
            break
    pred, jac = predict_ranges(x[0], x[1], a, cfg.tag_height)
    res = r - pred
    try:
        cov = np.linalg.inv(jac.T @ jac) * cfg.sigma**2
    except np.linalg.LinAlgError:
        return None
    sigma = math.sqrt(max(float(np.trace(cov)) / 2, 0.0))
    if not math.isfinite(sigma) or sigma > 10.0 or np.median(np.abs(res)) > cfg.max_residual:
        return None
    return float(x[0]), float(x[1]), sigma, 100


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

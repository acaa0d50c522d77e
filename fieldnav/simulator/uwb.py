"""Simulated DWM1001 tag ranges (and its PANS position) in the world's walls (DESIGN §5).

The tag hears anchors within range whose line of sight loses little enough in the walls it
crosses, and ranges to the four nearest. Each range = true 3-D distance + the range-dependent
bias real DWM1001 ranges show + a per-anchor bias + LOS noise, + NLOS excess per wall crossed by
its material (drywall and glass: exponential; brick, concrete, steel and the building's shell:
a reflected path 0.5-3 m longer), held for seconds as the geometry changes slowly, + body
shadowing when the anchor is behind the wearer, + passers-by, with dropouts and gross outliers.
Walls and obstacles the site file lacks do all of this too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from fieldnav.simulator.noise import crossings, gauss_markov
from fieldnav.simulator.params import UwbParams
from fieldnav.simulator.walker import Walk


@dataclass
class UwbStream:
    t: np.ndarray  # (m,) epoch times
    ranges: np.ndarray  # (m, a) measured range or NaN when not reported
    nlos: np.ndarray  # (m, a) bool: walls or obstacles in the way (diagnostic)
    pans: np.ndarray  # (m, 3) the tag's own position solution (e, n, quality) or NaN
    anchor_ids: list[str]
    anchors: np.ndarray  # (a, 3) as the site file has them (what the tag is configured with)


def synth_uwb(walk: Walk, anchors_true: np.ndarray, anchors_site: np.ndarray, ids: list[str],
              walls: tuple[np.ndarray, np.ndarray, np.ndarray], p: UwbParams, rng: np.random.Generator) -> UwbStream:
    """Ranges for a walk; ``walls`` = (segments (w, 4), attenuation (w,), hard (w,))."""
    dt = 1.0 / p.rate
    t = np.arange(rng.uniform(0, dt), walk.duration, dt)
    m, na = len(t), len(anchors_true)
    if na == 0:
        return UwbStream(t[:0], np.zeros((0, 0)), np.zeros((0, 0), bool), np.zeros((0, 3)), ids, anchors_site)
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    e, n = walk.position(t)
    psi = walk.heading(t)
    tag_h = u(p.tag_height)
    tag = np.stack([e, n], -1)
    d2 = np.hypot(e[:, None] - anchors_true[None, :, 0], n[:, None] - anchors_true[None, :, 1])
    true_r = np.sqrt(d2**2 + (tag_h - anchors_true[None, :, 2]) ** 2)
    total_loss, n_soft, n_hard = _through_walls(tag, anchors_true, walls)
    heard = (true_r < u(p.max_range)) & (total_loss <= p.max_loss)
    order = np.argsort(np.where(heard, true_r, np.inf), axis=1)
    chosen = np.zeros((m, na), bool)
    chosen[np.arange(m)[:, None], order[:, : p.max_anchors]] = True
    chosen &= heard
    tau = u(p.nlos_tau)
    curve = np.array(p.bias_curve)
    range_bias = np.interp(true_r, curve[:, 0], curve[:, 1]) * u(p.bias_scale)
    bias = rng.normal(0, p.anchor_bias_sd, na)
    sigma = u(p.los_sigma)
    u_soft = ndtr(gauss_markov(m, dt, tau, rng, na))
    u_hard = ndtr(gauss_markov(m, dt, tau, rng, na))
    soft = -u(p.drywall_excess) * np.log1p(-np.clip(u_soft, 0, 1 - 1e-12)) * n_soft
    lo, hi = p.hard_excess
    hard_x = (lo + (hi - lo) * u_hard) * np.sqrt(n_hard)
    bearing = np.arctan2(anchors_true[None, :, 0] - e[:, None], anchors_true[None, :, 1] - n[:, None])
    behind = np.abs(np.angle(np.exp(1j * (bearing - psi[:, None])))) > np.radians(u(p.body_angle_deg))
    u_body = ndtr(gauss_markov(m, dt, tau, rng, na))
    body = np.where(behind, -u(p.body_excess) * np.log1p(-np.clip(u_body, 0, 1 - 1e-12)), 0.0)
    passer = _passers(t, na, p, rng)
    nlos = (n_soft + n_hard > 0) | behind | (passer > 0)
    noise_sd = sigma * (1 + 0.5 * (n_soft + n_hard) + 0.5 * behind)
    meas = true_r + range_bias + bias + soft + hard_x + body + passer + rng.normal(0, 1, (m, na)) * noise_sd
    outlier = rng.random((m, na)) < u(p.outlier)
    meas[outlier] += rng.uniform(-0.5, 1.0, outlier.sum()) * np.minimum(true_r[outlier], 20.0) + 2.0
    meas = np.round(np.maximum(meas, 0.01), 3)
    reported = chosen & (rng.random((m, na)) >= u(p.dropout))
    ranges = np.where(reported, meas, np.nan)
    return UwbStream(t, ranges, nlos, _pans(ranges, anchors_site, tag_h), ids, anchors_site)


def _through_walls(tag: np.ndarray, anchors: np.ndarray,
                   walls: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per epoch and anchor: the attenuation of the walls between tag and anchor, and how many
    soft (drywall) and hard walls they are."""
    segs, loss, hard = walls
    m, na = len(tag), len(anchors)
    cross = np.zeros((m, na, len(segs)), bool)
    for a in range(na):
        cross[:, a] = crossings(tag, np.broadcast_to(anchors[a, :2], (m, 2)), segs)
    return cross @ loss, cross @ (~hard).astype(float), cross @ hard.astype(float)


def _passers(t: np.ndarray, na: int, p: UwbParams, rng: np.random.Generator) -> np.ndarray:
    """Someone walking through a line of sight for a few seconds: a soft excess."""
    out = np.zeros((len(t), na))
    dt = t[1] - t[0] if len(t) > 1 else 0.1
    for a in range(na):
        for s in np.flatnonzero(rng.random(len(t)) < p.passer_rate * dt):
            m = (t >= t[s]) & (t < t[s] + rng.uniform(*p.passer_duration))
            out[m, a] += rng.exponential(0.3)
    return out


def _pans(ranges: np.ndarray, anchors: np.ndarray, tag_h: float) -> np.ndarray:
    """The tag's own position: plain Gauss–Newton least squares that trusts every range."""
    out = np.full((len(ranges), 3), np.nan)
    x = None
    for k, row in enumerate(ranges):
        ok = np.isfinite(row)
        if ok.sum() < 3:
            continue
        a, r = anchors[ok], row[ok]
        x = a[:, :2].mean(axis=0) if x is None else x
        dz2 = (a[:, 2] - tag_h) ** 2
        for _ in range(5):
            diff = x[None, :] - a[:, :2]
            pred = np.sqrt(np.sum(diff**2, axis=1) + dz2)
            J = diff / np.maximum(pred, 1e-6)[:, None]
            step, *_ = np.linalg.lstsq(J, r - pred, rcond=None)
            x = x + step
        if not np.all(np.isfinite(x)) or np.abs(x - a[:, :2].mean(axis=0)).max() > 200:
            x = None
            continue
        resid = float(np.sqrt(np.mean((np.sqrt(np.sum((x - a[:, :2]) ** 2, axis=1) + dz2) - r) ** 2)))
        out[k] = (x[0], x[1], int(np.clip(100 - 100 * resid, 0, 100)))
    return out

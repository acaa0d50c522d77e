"""Simulated DWM1001 tag ranges (and its PANS position), DESIGN.md §5.

The tag hears anchors within range and behind at most two walls, and ranges to the four
nearest. Each range = true 3-D distance + per-anchor bias + LOS noise, + NLOS excess where
walls cut the line of sight (soft: exponential per wall; hard: a reflected path 0.5–3 m
longer), + body shadowing when the anchor is behind the wearer's chest, with dropouts and
rare gross outliers. NLOS excesses are correlated in time: the geometry changes slowly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr

from fieldnav.simulator.gnss import _gauss_markov
from fieldnav.simulator.params import UwbParams
from fieldnav.simulator.walker import Walk
from fieldnav.site import Site
from fieldnav.uwb import UwbConfig, count_crossings, solve_position


@dataclass
class UwbStream:
    t: np.ndarray  # (m,) epoch times
    ranges: np.ndarray  # (m, a) measured range or NaN when not reported
    nlos: np.ndarray  # (m, a) bool: walls in the way (diagnostic)
    pans: np.ndarray  # (m, 3) the tag's own position solution (e, n, quality) or NaN
    anchor_ids: list[str]


def synth_uwb(walk: Walk, site: Site, p: UwbParams, rng: np.random.Generator) -> UwbStream:
    anchors = site.anchor_array()
    ids = [a.id for a in site.anchors]
    dt = 1.0 / p.rate
    t = np.arange(rng.uniform(0, dt), walk.duration, dt)
    m, na = len(t), len(anchors)
    if na == 0:
        return UwbStream(t[:0], np.zeros((0, 0)), np.zeros((0, 0), bool), np.zeros((0, 3)), ids)
    e, n = walk.position(t)
    psi = walk.heading(t)
    tag = np.stack([e, n], -1)
    d2 = np.hypot(e[:, None] - anchors[None, :, 0], n[:, None] - anchors[None, :, 1])
    true_r = np.sqrt(d2**2 + (p.tag_height - anchors[None, :, 2]) ** 2)
    walls = count_crossings(np.broadcast_to(tag[:, None, :], (m, na, 2)), np.broadcast_to(anchors[None, :, :2], (m, na, 2)), site.wall_segments())
    heard = (true_r < p.max_range) & (walls <= p.max_walls)
    # The four nearest heard anchors.
    order = np.argsort(np.where(heard, true_r, np.inf), axis=1)
    chosen = np.zeros((m, na), bool)
    rows = np.arange(m)[:, None]
    chosen[rows, order[:, : p.max_anchors]] = True
    chosen &= heard
    sigma = rng.uniform(*p.los_sigma)
    bias = rng.normal(0, p.anchor_bias_sd, na)
    nlos = walls > 0
    # Correlated latent processes per anchor, mapped to the excess distributions.
    u_soft = ndtr(_gauss_markov(m, dt, p.nlos_tau, rng, na))
    u_kind = ndtr(_gauss_markov(m, dt, p.nlos_tau * 3, rng, na))
    u_hard = ndtr(_gauss_markov(m, dt, p.nlos_tau, rng, na))
    u_body = ndtr(_gauss_markov(m, dt, p.nlos_tau, rng, na))
    soft = -p.nlos_soft_mean * np.log1p(-np.clip(u_soft, 0, 1 - 1e-12)) * walls
    hard = p.nlos_hard[0] + (p.nlos_hard[1] - p.nlos_hard[0]) * u_hard
    excess = np.where(nlos, np.where(u_kind < p.nlos_hard_share, hard, soft), 0.0)
    bearing = np.arctan2(anchors[None, :, 0] - e[:, None], anchors[None, :, 1] - n[:, None])
    behind = np.abs(np.angle(np.exp(1j * (bearing - psi[:, None])))) > np.radians(p.body_angle_deg)
    shadowed = behind  # geometry decides; body_share thins it below
    body = np.where(shadowed & (u_kind > 1 - p.body_share), -p.body_mean * np.log1p(-np.clip(u_body, 0, 1 - 1e-12)), 0.0)
    noise_sd = sigma * np.where(nlos, p.nlos_sigma_factor, 1.0) * np.where(shadowed, 1.5, 1.0)
    meas = true_r + bias + excess + body + rng.normal(0, 1, (m, na)) * noise_sd
    outlier = rng.random((m, na)) < p.outlier
    meas[outlier] += rng.uniform(-0.5, 1.0, outlier.sum()) * np.minimum(true_r[outlier], 20.0) + 2.0
    meas = np.round(np.maximum(meas, 0.01), 3)
    reported = chosen & (rng.random((m, na)) >= p.dropout)
    ranges = np.where(reported, meas, np.nan)
    pans = _pans(ranges, anchors, p)
    return UwbStream(t, ranges, nlos, pans, ids)


def _pans(ranges: np.ndarray, anchors: np.ndarray, p: UwbParams) -> np.ndarray:
    """The tag's own position: plain least squares, no robust loss (it trusts every range)."""
    cfg = UwbConfig(tag_height=p.tag_height)
    out = np.full((len(ranges), 3), np.nan)
    last = None
    for k, row in enumerate(ranges):
        ok = np.isfinite(row)
        if ok.sum() < 3:
            continue
        a = anchors[ok]
        x0 = last if last is not None else tuple(a[:, :2].mean(axis=0))
        sol = solve_position(row[ok], a, cfg, x0, robust=False, iters=5)
        if sol is not None:
            out[k] = (sol[0], sol[1], sol[3])
            last = (sol[0], sol[1])
    return out

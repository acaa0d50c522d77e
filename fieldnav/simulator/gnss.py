"""Simulated ZED-F9P fixes without RTK, from satellites and the world's buildings (DESIGN §5).

Each satellite has an elevation and azimuth. Along the walk, a satellite is seen directly,
blocked by a building (the ray to it passes under a roof line on the height grid), or tracked
after a reflection off a facade behind the walker, with the reflection's excess path
2 d cos(el). Indoors, signals get through walls near windows with tens of metres of excess.
Every tracked satellite's pseudorange carries a slow atmospheric / orbit error, code noise that
grows at low elevation, and multipath near facades. The receiver solves a weighted least
squares fix, rejects its worst residuals, smooths with its navigation filter, and reports an
hAcc from its own residuals: optimistic, and not the error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fieldnav.simulator.noise import gauss_markov
from fieldnav.simulator.params import GnssParams
from fieldnav.simulator.walker import Walk
from fieldnav.simulator.world import HeightGrid

PDOP_MASK = 25.0  # u-blox default navigation PDOP mask
GEOMETRY_DT = 1.0  # s: sky visibility is evaluated once a second (the walker moves ~1.3 m)


@dataclass
class GnssStream:
    t: np.ndarray  # epoch times (s)
    e: np.ndarray  # measured ENU position (m)
    n: np.ndarray
    u: np.ndarray
    h_acc: np.ndarray
    num_sv: np.ndarray
    fix_type: np.ndarray
    err: np.ndarray  # (m, 2) true horizontal error, for diagnostics
    nlos: np.ndarray  # (m,) satellites used that arrived by reflection or through walls


@dataclass
class Sky:
    el: np.ndarray  # (s,) rad
    az: np.ndarray  # (s,) rad, clockwise from north


def draw_sky(p: GnssParams, rng: np.random.Generator) -> Sky:
    n = int(rng.integers(p.satellites[0], p.satellites[1] + 1))
    return Sky(np.radians(rng.uniform(p.mask_deg, 85.0, n)), rng.uniform(0, 2 * math.pi, n))


def synth_gnss(walk: Walk, grid: HeightGrid, indoor_depth, sky: Sky, p: GnssParams,
               rng: np.random.Generator) -> GnssStream:
    """Fixes for a walk; ``indoor_depth(e, n)`` is the depth (m) inside a building, or -1 outside."""
    dt = 1.0 / p.rate
    t = np.arange(rng.uniform(0, dt), walk.duration, dt)
    m, ns = len(t), len(sky.el)
    e, n = walk.position(t)
    tg = np.arange(0.0, walk.duration + GEOMETRY_DT, GEOMETRY_DT)
    ge, gn = walk.position(tg)
    state, reflect_d = _visibility(ge, gn, grid, sky, p)  # (g, s): 0 direct, 1 reflected, 2 blocked
    depth_g = indoor_depth(ge, gn)
    gi = np.clip(np.round(t / GEOMETRY_DT).astype(int), 0, len(tg) - 1)
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    # Per-satellite latent processes: what is tracked and how much it is off.
    track = rng.random(ns) < u(p.reflect_chance)
    pen = gauss_markov(m, dt, 5.0, rng, ns)
    pen_u = 0.5 * (1 + np.tanh(pen))
    excess_in = u(p.indoor_excess) * (0.3 + 0.7 * np.abs(gauss_markov(m, dt, 20.0, rng, ns)))
    atmos = gauss_markov(m, dt, u(p.atmos_tau), rng, ns) * u(p.atmos_sigma)
    sin_el = np.sin(sky.el)
    code = rng.normal(0, 1, (m, ns)) * u(p.code_noise) / sin_el
    mp = gauss_markov(m, dt, u(p.multipath_tau), rng, ns) * u(p.los_multipath)
    st = state[gi]
    depth = depth_g[gi]
    inside = depth >= 0
    near = np.isfinite(reflect_d[gi]) & (reflect_d[gi] < 20.0)
    p_in = u(p.indoor_penetration) * np.exp(-np.maximum(depth, 0.0) / p.indoor_depth)
    used_in = inside[:, None] & (pen_u < p_in[:, None])
    used_out = ~inside[:, None] & ((st == 0) | ((st == 1) & track[None, :]))
    used = used_in | used_out
    nlos_path = np.where(st == 1, 2.0 * np.nan_to_num(reflect_d[gi], nan=0.0) * np.cos(sky.el)[None, :], 0.0)
    err_rho = atmos + code + np.where(near & (st == 0), mp, 0.0) + np.where(inside[:, None], excess_in, nlos_path)
    raw, resid_rms, hdop, nsv, nlos_used = _epochs(sky, used, err_rho, st, inside, p.raim_sigma)
    err = _receiver_filter(raw, dt, u(p.rx_smoothing))
    ok = np.isfinite(err[:, 0]) & (rng.random(m) >= p.dropout)
    h_acc = np.maximum(0.3, hdop * np.maximum(np.nan_to_num(resid_rms, nan=1.0), 0.5) * u(p.h_acc_factor))
    height = p.antenna_height + err[:, 2]
    return GnssStream(t[ok], e[ok] + err[ok, 0], n[ok] + err[ok, 1], height[ok], h_acc[ok], nsv[ok],
                      np.full(int(ok.sum()), 3), err[ok, :2], nlos_used[ok])


def _epochs(sky: Sky, used: np.ndarray, err_rho: np.ndarray, st: np.ndarray, inside: np.ndarray,
            raim_sigma: float) -> tuple[np.ndarray, ...]:
    """Each epoch's least-squares fix from the satellites it uses (with outlier rejection):
    position error, residual RMS, HDOP, satellites kept, and how many of them were NLOS."""
    m, ns = used.shape
    sin_el = np.sin(sky.el)
    los = np.stack([np.cos(sky.el) * np.sin(sky.az), np.cos(sky.el) * np.cos(sky.az), sin_el], -1)
    H = np.concatenate([-los, np.ones((ns, 1))], axis=1)
    raw = np.full((m, 3), np.nan)
    resid_rms = np.full(m, np.nan)
    hdop = np.full(m, np.nan)
    nsv = np.zeros(m, int)
    nlos_used = np.zeros(m, int)
    w_all = sin_el ** 2
    for k in range(m):
        idx = np.flatnonzero(used[k])
        sol = _solve(H, err_rho[k], w_all, idx, raim_sigma)
        if sol is None:
            continue
        dx, keep, rms, hd = sol
        raw[k], resid_rms[k], hdop[k], nsv[k] = dx[:3], rms, hd, len(keep)
        nlos_used[k] = int(np.sum((st[k, keep] == 1) | inside[k]))
    return raw, resid_rms, hdop, nsv, nlos_used


def _visibility(e: np.ndarray, n: np.ndarray, grid: HeightGrid, sky: Sky, p: GnssParams):
    """Per position and satellite: 0 seen directly, 1 blocked but with a facade behind the walker
    to reflect it, 2 blocked; and the distance to that facade (NaN without one)."""
    top = float(grid.h.max())
    d = np.arange(0.5, 200.0, 0.75)
    tan_el = np.tan(sky.el)
    ray = p.antenna_height + d[None, :] * tan_el[:, None]  # (s, d)
    reach = ray < top + 0.5
    sa, ca = np.sin(sky.az), np.cos(sky.az)
    state = np.zeros((len(e), len(sky.el)), np.int8)
    refl = np.full((len(e), len(sky.el)), np.nan)
    back_d = d[d <= p.reflect_range]
    back_ray = ray[:, : len(back_d)]
    for k in range(len(e)):
        hx = grid.at(e[k] + sa[:, None] * d[None, :], n[k] + ca[:, None] * d[None, :])
        blocked = np.any((hx > ray) & reach, axis=1)
        hb = grid.at(e[k] - sa[:, None] * back_d[None, :], n[k] - ca[:, None] * back_d[None, :])
        wall = hb >= back_ray  # the facade behind is tall enough where the reflected ray meets it
        has = wall.any(axis=1)
        first = np.where(has, back_d[np.argmax(wall, axis=1)], np.nan)
        # A facade within a metre is the walker's own wall: the signal hits it at a grazing angle.
        refl[k] = np.where(first > 1.0, first, np.nan)
        state[k] = np.where(~blocked, 0, np.where(np.isfinite(refl[k]), 1, 2))
    return state, refl


def _solve(H: np.ndarray, rho: np.ndarray, w: np.ndarray, idx: np.ndarray, raim: float):
    """Weighted least squares position / clock error with the receiver's residual rejection."""
    idx = list(idx)
    while len(idx) >= 4:
        Hs, ws = H[idx], w[idx]
        N = Hs.T @ (Hs * ws[:, None])
        try:
            Q = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            return None
        dx = Q @ (Hs.T @ (ws * rho[idx]))
        r = rho[idx] - Hs @ dx
        if len(idx) > 5:
            worst = int(np.argmax(np.abs(r) * np.sqrt(ws)))
            if abs(r[worst]) * math.sqrt(ws[worst]) > raim:
                idx.pop(worst)
                continue
        rms = float(np.sqrt(np.mean(r ** 2))) if len(idx) > 4 else float("nan")
        G = np.linalg.inv(Hs.T @ Hs)
        if G[0, 0] + G[1, 1] + G[2, 2] > PDOP_MASK ** 2:
            return None  # the receiver's PDOP mask: no fix rather than a wild one
        hdop = float(math.sqrt(max(G[0, 0] + G[1, 1], 0.0)))
        return dx, np.array(idx), rms, hdop
    return None


def _receiver_filter(raw: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """The receiver's navigation filter: a first-order lag on its solutions; a gap restarts it."""
    out = np.full_like(raw, np.nan)
    a = min(1.0, dt / tau)
    prev = None
    for k in range(len(raw)):
        if not np.isfinite(raw[k, 0]):
            prev = None
            continue
        prev = raw[k].copy() if prev is None else prev + a * (raw[k] - prev)
        out[k] = prev
    return out

"""Simulated F9P fixes without RTK (DESIGN.md §5).

Error = slow Gauss–Markov (metres, minutes) + small white noise + façade multipath that grows
as the walker nears a building (mostly along the façade normal) + jumps of 5–30 m lasting
several epochs, usually thrown into the nearest footprint. Indoors there is mostly no fix, and
what comes is wild. The reported hAcc is drawn independently of the real error, and optimistic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from fieldnav.mapconstraint import MapConstraint
from fieldnav.simulator.params import GnssParams
from fieldnav.simulator.walker import Walk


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


def _gauss_markov(n: int, dt: float, tau: float, rng: np.random.Generator, dims: int = 2) -> np.ndarray:
    """Unit-variance first-order Gauss–Markov sequence(s), started in steady state."""
    phi = np.exp(-dt / tau)
    w = rng.normal(0, 1, (n, dims)) * np.sqrt(1 - phi * phi)
    x = np.empty((n, dims))
    x[0] = rng.normal(0, 1, dims)
    for k in range(1, n):
        x[k] = phi * x[k - 1] + w[k]
    return x


def synth_gnss(walk: Walk, mc: MapConstraint, p: GnssParams, rng: np.random.Generator) -> GnssStream:
    dt = 1.0 / p.rate
    t = np.arange(rng.uniform(0, dt), walk.duration, dt)
    m = len(t)
    e, n = walk.position(t)
    base = _gauss_markov(m, dt, rng.uniform(*p.base_tau), rng) * rng.uniform(*p.base_sigma)
    white = rng.normal(0, rng.uniform(*p.white_sigma), (m, 2))
    # Façade geometry: distance and unit vector to the nearest building outline.
    pts = shapely.points(e, n)
    lines = shapely.shortest_line(pts, mc.all_buildings.boundary)
    coords = shapely.get_coordinates(lines).reshape(m, 2, 2)
    vec = coords[:, 1] - coords[:, 0]
    dist = np.hypot(vec[:, 0], vec[:, 1])
    normal = vec / np.maximum(dist, 1e-6)[:, None]
    inside = shapely.contains_xy(mc.all_buildings, e, n)
    dist = np.where(inside, 0.0, dist)
    exposure = np.clip((p.facade_far - dist) / (p.facade_far - p.facade_near), 0.0, 1.0) * ~inside
    tangent = np.stack([-normal[:, 1], normal[:, 0]], -1)
    mp_unit = _gauss_markov(m, dt, rng.uniform(*p.facade_tau), rng)
    sigma_mp = rng.uniform(*p.facade_sigma) / np.sqrt(1.2**2 + 0.7**2)  # horizontal RMS -> axes
    multipath = exposure[:, None] * sigma_mp * (1.2 * mp_unit[:, :1] * normal + 0.7 * mp_unit[:, 1:] * tangent)
    jumps = _jumps(t, exposure, normal, p, rng)
    wild = _gauss_markov(m, dt, p.indoor_tau, rng) * rng.uniform(*p.indoor_sigma) * inside[:, None]
    err = base + white + multipath + jumps + wild
    depth = np.where(inside, shapely.distance(pts, mc.all_buildings.boundary), 0.0)
    avail_in = np.where(depth > 2.0, p.indoor_availability, 0.5 + 0.5 * p.indoor_availability)
    keep = np.where(inside, rng.random(m) < avail_in, rng.random(m) >= p.dropout)
    h_acc = np.where(inside, rng.uniform(*p.h_acc_indoor, m), rng.uniform(*p.h_acc_outdoor, m))
    num_sv = np.where(inside, rng.integers(4, 9, m), rng.integers(12, 21, m) - np.round(6 * exposure).astype(int))
    u = p.antenna_height + 1.5 * base[:, 0] + rng.normal(0, 0.3, m)
    fix_type = np.where(inside & (rng.random(m) < 0.3), 2, 3)
    k = keep
    return GnssStream(t[k], e[k] + err[k, 0], n[k] + err[k, 1], u[k], h_acc[k], num_sv[k], fix_type[k], err[k])


def _jumps(t, exposure, normal, p: GnssParams, rng: np.random.Generator) -> np.ndarray:
    """Multipath jumps near façades: constant offsets lasting a few seconds."""
    out = np.zeros((len(t), 2))
    dt = t[1] - t[0] if len(t) > 1 else 1.0
    starts = np.flatnonzero(rng.random(len(t)) < p.jump_rate * exposure * dt)
    for s in starts:
        size = rng.uniform(*p.jump_size)
        ang = rng.normal(0, np.radians(30))
        dx, dy = normal[s]
        if rng.random() >= p.jump_into_building:
            ang += rng.uniform(-np.pi, np.pi)
        c, si = np.cos(ang), np.sin(ang)
        direction = np.array([c * dx - si * dy, si * dx + c * dy])
        mask = (t >= t[s]) & (t < t[s] + rng.uniform(*p.jump_duration))
        out[mask] += size * direction
    return out

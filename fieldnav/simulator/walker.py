"""The simulated walker: true steps along a waypoint path, and the 100 Hz ground truth.

Position moves continuously along the path; step k ends at its heel strike ``t_end[k]``, which
is where the vertical acceleration peaks (see :mod:`fieldnav.simulator.imu`) and what a step
detector stamps its step with.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from shapely.geometry import Point

from fieldnav.simulator.params import WalkParams
from fieldnav.simulator.scenarios import Waypoint
from fieldnav.site import Site


@dataclass
class Walk:
    """True motion of one walk."""

    t_start: np.ndarray  # (k,) step start times
    t_end: np.ndarray  # (k,) heel-strike times
    length: np.ndarray  # (k,) true step lengths (m)
    psi: np.ndarray  # (k,) true step headings (chord, cw from north)
    turn: np.ndarray  # (k,) bool: a turning step
    door: np.ndarray  # (k,) bool: near a doorway
    knots_t: np.ndarray  # distance-along-path knots for interpolation
    knots_d: np.ndarray
    path: np.ndarray  # (m, 2) polyline vertices
    path_d: np.ndarray  # (m,) cumulative distance at vertices
    duration: float

    def distance(self, t):
        return np.interp(t, self.knots_t, self.knots_d)

    def position(self, t) -> tuple[np.ndarray, np.ndarray]:
        d = self.distance(t)
        return np.interp(d, self.path_d, self.path[:, 0]), np.interp(d, self.path_d, self.path[:, 1])

    def heading(self, t) -> np.ndarray:
        """Heading of the step under way at t (the first step's before walking, the last after)."""
        k = np.clip(np.searchsorted(self.t_end, t), 0, len(self.psi) - 1)
        return self.psi[k]


def make_walk(wps: list[Waypoint], site: Site, params: WalkParams, rng: np.random.Generator) -> Walk:
    """Lay true steps along the waypoints with per-walk cadence and speed."""
    path = np.array([(w[0], w[1]) for w in wps], dtype=float)
    seg = np.hypot(*np.diff(path, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-6])
    pauses_at = np.cumsum(np.concatenate([[0.0], seg]))
    pause_of = {round(float(d), 6): float(w[2]) for d, w in zip(pauses_at, wps) if w[2] > 0}
    path, path_d = path[keep], pauses_at[keep]
    cadence = max(1.4, rng.normal(params.cadence_mean, params.cadence_sd))
    speed = max(0.9, rng.normal(params.speed_mean, params.speed_sd))
    base_len = speed / cadence
    doors = [door.centroid for door in site.doorways]
    pause_ds = sorted(pause_of)
    t = params.stand_start
    d = 0.0
    total = float(path_d[-1])
    rows = []
    knots_t, knots_d = [0.0, t], [0.0, 0.0]
    while d < total - 1e-6:
        x, y = np.interp(d, path_d, path[:, 0]), np.interp(d, path_d, path[:, 1])
        near_door = any(Point(x, y).distance(c) < params.door_radius for c in doors)
        length = base_len * (1 + rng.normal(0, params.length_jitter))
        interval = (1 / cadence) * (1 + rng.normal(0, params.interval_jitter))
        if near_door:
            length *= params.door_slowdown
            interval /= params.door_slowdown ** 0.5
        psi_now = _path_heading(path, path_d, d + 0.05)
        psi_next = _path_heading(path, path_d, min(d + length, total) - 0.05)
        turning = abs(math.remainder(psi_next - psi_now, 2 * math.pi)) > math.radians(params.turn_threshold_deg)
        if turning:
            length *= params.turn_slowdown
        # Land exactly on a waypoint where the walker pauses, and on the end of the path.
        nxt = next((p for p in pause_ds if d + 1e-6 < p <= d + length), None)
        end = min(d + length, total) if nxt is None else nxt
        if end - d < 0.25 * base_len and nxt is None and end < total:
            end = min(d + 0.25 * base_len, total)
        x1, y1 = np.interp(end, path_d, path[:, 0]), np.interp(end, path_d, path[:, 1])
        rows.append((t, t + interval, end - d, math.atan2(x1 - x, y1 - y), turning, near_door))
        t += interval
        d = end
        knots_t.append(t)
        knots_d.append(d)
        pause = pause_of.get(round(d, 6), 0.0)
        if pause > 0:
            t += pause
            knots_t.append(t)
            knots_d.append(d)
    arr = np.array(rows, dtype=float)
    duration = t + 2.0
    knots_t.append(duration)
    knots_d.append(d)
    return Walk(
        t_start=arr[:, 0],
        t_end=arr[:, 1],
        length=arr[:, 2],
        psi=arr[:, 3],
        turn=arr[:, 4].astype(bool),
        door=arr[:, 5].astype(bool),
        knots_t=np.array(knots_t),
        knots_d=np.array(knots_d),
        path=path,
        path_d=path_d,
        duration=duration,
    )


def _path_heading(path: np.ndarray, path_d: np.ndarray, d: float) -> float:
    i = int(np.clip(np.searchsorted(path_d, d, side="right") - 1, 0, len(path) - 2))
    de, dn = path[i + 1] - path[i]
    return math.atan2(de, dn)

"""The simulated walker: true steps along a waypoint path, and the 100 Hz ground truth.

A walker has a leg length and a cadence; each step's length follows the cadence (longer legs
and quicker steps make longer steps, with step-to-step variation), slower and shorter at doors
and turns, where a turn sometimes starts with a shuffle. Step k ends at its heel strike
``t_end[k]``. Nothing here is Weinberg: the chest's vertical motion that a step detector sees is
the inverted pendulum's (:mod:`fieldnav.simulator.imu`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fieldnav.simulator.params import WalkParams
from fieldnav.simulator.scenarios import Waypoint


@dataclass(frozen=True)
class Walker:
    """One person's gait, drawn once per walker: the same in every scenario of a world."""

    leg: float  # m
    cadence: float  # Hz
    stride_a: float
    stride_b: float
    cadence_jitter: float
    length_jitter: float
    double_support: float  # s
    vibration: float  # m/s2
    sway: float  # m/s2

    @classmethod
    def draw(cls, p: WalkParams, rng: np.random.Generator) -> Walker:
        u = lambda r: float(rng.uniform(*r))  # noqa: E731
        return cls(u(p.leg_length), u(p.cadence), u(p.stride_a), u(p.stride_b), u(p.cadence_jitter),
                   u(p.length_jitter), u(p.double_support), u(p.chest_vibration), u(p.sway))

    def step_length(self, cadence: float) -> float:
        return self.leg * (self.stride_a + self.stride_b * cadence)


@dataclass
class Walk:
    """True motion of one walk."""

    t_start: np.ndarray  # (k,) step start times
    t_end: np.ndarray  # (k,) heel-strike times
    length: np.ndarray  # (k,) true step lengths (m)
    psi: np.ndarray  # (k,) true step headings (chord, cw from north)
    turn: np.ndarray  # (k,) bool: a turning step
    door: np.ndarray  # (k,) bool: near a doorway
    shuffle: np.ndarray  # (k,) bool: a tiny step at the start of a turn or a door passage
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


def _gait_step(walker: Walker, params: WalkParams, rng: np.random.Generator, hard: bool,
               was_hard: bool) -> tuple[float, float, bool]:
    """One step's interval (s) and length (m), and whether it is a shuffle: slower through a
    door or a turn (``hard``), where the first step may be a short shuffle."""
    f = walker.cadence * (1 + rng.normal(0, walker.cadence_jitter))
    if hard:
        f *= params.door_cadence
    length = walker.step_length(f) * (1 + rng.normal(0, walker.length_jitter))
    shuffle = hard and not was_hard and rng.random() < params.shuffle_chance
    if shuffle:
        length = rng.uniform(0.12, 0.3)
    return 1.0 / f, length, shuffle


def make_walk(wps: list[Waypoint], doors: list[tuple[float, float]], walker: Walker, params: WalkParams,
              rng: np.random.Generator) -> Walk:
    """Lay true steps along the waypoints with the walker's gait."""
    path = np.array([(w[0], w[1]) for w in wps], dtype=float)
    seg = np.hypot(*np.diff(path, axis=0).T)
    keep = np.concatenate([[True], seg > 1e-6])
    pauses_at = np.cumsum(np.concatenate([[0.0], seg]))
    pause_of = {round(float(d), 6): float(w[2]) for d, w in zip(pauses_at, wps) if w[2] > 0}
    path, path_d = path[keep], pauses_at[keep]
    pause_ds = sorted(pause_of)
    t = params.stand_start
    d = 0.0
    total = float(path_d[-1])
    rows = []
    knots_t, knots_d = [0.0, t], [0.0, 0.0]
    was_hard = False
    while d < total - 1e-6:
        x, y = np.interp(d, path_d, path[:, 0]), np.interp(d, path_d, path[:, 1])
        near_door = any(math.hypot(x - cx, y - cy) < params.door_radius for cx, cy in doors)
        nominal = walker.step_length(walker.cadence)
        psi_now = _path_heading(path, path_d, d + 0.05)
        psi_next = _path_heading(path, path_d, min(d + nominal, total) - 0.05)
        turning = abs(math.remainder(psi_next - psi_now, 2 * math.pi)) > math.radians(params.turn_threshold_deg)
        hard = near_door or turning
        interval, length, shuffle = _gait_step(walker, params, rng, hard, was_hard)
        was_hard = hard
        # Land exactly on a waypoint where the walker pauses, and on the end of the path.
        nxt = next((p for p in pause_ds if d + 1e-6 < p <= d + length), None)
        end = min(d + length, total) if nxt is None else nxt
        if end - d < 0.1 and nxt is None and end < total:
            end = min(d + 0.1, total)
        x1, y1 = np.interp(end, path_d, path[:, 0]), np.interp(end, path_d, path[:, 1])
        rows.append((t, t + interval, end - d, math.atan2(x1 - x, y1 - y), turning, near_door, shuffle))
        t += interval
        d = end
        knots_t.append(t)
        knots_d.append(d)
        pause = pause_of.get(round(d, 6), 0.0)
        if pause > 0:
            t += pause
            knots_t.append(t)
            knots_d.append(d)
    knots_t.append(t + 2.0)
    knots_d.append(d)
    return _walk_of(rows, knots_t, knots_d, path, path_d, t + 2.0)


def _walk_of(rows: list, knots_t: list, knots_d: list, path: np.ndarray, path_d: np.ndarray, duration: float) -> Walk:
    """The laid steps (t_start, t_end, length, psi, turn, door, shuffle rows) as a Walk."""
    arr = np.array(rows, dtype=float)
    return Walk(t_start=arr[:, 0], t_end=arr[:, 1], length=arr[:, 2], psi=arr[:, 3], turn=arr[:, 4].astype(bool),
                door=arr[:, 5].astype(bool), shuffle=arr[:, 6].astype(bool), knots_t=np.array(knots_t),
                knots_d=np.array(knots_d), path=path, path_d=path_d, duration=duration)


def _path_heading(path: np.ndarray, path_d: np.ndarray, d: float) -> float:
    i = int(np.clip(np.searchsorted(path_d, d, side="right") - 1, 0, len(path) - 2))
    de, dn = path[i + 1] - path[i]
    return math.atan2(de, dn)

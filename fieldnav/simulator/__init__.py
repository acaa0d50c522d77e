"""The embedded simulator: a world, a walker in it, and the raw streams its devices would send.

``simulate("seamless", seed=3)`` walks the demo world; ``simulate("indoor", 0, world=12)`` walks
random world 12 (:func:`fieldnav.simulator.world.random_world`). A :class:`SimRun` gives IMU,
GNSS, UWB range and PANS messages in host-time order exactly as drivers would deliver them,
``run.site`` is the site file a field team would have (a lossy copy of the world), and
``run.truth`` the 100 Hz ground truth, for scoring only. Same world and seed, same bytes.

The simulator shares no code and no constants with the estimators: it imports nothing from
``fieldnav.estimators``, ``fieldnav.sensing.uwb``, ``fieldnav.core.mapconstraint``, ``fieldnav.sensing.pdr`` or the
GNSS policy (a test checks). Every parameter is in :mod:`fieldnav.simulator.params`.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import shapely

from fieldnav.core.messages import (
    GnssFix,
    GroundTruth,
    ImuSample,
    UwbPosition,
    UwbRange,
    UwbRanges,
)
from fieldnav.core.site import DEMO_SITE, Site, load_site
from fieldnav.simulator.gnss import GnssStream, draw_sky, synth_gnss
from fieldnav.simulator.imu import ImuStream, synth_imu
from fieldnav.simulator.params import SimParams
from fieldnav.simulator.scenarios import SCENARIOS, waypoints
from fieldnav.simulator.uwb import UwbStream, synth_uwb
from fieldnav.simulator.walker import Walk, Walker, make_walk
from fieldnav.simulator.world import World, random_world, world_from_site

__all__ = ["SCENARIOS", "SimParams", "SimRun", "World", "simulate", "get_world", "random_world"]
DEMO_KEY = 10**6  # the demo world's place in the random streams


@dataclass
class Truth:
    t: np.ndarray
    e: np.ndarray
    n: np.ndarray
    psi: np.ndarray
    indoor: np.ndarray

    def at(self, t) -> tuple[np.ndarray, np.ndarray]:
        """True horizontal position interpolated at times t."""
        return np.interp(t, self.t, self.e), np.interp(t, self.t, self.n)


@dataclass
class SimRun:
    scenario: str
    seed: int
    site: Site
    walk: Walk
    imu: ImuStream
    gnss: GnssStream
    uwb: UwbStream
    truth: Truth
    host: dict[str, np.ndarray] = field(default_factory=dict)  # host receipt times per stream
    world: World | None = None
    walker: Walker | None = None  # for scoring and diagnostics only, never for an estimator

    @property
    def duration(self) -> float:
        return self.walk.duration

    def messages(self, pans: bool = True) -> Iterator[ImuSample | GnssFix | UwbRanges | UwbPosition]:
        """Every sensor message in host-time order (as a live system would receive them)."""
        kinds = [np.zeros(len(self.host["imu"]), np.int8), np.ones(len(self.host["gnss"]), np.int8),
                 np.full(len(self.host["uwb"]), 2, np.int8)]
        times = np.concatenate([self.host["imu"], self.host["gnss"], self.host["uwb"]])
        kind = np.concatenate(kinds)
        idx = np.concatenate([np.arange(len(k)) for k in kinds])
        order = np.lexsort((idx, kind, times))
        frame = self.site.frame
        lat, lon, h = frame.to_geodetic(self.gnss.e, self.gnss.n, self.gnss.u)
        ids = self.uwb.anchor_ids
        anchors = self.uwb.anchors
        imu = self.imu
        for o in order:
            k, i = kind[o], idx[o]
            if k == 0:
                yield ImuSample(
                    t=float(times[o]),
                    acc=tuple(imu.acc[i].tolist()),
                    gyr=tuple(imu.gyr[i].tolist()),
                    mag=tuple(imu.mag[i].tolist()),
                    quat=tuple(imu.quat[i].tolist()),
                    counter=int(i % 65536),
                    t_device=float(imu.t[i]),
                )
            elif k == 1:
                g = self.gnss
                yield GnssFix(float(times[o]), float(lat[i]), float(lon[i]), float(h[i]), float(g.h_acc[i]),
                              int(g.fix_type[i]), int(g.num_sv[i]), float(g.t[i]))
            else:
                row = self.uwb.ranges[i]
                rs = tuple(UwbRange(ids[a], float(row[a]), 100, tuple(anchors[a].tolist()))
                           for a in np.flatnonzero(np.isfinite(row)))
                if not rs:
                    continue
                yield UwbRanges(float(times[o]), rs, float(self.uwb.t[i]))
                if pans and np.isfinite(self.uwb.pans[i, 0]):
                    pe, pn, q = self.uwb.pans[i]
                    yield UwbPosition(float(times[o]), float(pe), float(pn), 1.3, int(q), source="pans")


@lru_cache(maxsize=8)
def _random_world(seed: int) -> World:
    return random_world(seed)


@lru_cache(maxsize=1)
def _demo_world() -> World:
    return world_from_site(load_site(DEMO_SITE))


def get_world(world: World | Site | int | None = None) -> World:
    """The demo world (None), random world N (an int), a world around a site file, or as given."""
    if world is None:
        return _demo_world()
    if isinstance(world, World):
        return world
    if isinstance(world, Site):
        return _demo_world() if world.path == DEMO_SITE else world_from_site(world)
    return _random_world(int(world))


def simulate(
    scenario: str = "seamless",
    seed: int = 0,
    world: World | Site | int | None = None,
    params: SimParams | None = None,
    distance: float | None = None,
    repeat: int = 0,
) -> SimRun:
    """Simulate one walk of a scenario in a world; ``seed`` picks the walker and the walk's noise
    (the same walker in every scenario of a world); ``distance`` (m) repeats the loop; ``repeat``
    walks it again: the same walker, new noise (a second calibration walk, say)."""
    w = get_world(world)
    params = params or SimParams()
    key = DEMO_KEY if w.seed is None else w.seed
    walker_rng = np.random.default_rng([key, seed, 11])
    walker = Walker.draw(params.walk, walker_rng)
    misalign = np.radians(walker_rng.uniform(-params.imu.misalignment_deg, params.imu.misalignment_deg))
    rng = np.random.default_rng([key, seed, SCENARIOS.index(scenario) if scenario in SCENARIOS else 99, repeat])
    walk = make_walk(waypoints(w.routes, scenario, distance), w.doors(), walker, params.walk, rng)
    site = w.site()
    segs = w.segments()
    steel_lines = shapely.union_all([ln for ln, m in w.walls if m == "steel"] or [shapely.LineString()])
    polys = [b.polygon for b in w.buildings]
    all_b = shapely.union_all(polys)

    def depth(e, n):
        inside = shapely.contains_xy(all_b, e, n)
        return np.where(inside, shapely.distance(all_b.boundary, shapely.points(e, n)), -1.0)

    tt = np.arange(0.0, walk.duration, 1.0 / params.imu.rate)
    te, tn = walk.position(tt)
    indoor = shapely.contains_xy(w.allowed_polygon, te, tn)
    steel = (shapely.distance(steel_lines, shapely.points(te, tn)) < 3.0) if not steel_lines.is_empty \
        else np.zeros(len(tt), bool)
    imu = synth_imu(walk, walker, indoor, steel, float(misalign), params.imu, params.walk, rng)
    sky = draw_sky(params.gnss, rng)
    gnss = synth_gnss(walk, w.height_grid(), depth, sky, params.gnss, rng)
    ids = [a.id for a in w.anchors]
    true_a = np.array([(a.e, a.n, a.u) for a in w.anchors], float).reshape(-1, 3)
    site_a = site.anchor_array()
    uwb = synth_uwb(walk, true_a, site_a, ids, segs, params.uwb, rng)
    truth = Truth(tt, te, tn, walk.heading(tt), indoor)
    host = {
        "imu": imu.t + rng.uniform(*params.imu.latency, len(imu.t)),
        "gnss": gnss.t + rng.uniform(*params.gnss.latency, len(gnss.t)),
        "uwb": uwb.t + rng.uniform(*params.uwb.latency, len(uwb.t)),
    }
    return SimRun(scenario, seed, site, walk, imu, gnss, uwb, truth, host, world=w, walker=walker)


def truth_messages(run: SimRun) -> Iterator[GroundTruth]:
    tr = run.truth
    for i in range(len(tr.t)):
        yield GroundTruth(float(tr.t[i]), float(tr.e[i]), float(tr.n[i]), float(tr.psi[i]), bool(tr.indoor[i]))

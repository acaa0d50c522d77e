"""The embedded simulator: a walker on a site and the raw streams its devices would send.

``simulate("seamless", seed=3)`` returns a :class:`SimRun`; ``run.messages()`` yields IMU,
GNSS, UWB range and PANS messages in host-time order exactly as drivers would deliver them,
and ``run.truth`` is the 100 Hz ground truth. Same seed, same bytes. All knobs are in
:mod:`fieldnav.simulator.params`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import shapely

from fieldnav.mapconstraint import MapConstraint
from fieldnav.messages import (
    GnssFix,
    GroundTruth,
    ImuSample,
    UwbPosition,
    UwbRange,
    UwbRanges,
)
from fieldnav.simulator.gnss import GnssStream, synth_gnss
from fieldnav.simulator.imu import ImuStream, synth_imu
from fieldnav.simulator.params import SimParams
from fieldnav.simulator.scenarios import SCENARIOS, waypoints
from fieldnav.simulator.uwb import UwbStream, synth_uwb
from fieldnav.simulator.walker import Walk, make_walk
from fieldnav.site import DEMO_SITE, Site, load_site

__all__ = ["SCENARIOS", "SimParams", "SimRun", "simulate"]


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

    @property
    def k_true(self) -> float:
        return self.imu.k_true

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
        anchors = self.site.anchor_array()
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


def simulate(
    scenario: str = "seamless",
    seed: int = 0,
    site: Site | None = None,
    params: SimParams | None = None,
    distance: float | None = None,
) -> SimRun:
    """Simulate one walk of a scenario; ``distance`` (m) repeats its loop to walk at least that far."""
    site = site or load_site(DEMO_SITE)
    params = params or SimParams()
    rng = np.random.default_rng([seed, SCENARIOS.index(scenario) if scenario in SCENARIOS else 99])
    walk = make_walk(waypoints(scenario, distance), site, params.walk, rng)
    mc = MapConstraint(site)
    allowed = site.allowed.polygon

    def indoor_at(t):
        e, n = walk.position(t)
        return shapely.contains_xy(allowed, e, n)

    imu = synth_imu(walk, indoor_at, params.imu, params.walk, rng)
    gnss = synth_gnss(walk, mc, params.gnss, rng)
    uwb = synth_uwb(walk, site, params.uwb, rng)
    tt = imu.t
    te, tn = walk.position(tt)
    truth = Truth(tt, te, tn, walk.heading(tt), indoor_at(tt))
    host = {
        "imu": imu.t + rng.uniform(*params.imu.latency, len(imu.t)),
        "gnss": gnss.t + rng.uniform(*params.gnss.latency, len(gnss.t)),
        "uwb": uwb.t + rng.uniform(*params.uwb.latency, len(uwb.t)),
    }
    return SimRun(scenario, seed, site, walk, imu, gnss, uwb, truth, host)


def truth_messages(run: SimRun) -> Iterator[GroundTruth]:
    tr = run.truth
    for i in range(len(tr.t)):
        yield GroundTruth(float(tr.t[i]), float(tr.e[i]), float(tr.n[i]), float(tr.psi[i]), bool(tr.indoor[i]))

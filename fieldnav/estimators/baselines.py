"""Baselines every back-end should beat: raw GNSS, UWB trilateration alone, PDR alone."""

from __future__ import annotations

import math

import numpy as np

from fieldnav.core.messages import Estimate, Gating, Motion, UwbRanges
from fieldnav.estimators.base import EnuFix, Estimator
from fieldnav.sensing.uwb import Trilateration, UwbConfig


class GnssRaw(Estimator):
    """The receiver's fixes as they come."""

    name = "gnss_raw"

    def __init__(self) -> None:
        self._last: Estimate | None = None

    def gnss(self, fix: EnuFix) -> list[Gating]:
        v = fix.raw.h_acc**2 if math.isfinite(fix.raw.h_acc) else 25.0
        self._last = Estimate(fix.t, self.name, fix.e, fix.n, (v, 0.0, v))
        return []

    def estimate(self, t: float) -> Estimate | None:
        return self._last


class UwbLs(Estimator):
    """The robust trilateration node's fixes, nothing else."""

    name = "uwb_ls"

    def __init__(self, anchor_ids: list[str], anchors: np.ndarray, cfg: UwbConfig | None = None) -> None:
        self.node = Trilateration(anchor_ids, anchors, cfg)
        self._last: Estimate | None = None

    def uwb_ranges(self, msg: UwbRanges) -> list[Gating]:
        pos = self.node.solve(msg)
        if pos is not None:
            v = pos.sigma**2
            self._last = Estimate(pos.t, self.name, pos.e, pos.n, (v, 0.0, v))
        return []

    def estimate(self, t: float) -> Estimate | None:
        return self._last


class PdrOnly(Estimator):
    """Dead reckoning from a known start (the truth's, in the benchmark): pure drift."""

    name = "pdr_only"

    def __init__(self, start: tuple[float, float], t0: float = 0.0) -> None:
        self.e, self.n = start
        self.t = t0
        self.dist = 0.0

    def motion(self, m: Motion) -> list[Gating]:
        if math.isfinite(m.psi):
            d = m.length * m.fraction
            self.e += d * math.sin(m.psi)
            self.n += d * math.cos(m.psi)
            self.dist += d
        self.t = m.t
        return []

    def estimate(self, t: float) -> Estimate | None:
        v = (0.05 * self.dist) ** 2 + 0.01
        return Estimate(t, self.name, self.e, self.n, (v, 0.0, v))

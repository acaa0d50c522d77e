"""The offline batch smoother: every factor of the whole walk in one graph, solved once at the
end — the reference for the best these measurements allow (see :mod:`fieldnav.estimators.graph`).
"""

from __future__ import annotations

import logging
import math

import gtsam
import numpy as np

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Estimate, Gating, Motion, UwbRanges
from fieldnav.core.orientation import wrap
from fieldnav.estimators.base import EnuFix, SharedConfig
from fieldnav.estimators.factors import G, L, S, X, gauss_newton, map_factor
from fieldnav.estimators.graph import FgoConfig, GraphBackend

log = logging.getLogger(__name__)


class BatchSmoother(GraphBackend):
    """Offline reference: every factor of the whole walk in one graph, solved once at the end.

    A batch has no online estimate to gate measurements with or to linearise around, so it
    runs an ESKF beside it for both: the batch is "every factor the filter found credible,
    solved jointly" — the best these measurements allow.
    """

    def __init__(self, anchor_ids=None, anchors=None, map_constraint: MapConstraint | None = None,
                 config: FgoConfig | None = None, name: str = "batch", walls=None, shared: SharedConfig | None = None) -> None:
        from fieldnav.estimators.eskf import Eskf

        super().__init__(anchor_ids, anchors, map_constraint, config, name, walls, shared)
        self.guide = Eskf(anchor_ids, anchors, map_constraint, name=name + ":guide", walls=walls, shared=shared)
        self.all_factors = gtsam.NonlinearFactorGraph()
        self.all_values = gtsam.Values()
        self.node_times: list[float] = []

    def motion(self, m: Motion) -> list[Gating]:
        self.guide.motion(m)
        return super().motion(m)

    def gnss(self, fix: EnuFix) -> list[Gating]:
        self.guide.gnss(fix)
        return super().gnss(fix)

    def uwb_ranges(self, msg: UwbRanges) -> list[Gating]:
        self.guide.uwb_ranges(msg)
        return super().uwb_ranges(msg)

    def _here(self) -> np.ndarray:
        est = self.guide.estimate(self.guide.t)
        return np.array([est.e, est.n]) if est is not None else self._position()

    def _add_node(self, m: Motion, theta_pdr: float) -> list[Gating]:
        out = super()._add_node(m, theta_pdr)
        # Linearise around the guiding filter, not around dead reckoning.
        est = self.guide.estimate(m.t)
        key = X(self.k)
        if est is not None and self.all_values.exists(key):
            self.all_values.update(key, gtsam.Pose2(est.e, est.n, self.all_values.atPose2(key).theta()))
        return out

    def _commit(self, t: float) -> None:
        self.all_factors.push_back(self.factors)
        self.all_values.insert(self.values)
        if self.values.exists(X(self.k)):
            self.node_times.append(t)
            self.pose = self.values.atPose2(X(self.k))
        self.factors = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.stamps = {}

    def estimate(self, t: float) -> Estimate | None:
        return None  # nothing online: see finish()

    def finish(self) -> list[Estimate]:
        """Solve the whole walk (twice if the map must gate nodes) and return one estimate per node."""
        if not self.initialised or self.all_values.size() == 0:
            return []
        # Every range factor touches an anchor: eliminate the anchors last or they make it dense.
        ordering = gtsam.Ordering()
        for k in range(len(self.node_times)):
            for key in (X(k), G(k), S(k)):
                if self.all_values.exists(key):
                    ordering.push_back(key)
        for j in range(len(self.anchors)):
            ordering.push_back(L(j))
        result = self.all_values
        for _ in range(3):
            try:
                result = gauss_newton(self.all_factors, result, ordering)
            except (RuntimeError, ValueError) as exc:
                log.warning("%s: batch solve failed (%s)", self.name, exc)
                return []
            if not self._gate_solution(result):
                break
        out = []
        for k, t in enumerate(self.node_times):
            if result.exists(X(k)):
                p = result.atPose2(X(k))
                e, n = self.admissible(p.x(), p.y())
                out.append(Estimate(t, self.name, e, n, (0.0, 0.0, 0.0), float(wrap(math.pi / 2 - p.theta())), "ok"))
        return out

    def _gate_solution(self, result: gtsam.Values) -> bool:
        """Gating factors for solved nodes inside forbidden buildings; True if any was added."""
        if self.map is None:
            return False
        added = False
        for k in range(len(self.node_times)):
            if not result.exists(X(k)):
                continue
            p = result.atPose2(X(k))
            factor = map_factor(self.map, X(k), p.x(), p.y(), np.eye(2), self.cfg.map_sd)
            if factor is not None:
                self.all_factors.add(factor)
                self.stats["map_factors"] += 1
                added = True
        return added

"""The sliding-window factor-graph smoother (FGO), online.

The graph is the one every factor-graph back-end builds (:mod:`fieldnav.estimators.graph`); this
one solves it with gtsam's ``IncrementalFixedLagSmoother`` over the last ``lag`` seconds. When
gtsam throws — its fixed-lag smoother has known marginalisation bugs — it logs, rebuilds from
the last estimate and the walk goes on; every ``refresh_nodes`` nodes it restarts from its newest
node, so that a walk of hours keeps a flat cost.
"""

from __future__ import annotations

import logging
import math
import time

import gtsam
import numpy as np

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Decision, Gating
from fieldnav.estimators.base import SharedConfig
from fieldnav.estimators.factors import G, L, S, X, conditioning_factor, map_factor, node_prior
from fieldnav.estimators.gnss_policy import Relocator, Start
from fieldnav.estimators.graph import FgoConfig, GraphBackend

log = logging.getLogger(__name__)


class Fgo(GraphBackend):
    """Sliding-window smoother: gtsam IncrementalFixedLagSmoother over the last ``lag`` seconds."""

    @property
    def bridge(self) -> bool:
        return self.cfg.bridge

    def __init__(self, anchor_ids=None, anchors=None, map_constraint: MapConstraint | None = None,
                 config: FgoConfig | None = None, name: str = "fgo", walls=None, shared: SharedConfig | None = None) -> None:
        self.node_cost: list[tuple[float, int]] = []  # (time, ns) of every smoother update
        self._last_restart = 0
        super().__init__(anchor_ids, anchors, map_constraint, config, name, walls, shared)
        self.smoother = self._new_smoother()
        if self.cfg.relocate:
            self.relocator = Relocator(self.cfg.gnss, self.guard, len(self.anchors) > 0, self.ucfg)

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        params = gtsam.ISAM2Params()
        params.relinearizeSkip = self.cfg.relinearize_skip
        params.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        lag = float(self.cfg.window_steps) if self.cfg.window_steps else self.cfg.lag
        return gtsam.IncrementalFixedLagSmoother(lag, params)

    def _commit(self, t: float) -> None:
        t0 = time.perf_counter_ns()
        for f in self._held:
            self.factors.add(f)
        self._held = []
        try:
            self.smoother.update(self.factors, self.values, self.stamps)
            est = self.smoother.calculateEstimate()
            self.pose = est.atPose2(X(self.k))
            self.g = np.asarray(est.atPoint2(G(self.k)), float)
            self.scale = float(est.atDouble(S(self.k)))
            held = self._bounds()
            if self.k % self.cfg.covariance_every == 0:  # a marginal costs about a fifth of an update
                self.cov, self.theta_var = self._marginal()
            if self.k - self._last_restart >= self.cfg.refresh_nodes:
                self._refresh(t)
            self._held = held
        except (RuntimeError, ValueError, IndexError) as exc:
            self._rebuild(t, exc)
        self.node_cost.append((t, time.perf_counter_ns() - t0))
        self.factors = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.stamps = {}

    def _bounds(self) -> list[gtsam.NonlinearFactor]:
        """A prior holding the newest node's step scale at its bound when the smoother put it
        beyond (the ESKF clamps it), added with the next node. Unbounded, a state the map held
        in the wrong street explained the walk by its GNSS error variable (40 m) and a step
        scale near zero (a walker standing still), and accepted every fix while claiming 2 m.
        (Bounding the GNSS error as well, at 5 sigmas as the ESKF does, cost 1 m in three of 23
        development worlds.)"""
        lo, hi = self.cfg.scale_bounds
        if lo <= self.scale <= hi:
            return []
        self.scale = min(max(self.scale, lo), hi)
        self.stats["scale_held"] = self.stats.get("scale_held", 0) + 1
        return [gtsam.PriorFactorDouble(S(self.k), self.scale, gtsam.noiseModel.Isotropic.Sigma(1, 0.01))]

    def _gate_map(self, t: float) -> list[Gating]:
        """The map's say on the newest node, as in the ESKF: a node inside a forbidden building,
        or one that went through a wall from the node before (into the allowed building beside
        its doorway, through an interior wall), gets the Gaussian factor that conditions its
        marginal on the admissible region (outside every building; reachable from the node
        before without a wall in the way): :func:`conditioning_factor` on
        ``MapConstraint.admissible_moments``. A node deep inside, or with nothing of its
        Gaussian left, falls back to the one-sided hinge on its Mahalanobis-nearest façade; one
        through a wall with nothing reachable stays (the evidence leaves no doubt).
        """
        prev, self._prev_node = self._prev_node, (self.pose.x(), self.pose.y())
        if self.map is None:
            return []
        x0, y0 = self.pose.x(), self.pose.y()
        inside = self.map.is_forbidden(x0, y0)
        through = not inside and self.cfg.map_moments and self.walled(prev, x0, y0, t)
        if not inside and not through:
            self._blocked = 0.0
            return []
        factor = self._moments_factor(prev if through else None) if self.cfg.map_moments else None
        if factor is None and inside:
            factor = map_factor(self.map, X(self.k), x0, y0, self.cov, self.cfg.map_sd)
        if factor is None:
            return []
        self.factors.add(factor)
        self.stats["map_factors"] += 1
        self._commit(t)
        self._prev_node = (self.pose.x(), self.pose.y())
        d = math.hypot(self.pose.x() - x0, self.pose.y() - y0)
        # A walker does not keep walking into a wall: when the map keeps pushing the nodes back,
        # the state (not the map) is wrong: the fixes the jump detector holds back are heard,
        # and the position gets the room it was pushed (the moments then find the way round).
        self._blocked += d
        if self._blocked > self.cfg.trap_distance:
            if self.cfg.map_moments:
                self._refresh(t, room=self._blocked)
            self._blocked = 0.0
            self.guard.reset_jump()
        why = "back from a wall it went through" if through else "out of a building"
        return [Gating(t, self.name, "state", Decision.PROJECTED, f"node {self.k} gated {d:.2f} m {why}",
                       extra={"distance": d})]

    def _marginal(self) -> tuple[np.ndarray, float]:
        """The newest node's position covariance in ENU and its heading variance (gtsam gives
        a Pose2 covariance in the body frame)."""
        full = np.asarray(self.smoother.marginalCovariance(X(self.k)))
        c, s = math.cos(self.pose.theta()), math.sin(self.pose.theta())
        rot = np.array([[c, -s], [s, c]])
        return rot @ full[:2, :2] @ rot.T, float(full[2, 2])

    def _moments_factor(self, origin: tuple[float, float] | None) -> gtsam.CustomFactor | None:
        """The conditioning factor for the newest node (its marginal fresh from the smoother,
        rotated out of the body frame), or None when the moments give no admissible mean."""
        try:
            P, _ = self._marginal()
        except (RuntimeError, ValueError, IndexError):
            return None
        mu = np.array([self.pose.x(), self.pose.y()])
        mom = self.map.admissible_moments(mu, P, origin)
        if mom is None or self.map.is_forbidden(*mom[0]) or (
                origin is not None and self.map.crosses_wall(origin[0], origin[1], *mom[0])):
            return None
        return conditioning_factor(X(self.k), mu, P, *mom)

    def _relocate(self, st: Start) -> list[Gating]:
        """Re-acquire a lost state (see ``Relocator``): a fresh smoother whose newest node sits
        where the new start puts the walker now, less what was walked since the node; heading,
        step scale and GNSS error started afresh."""
        p = self._position()
        d = math.hypot(st.e - p[0], st.n - p[1])
        walked = self._since + self._delta
        # Heading bias and step scale as the new start's fit finds them: what the state learned
        # while lost explained the fixes by the wrong street (scale at its bound, bias tens of
        # degrees) and, kept, drove it off again within a minute of clean fixes.
        self.pose = gtsam.Pose2(st.e - walked[0], st.n - walked[1], self._theta_prev + st.bias)
        self.scale = st.scale
        self.g = np.zeros(2)
        self._pending.clear()
        self._prev_node = None
        self.guard.reset_jump()
        self.stats["reacquired"] = self.stats.get("reacquired", 0) + 1
        gsd = self.cfg.gnss.bias_sd
        sh = self.shared
        self._restart(st.t, np.diag([st.sd**2, st.sd**2, sh.init_heading_sd**2, gsd * gsd, gsd * gsd, sh.init_scale_sd**2]))
        self.cov = np.eye(2) * st.sd**2
        self._delta[:] = 0.0
        self._bridge_from_node()
        return [Gating(st.t, self.name, "gnss", Decision.ACCEPTED, f"re-acquired, moved {d:.1f} m: {st.note}")]

    def _rebuild(self, t: float, exc: Exception) -> None:
        """gtsam gave up: start a fresh smoother at the last good estimate; the walk goes on."""
        log.warning("%s: smoother failed (%s); rebuilding from the last estimate", self.name, str(exc).splitlines()[0][:120])
        self.stats["rebuilds"] += 1
        sd = math.sqrt(max(float(np.trace(self.cov)) / 2, 0.25))
        gsd, _ = self.cfg.gnss.correlated(0.0)
        self._restart(t, np.diag([sd * sd, sd * sd, math.radians(5.0) ** 2, gsd * gsd, gsd * gsd, 0.03**2]))

    def _refresh(self, t: float, room: float = 0.0) -> None:
        """Restart from the newest node's marginals: planned every ``refresh_nodes`` steps, or
        with ``room`` metres more position sigma when a trapped window of gated nodes claimed
        decimetres where the walker could not be.

        gtsam's fixed-lag smoother slows down over hours (measured here: 3 ms per update in the
        first hour, 8 ms in the fourth) because its ISAM2 keeps bookkeeping for every factor it
        ever saw. Restarting from the newest node's marginals keeps the cost flat; the window
        refills within ``lag`` seconds.
        """
        try:
            # Jointly: with GNSS alone only position + error is observed, and the two marginals
            # are correlated at about -0.95; restarting from them apart claimed the position
            # known to a metre when only the sum was.
            cov = np.asarray(self.smoother.getISAM2().jointMarginalCovariance(
                gtsam.KeyVector([X(self.k), G(self.k), S(self.k)])).fullMatrix())
        except (RuntimeError, ValueError, IndexError) as exc:
            self._rebuild(t, exc)
            return
        if room > 0.0:
            self.stats["loosened"] = self.stats.get("loosened", 0) + 1
            cov = cov + np.diag([room * room, room * room, 0, 0, 0, 0])  # isotropic: body frame or not
            self.cov = self.cov + np.eye(2) * room * room
            self._bridge_from_node()
        else:
            self.stats["refreshes"] += 1
        self._restart(t, cov)

    def _restart(self, t: float, cov: np.ndarray) -> None:
        """A new smoother whose only knowledge is the newest node: pose, GNSS error and step
        scale with this joint covariance (6 × 6, in that order; the pose in its tangent space)."""
        c = self.cfg
        self._held = []
        self.smoother = self._new_smoother()
        self._last_restart = self.k
        values, factors = gtsam.Values(), gtsam.NonlinearFactorGraph()
        values.insert(X(self.k), self.pose)
        values.insert(G(self.k), self.g.copy())
        values.insert(S(self.k), self.scale)
        factors.add(node_prior(values, X(self.k), G(self.k), S(self.k), cov))
        now = self._stamp(t, self.k)
        stamps = {X(self.k): now, G(self.k): now, S(self.k): now}
        for j, a in enumerate(self.anchors):
            values.insert(L(j), a[:2].copy())
            factors.add(gtsam.PriorFactorPoint2(L(j), a[:2].copy(), gtsam.noiseModel.Isotropic.Sigma(2, c.anchor_sd)))
            stamps[L(j)] = now
        try:
            self.smoother.update(factors, values, stamps)
        except (RuntimeError, ValueError) as exc2:  # pragma: no cover - gtsam failing on a single prior
            log.error("%s: restart failed too (%s)", self.name, exc2)

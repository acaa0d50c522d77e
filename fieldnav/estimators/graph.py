"""What the factor-graph back-ends share: the graph a walk becomes, on gtsam.

One node ``x_k`` (``Pose2``: position and walking direction) per confirmed step, PDR between
factors, and — unlike the paper's smoother — the same error model as the ESKF:

* GNSS fixes as custom factors ``p_k + g_k = z`` with a correlated-error variable ``g_k`` per
  node chained by Gauss–Markov factors (a fix's error lasts minutes, multipath tens of
  seconds), robust (Huber) noise, the shared map check and multipath-jump detector;
* UWB ranges tightly coupled as ``RangeFactor2D`` to anchors held as ``Point2`` variables with
  tight priors (their timestamps are refreshed so the smoother never marginalises them),
  Cauchy-robust, with the map's walls inflating the noise of NLOS ranges;
* the building constraint as in the ESKF: a node the optimiser put inside a forbidden building
  or through a wall gets the factor that conditions it on the admissible region (a hinge on
  the nearest façade when that fails); a lost state is re-acquired from a window of fixes.

Measurements that fall between two steps are attached to the next node, corrected by the part
of the step still to be walked after them (the pipeline hands over partial steps). Between
nodes the online output is a *bridge*: a two-state Kalman filter started from the newest
node's marginal, moved by the partial steps and corrected by each UWB range set as it comes
(the same robust range update as the ESKF), then dropped at the next node, which holds the
same ranges as factors. Without it the output dead-reckons along the newest node's heading,
which only the next steps pin down.

The sliding window that solves it online is :mod:`fieldnav.estimators.fgo`; the offline batch
reference that solves it once, :mod:`fieldnav.estimators.batch`.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fieldnav.core.messages import Decision, Estimate, Gating, Motion, UwbPosition, UwbRanges
from fieldnav.core.orientation import wrap
from fieldnav.estimators.base import EnuFix, FusedEstimator, SharedConfig
from fieldnav.estimators.factors import G, L, S, X, gm_factor, gnss_error, pdr_factor, range_bound_error, range_split_error
from fieldnav.estimators.gnss_policy import GnssModel, Start
from fieldnav.sensing.uwb import (
    lasting,
    match_anchors,
    nlos_temper,
    wall_range_update,
)


@dataclass
class FgoConfig:
    """Factor-graph tuning; each default's origin is listed in docs/RESULTS.md, "Estimator constants"."""

    lag: float = 5.0  # s of steps in the sliding window (older nodes live on in its marginal prior; the cost grows with it) ...
    window_steps: int | None = None  # ... or, when set, this many step nodes
    step_length_sd: float = 0.06  # fraction of each step
    step_min_sd: float = 0.03  # m
    # Huber threshold (sigmas) on step factors: a missed step or a heading jump breaks one link, not the window
    pdr_huber: float | None = 1.345
    robust_heading_outdoors: bool = False  # the heading link robust outdoors too (see _add_step)
    scale_bounds: tuple[float, float] = (0.7, 1.4)  # step scales a mis-set K or an odd gait can make (as the ESKF's)
    gnss: GnssModel = field(default_factory=lambda: GnssModel(jump_sv_step=3))  # see GnssModel.jump_sv_step
    gnss_huber: float = 1.345
    uwb_learn: bool = True  # range noise learned per anchor from its residuals (uwb.RangeNoise)
    uwb_cauchy: float = 1.0  # sigmas: a range a few sigmas long (NLOS the map's walls do not explain) gets little say
    uwb_gate: float = 4.0  # m (per wall in the way, +100 %): the bridge's range gate, as in the ESKF
    uwb_iterations: int = 2
    bridge: bool = True  # between nodes, correct the output with each UWB range set (see above)
    group_ranges: bool = False  # one factor per anchor and step (their median) instead of one per range
    anchor_sd: float = 0.02  # m, surveyed anchors
    map_sd: float = 0.3  # m, the gating factor's pull onto the admissible boundary
    # The map as the ESKF uses it (moments of the admissible region, walls, room when trapped)
    # and re-acquisition of a lost state. The one-sided hinge alone says nothing along a façade
    # and cannot free a window that settled on the wrong side of a building.
    map_moments: bool = True
    relocate: bool = True
    gnss_agree: float = 9.21  # χ²(2) 99 %: a fix this consistent with the position keeps it from counting as lost
    relinearize_threshold: float = 0.05
    trap_distance: float = 3.0  # m the map may push nodes back before the state counts as trapped
    # gtsam's fixed-lag smoother re-eliminates (and relinearises) the whole window each time it
    # marginalises. Stamping nodes in blocks marginalises a block at once instead of one node a
    # step (cheaper), so the window spans lag … lag + block (window units).
    marginalise_block: float = 2.5
    relinearize_skip: int = 5  # updates between ISAM2's relinearisation checks (a step moves the linearisation point little)
    covariance_every: int = 4  # nodes between marginal-covariance computations (for the output only)
    refresh_nodes: int = 1200  # restart the smoother from its newest node this often (~10 min)
    use_map: bool = True


class GraphBackend(FusedEstimator):
    """What the sliding window and the batch share: turning steps and fixes into factors."""

    def __init__(self, anchor_ids, anchors, map_constraint, config, name, walls, shared: SharedConfig | None = None) -> None:
        self.cfg = c = config or FgoConfig()
        super().__init__(name, anchor_ids, anchors, map_constraint, walls, c.use_map, c.gnss, shared)
        self.k = 0  # index of the newest node
        self.node_t = 0.0
        self.pose = gtsam.Pose2()  # estimate of the newest node
        self.g = np.zeros(2)  # estimate of the newest node's correlated GNSS error
        self.scale = 1.0  # estimate of the step-length scale
        self.cov = np.eye(2)
        self._theta_prev = 0.0  # the last step's raw PDR heading as a Pose2 angle
        self._since = np.zeros(2)  # world-frame motion since the newest node (dead reckoning)
        self._delta = np.zeros(2)  # the bridge's correction to it
        self._bP = np.eye(2)  # the bridge's position covariance (its ranges' gain) ...
        self._rP = np.eye(2)  # ... and the one reported: the node's, grown by the walk (estimate())
        self.theta_var = self.shared.init_heading_sd**2  # heading variance of the newest node (for the bridge)
        self._pending: list[tuple[str, object, np.ndarray]] = []  # measurements waiting for the next node
        self._last_uwb = -math.inf
        self._held: list = []  # Fgo: priors holding the newest node within bounds, for the next update
        self._blocked = 0.0  # metres the map has pushed nodes back since one was last free
        self._prev_node: tuple[float, float] | None = None  # the node before, after its map check
        self.factors = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.stamps: dict[int, float] = {}
        self.stats = {"nodes": 0, "gnss_factors": 0, "uwb_factors": 0, "map_factors": 0, "gnss_rejected": 0,
                      "rebuilds": 0, "refreshes": 0}

    bridge = False  # the online output's bridge between nodes (Fgo; a batch has no online output)

    def _stamp(self, t: float, k: int) -> float:
        """The smoother's clock: seconds, or the node index when the window counts steps."""
        x = float(k) if self.cfg.window_steps else t
        b = self.cfg.marginalise_block
        return math.floor(x / b) * b if b > 0 else x  # see FgoConfig.marginalise_block

    # ------------------------------------------------------------------------ start
    def _start(self, st: Start) -> list[Gating]:
        c = self.cfg
        self.initialised = True
        self.k = 0
        self.node_t = st.t
        theta = self._theta_prev + st.bias  # Pose2 angle = π/2 − (ψ − b); see motion()
        self.pose = gtsam.Pose2(st.e, st.n, theta)
        self.values.insert(X(0), self.pose)
        self.factors.add(gtsam.PriorFactorPose2(X(0), self.pose, gtsam.noiseModel.Diagonal.Sigmas(
            np.array([st.sd, st.sd, self.shared.init_heading_sd]))))
        sd, _ = self.guard.correlated(st.e, st.n)
        self.values.insert(S(0), float(st.scale))
        self.factors.add(gtsam.PriorFactorDouble(S(0), float(st.scale), gtsam.noiseModel.Isotropic.Sigma(1, self.shared.init_scale_sd)))
        self.scale = float(st.scale)
        self.stamps[S(0)] = self._stamp(st.t, 0)
        self.values.insert(G(0), np.zeros(2))
        self.factors.add(gtsam.PriorFactorPoint2(G(0), np.zeros(2), gtsam.noiseModel.Isotropic.Sigma(2, sd)))
        self.stamps[X(0)] = self.stamps[G(0)] = self._stamp(st.t, 0)
        for j, a in enumerate(self.anchors):
            self.values.insert(L(j), a[:2].copy())
            self.factors.add(gtsam.PriorFactorPoint2(L(j), a[:2].copy(), gtsam.noiseModel.Isotropic.Sigma(2, c.anchor_sd)))
            self.stamps[L(j)] = self._stamp(st.t, 0)
        self.cov = np.eye(2) * st.sd**2
        self._commit(st.t)
        self._reset_bridge()
        return [Gating(st.t, self.name, st.source, Decision.ACCEPTED, st.note)]

    # ------------------------------------------------------------------------ motion
    def motion(self, m: Motion) -> list[Gating]:
        if not (math.isfinite(m.psi) and math.isfinite(m.length)) or m.length < 0:
            return [Gating(m.t, self.name, "pdr", Decision.REJECTED, "non-finite step")]
        self.guard.walked(m)
        if self.relocator is not None:
            self.relocator.motion(m)
        theta_pdr = math.pi / 2 - m.psi  # the PDR heading as a Pose2 angle (CCW from east)
        if not self.initialised:
            self.starter.motion(m)
            self._theta_prev = theta_pdr
            return []
        d = m.length * m.fraction * self.scale
        # Dead reckoning of the newest node's heading, turned by the PDR's relative heading.
        th = self.pose.theta() + wrap(theta_pdr - self._theta_prev)
        if self.bridge:
            self._grow_bridge(d, th)
        self._since += (d * math.cos(th), d * math.sin(th))
        if not m.step_end:
            return []
        return self._add_node(m, theta_pdr)

    def _add_node(self, m: Motion, theta_pdr: float) -> list[Gating]:
        c = self.cfg
        k0, k1 = self.k, self.k + 1
        dth = wrap(theta_pdr - self._theta_prev)
        self._theta_prev = theta_pdr
        length = m.length
        dt = max(m.t - self.node_t, 1e-3)
        sig = np.array([max(c.step_length_sd * length, c.step_min_sd), max(self.shared.step_heading_sd * length, c.step_min_sd),
                        self.shared.heading_rw * math.sqrt(dt / 60.0) + 1e-4])
        self._add_step(k0, k1, length, dth, sig, self.guard.indoors(self.pose.x(), self.pose.y(), m.t))
        self.factors.add(gtsam.BetweenFactorDouble(S(k0), S(k1), 0.0, gtsam.noiseModel.Isotropic.Sigma(
            1, self.shared.scale_rw * math.sqrt(dt / 60.0) + 1e-5)))
        sl = self.scale * length
        guess = self.pose.compose(gtsam.Pose2(sl * math.cos(dth), sl * math.sin(dth), dth))
        if self.bridge:
            # Linearise where the bridge is (it has the ranges heard since the last node): the
            # robust range factors judge their residuals at the guess.
            p = self._position()
            guess = gtsam.Pose2(float(p[0]), float(p[1]), guess.theta())
        self.values.insert(X(k1), guess)
        self.values.insert(S(k1), self.scale)
        self.stamps[S(k1)] = self._stamp(m.t, k1)
        # Correlated GNSS error: Gauss–Markov from node to node, its sigma and time constant set
        # by the façade exposure where the walker is.
        sd, tau = self.guard.correlated(guess.x(), guess.y())
        phi = math.exp(-dt / tau)
        self.values.insert(G(k1), phi * self.g)
        self.factors.add(gm_factor(G(k0), G(k1), phi, sd * math.sqrt(1 - phi * phi) + 1e-3))
        self.stamps[X(k1)] = self.stamps[G(k1)] = self._stamp(m.t, k1)
        for j in range(len(self.anchors)):
            self.stamps[L(j)] = self._stamp(m.t, k1)  # anchors are never marginalised
        out = self._attach(k1, guess)
        self.k, self.node_t = k1, m.t
        self.stats["nodes"] += 1
        self._commit(m.t)
        out += self._gate_map(m.t)
        self._reset_bridge()
        return out

    def _add_step(self, k0: int, k1: int, length: float, dth: float, sig: np.ndarray, indoors: bool) -> None:
        """A step's factors (rows along, across, heading), Huber-robust so that a missed step
        breaks one link and not the window. Indoors the heading row is robust too (the AHRS
        heading jumps by 5–15° near steel and back tens of seconds later); outdoors, away from
        that steel, it is a Gaussian factor of its own: with a robust heading link, multipath
        pulling on a node could bend the track at one step instead of along the window."""
        c = self.cfg
        whole = not c.pdr_huber or indoors or c.robust_heading_outdoors
        rows = slice(0, 3) if whole else slice(0, 2)
        noise = gtsam.noiseModel.Diagonal.Sigmas(sig[rows])
        if c.pdr_huber:
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(c.pdr_huber), noise)
        self.factors.add(pdr_factor(X(k0), X(k1), S(k0), length, dth, noise, rows))
        if not whole:
            # The heading row alone, in C++ (no Python callback): a between factor whose
            # translation is left free (a kilometre of sigma).
            self.factors.add(gtsam.BetweenFactorPose2(X(k0), X(k1), gtsam.Pose2(0.0, 0.0, dth),
                                                      gtsam.noiseModel.Diagonal.Sigmas(np.array([1e3, 1e3, sig[2]]))))

    # ------------------------------------------------------------------------ measurements
    def gnss(self, fix: EnuFix) -> list[Gating]:
        t = fix.t
        if not (math.isfinite(fix.e) and math.isfinite(fix.n)):
            return [Gating(t, self.name, "gnss", Decision.REJECTED, "non-finite fix")]
        self.guard.saw(fix.raw, t, fix.e, fix.n, tuple(self._here()) if self.initialised else None)
        if not self.initialised:
            st, why = self.starter.gnss(t, fix.e, fix.n)
            if st is None:
                return [Gating(t, self.name, "gnss", Decision.REJECTED, why)]
            return self._start(st) + self.catch_up(t)
        if self.relocator is not None:
            st = self.relocator.offer(t, fix.e, fix.n, self.integrity_here)
            if st is not None:
                return self._relocate(st)
        self._consensus_calibration()
        e, n, scale = fix.e, fix.n, 1.0
        here = self._here()
        out, e, n, scale, usable = self.map_fix(t, e, n)
        if not usable:
            return out
        nu = np.array([e, n]) - here - self.g
        reason = self.guard.jump(t, nu, here[0], here[1], scale)
        m = self.cfg.gnss
        indoors = self.guard.indoors(here[0], here[1], t)
        held = indoors or self.ranges_hold(t, here[0], here[1])
        white = self.fix_noise.sigma(fix.raw.h_acc)
        if self.guard.take_recovered() and self.relocator is not None:
            reason = self.relocator.restart(t, fix.e, fix.n, held, (float(here[0]), float(here[1])), white**2)
        sigma = m.indoor_sigma if indoors else white * scale
        # Whether the fix fits the position, its correlated error at the prior's sigma (not at
        # the estimated one: the smoother's error variable absorbs a lost position).
        gsd, _ = self.guard.correlated(here[0], here[1])
        nu0 = np.array([e, n]) - here
        nis = float(nu0 @ np.linalg.solve(self._bP + np.eye(2) * (sigma**2 + gsd**2), nu0))
        if not indoors and not reason and nis <= self.cfg.gnss_agree:
            # Only fixes that fit: those a lost state disagrees with would teach it every fix is wild.
            self.fix_noise.learn(fix.raw.h_acc, nu, 0.5 * float(self._bP[0, 0] + self._bP[1, 1]))
        if self.relocator is not None:
            if reason or nis > self.cfg.gnss_agree:
                note = self.relocator.rejected(t, fix.e, fix.n, held)
                reason = reason + note if reason else ""
            else:
                self.relocator.agreed()
        if reason:
            self.stats["gnss_rejected"] += 1
            return out + [Gating(t, self.name, "gnss", Decision.REJECTED, reason)]
        self._pending.append(("gnss", (np.array([e, n]), sigma), self._since.copy()))
        return out + [Gating(t, self.name, "gnss", Decision.ACCEPTED, "queued for the next step node")]

    def _consensus_calibration(self) -> None:
        """Priors on the newest node's heading bias and step scale from what the walked track's
        consensus found (:meth:`TrackConsensus.calibration`, as the ESKF's measurement): the
        node's Pose2 angle is its PDR heading plus the bias (see :meth:`calibration`)."""
        cons = self.guard.consensus
        cal = cons.calibration()
        if cal is None:
            return
        theta, scale, sd = cal
        sd *= math.sqrt(cons.fits_per_window)
        self.factors.add(gtsam.PriorFactorPose2(X(self.k), gtsam.Pose2(0.0, 0.0, self._theta_prev + theta),
                                                gtsam.noiseModel.Diagonal.Sigmas(np.array([1e4, 1e4, sd]))))
        self.factors.add(gtsam.PriorFactorDouble(S(self.k), scale, gtsam.noiseModel.Isotropic.Sigma(1, sd)))

    def uwb_ranges(self, msg: UwbRanges) -> list[Gating]:
        r, a, ids = match_anchors(msg, self.anchor_index, self.anchors)
        if len(r) == 0:
            return []
        if not self.initialised:
            st = self.starter.uwb(msg.t, r, a)
            if st is None:
                self.hold_uwb(msg)
                return []
            return self._start(st)
        self._last_uwb, dt = msg.t, self.range_gap(msg.t)
        idx = [self.anchor_index[i] for i in ids]
        p = self._position()
        walls = self.walls_to(float(p[0]), float(p[1]), a)
        infl = self.range_inflation(msg, idx, r, a, self.ucfg.sigma * (1.0 + self.shared.uwb_wall_factor * walls),
                                    (float(p[0]), float(p[1])))
        self._pending.append(("uwb", (r, idx, dt, infl), self._since.copy()))
        if self.bridge:
            self._bridge_uwb(r, a, walls, infl)
        return []

    def uwb_position(self, pos: UwbPosition) -> list[Gating]:
        return []  # ranges are fused directly

    def _attach(self, k: int, guess: gtsam.Pose2) -> list[Gating]:
        """Turn the measurements queued since the last node into factors on node k.

        Each is first moved to the node (by what was still walked after it); then the fixes
        of one step become one factor (their median) and so do the ranges to each anchor: the
        information is nearly the same (their errors are correlated over a step anyway), and
        the graph stays small enough for the Pi.
        """
        fixes, sigmas, ranges, gaps, learned = self._at_node(guess)
        if fixes:
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.cfg.gnss_huber),
                                                   gtsam.noiseModel.Isotropic.Sigma(2, float(np.median(sigmas))))
            self.factors.add(gtsam.CustomFactor(noise, [X(k), G(k)], gnss_error(np.median(fixes, axis=0))))
            self.stats["gnss_factors"] += 1
        if ranges:
            self._range_factors(k, guess, ranges, gaps, learned)
        return []

    def _at_node(self, guess: gtsam.Pose2) -> tuple[list, list, dict, dict, dict]:
        """The queued fixes (with their sigmas) and horizontal ranges per anchor (with the
        seconds since the tag's previous set, and each anchor's learned inflation), each moved
        along what was still walked after it to the node at ``guess``; the queue emptied."""
        uc = self.ucfg
        fixes, sigmas = [], []
        ranges: dict[int, list[float]] = {}
        gaps: dict[int, list[float]] = {}
        learned: dict[int, float] = {}
        # Per anchor: squared height difference and the unit vector from it to the node
        # (plain floats: a step brings ~20 ranges and numpy's overhead per tiny array dominated).
        hx, hy = guess.x(), guess.y()
        geo = []
        for ae, an, az in self.anchors.tolist():
            dd = max(math.hypot(hx - ae, hy - an), 1e-3)
            geo.append(((uc.tag_height - az) ** 2, (hx - ae) / dd, (hy - an) / dd))
        sx, sy = float(self._since[0]), float(self._since[1])
        for kind, data, since in self._pending:
            ox, oy = sx - float(since[0]), sy - float(since[1])  # what was still walked after the measurement
            if kind == "gnss":
                z, sigma = data
                fixes.append(z + (ox, oy))
                sigmas.append(sigma)
                continue
            r, idx, dt, infl = data
            for j, rj, fj in zip(idx, r.tolist(), infl.tolist()):
                dz2, ue, un = geo[j]
                # the range the node would measure: horizontal range, moved along the walk
                ranges.setdefault(j, []).append(math.sqrt(max(rj * rj - dz2, 0.01)) + ue * ox + un * oy)
                gaps.setdefault(j, []).append(dt)
                learned[j] = max(learned.get(j, 1.0), fj)
        self._pending.clear()
        return fixes, sigmas, ranges, gaps, learned

    def _range_factors(self, k: int, guess: gtsam.Pose2, ranges: dict, gaps: dict, learned: dict) -> None:
        """One robust range factor per anchor (or per range, ungrouped) on node k; from the street
        (outside the allowed building) a one-sided bound instead."""
        c, uc = self.cfg, self.ucfg
        here = np.array([guess.x(), guess.y()])
        ids = sorted(ranges)
        a = self.anchors[ids]
        walls = self.walls_to(float(here[0]), float(here[1]), a)
        lasts = lasting(float(here[0]), float(here[1]), float(wrap(math.pi / 2 - guess.theta())), a, walls)
        bound = self.outside(float(here[0]), float(here[1]))
        for j, w, long, dz in zip(ids, walls, lasts, uc.tag_height - a[:, 2]):
            # A group's median of n line-of-sight ranges carries about their information
            # (1.25 σ/√n); through a wall the NLOS excess lasts about a second, so the ranges
            # of one step share it and their median knows no more than one of them.
            grouped = c.group_ranges and len(ranges[j]) > 1
            shrink = 1.25 / math.sqrt(len(ranges[j])) if grouped and w == 0 else 1.0
            for rng, dt in ([(float(np.median(ranges[j])), 1.0)] if grouped else zip(ranges[j], gaps[j])):
                rr = max(rng - self.shared.uwb_wall_bias * w, 0.1)
                temper = nlos_temper(dt, uc, self.shared.uwb_temper) if long else self.shared.uwb_temper
                sigma = (learned[j] * shrink * uc.sigma * max(1.0, math.hypot(rr, dz) / max(rr, 0.5))
                         / math.sqrt(temper))  # line of sight
                long_sigma = sigma * (1.0 + self.shared.uwb_wall_factor * w)
                noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(c.uwb_cauchy),
                                                       gtsam.noiseModel.Isotropic.Sigma(1, long_sigma))
                if bound:
                    self.factors.add(gtsam.CustomFactor(noise, [X(k), L(j)], range_bound_error(rr)))
                elif w:  # see uwb.wall_range_update: through a wall, short of it a range has its LOS sigma
                    self.factors.add(gtsam.CustomFactor(noise, [X(k), L(j)],
                                                        range_split_error(max(rng, 0.1), max(rng - rr, 0.0), long_sigma / sigma)))
                else:
                    self.factors.add(gtsam.RangeFactor2D(X(k), L(j), rr, noise))
                self.stats["uwb_factors"] += 1

    def _gate_map(self, t: float) -> list[Gating]:
        """Map gating of the newest node (Fgo); a batch gates its solution, in finish()."""
        return []

    def _relocate(self, st: Start) -> list[Gating]:
        """Start a lost state again (Fgo, which has a ``relocator``; a batch follows its guide)."""
        return []

    # ------------------------------------------------------------------------ bridge
    def _reset_bridge(self) -> None:
        """A new node: the bridge restarts from it (its ranges are now factors on the node)."""
        self._since[:] = 0.0
        self._delta[:] = 0.0
        self._bridge_from_node()

    def _bridge_from_node(self) -> None:
        """Both bridge covariances start again from the newest node's marginal."""
        self._bP = self.cov.copy()
        self._rP = self.cov.copy()

    def _grow_bridge(self, d: float, th: float) -> None:
        """Step noise of a partial step along heading ``th``, plus the newest node's own heading
        uncertainty, which displaces everything walked since the node alike."""
        c = self.cfg
        walked = math.hypot(*self._since)
        u = np.array([math.cos(th), math.sin(th)])
        v = np.array([-u[1], u[0]])
        along = (c.step_length_sd * d) ** 2
        across = (self.shared.step_heading_sd * d) ** 2 + self.theta_var * ((walked + d) ** 2 - walked**2)
        grown = along * np.outer(u, u) + across * np.outer(v, v)
        self._bP = self._bP + grown
        self._rP = self._rP + grown

    def _bridge_uwb(self, r: np.ndarray, a: np.ndarray, walls: np.ndarray, infl: np.ndarray) -> None:
        c, uc = self.cfg, self.ucfg
        p = self._position()
        # Untempered (unlike the factors): the bridge lives for one step, and the node that
        # replaces it holds the same ranges as tempered factors.
        sig = infl * uc.sigma * (1.0 + self.shared.uwb_wall_factor * walls)
        upd = wall_range_update(p, self._bP, r, a, sig, infl * uc.sigma, self.shared.uwb_wall_bias * walls, uc,
                                c.uwb_gate * (1.0 + walls), c.uwb_iterations, self.outside(float(p[0]), float(p[1])))
        if upd is not None:
            self._delta += upd.x - p
            self._bP = upd.P

    # ------------------------------------------------------------------------ output
    def _position(self) -> np.ndarray:
        return np.array([self.pose.x(), self.pose.y()]) + self._since + self._delta

    def calibration(self) -> tuple[float, float]:
        # The newest node's Pose2 angle is the PDR's (at that step) plus the bias; see motion().
        return float(self.scale), float(wrap(self.pose.theta() - self._theta_prev))

    def estimate(self, t: float) -> Estimate | None:
        if not self.initialised:
            return None
        p = self._short_of_walls(self._position())
        if self.bridge:
            # The newest node's marginal grown by the walk since, not the bridge's own: the
            # ranges the bridge takes whole carry errors that last about a second (uwb.nlos_tau),
            # longer than a step, so they mostly repeat what the node's range factors said: the
            # covariance they shrink would count that information twice.
            c = self._rP
        else:
            c = self.cov + np.eye(2) * float(self._since @ self._since) * self.cfg.step_length_sd**2
        e, n = self.admissible(float(p[0]), float(p[1]))
        return Estimate(t, self.name, e, n, self.floored(t, c),
                        float(wrap(math.pi / 2 - self.pose.theta())), "ok")

    def _short_of_walls(self, p: np.ndarray) -> np.ndarray:
        """Between nodes the output is dead-reckoned (and bridged) from the newest node; it may
        no more go through a wall than a node may, so it stops short of the first wall in the
        way: a walker hugging a façade would otherwise seem to pass through it and back."""
        if self.map is None:
            return p
        node = np.array([self.pose.x(), self.pose.y()])
        if not self.map.crosses_wall(node[0], node[1], float(p[0]), float(p[1])):
            return p
        lo, hi = 0.0, 1.0  # bisect for the last point of the way that is short of the wall
        for _ in range(8):
            mid = 0.5 * (lo + hi)
            q = node + mid * (p - node)
            if self.map.crosses_wall(node[0], node[1], float(q[0]), float(q[1])):
                hi = mid
            else:
                lo = mid
        return node + lo * (p - node)

    @abstractmethod
    def _commit(self, t: float) -> None:
        """Hand the new factors and values to the solver (each back-end solves its own way)."""

    def _here(self) -> np.ndarray:
        """Current position, for gating measurements."""
        return self._position()

"""Step-driven particle filter, fully vectorised (the paper's PF, made robust).

Particles carry position (e, n), heading bias b and step scale s; the PDR increment moves
them with noise. The GNSS error's slow correlated part is Rao-Blackwellised: given a
particle's position it is linear-Gaussian, so each particle carries its own estimate of it
(``ge``, ``gn``) while the covariance, which depends only on time and exposure, is shared. The
likelihoods are heavy-tailed: a Gaussian core plus an outlier floor for GNSS; for UWB also an
exponential tail on the *long* side, because NLOS only lengthens ranges. Particles inside a
forbidden building get a near-zero weight. Systematic resampling when the effective sample
size drops below ``ess_threshold · N``. When no particle explains the measurements for a while
(the cloud lost the walker), it is re-seeded around the next fix; each re-seed is counted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Decision, Estimate, Gating, Motion, UwbPosition, UwbRanges
from fieldnav.core.orientation import wrap
from fieldnav.estimators.base import EnuFix, FusedEstimator, SharedConfig
from fieldnav.estimators.gnss_policy import GnssModel, Relocator, Start
from fieldnav.sensing.uwb import lasting, match_anchors, nlos_temper


@dataclass
class PfConfig:
    """PF tuning; each default's origin is listed in docs/RESULTS.md, "Estimator constants"."""

    n: int = 2000
    seed: int = 0
    step_length_sd: float = 0.06  # fraction of each step
    gnss: GnssModel = field(default_factory=GnssModel)
    gnss_outlier: float = 0.05  # share of fixes that are garbage (the likelihood's floor)
    uwb_outlier: float = 0.02
    uwb_nlos: float = 0.25  # share of ranges on a long (NLOS) path ...
    uwb_nlos_mean: float = 0.6  # ... with this mean excess (m)
    forbidden_weight: float = 1e-3  # the least a step deep inside a forbidden building weighs ...
    footprint_sd: float = 1.0  # ... m: how far a mapped footprint may lie from the real building (see _apply_map)
    wall_weight: float = 1e-9  # a step through a wall: people do not walk through walls (see motion)
    walls_block: bool = True  # a particle whose step goes through a wall gets wall_weight
    ess_threshold: float = 0.5
    roughen: float = 0.1  # m of jitter after resampling (keeps duplicates apart) ...
    regularise_ess: float = 0.1  # ... or, below this share of effective particles, the cloud's own spread (_resampled_positions)
    roughen_bias: float = math.radians(0.5)  # ... and of heading bias ...
    roughen_scale: float = 0.005  # ... and of step scale
    roughen_gnss: float = 1.0  # m of jitter moved from the GNSS error into the position (their sum kept) ...
    # ... when only the fixes place the cloud (_gnss_alone): see _maybe_resample
    consensus_refresh: float = 2.0  # particles' (bias, scale) drawn from the consensus, per window of fits (see _consensus_calibration)
    uwb_every: int = 2  # ... so weigh only every 2nd range set (counted double): the same information, half the cost
    uwb_learn: bool = True  # range noise learned per anchor from its residuals (uwb.RangeNoise)
    gnss_bias_bound: float = 5.0  # sigmas of its steady state a particle's GNSS error may reach (as the ESKF's)
    lost_loglik: float = -12.0  # best particle's GNSS core log-likelihood below this: the cloud is lost
    lost_loglik_uwb: float = -20.0  # the same for a UWB range set (about three ranges unexplained)
    lost_after: int = 15  # consecutive lost measurements before re-seeding
    use_map: bool = True


class ParticleFilter(FusedEstimator):
    def __init__(
        self,
        anchor_ids: list[str] | None = None,
        anchors: np.ndarray | None = None,
        map_constraint: MapConstraint | None = None,
        config: PfConfig | None = None,
        name: str = "pf",
        walls: np.ndarray | None = None,
        shared: SharedConfig | None = None,
    ) -> None:
        self.cfg = c = config or PfConfig()
        super().__init__(name, anchor_ids, anchors, map_constraint, walls, c.use_map, c.gnss, shared)
        self.rng = np.random.default_rng(c.seed)
        self.t = -math.inf
        self.psi = float("nan")
        n = self.cfg.n
        self.p = np.zeros((n, 2))
        self.b = np.zeros(n)
        self.s = np.ones(n)
        self.g = np.zeros((n, 2))
        self.g_var = self.cfg.gnss.bias_sd**2  # shared variance of the correlated GNSS error
        self._p_step = self.p.copy()
        self._uniform()
        self._lost = 0
        self._pending_reseed = False
        self._cached: tuple[tuple, Estimate] | None = None
        self._rw_dt = 0.0
        self._uwb_seen = 0
        self._dir: tuple[int, np.ndarray, np.ndarray] | None = None  # heading of the step under way
        self.relocator = Relocator(c.gnss, self.guard, len(self.anchors) > 0, self.ucfg)  # its integrity monitor
        self.stats = {"resamples": 0, "reseeds": 0, "gnss_rejected": 0, "gnss_accepted": 0, "uwb_updates": 0,
                      "lost_measurements": 0}

    # ------------------------------------------------------------------------ start and time
    def _seed(self, st: Start, again: bool = False) -> list[Gating]:
        """The cloud around a start. ``again``: a re-seed of a cloud that was lost — its
        particles keep the heading bias and step scale they had learned (drawn by weight),
        unless the start found them over minutes of fixes (the walked track's consensus), as
        the ESKF keeps its values (at its prior's sigma); the FGO takes the start's fit instead.
        Drawn afresh around a short window's fit here, re-seeds cost the PF more on the
        development worlds (docs/RESULTS.md, session 28)."""
        c, n = self.cfg, self.cfg.n
        self.p = np.array([st.e, st.n]) + self.rng.normal(0, st.sd, (n, 2))
        if again and not st.calibrated:
            idx = self._systematic()
            self.b, self.s = self.b[idx], self.s[idx]
        else:
            self.b = st.bias + self.rng.normal(0, self.shared.init_heading_sd, n)
            self.s = st.scale + self.rng.normal(0, self.shared.init_scale_sd, n)
        self.g = np.zeros((n, 2))
        self.g_var = c.gnss.bias_sd**2
        self._p_step = self.p.copy()  # where each particle's current step began
        self._uniform()
        self.t = st.t
        self.initialised = True
        self._pending_reseed = False  # the operator's known start while a re-seed was pending ends it too
        self._lost = 0
        self.guard.reset_jump()  # a jump's level was the lost cloud's innovation, as the others' re-acquisition
        self.relocator.found()
        self._apply_map()
        return [Gating(st.t, self.name, st.source, Decision.ACCEPTED, st.note)]

    def _start(self, st: Start) -> list[Gating]:
        return self._seed(st)

    def _relocate(self, st: Start) -> list[Gating]:
        self.stats["reseeds"] += 1
        return self._seed(st, again=True)

    def _advance(self, t: float) -> None:
        if not self.initialised:
            self.t = t
            return
        dt = t - self.t
        if dt <= 0:
            return
        self._rw_dt += dt  # bias and scale random walks are drawn at the next step (fewer draws)
        e, nn = self._mean()
        sd, tau = self.guard.correlated(e, nn)
        phi = math.exp(-dt / tau)
        self.g *= phi
        self.g_var = phi * phi * self.g_var + sd * sd * (1 - phi * phi)
        self.t = t

    # ------------------------------------------------------------------------ motion
    def motion(self, m: Motion) -> list[Gating]:
        if not (math.isfinite(m.psi) and math.isfinite(m.length)) or m.length < 0:
            return [Gating(m.t, self.name, "pdr", Decision.REJECTED, "non-finite step")]
        self.guard.walked(m)
        self.relocator.motion(m)
        self._advance(m.t)
        if not self.initialised or self._pending_reseed:
            self.starter.motion(m)  # a pending re-seed fits the coming fixes onto the walk too
        if not self.initialised:
            return []
        c, n = self.cfg, self.cfg.n
        if not m.step_end:
            # Mid-step (a fix is due): move every particle along its own heading, no noise yet;
            # the step's noise is drawn once, when it ends.
            if self._dir is None or self._dir[0] != m.step_index:
                psi = m.psi - self.b
                self._dir = (m.step_index, np.sin(psi) * self.s, np.cos(psi) * self.s)
            d = m.length * m.fraction
            self.p[:, 0] += d * self._dir[1]
            self.p[:, 1] += d * self._dir[2]
            return []
        if self._rw_dt > 0:
            self.b += self.rng.normal(0, self.shared.heading_rw * math.sqrt(self._rw_dt / 60.0), n)
            self.s += self.rng.normal(0, self.shared.scale_rw * math.sqrt(self._rw_dt / 60.0), n)
            self._rw_dt = 0.0
        psi = m.psi - self.b
        sp, cp = np.sin(psi), np.cos(psi)
        # This part of the step, plus the whole step's noise along and across it.
        whole = m.length * self.s
        along = whole * (m.fraction + self.rng.normal(0, c.step_length_sd, n))
        across = whole * self.rng.normal(0, self.shared.step_heading_sd, n)
        self.p[:, 0] += along * sp + across * cp
        self.p[:, 1] += along * cp - across * sp
        self._dir = None
        self.psi = m.psi
        if self.map is not None and self.cfg.walls_block:
            # A step through a wall is all but impossible: people use doors. With only a
            # building's weight, the few particles that slip through a wall beside a walker
            # outside can outweigh the rest once multipath throws a couple of fixes inside, and
            # the cloud follows them in. A building is softer: a whole cloud inside one must
            # survive until the fixes lead it out.
            through = self.map.crossing_mask(self._p_step, self.p)
            if through.any():  # through the allowed building's outline the way the sensors say (see walled)
                was, now = self.map.allowed_mask(*self._p_step.T), self.map.allowed_mask(self.p[:, 0], self.p[:, 1])
                if self.may_enter(m.t):
                    through &= ~(now & ~was)
                if m.t - self.guard.sky_seen < self.guard.model.sky_recent:
                    through &= ~(was & ~now)
            if through.any():  # into or out of a forbidden building: its footprint is for _apply_map
                k = np.flatnonzero(through)
                through[k] = ~(self.map.forbidden_mask(*self.p[k].T) | self.map.forbidden_mask(*self._p_step[k].T))
            if through.any():
                self.logw[through] += math.log(self.cfg.wall_weight)
        self._p_step = self.p.copy()
        self._apply_map()
        self._maybe_resample()
        return []

    def _apply_map(self) -> None:
        """Weigh particles inside forbidden buildings down by how deep they are. A mapped
        footprint is not the building: OSM's are offset and rotated by a metre or two, so a
        walker beside a façade is often just inside its footprint. Weighed down alike at any
        depth, the particles that lag (a shorter step scale) were the ones to cut into the
        footprint at every corner, and the cloud's step scale ran 3-10 % long."""
        if self.map is None:
            return
        bad = self.map.forbidden_mask(self.p[:, 0], self.p[:, 1])
        if bad.any():
            c = self.cfg
            u = self.map.depth_mask(*self.p[bad].T) / c.footprint_sd
            self.logw[bad] += np.maximum(-0.5 * u * u, math.log(c.forbidden_weight))
            self._normalise()

    # ------------------------------------------------------------------------ GNSS
    def gnss(self, fix: EnuFix) -> list[Gating]:
        """A fix: start, re-seed or re-acquire; project it out of forbidden buildings; refuse a
        multipath jump; else weigh every particle by it and update its GNSS error."""
        t = fix.t
        if not (math.isfinite(fix.e) and math.isfinite(fix.n)):
            return [Gating(t, self.name, "gnss", Decision.REJECTED, "non-finite fix")]
        self.guard.saw(fix.raw, t, fix.e, fix.n, self._mean() if self.initialised else None)
        self._advance(t)
        if not self.initialised or self._pending_reseed:
            return self._gnss_start(fix)
        self._consensus_calibration()
        start = self.relocator.offer(t, fix.e, fix.n, self.integrity_here)
        if start is not None:
            self.stats["reseeds"] += 1
            return self._seed(start, again=True)
        me, mn = self._mean()
        out, e, n, scale, usable = self.map_fix(t, fix.e, fix.n)
        if not usable:
            return out
        indoors = self.guard.indoors(me, mn, t)
        sigma = self.cfg.gnss.indoor_sigma if indoors else self.fix_noise.sigma(fix.raw.h_acc) * scale
        pred = self.w @ (self.p + self.g)
        nu = np.array([e, n]) - pred
        if not indoors and not self.guard.off_track:
            spread = self.p + self.g - pred
            self.fix_noise.learn(fix.raw.h_acc, nu, 0.5 * float(self.w @ (spread * spread).sum(1)) + self.g_var)
        reason = self.guard.jump(t, nu, me, mn, scale)
        if not reason and self.guard.take_recovered():
            self._pending_reseed = True  # the cloud followed multipath: start again from the coming fixes
            if not indoors:  # as the others' restart when held (Relocator.restart)
                self.relocator.lost(t, fix.e, fix.n, (me, mn), self.fix_noise.sigma(fix.raw.h_acc) ** 2)
            reason = "fixes better after a jump (more satellites): re-seeding from the coming fixes"
        if reason:
            self.stats["gnss_rejected"] += 1
            self.relocator.refused(t)
            return out + [Gating(t, self.name, "gnss", Decision.REJECTED, reason)]
        out.append(self._weigh_fix(t, e, n, sigma, nu, (me, mn)))
        self._maybe_resample()
        return out

    def _consensus_calibration(self) -> None:
        """Weigh the particles by the heading bias and step scale the walked track's consensus
        found (:meth:`TrackConsensus.calibration`, as the ESKF's measurement of them). Given a
        particle's path its GNSS error takes up whatever the fixes show along the track, so
        fixes hardly tell step scales apart, while every corner a short-stepping particle cuts
        into a footprint is held against it: the cloud's scale ran long.

        Weights only choose among the particles there are: a cloud whose scale has collapsed
        onto a wrong value (a start in multipath) has no particle near the consensus's, and its
        random walk takes hours to get there. So at each fit a share of the particles
        (``consensus_refresh`` per window of fits) take their heading bias and step scale
        from the consensus's distribution, and the fixes and the map choose among them."""
        cons = self.guard.consensus
        cal = cons.calibration()
        if cal is None:
            return
        theta, scale, sd = cal
        k = self.rng.random(self.cfg.n) < self.cfg.consensus_refresh / cons.fits_per_window
        m = int(k.sum())
        if m:
            self.b[k] = theta + sd * self.rng.standard_normal(m)
            self.s[k] = scale + sd * self.rng.standard_normal(m)
        db = wrap(self.b - theta)
        self.logw = self.logw - 0.5 * (db * db + (self.s - scale) ** 2) / (sd * sd * cons.fits_per_window)
        self._normalise()

    def _gnss_start(self, fix: EnuFix) -> list[Gating]:
        """Before the start, or re-seeding after the cloud followed multipath: the fixes
        collected against the walked track start it (:class:`Starter`)."""
        start, why = self.starter.gnss(fix.t, fix.e, fix.n)
        if start is None:
            return [Gating(fix.t, self.name, "gnss", Decision.REJECTED, why)]
        again = self._pending_reseed
        if again:
            self.stats["reseeds"] += 1
        return self._seed(start, again) + self.catch_up(fix.t)

    def _weigh_fix(self, t: float, e: float, n: float, sigma: float, nu: np.ndarray,
                   mean: tuple[float, float]) -> Gating:
        """Each particle's likelihood of the fix (a Gaussian on its position plus its GNSS
        error, with a uniform floor for garbage fixes), then the Rao-Blackwellised Kalman step
        of each particle's correlated GNSS error."""
        var = self.g_var + sigma * sigma
        res = np.array([e, n]) - self.p - self.g
        d2 = (res * res).sum(1) / var
        core = -0.5 * d2 - math.log(2 * math.pi * var)
        floor = math.log(1.0 / (100.0 * 100.0))  # uniform over a 100 m square
        ll = np.logaddexp(math.log(1 - self.cfg.gnss_outlier) + core, math.log(self.cfg.gnss_outlier) + floor)
        if not self._update_weights(ll, float(core.max()) < self.cfg.lost_loglik):
            self.relocator.refused(t)
            return Gating(t, self.name, "gnss", Decision.REJECTED, "no particle explains the fix")
        k = self.g_var / var
        self.g += k * res
        self.g_var *= 1 - k
        self._bound_g(*mean)
        self.relocator.agreed()
        self.stats["gnss_accepted"] += 1
        return Gating(t, self.name, "gnss", Decision.ACCEPTED, "", float(nu @ nu / var))

    def _bound_g(self, e: float, n: float) -> None:
        """Clamp each particle's GNSS error at ``gnss_bias_bound`` sigmas of its steady state.
        Given a particle's position the error absorbs whatever offset the fixes show, so a
        cloud that drifted off (a start in multipath, then dead reckoning) explains clean fixes
        tens of metres away by an error far beyond the model and claims a small sigma there;
        clamped, the offset shows in the likelihood, where the weights and the lost-cloud
        re-seed see it (the ESKF's error state is bounded alike)."""
        sd, _ = self.guard.correlated(e, n)
        lim = self.cfg.gnss_bias_bound * sd
        mag = np.hypot(self.g[:, 0], self.g[:, 1])
        over = mag > lim
        if over.any():
            self.g[over] *= (lim / mag[over])[:, None]

    # ------------------------------------------------------------------------ UWB
    def uwb_ranges(self, msg: UwbRanges) -> list[Gating]:
        """A range set: start or re-seed inside the UWB building, else weigh every particle by
        the ranges (every ``uwb_every``-th set)."""
        r, a, ids = match_anchors(msg, self.anchor_index, self.anchors)
        if len(r) == 0:
            return []
        self._advance(msg.t)
        if not self.initialised or self._pending_reseed:
            st = self.starter.uwb(msg.t, r, a)
            if st is None:
                self.hold_uwb(msg)
                return []
            again = self._pending_reseed
            if again:
                self.stats["reseeds"] += 1
            return self._seed(st, again)
        c = self.cfg
        self._uwb_seen += 1
        if (self._uwb_seen - 1) % c.uwb_every:
            return []  # see uwb_every (the first set after a start counts)
        dt = self.range_gap(msg.t)
        me, mn = self._mean()
        walls = self.walls_to(me, mn, a)
        sig = self.ucfg.sigma * (1.0 + self.shared.uwb_wall_factor * walls)
        infl = self.range_inflation(msg, [self.anchor_index[i] for i in ids], r, a, sig, (me, mn))
        mix = self._range_mixture(r, a, sig * infl, self.ucfg.sigma * infl, self.shared.uwb_wall_bias * walls,
                                  self.outside(me, mn))
        # Clear ranges count uwb_temper each (uwb_every sets in one), ranges through a wall or the
        # wearer's torso less (their error lasts: uwb.nlos_temper); one log per kind.
        facing = self.psi - float(self.w @ self.b) if math.isfinite(self.psi) else float("nan")
        temper = {False: self.shared.uwb_temper * c.uwb_every, True: nlos_temper(dt, self.ucfg, self.shared.uwb_temper * c.uwb_every)}
        lik: dict[bool, np.ndarray] = {}
        for row, kind in zip(mix, lasting(me, mn, facing, a, walls)):
            if kind in lik:
                lik[kind] *= row  # ≥ (outlier floor)^k: no underflow for a tag's ≤ 8 anchors
            else:
                lik[kind] = row.copy()
        total = sum(temper[kind] * np.log(v) for kind, v in lik.items())
        if self._update_weights(total, float(total.max()) < self.cfg.lost_loglik_uwb):
            self.stats["uwb_updates"] += 1
            out = [Gating(msg.t, self.name, "uwb", Decision.ACCEPTED, f"{len(r)} ranges")]
        else:
            out = [Gating(msg.t, self.name, "uwb", Decision.REJECTED, "no particle explains the ranges")]
        self._maybe_resample()
        return out

    def _range_mixture(self, r: np.ndarray, a: np.ndarray, sig: np.ndarray, short: np.ndarray,
                       excess: np.ndarray, outside: bool) -> np.ndarray:
        """Each range's likelihood at each particle, (k, N): a split Gaussian core (``short``
        sigma below the prediction, ``sig`` beyond the ``excess`` a wall is expected to add, flat
        in between: see uwb.wall_range_update), an exponential NLOS tail beyond the excess, a uniform
        outlier floor over 30 m. The core keeps the height of a plain ``sig`` Gaussian, so the
        NLOS tail weighs against it as before (a split normal's own normalisation raises the
        core and leaves NLOS ranges too little room: docs/RESULTS.md). ``outside``: through the
        building's envelope a range less its excess is an upper bound only, with ``sig``
        (as :func:`fieldnav.sensing.uwb.wall_range_update` has it). One model for the whole cloud,
        chosen at its mean: at a particle outside, one-sided ranges fit every long range best,
        and a cloud straddling the envelope left the building for that.
        One row per anchor: along the particles numpy runs two to three times faster than across
        a (N, k) layout's short rows."""
        c = self.cfg
        if outside:
            r, short, excess = r - excess, sig, np.zeros(len(r))
        dx = self.p[:, 0] - a[:, 0, None]
        dy = self.p[:, 1] - a[:, 1, None]
        res = r[:, None] - np.sqrt(dx * dx + dy * dy + ((self.ucfg.tag_height - a[:, 2]) ** 2)[:, None])  # measured − predicted
        if outside:
            res = np.minimum(res, 0.0)
        long = res - excess[:, None]
        u = np.where(res < 0.0, res / short[:, None], np.maximum(long, 0.0) / sig[:, None])
        lam = 1.0 / c.uwb_nlos_mean
        mix = np.exp(-0.5 * u * u) * ((1 - c.uwb_nlos - c.uwb_outlier) / (sig * math.sqrt(2 * math.pi)))[:, None]
        mix += np.exp(-lam * np.maximum(long, 0.0)) * (long > 0) * (c.uwb_nlos * lam)
        mix += c.uwb_outlier / 30.0
        return mix

    def uwb_position(self, pos: UwbPosition) -> list[Gating]:
        return []  # ranges are fused directly

    # ------------------------------------------------------------------------ weights
    def _update_weights(self, loglik: np.ndarray, lost: bool) -> bool:
        """Apply a likelihood; False (and no change) when not one particle explains it."""
        if not np.all(np.isfinite(loglik)):
            loglik = np.nan_to_num(loglik, nan=-1e3, neginf=-1e3, posinf=0.0)
        if lost:
            self._lost += 1
            self.stats["lost_measurements"] += 1
            if self._lost >= self.cfg.lost_after:
                self._pending_reseed = True  # re-seed around the next fix that starts a filter
            return False
        self._lost = 0
        self.logw = self.logw + loglik
        self._normalise()
        return True

    def _uniform(self) -> None:
        n = self.cfg.n
        self.logw = np.full(n, -math.log(n))
        self.w = np.full(n, 1.0 / n)  # the normalised weights, kept beside logw (asked for at every output)

    def _normalise(self) -> None:
        m = self.logw.max()
        if not math.isfinite(m):
            self._uniform()
            return
        w = np.exp(self.logw - m)
        total = float(w.sum())
        self.logw -= m + math.log(total)
        self.w = w / total

    def _maybe_resample(self) -> None:
        """Systematic resampling below ``ess_threshold``, then roughening. With only GNSS placing
        the cloud, a position and its particle's GNSS error are seen only as their sum: moving
        one by ``roughen_gnss`` and the other back keeps what the fixes see and the cloud's
        spread along what they cannot, which resampling alone collapsed (a cloud claiming 0.2 m
        while 10 m off, its GNSS errors holding the offset)."""
        w = self.w
        ess = 1.0 / float(w @ w)
        n = self.cfg.n
        if ess >= self.cfg.ess_threshold * n:
            return
        idx = self._systematic()
        c = self.cfg
        self.p = self._resampled_positions(idx, ess)
        self.b = self.b[idx] + self.rng.normal(0, c.roughen_bias, n)
        self.s = self.s[idx] + self.rng.normal(0, c.roughen_scale, n)
        self.g = self.g[idx]
        if c.roughen_gnss > 0 and self._gnss_alone():
            d = self.rng.normal(0, c.roughen_gnss, (n, 2))
            self.p += d
            self.g -= d
        self._p_step = self._p_step[idx]
        self._uniform()
        self.stats["resamples"] += 1

    def _systematic(self) -> np.ndarray:
        """Systematic resampling: the indices of n particles drawn by weight."""
        n = self.cfg.n
        cum = np.cumsum(self.w)
        cum[-1] = 1.0
        return np.searchsorted(cum, (self.rng.random() + np.arange(n)) / n)

    def _resampled_positions(self, idx: np.ndarray, ess: float) -> np.ndarray:
        """The resampled particles' positions, roughened by ``roughen``. After an update that
        left fewer than ``regularise_ess`` of the particles effective, the few survivors'
        copies are spread over the weighted cloud's own covariance instead (the regularised
        particle filter, Musso et al. 2001: Silverman's bandwidth, shrunk towards the mean as
        Liu and West's so the cloud's mean and covariance stay what they were): the copies of
        a handful of particles, pressed further by the next measurements, claimed 0.3 m while
        6 m off (development seamless world 36, after a start in multipath)."""
        c, n = self.cfg, self.cfg.n
        if ess >= c.regularise_ess * n:
            return self.p[idx] + self.rng.normal(0, c.roughen, (n, 2))
        h2 = (4.0 / (n * 4.0)) ** (2.0 / 6.0)  # Silverman's (4 / (N (d + 2)))^(2 / (d + 4)), d = 2
        mean, cov = self._moments()
        a = math.sqrt(1.0 - h2)
        kern = np.linalg.cholesky(h2 * cov + np.eye(2) * (c.roughen**2 + 1e-12))
        return a * self.p[idx] + (1.0 - a) * mean + self.rng.standard_normal((n, 2)) @ kern.T

    def _gnss_alone(self) -> bool:
        """Whether only the fixes place the cloud now: outdoors, no range set used lately (one
        from the street bounds the distance to an anchor, and the cloud's shape keeps that)."""
        e, n = self._mean()
        return not self.guard.indoors(e, n, self.t) and self.t - self._ranges_at >= self.guard.model.uwb_recent

    # ------------------------------------------------------------------------ output
    def _moments(self) -> tuple[np.ndarray, np.ndarray]:
        """The cloud's weighted mean and covariance of position. E[ppᵀ] − mmᵀ: a third of the
        cost of centring first (this runs at every output); in float64 the cancellation error is
        ~1e-16·|p|², far below any real spread."""
        m = self.w @ self.p
        return m, (self.p.T * self.w) @ self.p - np.outer(m, m)

    def _mean(self) -> tuple[float, float]:
        m = self.w @ self.p
        return float(m[0]), float(m[1])

    def calibration(self) -> tuple[float, float]:
        return float(self.w @ self.s), float(self.w @ self.b)

    def estimate(self, t: float) -> Estimate | None:
        if not self.initialised:
            return None
        key = (id(self.p), float(self.p[0, 0]), float(self.logw[0]), float(self.logw[-1]), self._pending_reseed)
        if self._cached is not None and self._cached[0] == key:
            return replace(self._cached[1], t=t)
        est = self._estimate(t)
        self._cached = (key, est)
        return est

    def _estimate(self, t: float) -> Estimate:
        m, cov = self._moments()
        psi = self.psi - float(self.w @ self.b) if math.isfinite(self.psi) else float("nan")
        status = "reseeding" if self._pending_reseed else "ok"
        e, n = self.admissible(float(m[0]), float(m[1]))
        return Estimate(t, self.name, e, n, self.floored(t, cov),
                        psi, status)



"""PDR-driven error-state Kalman filter with the building constraint (the paper's ESKF, improved).

As in the paper, PDR increments are the motion input, GNSS and UWB correct the position, and
the filter starts at the first accepted absolute fix. A pedestrian's velocity and attitude are
not observable from step increments, so the error state is planar and names what *is*
observable; the optional states are what the paper lacks:

=====  ==========================================================================
index  error state
=====  ==========================================================================
0, 1   δe, δn — position (m)
2      δb — heading bias (rad): body misalignment + AHRS drift + magnetic excursions
3      δs — step-length scale (1 = the configured K is right for this walk)
4, 5   δg_e, δg_n — GNSS time-correlated error (first-order Gauss–Markov)
=====  ==========================================================================

UWB ranges are fused tightly with asymmetric robust weights (NLOS only makes ranges longer).
GNSS fixes are gated by the map (reject / project), by χ² on an innovation that includes the
correlated error, and by continuity with the last accepted fix against the PDR displacement
since then (what catches multipath jumps that a χ² gate alone lets through), and their noise
grows with façade exposure and indoors, where the receiver cannot be trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import erfcx

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Decision, Estimate, Gating, Motion, UwbPosition, UwbRanges
from fieldnav.core.orientation import wrap
from fieldnav.estimators.base import EnuFix, FusedEstimator, SharedConfig
from fieldnav.estimators.gnss_policy import GnssModel, Relocator, Start
from fieldnav.sensing.uwb import (
    lasting,
    match_anchors,
    nlos_temper,
    wall_range_update,
)

E, N, B, S, GE, GN = range(6)


@dataclass
class EskfConfig:
    """ESKF tuning. Where each default comes from (a datasheet, a physical argument, or tuning
    on the old simulator) is listed in docs/RESULTS.md, "Estimator constants"."""

    heading_bias: bool = True
    step_scale: bool = True
    gnss_bias: bool = True
    tight_uwb: bool = True  # ranges (True) or the trilateration node's positions (False)
    # Motion model
    step_length_sd: float = 0.05  # fraction of each step
    position_rw: float = 0.02  # m²/s, missed steps and shuffles
    # GNSS (the shared physical model) and this filter's gates
    gnss: GnssModel = field(default_factory=lambda: GnssModel(jump_sv_step=3))  # see GnssModel.jump_sv_step
    gnss_gate: float = 9.2  # χ²(2) 99 %: beyond it a fix's noise is inflated ...
    gnss_soft: float = 4.0  # ... and beyond gnss_gate × gnss_soft it is rejected
    project_doubt: bool = True  # see gnss(): a fix projected across a wall from the state pulls by 1/depth
    # m of blocked walking after which the jump detector lets go; also the most one push after a
    # fix or range set grows the position sigma by
    trap_distance: float = 3.0
    # UWB
    uwb_gate: float = 4.0  # m: farther than this from the prediction a range is an outlier
    uwb_iterations: int = 2
    # Range noise learned per anchor (RangeNoise). Off here: on worlds 0-4 it halved this
    # filter's indoor NEES but a state the wall rule held outside the building, its ranges
    # widened, diverged in two of five seamless walks (17-25 m); the FGO and PF gain from it.
    uwb_learn: bool = False  # learned range noise applied to the updates (it always sets the covariance floor)
    # Map
    use_map: bool = True  # the building map: constraint, façade exposure, indoor detection
    gnss_bias_bound: float = 5.0  # sigmas of its steady state the GNSS error state may reach (see _bound)
    scale_bounds: tuple[float, float] = (0.7, 1.4)  # step scales a mis-set K or an odd gait can make
    bias_bound: float = math.radians(30.0)  # rad: the most a chest IMU is misaligned, plus drift


class Eskf(FusedEstimator):
    """Planar PDR-driven ESKF; see the module docstring for its state."""

    def __init__(
        self,
        anchor_ids: list[str] | None = None,
        anchors: np.ndarray | None = None,
        map_constraint: MapConstraint | None = None,
        config: EskfConfig | None = None,
        name: str = "eskf",
        walls: np.ndarray | None = None,
        shared: SharedConfig | None = None,
    ) -> None:
        self.cfg = c = config or EskfConfig()
        super().__init__(name, anchor_ids, anchors, map_constraint, walls, c.use_map, c.gnss, shared)
        self._blocked = 0.0  # metres of motion the map has pushed back since the state last moved freely
        self._prev: tuple[float, float] | None = None  # the mean after the last map check (None: no wall rule)
        self.relocator = Relocator(c.gnss, self.guard, len(self.anchors) > 0, self.ucfg)
        self.x = np.zeros(6)
        self.x[S] = 1.0
        self.P = np.eye(6)
        self._F = np.eye(6)  # motion Jacobian, reused (its constant part is the identity)
        self.t = -math.inf
        self.psi = float("nan")
        self._last_uwb = -math.inf  # the last range set or UWB position that corrected the state
        self.stats = {"gnss_accepted": 0, "gnss_rejected": 0, "gnss_projected": 0, "uwb_updates": 0,
                      "uwb_outliers": 0, "state_projections": 0, "reacquired": 0}

    # ------------------------------------------------------------------------ prediction
    def _advance(self, t: float) -> None:
        """Propagate the time-driven states (bias and scale random walks, GNSS Gauss–Markov)."""
        if not self.initialised:
            self.t = t
            return
        dt = t - self.t
        if dt <= 0:
            return
        c, P = self.cfg, self.P
        # Element by element: numpy's per-call overhead on a 6×6 is most of the cost here, and
        # this runs before every step, fix and range set of every walk.
        P[E, E] += c.position_rw * dt
        P[N, N] += c.position_rw * dt
        if c.heading_bias:
            P[B, B] += self.shared.heading_rw**2 * dt / 60.0
        if c.step_scale:
            P[S, S] += self.shared.scale_rw**2 * dt / 60.0
        if c.gnss_bias:
            # Correlated GNSS error: slow (minutes) in the open; near a façade multipath adds a
            # larger, faster-decorrelating part, so the state's sigma and time constant follow
            # the façade exposure the map gives at the current position.
            sd, tau = self.guard.correlated(self.x[E], self.x[N])
            phi = math.exp(-dt / tau)
            self.x[GE:] *= phi
            P[GE:, :] *= phi
            P[:, GE:] *= phi
            q = sd * sd * (1 - phi * phi)
            P[GE, GE] += q
            P[GN, GN] += q
        self.t = t

    def motion(self, m: Motion) -> list[Gating]:
        if not math.isfinite(m.psi) or not math.isfinite(m.length) or m.length < 0:
            return [Gating(m.t, self.name, "pdr", Decision.REJECTED, "non-finite step")]
        self.guard.walked(m)
        self.relocator.motion(m)
        self._advance(m.t)
        if not self.initialised:
            self.starter.motion(m)
            return []
        c = self.cfg
        base = m.length * m.fraction
        psi = m.psi - self.x[B]
        sp, cp = math.sin(psi), math.cos(psi)
        d = base * self.x[S]
        self.x[E] += d * sp
        self.x[N] += d * cp
        self.psi = psi
        F = self._F  # the identity but for rows E, N (columns B, S)
        F[E, B], F[N, B] = -d * cp, d * sp
        F[E, S], F[N, S] = base * sp, base * cp
        P = F @ self.P @ F.T
        # Along- and cross-track step noise, rotated into ENU.
        sa2, sc2 = (c.step_length_sd * d) ** 2, (self.shared.step_heading_sd * d) ** 2
        P[E, E] += sa2 * sp * sp + sc2 * cp * cp
        P[N, N] += sa2 * cp * cp + sc2 * sp * sp
        cross = (sa2 - sc2) * sp * cp
        P[E, N] += cross
        P[N, E] += cross
        self.P = P
        out = self._apply_map(m.t, walked=True)
        if not out:
            self._blocked = 0.0
        return out

    # ------------------------------------------------------------------------ GNSS
    def gnss(self, fix: EnuFix) -> list[Gating]:
        """A fix: start or re-acquire, project it out of forbidden buildings (the map), then
        predict, gate and update as a textbook Kalman step, then the map constraint."""
        t = fix.t
        if not (math.isfinite(fix.e) and math.isfinite(fix.n)):
            return [Gating(t, self.name, "gnss", Decision.REJECTED, "non-finite fix")]
        self.guard.saw(fix.raw, t, fix.e, fix.n, (self.x[E], self.x[N]) if self.initialised else None)
        self._advance(t)
        if self.initialised:
            self._consensus_calibration()
        start = self.relocator.offer(t, fix.e, fix.n, self.integrity_here)
        if start is not None:
            return self._relocate(start)
        if not self.initialised:
            start, why = self.starter.gnss(t, fix.e, fix.n)
            if start is None:
                return [Gating(t, self.name, "gnss", Decision.REJECTED, why)]
            return self._start(start) + self.catch_up(t)
        out, e, n, scale, usable = self.map_fix(t, fix.e, fix.n)
        if not usable:
            return out
        self.stats["gnss_projected"] += len(out)
        self._advance(t)
        indoors = self.guard.indoors(self.x[E], self.x[N], t)
        z, H, R = self._gnss_model(fix, e, n, scale, indoors)
        y, S_ = z - H @ self.x, H @ self.P @ H.T + R  # innovation and its covariance (filterpy's y, S)
        nis = float(y @ np.linalg.solve(S_, y))
        reason = self._gnss_gate(fix, y, nis, scale, indoors)
        if reason:
            self.stats["gnss_rejected"] += 1
            return out + [Gating(t, self.name, "gnss", Decision.REJECTED, reason, nis)]
        if not indoors:  # the fixes a lost state refuses would teach it that every fix is wild
            self.fix_noise.learn(fix.raw.h_acc, y, 0.5 * float(S_[0, 0] + S_[1, 1]) - float(R[0, 0]))
        self._gnss_update(y, H, R, nis, self._projection_doubt(bool(out), e, n, scale))
        self.stats["gnss_accepted"] += 1
        if not out or out[-1].decision is not Decision.ACCEPTED:
            out.append(Gating(t, self.name, "gnss", Decision.ACCEPTED, "", nis))
        return out + self._apply_map(t)

    def _gnss_model(self, fix: EnuFix, e: float, n: float, scale: float,
                    indoors: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The measurement z, its model H (position plus the correlated GNSS error) and noise R.
        Indoors (by the map) GNSS is wild; but a receiver that sees many satellites is not
        indoors, whatever the state believes."""
        c = self.cfg
        sigma = self.fix_noise.sigma(fix.raw.h_acc) * scale if not indoors else c.gnss.indoor_sigma
        if self.map is None and fix.t - self._last_uwb < c.gnss.uwb_recent:
            sigma = max(sigma, c.gnss.indoor_sigma)  # no map: UWB in range is the best indoor hint
        H = np.zeros((2, 6))
        H[0, E] = H[1, N] = 1.0
        if c.gnss_bias:
            H[0, GE] = H[1, GN] = 1.0
        return np.array([e, n]), H, np.eye(2) * sigma**2

    def _gnss_gate(self, fix: EnuFix, y: np.ndarray, nis: float, scale: float, indoors: bool) -> str:
        """Why the fix is refused ("" to take it): a multipath jump, better fixes after one
        (the state followed it: re-acquire), or beyond the hard χ² gate."""
        c, t = self.cfg, fix.t
        held = indoors or self.ranges_hold(t, self.x[E], self.x[N])
        reason = self.guard.jump(t, y, self.x[E], self.x[N], scale)
        if not reason and self.guard.take_recovered():
            reason = self.relocator.restart(t, fix.e, fix.n, held, (float(self.x[E]), float(self.x[N])),
                                            self.fix_noise.sigma(fix.raw.h_acc) ** 2)
        if not reason and nis > c.gnss_gate * c.gnss_soft:
            reason = f"χ² gate (NIS {nis:.1f})"
        if reason:
            reason += self.relocator.rejected(t, fix.e, fix.n, held)
        return reason

    def _projection_doubt(self, projected: bool, e: float, n: float, scale: float) -> float:
        """A fix the map projected out of a building onto the far side of a wall from the state
        is doubtful by its depth there (metres): from deep inside, its nearest façade may be the
        far one, and the walker is as likely to be on the near side."""
        c = self.cfg
        if projected and self.map is not None and c.project_doubt and self.map.crosses_wall(self.x[E], self.x[N], e, n):
            return scale / self.map.project_sigma_scale
        return 1.0

    def _gnss_update(self, y: np.ndarray, H: np.ndarray, R: np.ndarray, nis: float, doubt: float) -> None:
        """The Kalman update. Between the soft and the hard gate the fix counts with its whole
        innovation covariance inflated: the gain shrinks by the same factor, so the pull is
        bounded (it falls off as 1/|y|) even when the state is vaguer than the fix; inflating
        only the fix's noise leaves a vague state's gain near one, so a single doubtful fix
        would move it all the way."""
        infl = max(1.0, nis / self.cfg.gnss_gate, doubt)
        if infl > 1.0:
            R = infl * R + (infl - 1.0) * (H @ self.P @ H.T)
        self._update(y, H, R)
        if infl == 1.0:
            self.relocator.agreed()

    def _start(self, st: Start) -> list[Gating]:
        self._init(st.t, st.e, st.n, st.sd)
        if self.cfg.heading_bias:
            self.x[B] = st.bias
        if self.cfg.step_scale:
            self.x[S] = st.scale
        self._start_gnss_error(st)
        return [Gating(st.t, self.name, st.source, Decision.ACCEPTED, st.note)] + self._apply_map(st.t)

    def _relocate(self, st: Start) -> list[Gating]:
        """Re-acquire a lost state at a new start: the position is replaced (and forgets its
        correlations), heading bias and step scale are kept, at no better than their prior's
        sigma (:meth:`_doubt_calibration`), unless the start found them over minutes of fixes
        (the walked track's consensus); the GNSS error starts afresh. The operator's known
        start (``begin``) keeps them as they are: the state was moved, not found lost."""
        d = math.hypot(st.e - self.x[E], st.n - self.x[N])
        self._prev = None  # where it was is no guide to which side of a wall it is
        self.guard.reset_jump()
        self.stats["reacquired"] += 1
        self.x[E], self.x[N] = st.e, st.n
        self.P[:2, :] = 0.0
        self.P[:, :2] = 0.0
        self.P[E, E] = self.P[N, N] = st.sd**2
        if st.calibrated:  # minutes of fixes found them: what the state held led it off
            self._recalibrate(st)
        elif st.source != "start":
            self._doubt_calibration()
        if self.cfg.gnss_bias:
            self.x[GE:] = 0.0
            self.P[GE:, :] = 0.0
            self.P[:, GE:] = 0.0
            self.P[GE, GE] = self.P[GN, GN] = self.cfg.gnss.bias_sd**2
            self._start_gnss_error(st)
        g = Gating(st.t, self.name, "gnss", Decision.ACCEPTED, f"re-acquired, moved {d:.1f} m: {st.note}")
        return [g] + self._apply_map(st.t)

    def _start_gnss_error(self, st: Start) -> None:
        """A start from a window of fixes is off by their correlated error, and the fixes after
        it carry nearly the same error: the GNSS error state starts at its steady state where
        the start is, correlated with the position by −``st.gnss_cov`` (the error state then
        holds the start's error with the opposite sign; kept within 0.9 of the bound a
        covariance matrix allows). Started independent of it, with the open sky's sigma, a state
        took the fix after a start in façade multipath for news and moved onto it, claiming the
        fix's sigma while 30 m off (measured: docs/RESULTS.md, session 24)."""
        if not (self.cfg.gnss_bias and st.gnss_cov > 0.0):
            return
        sd, _ = self.guard.correlated(st.e, st.n)
        cov = -min(st.gnss_cov, 0.9 * st.sd * sd)
        self.P[GE, GE] = self.P[GN, GN] = sd * sd
        self.P[E, GE] = self.P[GE, E] = self.P[N, GN] = self.P[GN, N] = cov

    def _consensus_calibration(self) -> None:
        """The walked track's consensus found the heading bias and step scale over its window:
        a measurement of both (see :meth:`TrackConsensus.calibration`). Fixes tell the position
        from the bias and scale only through the walked path, and near façades the correlated
        GNSS error absorbs much of what they show; the fit over minutes of fixes does not."""
        cons = self.guard.consensus
        cal = cons.calibration()
        if cal is None:
            return
        theta, scale, sd = cal
        c = self.cfg
        rows = [i for i, on in ((B, c.heading_bias), (S, c.step_scale)) if on]
        if not rows:
            return
        H = np.zeros((len(rows), 6))
        z = []
        for k, i in enumerate(rows):
            H[k, i] = 1.0
            z.append(wrap(theta - self.x[B]) if i == B else scale - self.x[S])
        self._update(np.array(z), H, np.eye(len(rows)) * (sd * sd * cons.fits_per_window))

    def _doubt_calibration(self) -> None:
        """A lost state's heading bias and step scale are kept (a short window of fixes does
        not find them) but at no better than their prior's sigma: while the state was off, the
        offset the fixes showed went partly into them — a state 8 m off after a start in
        multipath turned its bias 9° the wrong way, then took 90 s of clean fixes to unlearn it.
        Uncorrelated from the rest, so the fixes after the re-acquisition teach them afresh."""
        sh = self.shared
        for i, on, sd in ((B, self.cfg.heading_bias, sh.init_heading_sd), (S, self.cfg.step_scale, sh.init_scale_sd)):
            if on and self.P[i, i] < sd * sd:
                self.P[i, :] = 0.0
                self.P[:, i] = 0.0
                self.P[i, i] = sd * sd

    def _recalibrate(self, st: Start) -> None:
        sh = self.shared
        for i, on, v, sd in ((B, self.cfg.heading_bias, st.bias, sh.init_heading_sd),
                             (S, self.cfg.step_scale, st.scale, sh.init_scale_sd)):
            if on:
                self.x[i] = v
                self.P[i, :] = 0.0
                self.P[:, i] = 0.0
                self.P[i, i] = sd * sd

    # ------------------------------------------------------------------------ UWB
    def uwb_ranges(self, msg: UwbRanges) -> list[Gating]:
        if not self.cfg.tight_uwb:
            return []
        r, a, ids = match_anchors(msg, self.anchor_index, self.anchors)
        if len(r) == 0:
            return []
        self._advance(msg.t)
        if not self.initialised:
            st = self.starter.uwb(msg.t, r, a)
            if st is None:
                self.hold_uwb(msg)
                return []
            self._last_uwb = msg.t
            return self._start(st)
        c, uc = self.cfg, self.ucfg
        dt = self.range_gap(msg.t)
        e, n = float(self.x[E]), float(self.x[N])
        walls = self.set_walls(msg, r, a, e, n)
        clear, lasts = math.sqrt(self.shared.uwb_temper), math.sqrt(nlos_temper(dt, uc, self.shared.uwb_temper))
        temper = np.array([lasts if long else clear for long in lasting(e, n, self.psi, a, walls)])
        gate = c.uwb_gate * (1.0 + walls)
        idx = [self.anchor_index[i] for i in ids]
        wall_sigma = uc.sigma * (1.0 + self.shared.uwb_wall_factor * walls)
        infl = self.range_inflation(msg, idx, r, a, wall_sigma, (e, n))
        sig = wall_sigma * infl / temper
        outside = self.outside(e, n)
        upd = wall_range_update(self.x, self.P, r, a, sig, uc.sigma * infl / temper, self.shared.uwb_wall_bias * walls,
                                uc, gate, c.uwb_iterations, outside)
        if upd is None:
            self.stats["uwb_outliers"] += len(r)
            return [Gating(msg.t, self.name, "uwb", Decision.REJECTED, "every range is an outlier")]
        self.x, self.P = upd.x, upd.P
        if not outside:  # ranges from the street, used one-sided, do not hold the state
            self.relocator.agreed()
        self.stats["uwb_updates"] += 1
        n_used = int(np.count_nonzero(upd.used))
        n_out = len(r) - n_used
        self.stats["uwb_outliers"] += n_out
        self._last_uwb = msg.t
        reason = f"{n_used} ranges, mean weight {float(upd.weights @ upd.used) / n_used:.2f}" + (
            f", {n_out} outliers" if n_out else "")
        out = [Gating(msg.t, self.name, "uwb", Decision.ACCEPTED, reason, upd.nis)]
        out.extend(self._apply_map(msg.t))
        return out

    def uwb_position(self, pos: UwbPosition) -> list[Gating]:
        if self.cfg.tight_uwb or pos.source == "pans":
            return []
        self._advance(pos.t)
        sigma = max(pos.sigma if math.isfinite(pos.sigma) else 0.3, 0.15)
        if not self.initialised:
            self._init(pos.t, pos.e, pos.n, max(sigma, 0.3))
            self._last_uwb = pos.t
            return [Gating(pos.t, self.name, "uwb", Decision.ACCEPTED, "initialised from UWB position")]
        H = np.zeros((2, 6))
        H[0, E] = H[1, N] = 1.0
        nu = np.array([pos.e - self.x[E], pos.n - self.x[N]])
        S_ = self.P[:2, :2] + np.eye(2) * sigma**2
        nis = float(nu @ np.linalg.solve(S_, nu))
        scale = 1.0 if nis < 9.0 else nis / 9.0  # Huber-like inflation instead of a hard gate
        if nis > 100.0:
            return [Gating(pos.t, self.name, "uwb", Decision.REJECTED, f"χ² gate (NIS {nis:.1f})", nis)]
        self._update(nu, H, np.eye(2) * sigma**2 * scale)
        self._last_uwb = pos.t
        return [Gating(pos.t, self.name, "uwb", Decision.ACCEPTED, "", nis)] + self._apply_map(pos.t)

    # ------------------------------------------------------------------------ common
    def _init(self, t: float, e: float, n: float, sd: float) -> None:
        c = self.cfg
        self.x[:] = 0.0
        self.x[E], self.x[N], self.x[S] = e, n, 1.0
        self.P = np.diag([sd**2, sd**2, self.shared.init_heading_sd**2 if c.heading_bias else 0.0,
                          self.shared.init_scale_sd**2 if c.step_scale else 0.0,
                          c.gnss.bias_sd**2 if c.gnss_bias else 0.0, c.gnss.bias_sd**2 if c.gnss_bias else 0.0])
        self.t = t
        self.initialised = True
        self._prev = None

    def _update(self, nu: np.ndarray, H: np.ndarray, R: np.ndarray) -> None:
        """Joseph-form Kalman update (keeps P symmetric positive definite)."""
        PHt = self.P @ H.T
        S_ = H @ PHt + R
        K = np.linalg.solve(S_, PHt.T).T
        self.x = self.x + K @ nu
        IKH = np.eye(6) - K @ H
        self.P = IKH @ self.P @ IKH.T + K @ R @ K.T
        self._bound()

    def _bound(self) -> None:
        """Keep the states within what they can physically be. The position and the GNSS error
        state are told apart only by the walked path, and when the state is lost the filter can
        explain fixes tens of metres away by a GNSS error far beyond anything its own model
        allows (its steady-state sigma is a few metres), and then claim a small sigma in the
        wrong place. The error state is clamped at ``gnss_bias_bound`` sigmas: what it held
        beyond that shows again in the innovations, where the gates and the re-acquisition see
        it. (Moving the excess into the position instead threw a state 15 m off at a façade on
        the demo world, where 8 m of multipath is real.) Step scale and heading bias are clamped
        to what a mis-set K or a misaligned plate can be."""
        c, x = self.cfg, self.x
        if c.gnss_bias:
            sd, _ = self.guard.correlated(x[E], x[N])
            lim = c.gnss_bias_bound * sd
            mag = math.hypot(x[GE], x[GN])
            if mag > lim:
                x[GE:] *= lim / mag
        if c.step_scale:
            x[S] = min(max(x[S], c.scale_bounds[0]), c.scale_bounds[1])
        if c.heading_bias:
            x[B] = min(max(x[B], -c.bias_bound), c.bias_bound)

    def _apply_map(self, t: float, walked: bool = False) -> list[Gating]:
        """Constrained Kalman filtering: a state inside a forbidden building takes the moments
        of its Gaussian outside every building (:meth:`MapConstraint.admissible_moments`, which
        slides it round corners), carried to heading bias, scale and GNSS error through their
        correlation with the position. When those moments still fall inside (a state deep in a
        building, or with mass on both sides of it) it is conditioned on being outside the
        Mahalanobis-nearest façade (:meth:`_truncate`); Euclidean projection is the last resort.
        ``walked``: the state got there by a step (not by a fix or range set); see the growth below.

        Moments, not an equality "on the façade": the map says only that the walker is outside,
        not where along the façade or how far from it; a pseudo-measurement pinned to the façade
        line claims far more, collapses the covariance and makes every later fix look like an
        outlier. The position sigma grows at every push, not only once the state is trapped:
        each push is evidence that the state, not the map, is wrong."""
        if self.map is None:
            return []
        e0, n0 = float(self.x[E]), float(self.x[N])
        prev, self._prev = self._prev, None
        # Into a forbidden building: the moments of what lies outside every building. Through a
        # wall into admissible space (the allowed building's outline, an interior wall): of what
        # is reachable from the last mean without a wall in the way. (Reachability is not used
        # for buildings: from a mean just beside a corner it blocks the way round it.)
        inside = self.map.is_forbidden(e0, n0)
        through = not inside and self.walled(prev, e0, n0, t)
        if not through and not inside:
            self._prev = (e0, n0)
            return []
        self._into_admissible(t, prev if through else None)
        self._prev = (float(self.x[E]), float(self.x[N]))
        d = math.hypot(self.x[E] - e0, self.x[N] - n0)
        if d < 1e-9:
            return []  # through a wall, and the evidence that it went through leaves no doubt
        self._pushed(d, walked)
        why = "back from a wall it went through" if through else "out of a forbidden building"
        return [Gating(t, self.name, "state", Decision.PROJECTED, f"state moved {d:.2f} m {why}",
                       extra={"distance": d})]

    def _into_admissible(self, t: float, prev: tuple[float, float] | None) -> None:
        """The state moved where the map allows: the moments of its Gaussian there (reachable
        from ``prev`` without a wall, when it went through one), else truncated at the nearest
        façade, else projected."""
        mom = self.map.admissible_moments(self.x[:2], self.P[:2, :2], prev)
        if mom is not None and not self.map.is_forbidden(*mom[0]) and not (
                prev is not None and self.map.crosses_wall(prev[0], prev[1], *mom[0])):
            self._condition_position(*mom)
        for _ in range(3):
            if not self.map.is_forbidden(self.x[E], self.x[N]):
                break
            con = self.map.constraint_for(self.x[E], self.x[N], self.P[:2, :2])
            if con is None:
                break
            self._truncate(*con)
        if self.map.is_forbidden(self.x[E], self.x[N]):
            e, n, _ = self.map.project_state(t, float(self.x[E]), float(self.x[N]), self.name)
            self.x[E], self.x[N] = e, n

    def _pushed(self, d: float, walked: bool) -> None:
        """A walker does not keep walking into a wall: when the map keeps pushing the state back,
        the state (not the map) is wrong, so its position uncertainty grows by what was blocked.
        After a fix or a range set the push is the truncation of that update's own Gaussian:
        its length says how far the update pulled, not how wrong the state was, so one such
        push adds at most the trap distance. Grown by all of it, a state that one fix pulled
        deep into a building gets the sigma to land on the building's far side at the next."""
        g = d if walked else min(d, self.cfg.trap_distance)
        self.P[E, E] += g * g
        self.P[N, N] += g * g
        self._blocked += d
        if self._blocked > self.cfg.trap_distance:
            self.guard.reset_jump()
            self._blocked = 0.0
        self.stats["state_projections"] += 1

    def _condition_position(self, m: np.ndarray, C: np.ndarray) -> None:
        """Give the position the moments (m, C) and carry the change to every correlated state
        through their linear regression on the position (the other states' conditional
        distribution given the position is kept)."""
        Ppp = self.P[:2, :2]
        A = np.linalg.solve(Ppp, self.P[:2, :]).T  # (6, 2): regression of the state on the position
        self.x = self.x + A @ (m - self.x[:2])
        self.P = self.P + A @ (C - Ppp) @ A.T
        self.P = 0.5 * (self.P + self.P.T)

    def _truncate(self, a: np.ndarray, b: float) -> None:
        """Condition the state on the half-plane a·p ≥ b by truncating its Gaussian along a
        (density truncation, Simon & Simon): the mean moves to the truncated mean and the
        variance along a shrinks to the truncated variance, carried to every correlated state.
        An equality "the walker is on the façade ± 5 cm" claimed far more than the map knows."""
        h = np.zeros(6)
        h[:2] = a
        Ph = self.P @ h
        var = float(h @ Ph)
        if var <= 1e-12:
            return
        sd = math.sqrt(var)
        mu = float(a @ self.x[:2])
        alpha = (b - mu) / sd
        lam = math.sqrt(2.0 / math.pi) / float(erfcx(alpha / math.sqrt(2.0)))  # φ(α)/(1−Φ(α)), stable
        var_new = var * min(max(1.0 + alpha * lam - lam * lam, 1e-6), 1.0)
        self.x = self.x + Ph * (sd * lam / var)
        self.P = self.P - np.outer(Ph, Ph) * ((var - var_new) / (var * var))

    def calibration(self) -> tuple[float, float]:
        return float(self.x[S]), float(self.x[B])

    def estimate(self, t: float) -> Estimate | None:
        if not self.initialised:
            return None
        P = self.P
        return Estimate(t, self.name, float(self.x[E]), float(self.x[N]), self.floored(t, P[:2, :2]),
                        float(self.psi), "ok")


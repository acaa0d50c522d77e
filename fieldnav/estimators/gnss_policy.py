"""What every back-end knows about GNSS and UWB starts, in one place.

* :class:`GnssModel` — the error model the back-ends assume (a slow correlated error in the
  open, faster and larger multipath at façades, wild indoors; each constant's origin is listed
  in docs/RESULTS.md, "Estimator constants").
* :class:`FixNoise` — each fix's sigma from the receiver's own hAcc, at a ratio learned from
  the innovations (receivers are optimistic, and more so in multipath).
* :class:`GnssGuard` — per-estimator bookkeeping: façade exposure from the map, whether the
  walker is indoors, and the multipath-jump detector.
* :class:`Starter` — where a back-end starts: from GNSS fixes aligned with the walked PDR track
  (long enough to average multipath), or from UWB ranges that agree, inside the UWB building.
* :class:`Relocator` — when a back-end's state is lost, where it starts again (a new Starter).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import GnssFix, Motion
from fieldnav.sensing.uwb import UwbConfig, predict_ranges, solve_position


@dataclass
class GnssModel:
    white_sigma: float = 0.6  # m, white part of the fix noise
    bias_sd: float = 1.5  # m, correlated part in the open (Gauss–Markov steady-state sigma)
    bias_tau: float = 120.0  # s
    facade_sigma: float = 5.0  # m of multipath at full façade exposure
    facade_tau: float = 20.0  # s: multipath decorrelates as the walker moves along a façade
    facade_near: float = 3.0  # m: full exposure this close to a building
    facade_far: float = 12.0  # m: no exposure this far away
    indoor_sigma: float = 15.0  # m: a fix while inside the allowed building
    sky_num_sv: int = 10  # a fix with this many satellites means the sky is in view ...
    sky_recent: float = 3.0  # ... for this long (s): not indoors
    continuity_tol: float = 2.0  # m: floor of the jump detector's tolerance
    jump_timeout: float = 15.0  # s: a "jump" that lasts longer is the new truth ...
    # ... unless the receiver itself says which side of the jump to believe: satellites blocked
    # or reflected drop out of its solution, so a jump to this many fewer satellites is held for
    # up to jump_hold s, and one to this many more (at no worse hAcc) means the state followed
    # multipath and is re-acquired from the coming fixes. 0: off — on in the FGO and the ESKF,
    # where it paid on the development worlds (docs/RESULTS.md, "Estimator constants").
    jump_sv_step: int = 0
    jump_hold: float = 60.0
    # Façade multipath learned (FacadeNoise): the map says how close a building is, not how
    # much its reflections hurt. facade_sigma is the ceiling; the learned share of its variance
    # starts at 1, held as strongly as facade_prior windows of facade_window s of fixes.
    facade_learn: bool = True
    facade_window: float = 30.0
    facade_prior: float = 3.0
    facade_min: float = 0.05
    # Start
    init_fixes: int = 5  # fixes needed to start from GNSS
    init_window: float = 1.0  # s of consistent fixes to start in the open ...
    init_window_facade: float = 20.0  # ... and at a façade, where multipath holds for tens of seconds
    init_spread: float = 6.0  # m: median residual of the fixes once the PDR track is fitted
    uwb_init_residual: float = 0.5  # m RMS: UWB ranges must agree this well to start from them
    # Re-acquisition (Relocator)
    reacquire_after: float = 25.0  # s of continuous GNSS rejection before the state is given up ...
    uwb_recent: float = 2.0  # ... unless UWB this recent holds it
    # Integrity monitor (Relocator.offer): a state this far from windows of fixes (χ² in 2 dof at
    # 0.999 on both sigmas, and at least integrity_min), two in a row for jump_timeout, is re-acquired.
    integrity_chi2: float = 13.8
    integrity_min: float = 3.0  # m
    # ... and a state further from a window than χ² in 2 dof at 0.99 allows reports at least the
    # variance that distance shows (Relocator.widening), for up to widen_hold s.
    widen_chi2: float = 9.21
    widen_hold: float = 40.0
    # The walked track's consensus (TrackConsensus): a fix this far from where the last
    # consensus_window s of agreeing fixes put the walked track (and consensus_k times their
    # median scatter about it) is multipath, whatever the state; 0 s: off.
    consensus_window: float = 120.0
    consensus_min: float = 6.0  # m
    consensus_k: float = 4.0
    consensus_scale: float = 3.0  # m: the fit's Cauchy scale
    consensus_calibrate: bool = True  # its heading bias and step scale a measurement for the state's
    consensus_drift: float = 0.05  # m per m walked since the last agreeing fix: the raw track's drift

    # Fix noise learned per hAcc level (FixNoise)
    hacc_prior_ratio: float = 2.0  # prior: a fix is off by twice the hAcc it claims ...
    hacc_prior_count: float = 20.0  # ... held as strongly as this many fixes
    hacc_memory: float = 600.0  # fixes: the learning forgets older ones (2 min at 5 Hz)

    def correlated(self, exposure: float, share: float = 1.0) -> tuple[float, float]:
        """Steady-state sigma (m) and time constant (s) of the correlated error at an exposure,
        with ``share`` of the façade part's variance (learned: :class:`FacadeNoise`)."""
        x = max(exposure, 0.0)
        return (math.hypot(self.bias_sd, x * self.facade_sigma * math.sqrt(share)),
                self.bias_tau + x * (self.facade_tau - self.bias_tau))

    def averaged_sd(self, exposure: float, span: float, share: float = 1.0) -> float:
        """Sigma (m, per axis) of the correlated error left in the mean of fixes over ``span``
        seconds: a Gauss–Markov error with time constant τ averages down only as
        σ²·(2τ/T)·(1 − (τ/T)(1 − e^(−T/τ))) — over 20 s at a façade (τ 20 s) it keeps 86 % of
        its sigma, so a start there must not claim much better. ``share``: of the façade part's
        variance, as learned (:class:`FacadeNoise`)."""
        out = 0.0
        for sd, r in self._parts(exposure, span, share):
            out += sd * sd * min((2.0 / r) * (1.0 - (1.0 - math.exp(-r)) / r), 1.0)
        return math.sqrt(out)

    def window_covariance(self, exposure: float, span: float, share: float = 1.0) -> float:
        """Per-axis covariance (m²) between the correlated error's mean over the last ``span``
        seconds and its value now: σ²·(τ/T)·(1 − e^(−T/τ)) per part — how much of a start's
        error from that window the fixes after it share (:attr:`Start.gnss_cov`)."""
        return sum(sd * sd * (1.0 - math.exp(-r)) / r for sd, r in self._parts(exposure, span, share))

    def _parts(self, exposure: float, span: float, share: float) -> tuple[tuple[float, float], ...]:
        """The correlated error's open-sky and façade parts: (sigma, span over time constant)."""
        x = max(exposure, 0.0)
        t = max(span, 1e-3)
        return ((self.bias_sd, t / self.bias_tau), (x * self.facade_sigma * math.sqrt(share), t / self.facade_tau))


def raw_step(m: Motion) -> tuple[float, float]:
    """The increment's displacement (east, north) on the raw PDR heading and K: the track that
    fits onto fixes (starts, façade learning, the walked track's consensus) is walked so."""
    d = m.length * m.fraction
    return d * math.sin(m.psi), d * math.cos(m.psi)


class FixNoise:
    """Sigma of a fix from the hAcc the receiver claims, learned online (covariance matching).

    hAcc is the receiver's own accuracy estimate from its residuals: it rises with multipath, but
    by less than the error does (reflections it cannot see in its residuals), and how much less
    depends on the receiver, the antenna and the street. So fixes are sorted by their hAcc into
    octave bins, and each bin learns the variance of its fixes' innovations beyond what the
    state's own uncertainty explains — the noise it actually has, not the noise it claims. A
    fix without hAcc (NMEA without GST) has a bin of its own. Learning starts from
    ``hacc_prior_ratio`` × hAcc, held as strongly as ``hacc_prior_count`` fixes.
    """

    EDGES = (0.35, 0.7, 1.4, 2.8, 5.6, 11.2)  # m of hAcc: octave bins

    def __init__(self, model: GnssModel) -> None:
        self.model = model
        mids = [0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0]
        prior = [max((model.hacc_prior_ratio * h) ** 2, model.white_sigma**2) for h in mids]
        self.var = prior + [max(model.white_sigma, 3.0) ** 2]  # the last bin: no hAcc
        self.count = [model.hacc_prior_count] * len(self.var)

    def _bin(self, h_acc: float) -> int:
        if not math.isfinite(h_acc) or h_acc <= 0:
            return len(self.var) - 1
        return int(np.searchsorted(self.EDGES, h_acc))

    def sigma(self, h_acc: float) -> float:
        """Per-axis sigma (m) of a fix claiming ``h_acc``."""
        return math.sqrt(max(self.var[self._bin(h_acc)], self.model.white_sigma**2))

    def learn(self, h_acc: float, nu: np.ndarray, state_var: float) -> None:
        """One innovation (fix minus predicted position, m) with the prediction's variance per
        axis: the bin's variance moves toward what is left of ν²/2 once that is taken out."""
        i = self._bin(h_acc)
        z = max(0.5 * float(nu @ nu) - state_var, 0.0)
        z = min(z, 100.0 * self.var[i])  # one wild fix moves a bin by at most a bounded amount
        self.count[i] = min(self.count[i] + 1.0, self.model.hacc_memory)
        self.var[i] += (z - self.var[i]) / self.count[i]


class GnssGuard:
    """Façade exposure, indoor test and multipath-jump detection for one estimator."""

    def __init__(self, model: GnssModel, map_constraint: MapConstraint | None) -> None:
        self.model = model
        self.map = map_constraint
        self.sky_seen = -math.inf  # last fix with many satellites (open sky)
        self._last_nu: tuple[float, np.ndarray] | None = None
        self._jump_base: tuple[float, np.ndarray] | None = None
        self._fix: GnssFix | None = None  # the fix at hand (its satellites and hAcc)
        self._level: tuple[float, float] | None = None  # satellites and hAcc of the fixes outside a jump (~10 s EMA)
        self._jump_level: tuple[float, float] | None = None  # ... at the jump's start
        self.recovered = False  # the last jump ended on better fixes: the state followed multipath
        self.facade = FacadeNoise(model)
        self.consensus = TrackConsensus(model)
        self.off_track = ""  # why the fix at hand is off the walked track's consensus ("" if not)
        # (t, metres the fixes moved, the state's e and n) at the open jump's last refusal that
        # the receiver's account cannot judge (FusedEstimator.jump_widening)
        self.jump_seen: tuple[float, float, float, float] | None = None

    def walked(self, m: Motion) -> None:
        """Every PDR increment, started or not (the façade learning and the track's consensus
        fit fixes onto the walk)."""
        self.facade.motion(m)
        self.consensus.motion(m)

    def correlated(self, e: float, n: float) -> tuple[float, float]:
        """The correlated error's sigma and time constant at (e, n), façade part as learned."""
        return self.model.correlated(self.exposure(e, n), self.facade.share)

    def saw(self, fix: GnssFix, t: float, e: float = math.nan, n: float = math.nan,
            at: tuple[float, float] | None = None) -> None:
        """Every fix (``e``, ``n``: in the local frame), before any decision on it; ``at``: the
        state's position, if it has one. Indoors by it, the walked track's consensus neither
        learns from the fix nor judges it (the indoor noise does)."""
        self.off_track = ""
        if math.isfinite(e) and math.isfinite(n):
            if at is None or not self.indoors(at[0], at[1], t):
                self.off_track = self.consensus.fix(t, e, n)
            self.facade.fix(t, e, n, self.exposure(e, n))
        if fix.num_sv >= self.model.sky_num_sv:
            self.sky_seen = t
        self._fix = fix
        if self._jump_base is None and fix.num_sv > 0 and math.isfinite(fix.h_acc):
            if self._level is None:
                self._level = (float(fix.num_sv), fix.h_acc)
            else:  # ~10 s at 5 Hz
                self._level = tuple(v + 0.02 * (x - v) for v, x in zip(self._level, (fix.num_sv, fix.h_acc)))

    def exposure(self, e: float, n: float) -> float:
        """Façade exposure 0..1 from the map: 1 inside a forbidden building, -1 inside the allowed
        one (indoors, where GNSS is wild), 0 without a map."""
        if self.map is None:
            return 0.0
        m = self.model
        inside = self.map.building_at(e, n)
        if inside:
            return float(inside)
        d = self.map.facade_distance(e, n)
        return min(max((m.facade_far - d) / (m.facade_far - m.facade_near), 0.0), 1.0)

    def indoors(self, e: float, n: float, t: float) -> bool:
        """Inside the allowed building by the map — unless the receiver sees the sky."""
        return self.exposure(e, n) < 0 and t - self.sky_seen >= self.model.sky_recent

    def reset_jump(self) -> None:
        """Forget the jump and the last innovation: the state moved by more than its walk (a
        re-acquisition, a push by the map), so the next fix's innovation is no step from it."""
        self._jump_base, self.recovered, self.jump_seen, self._last_nu = None, False, None, None

    def jump(self, t: float, nu: np.ndarray, e: float, n: float, scale: float = 1.0) -> str:
        """Multipath jumps: a sudden step in the innovation that the walked path does not explain.

        The innovation (fix minus prediction) already has the PDR motion taken out, so from one
        fix to the next it changes only by the slow correlated error. A sudden change opens a
        "jump" (fixes are refused while the innovation stays away from its level before the
        jump); it closes when the innovation comes back, or after ``jump_timeout``.
        Returns the reason to refuse the fix, or "".
        """
        m = self.model
        prev, self._last_nu = self._last_nu, (t, np.array(nu, dtype=float))
        if self.off_track:
            return self.off_track
        if prev is None:
            return ""
        dt = max(t - prev[0], 0.0)
        sd, tau = self.correlated(e, n)
        tol = m.continuity_tol + 3.0 * sd * math.sqrt(2.0 * min(dt / tau, 1.0)) + 0.3 * (scale - 1.0)
        if self._jump_base is not None:
            t0, base = self._jump_base
            off = float(np.hypot(*(nu - base)))
            quality = self._quality()
            if quality > 0:
                self._jump_base, self.recovered, self.jump_seen = None, True, None
                return ""
            if off < tol or t - t0 > (m.jump_hold if quality < 0 else m.jump_timeout):
                self._jump_base = self.jump_seen = None
                return ""
            self.jump_seen = (t, off, e, n) if quality == 0 else None
            return f"multipath jump: {off:.1f} m from the level before it" + (
                " (fewer satellites)" if quality < 0 else "")
        step = float(np.hypot(*(nu - prev[1])))
        if step > tol and dt < 2.0:
            self._jump_base, self._jump_level = (t, prev[1]), self._level
            self.jump_seen = (t, step, e, n) if self._quality() == 0 else None
            return f"multipath jump: innovation moved {step:.1f} m in {dt:.1f} s"
        return ""

    def _quality(self) -> int:
        """The fix at hand against the fixes before the jump, by the receiver's own account:
        +1 with ``jump_sv_step`` more satellites at no worse hAcc, −1 with that many fewer,
        else 0 (also without satellite counts, as from NMEA-only receivers)."""
        fix, level, step = self._fix, self._jump_level, self.model.jump_sv_step
        if fix is None or level is None or fix.num_sv <= 0 or step <= 0:
            return 0
        if fix.num_sv >= level[0] + step and not fix.h_acc > level[1]:
            return 1
        return -1 if fix.num_sv <= level[0] - step else 0

    def take_recovered(self) -> bool:
        """Whether a jump just ended on better fixes (then the state, not the fixes, is off)."""
        out, self.recovered = self.recovered, False
        return out


def retained(span: float, tau: float, count: int = 30) -> float:
    """Share of a Gauss–Markov error's variance (time constant ``tau``) left in ``count`` samples
    over ``span`` seconds once their mean and linear trend are fitted out — what a fit of the
    walked track onto the fixes (offset, rotation, scale: a straight walk's trend) leaves of it."""
    t = np.linspace(0.0, span, count)
    c = np.exp(-np.abs(t[:, None] - t[None, :]) / tau)
    x = np.stack([np.ones(count), t - t.mean()], axis=1)
    m = np.eye(count) - x @ np.linalg.solve(x.T @ x, x.T)
    return float(np.trace(m @ c @ m)) / count


class TrackConsensus:
    """Where the last minutes of fixes put the walk — the judge of a fix that needs no state.

    Façade multipath holds a fix ten or twenty metres off for a minute; a state that weighs
    each fix against its own prediction follows it (a correlated-error model explains a lasting
    offset) or, refusing, takes the episode for the truth once it lasts. The walked track knows
    better: over two minutes the PDR's own drift is a metre or two, so the raw track fitted
    onto the fixes that agreed with it (:func:`fit_track`: offset, rotation, scale; robust)
    says where the walker is now, and a fix far from that, by more than ``consensus_k`` times
    the agreeing fixes' median scatter about the fit and at least ``consensus_min`` — plus
    ``consensus_drift`` of the distance walked since the last agreeing fix, as the raw track
    drifts (a walk indoors, a long episode) — is off.
    Fixes judged off do not enter the next fit, so an episode cannot out-vote the fixes before
    it while they are in the window; when too few agreeing fixes are left (an episode longer
    than the window, a walk indoors), the fit starts over from every fix in it.
    """

    REFIT = 1.0  # s between fits
    MIN_FIXES = 100
    MIN_SPAN = 30.0  # s the agreeing fixes must span

    def __init__(self, model: GnssModel) -> None:
        self.model = model
        self.pdr = np.zeros(2)
        self.walked = 0.0  # m
        self._agreed_at = 0.0  # m walked at the last agreeing fix
        self._rows: deque[list[float]] = deque()  # t, e, n, pdr e, pdr n, agreed (1/0)
        self._fit: tuple[np.ndarray, np.ndarray, float] | None = None  # rotation·scale, offset, threshold
        self._cal: tuple[float, float, float] | None = None  # θ, scale, spread of a fit on agreeing fixes
        self._next = -math.inf
        self.fresh = False  # the fix at hand came with a new fit

    def motion(self, m: Motion) -> None:
        if math.isfinite(m.psi) and math.isfinite(m.length):
            self.pdr += raw_step(m)
            self.walked += abs(m.length * m.fraction)

    def fix(self, t: float, e: float, n: float) -> str:
        """Offer a fix (local frame). Returns why it is off the track's consensus, or ""."""
        m = self.model
        self.fresh = False
        if m.consensus_window <= 0:
            return ""
        rows = self._rows
        while rows and t - rows[0][0] > m.consensus_window:
            rows.popleft()
        if rows and t - rows[0][0] >= 0.8 * m.consensus_window and t >= self._next:
            self._refit()
            self._next = t + self.REFIT
            self.fresh = True
        row = [t, e, n, float(self.pdr[0]), float(self.pdr[1]), 1.0]
        rows.append(row)
        if self._fit is None:
            return ""
        rot, offset, thr = self._fit
        off = math.hypot(*(np.array([e, n]) - self.pdr @ rot - offset))
        if off <= thr + m.consensus_drift * (self.walked - self._agreed_at):
            self._agreed_at = self.walked
            return ""
        row[5] = 0.0
        return f"off track by {off:.1f} m: the walked track fitted onto the last {m.consensus_window:.0f} s of fixes"

    def _refit(self) -> None:
        m = self.model
        arr = np.array(self._rows)
        use = arr[arr[:, 5] > 0]
        trusted = len(use) >= self.MIN_FIXES and use[-1, 0] - use[0, 0] >= self.MIN_SPAN
        if not trusted:
            use = arr
        theta, scale, offset, spread = fit_track(use[:, 3:5], use[:, 1:3], m.consensus_scale)
        track = use[:, 3:5]
        extent = float(np.sqrt(np.mean(((track - track.mean(0)) ** 2).sum(1))))
        self._cal = (theta, scale, spread, extent) if trusted else None
        ct, st = math.cos(theta), math.sin(theta)
        rot = scale * np.array([[ct, st], [-st, ct]])
        thr = max(m.consensus_min, m.consensus_k * spread)
        res = np.hypot(*(arr[:, 1:3] - arr[:, 3:5] @ rot - offset).T)
        for row, r in zip(self._rows, res):
            row[5] = float(r <= thr)
        self._fit = (rot, offset, thr)

    def start(self, t: float) -> Start | None:
        """Where the fit made at the fix at hand puts the walker now, with the heading bias and
        step scale it found — when it was fitted on agreeing fixes and the newest fix agreed."""
        if not self.fresh or self._cal is None or self._fit is None or self._agreed_at != self.walked:
            return None
        rot, offset, _ = self._fit
        theta, scale, spread, _ = self._cal
        p = self.pdr @ rot + offset
        return Start(t, float(p[0]), float(p[1]), max(spread, self.model.white_sigma), theta, scale, "gnss",
                     f"the walked track's consensus over {self.model.consensus_window:.0f} s", calibrated=True)

    def calibration(self) -> tuple[float, float, float] | None:
        """The heading bias (rad), step scale and their sigma (rad, fraction) the fit made at the
        fix at hand found on agreeing fixes, or None. Both are known to about the scatter over
        the track's extent (:func:`fit_track`): fixes minutes apart share their error, so their
        number does not help. The window's fixes enter ``consensus_window / REFIT`` fits, so a
        back-end counts each fit with its variance times that (one window, one measurement)."""
        if not (self.fresh and self.model.consensus_calibrate and self._cal is not None):
            return None
        theta, scale, spread, extent = self._cal
        if theta == 0.0 and scale == 1.0:  # fit_track kept neither: the track could not show them
            return None
        return theta, scale, 1.25 * max(spread, self.model.white_sigma) / max(scale * extent, 1e-9)

    @property
    def fits_per_window(self) -> float:
        """How many fits share one window's fixes (what a back-end divides each fit's weight by)."""
        return max(self.model.consensus_window / self.REFIT, 1.0)


class FacadeNoise:
    """How strong façade multipath is where this walker walks, learned from the fixes themselves.

    The model's façade sigma is the worst a building does; a low building, a wide street or a
    lucky receiver does far less, and an estimator that assumes the worst dead-reckons past good
    fixes. Every ``facade_window``/3 s the last ``facade_window`` s of fixes are fitted onto the
    raw PDR track (:func:`fit_track`: offset, rotation, scale — which also absorbs the PDR's own
    heading and scale error). What the fixes scatter by about the fitted track, less their white
    part (from consecutive fixes, in which a correlated error cancels) and less the open-sky
    part the model keeps, is the façade error the window showed; the model predicts its
    exposure² · facade_sigma² · :func:`retained`. The learned share is the ratio of the two
    (sums over windows, forgetting older ones, the prior as ``facade_prior`` windows of full
    exposure), bounded to [facade_min, 1]. Robust statistics (medians) throughout: a multipath
    jump in the window is for the jump detector.
    """

    MEMORY = 20  # windows (~200 s)

    def __init__(self, model: GnssModel) -> None:
        self.model = model
        m = model
        self._rf = retained(m.facade_window, m.facade_tau)
        self._rb = retained(m.facade_window, m.bias_tau)
        full = self._rf * m.facade_sigma**2
        self._num = self._den = m.facade_prior * full
        self.share = 1.0
        self.pdr = np.zeros(2)
        self._rows: deque[tuple[float, float, float, float, float, float]] = deque()  # t, e, n, pdr e, pdr n, exposure
        self._next = -math.inf

    def motion(self, m: Motion) -> None:
        if math.isfinite(m.psi) and math.isfinite(m.length):
            self.pdr += raw_step(m)

    def fix(self, t: float, e: float, n: float, exposure: float) -> None:
        """Offer a fix (local frame) taken at façade ``exposure`` (< 0: indoors, not used)."""
        m = self.model
        if not (m.facade_learn and math.isfinite(e) and math.isfinite(n)) or exposure < 0:
            self._rows.clear()
            return
        self._rows.append((t, e, n, float(self.pdr[0]), float(self.pdr[1]), exposure))
        while t - self._rows[0][0] > m.facade_window:
            self._rows.popleft()
        if t < self._next or t - self._rows[0][0] < 0.8 * m.facade_window or len(self._rows) < 15:
            return
        self._next = t + m.facade_window / 3.0
        self._learn(np.array(self._rows))

    def _learn(self, arr: np.ndarray) -> None:
        m = self.model
        x = float(np.mean(arr[:, 5]))
        if x < 0.3:
            return  # too far from any building to say anything about its reflections
        fixes, track = arr[:, 1:3], arr[:, 3:5]
        theta, scale, offset, _ = fit_track(track, fixes, m.init_spread)
        ct, st = math.cos(theta), math.sin(theta)
        placed = track @ (scale * np.array([[ct, st], [-st, ct]])) + offset
        res = fixes - placed
        ln4 = 2.0 * math.log(2.0)  # median |r|² of a 2-D Gaussian over its per-axis variance
        total = float(np.median((res * res).sum(1))) / ln4
        d = np.diff(res, axis=0)
        white = 0.5 * float(np.median((d * d).sum(1))) / ln4
        seen = max(total - white - self._rb * m.bias_sd**2, 0.0)
        k = 1.0 - 1.0 / self.MEMORY
        self._num = k * self._num + seen
        self._den = k * self._den + self._rf * (x * m.facade_sigma) ** 2
        self.share = min(max(self._num / self._den, m.facade_min), 1.0)


@dataclass(frozen=True)
class Start:
    """Where and how confidently a back-end starts."""

    t: float
    e: float
    n: float
    sd: float  # m, 1-sigma per axis
    bias: float = 0.0  # heading bias (rad) the alignment found
    scale: float = 1.0  # step scale the alignment found
    source: str = "gnss"
    note: str = ""
    calibrated: bool = False  # bias and scale from minutes of fixes: a re-acquisition takes them too
    gnss_cov: float = 0.0  # m², per axis: covariance of the start's error with the fixes' correlated error now


class Starter:
    """Collects what is needed to start: GNSS fixes against the PDR track, or agreeing UWB ranges."""

    def __init__(self, model: GnssModel, guard: GnssGuard, has_anchors: bool, uwb: UwbConfig | None = None) -> None:
        self.model = model
        self.guard = guard
        self.has_anchors = has_anchors
        self.ucfg = uwb or UwbConfig()
        self._fixes: list[tuple[float, float, float, float, float]] = []  # t, e, n, track e, track n
        self.pdr = np.zeros(2)  # PDR displacement walked so far (raw heading)

    def motion(self, m: Motion) -> None:
        if math.isfinite(m.psi) and math.isfinite(m.length):
            self.pdr += raw_step(m)

    def gnss(self, t: float, e: float, n: float) -> tuple[Start | None, str]:
        """Offer a raw fix (map or not: keeping only fixes outside buildings would bias the start
        toward open space). Returns a Start once the window is long and consistent enough.

        In the open a few fixes while standing are enough. Near a façade multipath holds its
        error for tens of seconds, so fixes are collected over a longer window while walking and
        the PDR track is fitted onto them (rotation, scale, offset, robustly).
        """
        m = self.model
        pdr = self.pdr.copy()
        self._fixes.append((t, e, n, pdr[0], pdr[1]))
        # Keep a little more than the longest window asked for: fixes are not exactly periodic,
        # and a window pruned to exactly init_window_facade would never span it at a façade.
        self._fixes = [f for f in self._fixes if t - f[0] <= m.init_window_facade + 2.0]
        arr = np.array(self._fixes)
        fixes, track = arr[:, 1:3], arr[:, 3:5]
        med = np.median(fixes - track, axis=0) + pdr
        expo = self.guard.exposure(med[0], med[1])
        if expo < 0 and self.has_anchors:
            return None, "indoors: waiting for UWB to initialise"
        expo = abs(expo)
        need = m.init_window + expo * (m.init_window_facade - m.init_window)
        span = t - arr[0, 0]
        if len(arr) < m.init_fixes or span < need:
            return None, f"initialising: {span:.0f}/{need:.0f} s of fixes"
        theta, scale, offset, spread = fit_track(track, fixes, m.init_spread)
        if spread > m.init_spread:
            self._fixes = self._fixes[len(self._fixes) // 2:]
            return None, f"initial fixes disagree ({spread:.1f} m)"
        ct, st = math.cos(theta), math.sin(theta)
        rot = scale * np.array([[ct, st], [-st, ct]])
        shift = self._admissible_shift(track @ rot + offset)
        pos = pdr @ rot + offset + shift
        share = self.guard.facade.share
        sd = max(math.hypot(m.white_sigma, 1.5 * spread, m.averaged_sd(expo, span, share)), 1.0)
        self._fixes = []
        moved = f", moved {math.hypot(*shift):.1f} m out of buildings" if shift.any() else ""
        return Start(t, float(pos[0]), float(pos[1]), sd, theta, scale, "gnss",
                     f"initialised from {len(arr)} GNSS fixes over {span:.0f} s{moved}",
                     gnss_cov=m.window_covariance(expo, span, share)), ""

    def _admissible_shift(self, placed: np.ndarray, rounds: int = 6) -> np.ndarray:
        """The smallest shift (found greedily) that takes the whole fitted walk out of forbidden
        buildings. Multipath that holds its error for tens of seconds often throws the fixes —
        and with them the fitted track — into the façade the walker walks along; the walker was
        never inside, so the map truncates the start there. No shift without a map, or when no
        shift clears every building (a canyon narrower than the fitted walk's scatter)."""
        mc = self.guard.map
        shift = np.zeros(2)
        if mc is None:
            return shift
        pts = placed[:: max(1, len(placed) // 40)]
        for _ in range(rounds):
            q = pts + shift
            bad = np.flatnonzero(mc.forbidden_mask(q[:, 0], q[:, 1]))
            if len(bad) == 0:
                return shift
            pushes = np.array([np.subtract(mc.nearest_admissible(*q[i]), q[i]) for i in bad])
            shift = shift + pushes[np.argmax(np.hypot(*pushes.T))]
        return np.zeros(2)

    def uwb(self, t: float, r: np.ndarray, a: np.ndarray) -> Start | None:
        """Start from UWB ranges only inside the UWB building, with the sky out of view and the
        ranges agreeing (outside, they come through walls)."""
        if len(r) < 3 or t - self.guard.sky_seen < self.model.sky_recent:
            return None
        sol = solve_position(r, a, self.ucfg, tuple(a[:, :2].mean(axis=0)))
        if sol is None or (self.guard.map is not None and self.guard.exposure(sol[0], sol[1]) >= 0):
            return None
        pred, _ = predict_ranges(sol[0], sol[1], a, self.ucfg.tag_height)
        if float(np.sqrt(np.mean((r - pred) ** 2))) > self.model.uwb_init_residual:
            return None
        return Start(t, sol[0], sol[1], max(sol[2], 0.3), source="uwb", note="initialised from UWB trilateration")


class Relocator:
    """Re-acquisition of a state that is wrong, as at the beginning of a walk: a
    :class:`Starter` collects the coming fixes against the walked track and offers a new start
    (the one fix at hand may carry tens of metres of multipath: a state moved onto it would be
    lost again). Two ways to find a state wrong:

    * every fix has disagreed with it for ``reacquire_after`` seconds (outdoors, no UWB holding
      it), or a jump ended on better fixes;
    * the integrity monitor: a Starter of its own runs all along, and when — the fixes being
      accepted — its windows put the walker further from the state than both their sigmas allow (``integrity_chi2``,
      ``integrity_min``) two in a row and for longer than a multipath jump is held off
      (``jump_timeout``), the state is re-acquired at the last. A state
      whose GNSS error absorbed an offset accepts every fix while tens of metres off and
      claiming a small sigma; no gate sees it, a window of fixes fitted to the walk does.
    """

    def __init__(self, model: GnssModel, guard: GnssGuard, has_anchors: bool, uwb: UwbConfig | None = None) -> None:
        self.model, self.guard, self.has_anchors, self.ucfg = model, guard, has_anchors, uwb
        self.since: float | None = None  # start of the current run of rejected fixes
        self.starter: Starter | None = None  # collecting fixes for a new start
        self.watch = Starter(model, guard, has_anchors, uwb)  # the integrity monitor's windows
        self._far: tuple[float, int] | None = None  # since when, and how many windows in a row, far from the state
        self._committed = False  # the starter runs to its end whatever the fixes say meanwhile
        self.widen: tuple[float, float] | None = None  # (t, per-axis variance) see widening
        self._off_consensus = 0  # fits in a row the state was far from
        self.widen_consensus: tuple[float, float] | None = None  # (t, per-axis variance) the consensus shows
        self.widen_lost: tuple[float, float] | None = None  # (t, per-axis variance) see lost
        self._held_from: float | None = None  # since when the state is held while a re-acquisition collects

    def rejected(self, t: float, e: float, n: float, held: bool) -> str:
        """A fix (raw e, n) was refused. Returns a note for the gating record when the state is
        given up now — never while ``held`` (indoors, or ranges from inside hold the state), and
        a fix off the walked track's consensus does not count: the fix is wrong, not the state."""
        if self.guard.off_track:
            return ""
        self.refused(t)
        if self.starter is not None or held or t - self.since <= self.model.reacquire_after:
            return ""
        self.starter, self._held_from = Starter(self.model, self.guard, self.has_anchors, self.ucfg), None
        self.starter.gnss(t, e, n)
        return "; lost for long: re-acquiring from the coming fixes"

    def refused(self, t: float) -> None:
        """A fix was refused (the run of refusals starts): the integrity monitor waits, the
        jump detector and the gates are judging these fixes. A fix off the walked track's
        consensus is not one of them: the fix is wrong, not the state."""
        if self.since is None and not self.guard.off_track:
            self.since = t

    def restart(self, t: float, e: float, n: float, held: bool = False,
                at: tuple[float, float] | None = None, fix_var: float = 0.0) -> str:
        """Give the state up now (better fixes after a jump: it followed multipath). Fixes that
        agree with it afterwards do not call this off — a state that followed multipath has
        taken the offset into its GNSS error and agrees with the better fixes too — unless
        ``held``: indoors, or ranges from inside holding the state
        (:meth:`FusedEstimator.ranges_hold`), where a jump says little about the state
        (docs/RESULTS.md, sessions 16 and 17). The state at ``at`` reports itself lost until the
        new start (:meth:`lost`)."""
        if self.starter is None:
            self.starter, self._held_from = Starter(self.model, self.guard, self.has_anchors, self.ucfg), None
            self.starter.gnss(t, e, n)
        self._committed = not held
        if held:
            self.widen_lost = None
        elif at is not None:
            self.lost(t, e, n, at, fix_var)
        return "fixes better after a jump (more satellites): re-acquiring from the coming fixes"

    def lost(self, t: float, e: float, n: float, at: tuple[float, float], fix_var: float) -> None:
        """A state at ``at`` given up (it followed multipath) by the better fix (e, n) of
        per-axis variance ``fix_var`` (its white part: the fix's correlated error left in, on
        the conservative side): until its new start, for at most ``widen_hold``, it reports at
        least the variance their distance shows. Re-acquiring takes up to a façade window
        (20 s), in which a state that has taken the offset into its GNSS error agrees with
        every fix and claimed under a metre while 9 m off (development seamless world 0, the FGO)."""
        self.widen_lost = (t, 0.5 * ((e - at[0]) ** 2 + (n - at[1]) ** 2) - fix_var)

    def found(self) -> None:
        """The state has a new start from elsewhere (the PF's own re-seeds): what was judged
        against the old one no longer holds, and its own covariance speaks again."""
        self.widen = self.widen_consensus = self.widen_lost = None

    def agreed(self) -> None:
        """A fix (or UWB) agreed with the state: it is not lost."""
        self.since = None
        if not self._committed:
            self.starter = self.widen_lost = self._held_from = None

    def _done(self) -> None:
        self.since = self.starter = self.widen = self.widen_consensus = self.widen_lost = None
        self._committed = False
        self._held_from = None

    def _held_long(self, t: float, here: Callable[[float], tuple[float, float, float] | None] | None) -> bool:
        """Whether the state has been held (``here(t)`` None: indoors, or ranges from inside
        holding it) for ``reacquire_after`` seconds while a re-acquisition collects fixes. Then
        the walker has walked in since the jump the re-acquisition was for, and a start from
        the fixes there, minutes later, would throw a state the ranges hold out of the
        building: one committed at a jump outdoors completed minutes later, indoors, on a
        window of consistent multipath 100 m off (docs/RESULTS.md, session 28)."""
        if here is None or here(t) is not None:
            self._held_from = None
            return False
        if self._held_from is None:
            self._held_from = t
        return t - self._held_from > self.model.reacquire_after

    def motion(self, m: Motion) -> None:
        if self.starter is not None:
            self.starter.motion(m)
        self.watch.motion(m)

    def offer(self, t: float, e: float, n: float,
              here: Callable[[float], tuple[float, float, float] | None] | None = None) -> Start | None:
        """Every raw fix; a new start once a window is long and consistent — while collecting
        for a lost state, or when the monitor finds the state (``here(t)``: e, n and per-axis
        variance, None when UWB or the building holds it; asked when a window is complete, and
        at every fix while a re-acquisition collects, :meth:`_held_long`) far from its windows.
        Fixes off the walked track's consensus are left out of both."""
        if self.guard.off_track:
            return None
        if self.starter is not None:
            if self._held_long(t, here):
                self._done()
                return None
            st, _ = self.starter.gnss(t, e, n)
            if st is not None:
                self._done()
            return st
        st = self._consensus(t, here)
        if st is not None:
            return st
        st, _ = self.watch.gnss(t, e, n)
        state = here(t) if st is not None and here is not None else None
        d2 = self._judge(t, st, state)
        if self.since is not None:
            self._far = None  # fixes are being refused: whether they or the state are wrong is
            return None  # for the jump detector and the long-rejection rule above
        if state is None:
            return None
        m = self.model
        if not (d2 > m.integrity_chi2 * (st.sd**2 + state[2]) and d2 > m.integrity_min**2):
            self._far = None
            return None
        if self._far is None:
            self._far = (t, 0)
        self._far = (self._far[0], self._far[1] + 1)
        if self._far[1] < 2 or t - self._far[0] < m.jump_timeout:
            return None  # a multipath jump the jump detector is holding off lasts up to that
        self._done()
        self._far = None
        return replace(st, note=f"{math.sqrt(d2):.1f} m from two windows of fixes while claiming "
                                f"{math.sqrt(state[2]):.1f} m (integrity)")

    def _consensus(self, t: float, here: Callable[[float], tuple[float, float, float] | None] | None) -> Start | None:
        """The walked track's consensus against the state, at each new fit: further than both
        sigmas allow (``integrity_chi2``, ``integrity_min``) three fits in a row, the state is
        re-acquired there with the consensus's heading bias and step scale — a state that took a
        start in multipath, or the move from it onto clean fixes, for a heading bias of tens of
        degrees, accepts clean fixes for minutes while metres off. Further than χ² at 0.99
        allows (``widen_chi2``), it reports at least the variance the distance shows, as a
        window's does (:meth:`_judge`)."""
        st = self.guard.consensus.start(t)
        state = here(t) if st is not None and here is not None else None
        if st is None or state is None:
            return None
        m = self.model
        d2 = (st.e - state[0]) ** 2 + (st.n - state[1]) ** 2
        far = d2 > m.widen_chi2 * (st.sd**2 + state[2])
        self.widen_consensus = (t, 0.5 * d2 - st.sd**2) if far else None
        if not (d2 > m.integrity_chi2 * (st.sd**2 + state[2]) and d2 > m.integrity_min**2):
            self._off_consensus = 0
            return None
        self._off_consensus += 1
        if self._off_consensus < 3:
            return None
        self._done()
        self._off_consensus = 0
        return replace(st, note=f"{math.sqrt(d2):.1f} m from {st.note} while claiming {math.sqrt(state[2]):.1f} m")

    def _judge(self, t: float, st: Start | None, state: tuple[float, float, float] | None) -> float:
        """A completed window against the state: the squared distance between them, and the
        widening it shows. Both honest, the distance is Gaussian with the sum of their variances;
        beyond χ² at 0.99 the state's own per-axis variance is at least what the distance leaves
        once the window's is taken off — the state claims less than the fixes show it to have, and
        reports that much until the next window says otherwise (the monitor above, which may move
        it, judges on the state's own claim). Judged while fixes are being refused too: the
        window cannot tell which is wrong, and the larger sigma is the honest one then."""
        if st is None or state is None:
            if st is not None:
                self.widen = None
            return math.nan
        d2 = (st.e - state[0]) ** 2 + (st.n - state[1]) ** 2
        m = self.model
        self.widen = (t, 0.5 * d2 - st.sd**2) if d2 > m.widen_chi2 * (st.sd**2 + state[2]) else None
        return d2

    def widening(self, t: float) -> float:
        """The per-axis variance a recent window of fixes, the walked track's consensus or a
        restart (:meth:`lost`) shows the state to have at least (0: none)."""
        out = 0.0
        for w in (self.widen, self.widen_consensus, self.widen_lost):
            if w is not None and 0.0 <= t - w[0] <= self.model.widen_hold:
                out = max(out, w[1])
        return out


def fit_track(track: np.ndarray, fixes: np.ndarray, scale_m: float, max_angle_sd: float = math.radians(4.0),
              rotate: bool = True) -> tuple[float, float, np.ndarray, float]:
    """Robust 2-D similarity fit of a PDR track onto GNSS fixes: fixes ≈ s·R(θ)·track + t.

    θ is counter-clockwise in the E–N plane, which is exactly the heading bias the back-ends
    subtract. Rotation and scale are kept only when the track is long enough to show them
    and the residual scatter cannot fake them (the angle's uncertainty is about scatter /
    extent: fixes minutes apart share their error, so their number does not help), and only
    within what a body misalignment or a mis-set K can be; else θ = 0, s = 1.
    Returns (θ, s, t, median residual).
    """
    w = np.ones(len(track))
    theta, scale = 0.0, 1.0
    extent = float(np.sqrt(np.mean(((track - track.mean(0)) ** 2).sum(1))))
    rotate = rotate and extent > 8.0
    for _ in range(6):
        ws = w / w.sum()
        mp, mq = ws @ track, ws @ fixes
        if rotate:
            a, b = track - mp, fixes - mq
            sxx = float(ws @ (a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))
            sxy = float(ws @ (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
            th = math.atan2(sxy, sxx)
            sc = math.hypot(sxx, sxy) / max(float(ws @ (a * a).sum(1)), 1e-9)
            if abs(th) < math.radians(25) and 0.75 < sc < 1.33:
                theta, scale = th, sc
        ct, st = math.cos(theta), math.sin(theta)
        rot = scale * (track @ np.array([[ct, st], [-st, ct]]))
        offset = mq - scale * np.array([ct * mp[0] - st * mp[1], st * mp[0] + ct * mp[1]])
        res = np.hypot(*(fixes - rot - offset).T)
        w = 1.0 / (1.0 + (res / scale_m) ** 2)  # Cauchy: multipath jumps get next to no say
    if rotate and 1.25 * float(np.median(res)) / extent > max_angle_sd:
        return fit_track(track, fixes, scale_m, max_angle_sd, rotate=False)
    return theta, scale, offset, float(np.median(res))

"""The one small interface every back-end implements (ESKF here; FGO and PF plug in beside it).

The pipeline hands each estimator, in event-time order: :class:`Motion` increments (whole or
partial steps), GNSS fixes already converted to local ENU, UWB range sets and UWB positions.
Each update call returns the gating decisions it made; :meth:`Estimator.estimate` gives the
current position and covariance (``None`` until initialised).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from fieldnav.core.messages import (
    Decision,
    Estimate,
    Gating,
    GnssFix,
    Motion,
    UwbPosition,
    UwbRanges,
)
from fieldnav.sensing.uwb import UwbConfig, predict_ranges

if TYPE_CHECKING:
    from fieldnav.estimators.gnss_policy import Relocator

HOLD_UWB = 0.3  # s: how old a range set may be to join a GNSS start (tags range at ≥ 4 Hz)
FLOOR_HOLD = 1.0  # s a range set counts as recent (tags range at ≥ 4 Hz; see note_ranges)
JUMP_MIX = 0.125  # mean per-axis variance of an even two-point mixture over its points' squared distance ...
JUMP_HOLD = 2.0  # ... reported while the jump refuses fixes, this long after the last (fixes come at ≥ 1 Hz)
SET_WINDOW = 3.0  # s of range sets' own fixes that judge the state (see set_widening) ...
SET_WIDEN = 2.8  # ... beyond this mean normalised distance (χ² at 0.99 over ~6 dof: NLOS lasts ~1 s)
BOUND_MARGIN = 3.0  # range sigmas a range from the street may fall short of the state's before it counts ...
BOUND_RANGES, BOUND_SPAN = 3, 0.3  # ... in every one of at least 3 of its ranges, over 0.3 s of the last FLOOR_HOLD
ENTER_SHORT = 1.0  # m beyond that: ranges from the street this short of the state let it in (see walled)


@dataclass
class SharedConfig:
    """What the ESKF, the FGO and the PF assume alike of the walker and of the ranges: one block
    of the settings (``shared.*``), so a change reaches every back-end at once. Each default's
    origin is listed in docs/RESULTS.md, "Estimator constants"."""

    step_heading_sd: float = math.radians(3.0)  # cross-track noise per step (gait sway, AHRS jitter)
    heading_rw: float = math.radians(3.0)  # rad per sqrt(minute): drift of the heading bias
    init_heading_sd: float = math.radians(12.0)  # the chest plate's misalignment before any fix
    scale_rw: float = 0.01  # step scale's drift per sqrt(minute)
    init_scale_sd: float = 0.12  # the default K against this walker's
    uwb: UwbConfig = field(default_factory=UwbConfig)  # the ranges' model (noise, NLOS, tag height)
    uwb_wall_factor: float = 6.0  # range sigma (its long side inside) grows by this per wall in the way
    uwb_wall_bias: float = 0.3  # m a range is expected to be long per wall in its way (NLOS)
    # 10 Hz ranges are not independent: their errors (NLOS above all) last longer than the 0.1 s
    # between sets, so each counts this much. A range through a wall or the wearer's torso counts
    # less still: its error lasts (uwb.nlos_temper).
    uwb_temper: float = 0.3


@dataclass(frozen=True)
class EnuFix:
    """A GNSS fix in the local frame, with the original record for its metadata."""

    t: float
    e: float
    n: float
    raw: GnssFix


class Estimator(ABC):
    """Base of every back-end and baseline."""

    name: str = "estimator"

    def motion(self, m: Motion) -> list[Gating]:
        """Apply a PDR displacement increment."""
        return []

    def gnss(self, fix: EnuFix) -> list[Gating]:
        """Correct with a GNSS fix."""
        return []

    def uwb_ranges(self, msg: UwbRanges) -> list[Gating]:
        """Correct with UWB ranges to surveyed anchors (tight coupling)."""
        return []

    def uwb_position(self, pos: UwbPosition) -> list[Gating]:
        """Correct with a UWB position (trilateration node or the tag's PANS solution)."""
        return []

    @abstractmethod
    def estimate(self, t: float) -> Estimate | None:
        """Current estimate stamped ``t``, or None before initialisation."""

    def finish(self) -> list[Estimate]:
        """End of the stream: an offline back-end returns its whole answer here."""
        return []

    def begin(self, t: float, e: float, n: float, sd: float, note: str) -> list[Gating]:
        """Start at a known point (the operator's, :class:`fieldnav.engine.settings.StartPoint`);
        a baseline has no state to start."""
        return []


_last_set: tuple[object, np.ndarray | None] = (None, None)


def set_fix(msg: UwbRanges, r: np.ndarray, a: np.ndarray, cfg):
    """A range set's own robust trilateration when it has redundancy (≥ 4 ranges, 3 agreeing,
    a usable geometry), else None; the back-ends of one pipeline see the same message, so it is
    solved once."""
    global _last_set
    if _last_set[0] is msg:
        return _last_set[1]
    from fieldnav.sensing.uwb import trilaterate

    out = None
    if len(r) >= 4:
        fix = trilaterate(r, a, cfg, tuple(a[:, :2].mean(axis=0)))
        if fix is not None and fix.agree >= 3 and fix.hdop <= cfg.max_hdop:
            out = fix
    _last_set = (msg, out)
    return out


class FusedEstimator(Estimator):
    """What every fused back-end sets up alike: anchors, walls, the map, the GNSS guard, the start."""

    def __init__(self, name: str, anchor_ids, anchors, map_constraint, walls, use_map: bool, gnss_model,
                 shared: SharedConfig | None) -> None:
        from fieldnav.estimators.gnss_policy import FixNoise, GnssGuard, Starter
        from fieldnav.sensing.uwb import RangeNoise, WallCrossings

        self.name = name
        self.shared = shared or SharedConfig()
        self.ucfg = self.shared.uwb
        # The building map serves as geometry (façade exposure, indoors) and as the constraint.
        self.map = map_constraint if use_map else None
        self.anchor_index = {a: i for i, a in enumerate(anchor_ids or [])}
        self.anchors = np.asarray(anchors if anchors is not None else np.zeros((0, 3)), float).reshape(-1, 3)
        # Wall segments (array) or a WallCrossings shared with the pipeline's other back-ends.
        self.walls = walls if isinstance(walls, WallCrossings) else WallCrossings(walls)
        self.guard = GnssGuard(gnss_model, self.map)
        self.fix_noise = FixNoise(gnss_model)
        self.range_noise = RangeNoise(len(self.anchors), self.ucfg)
        self.starter = Starter(gnss_model, self.guard, len(self.anchors) > 0, self.ucfg)
        self.initialised = False
        self._held_uwb: UwbRanges | None = None  # the last range set heard before the start
        self._ranges_at = -math.inf  # the last range set this back-end used
        self._uwb_inside = -math.inf  # the last range set whose own fix agreed inside the allowed building
        self._floor: tuple[float, np.ndarray] | None = None  # (t, covariance) see note_ranges
        self.claimed_var = math.nan  # per-axis, of the last estimate before any widening (floored)
        self.relocator: Relocator | None = None  # set by a back-end that re-acquires a lost state
        self._set_gaps: deque[tuple[float, float, float]] = deque()  # (t, d², fix variance) see set_widening
        self._bound_gaps: deque[tuple[float, list[int], list[float]]] = deque()  # (t, anchors, shortfalls m) see note_bounds
        self._bound_var: tuple[float, float] | None = None  # (t, per-axis variance) they show, see note_bounds

    def range_inflation(self, msg: UwbRanges, idx: list[int], r: np.ndarray, a: np.ndarray,
                        sigma: np.ndarray, at: tuple[float, float]) -> np.ndarray:
        """The factors (≥ 1) on this set's range sigmas from what each anchor's residuals have
        shown (:class:`fieldnav.sensing.uwb.RangeNoise`; ones unless ``uwb_learn``). The residuals are
        taken at the set's own robust trilateration, not at the state: at a wrong state (or one a
        wall holds back) every residual is large, and learning from those would widen every range
        and keep the state where it is; at the set's own fix, what one range disagrees by is that
        range's own. Sets of fewer than four ranges have no redundancy to show it and teach
        nothing. The learned sigmas also set the reported covariance's floor
        (:meth:`note_ranges`) at the state's position ``at``."""
        fix = set_fix(msg, r, a, self.ucfg)
        if fix is not None:
            self._judge_set(msg.t, fix, at)
            res = np.asarray(fix.residuals, float)
            self.range_noise.learn(msg.t, idx, res, np.full(len(r), self.ucfg.max_residual), fix.leverages)
            if (self.map is not None and self.guard.exposure(fix.e, fix.n) < 0
                    and float(np.sqrt(np.mean(res * res))) <= self.guard.model.uwb_init_residual):
                self._uwb_inside = msg.t
        infl = self.range_noise.inflation(idx, sigma)
        self.note_ranges(msg.t, at, a, sigma * self.range_noise.inflation(idx, sigma, floor=True))
        self.note_bounds(msg.t, at, idx, r, a)
        return infl if self.cfg.uwb_learn else np.ones(len(r))

    def _judge_set(self, t: float, fix, at: tuple[float, float]) -> None:
        """Keep how far a range set's own fix lies from the state at ``at`` (inside: from the
        street a set's fix comes through the envelope and is no fix)."""
        if self.outside(*at):
            return
        q = self._set_gaps
        q.append((t, (fix.e - at[0]) ** 2 + (fix.n - at[1]) ** 2, 0.5 * float(fix.cov[0, 0] + fix.cov[1, 1])))
        while q and t - q[0][0] > SET_WINDOW:
            q.popleft()

    def set_widening(self, t: float, claimed: float) -> float:
        """The per-axis variance the range sets' own fixes of the last ``SET_WINDOW`` s show the
        state to have at least (0: none): the UWB building's counterpart of the integrity
        monitor's windows of fixes. Their mean squared distance from the state, beyond
        ``SET_WIDEN`` times what both claim, less what the fixes claim. A state a wall or a
        missing wall holds metres from where every set puts it otherwise claims the few
        centimetres its ten updates a second gave it."""
        q = self._set_gaps
        if len(q) < 10 or not 0.0 <= t - q[-1][0] <= FLOOR_HOLD:
            return 0.0
        d2 = sum(x[1] for x in q) / len(q)
        fv = sum(x[2] for x in q) / len(q)
        return 0.5 * d2 - fv if d2 > SET_WIDEN * 2.0 * (fv + claimed) else 0.0

    def note_bounds(self, t: float, at: tuple[float, float], idx: list[int], r: np.ndarray, a: np.ndarray) -> None:
        """Outside the allowed building a range only bounds the distance to its anchor (NLOS
        makes ranges long, never short: :meth:`outside`), so a state farther from an anchor
        than its range allows is at least that much off, whatever it claims. Each range's
        shortfall, less ``BOUND_MARGIN`` range sigmas, is kept for ``FLOOR_HOLD`` s. An anchor's
        least over that second (a gross outlier is one range's, a state off is every range's),
        when at least ``BOUND_RANGES`` of its ranges over ``BOUND_SPAN`` s show it — the largest
        over anchors — is a per-axis standard deviation the state reports at least
        (:meth:`bound_widening`). A walker gone in by a door while the state stayed at the
        façade (the receiver still seeing the sky there) pulls it against the wall, where the
        bounds and the map squeezed its covariance to decimetres while it was metres off.
        Worked out here, at the sets' rate, not at every estimate."""
        q = self._bound_gaps
        if not self.outside(*at):
            q.clear()
            self._bound_var = None
            return
        pred, _ = predict_ranges(at[0], at[1], a, self.ucfg.tag_height)
        q.append((t, idx, (pred - r - BOUND_MARGIN * self.ucfg.sigma).tolist()))
        while q and t - q[0][0] > FLOOR_HOLD:
            q.popleft()
        seen: dict[int, list[float]] = {}  # anchor: [least shortfall, first t, ranges]
        for ts, ids, short in q:
            for i, v in zip(ids, short):
                if i in seen:
                    k = seen[i]
                    k[0], k[2] = min(k[0], v), k[2] + 1
                else:
                    seen[i] = [v, ts, 1]
        v = max((k[0] for k in seen.values() if k[2] >= BOUND_RANGES and t - k[1] >= BOUND_SPAN), default=0.0)
        self._bound_var = (t, v * v) if v > 0.0 else None

    def bound_widening(self, t: float) -> float:
        """The per-axis variance the last second of range sets from the street shows the state
        to have at least (0: none; :meth:`note_bounds`), while the last set is recent."""
        g = self._bound_var
        return g[1] if g is not None and 0.0 <= t - g[0] <= FLOOR_HOLD else 0.0

    def note_ranges(self, t: float, at: tuple[float, float], a: np.ndarray, sigma: np.ndarray) -> None:
        """Keep the covariance of a one-epoch fix from this set at ``at``: the floor of what the
        back-end may claim while it hears the anchors, and for a while after
        (:meth:`range_floor`). A range's error lasts — its anchor's bias at this distance, a
        reflection for as long as one stands in a spot — so ten sets a second do not know ten
        times what one knows, and tempering them by a constant still let every back-end claim a
        few centimetres while 0.4 m off indoors.
        Outside the allowed building the ranges only bound the distance (:meth:`outside`) and
        set no floor."""
        if self.outside(*at):
            return
        _, jac = predict_ranges(at[0], at[1], a, self.ucfg.tag_height)
        info = (jac.T / np.square(sigma)) @ jac
        a, b, c = float(info[0, 0]), float(info[0, 1]), float(info[1, 1])
        det = a * c - b * b
        if det > 1e-9:
            self._floor = (t, np.array([[c, -b], [-b, a]]) / det)

    def floored(self, t: float, cov: np.ndarray) -> tuple[float, float, float]:
        """A 2×2 position covariance as reported: raised to the last range set's one-epoch floor
        (:meth:`range_floor`), then to the largest variance the state is shown to have — by the
        integrity monitor's last window of fixes (:meth:`Relocator.widening`), the range sets'
        own fixes (:meth:`set_widening`), ranges from the street short of it
        (:meth:`bound_widening`) or a multipath jump (:meth:`jump_widening`) — as an Estimate's
        (var_e, cov_en, var_n). The monitor itself judges the state on its claim before the
        widening (the floor included)."""
        a, b, c = self.range_floor(t, cov)
        self.claimed_var = 0.5 * (a + c)
        shown = max(self.relocator.widening(t) if self.relocator is not None else 0.0,
                    self.set_widening(t, self.claimed_var), self.bound_widening(t), self.jump_widening(t))
        more = shown - self.claimed_var
        return (a + more, b, c + more) if more > 0.0 else (a, b, c)

    def jump_widening(self, t: float) -> float:
        """The per-axis variance a multipath jump shows the state to have (0: none), while the
        jump refuses fixes and the receiver's own account (:meth:`GnssGuard._quality`) does not
        say which side to believe: the state kept to the walker, or it followed multipath and
        the new level is the walker. An even mixture of the two: its variance along the jump
        is a quarter of the jump's square, none across, ``JUMP_MIX`` of it per axis on the
        mean (:meth:`floored` widens both axes alike). A state started on a window of coherent
        multipath refused the better fixes after it as a jump for its whole ``jump_timeout``,
        claiming 4 m while 19 m off. Not while the state is held (indoors by the map, or ranges
        from inside): there the fixes are wild and the ranges say which side."""
        j = self.guard.jump_seen
        if j is None or not 0.0 <= t - j[0] <= JUMP_HOLD:
            return 0.0
        if self.guard.indoors(j[2], j[3], t) or self.ranges_hold(t, j[2], j[3]):
            return 0.0
        return JUMP_MIX * j[1] ** 2

    def range_floor(self, t: float, cov: np.ndarray) -> tuple[float, float, float]:
        """A 2×2 position covariance raised to the last range set's one-epoch floor, for a
        façade's multipath time constant (``facade_tau``) after that set. A walker leaving the
        anchors' building takes the last sets' error out with it, and the fixes by the façade
        carry their multipath for about as long, so they cannot tell the state better sooner:
        with the floor gone a second after the last set, the FGO claimed 0.25–0.5 m while
        1.1–1.3 m off for a minute after leaving, the fixes' offset taken into its GNSS error."""
        a, b, c = float(cov[0, 0]), float(cov[0, 1]), float(cov[1, 1])
        if self._floor is None or not 0.0 <= t - self._floor[0] <= self.guard.model.facade_tau:
            return a, b, c
        # The positive part of (floor − cov), in closed form for 2×2 (numpy's eigh cost 20 µs
        # per output, a tenth of a back-end's update).
        f = self._floor[1]
        da, db, dc = float(f[0, 0]) - a, float(f[0, 1]) - b, float(f[1, 1]) - c
        mid, rad = 0.5 * (da + dc), math.hypot(0.5 * (da - dc), db)
        hi, lo = mid + rad, mid - rad
        if hi <= 0.0:
            return a, b, c
        if lo >= 0.0:
            return a + da, b + db, c + dc
        # One positive eigenvalue: add hi·v·vᵀ along its eigenvector v.
        # Both (db, hi − da) and (hi − dc, db) solve (D − hi·I)v = 0; the longer is the stable one.
        ve, vn = (db, hi - da) if abs(hi - da) >= abs(hi - dc) else (hi - dc, db)
        k = hi / (ve * ve + vn * vn)
        return a + k * ve * ve, b + k * ve * vn, c + k * vn * vn

    @abstractmethod
    def calibration(self) -> tuple[float, float]:
        """What the back-end has learned of the walker: (step scale, heading bias in rad), the
        scale on the configured K's step lengths and the angle subtracted from the PDR heading."""

    def range_gap(self, t: float) -> float:
        """Seconds since the range set this back-end used before the one at ``t`` (inf for the
        first): how much a range whose error lasts may count (``uwb.nlos_temper``). Call it once
        per range set used."""
        gap, self._ranges_at = t - self._ranges_at, t
        return gap

    def hold_uwb(self, msg: UwbRanges) -> None:
        """Keep a range set that could not start the estimator (outdoors, ranges through walls)."""
        self._held_uwb = msg

    def catch_up(self, t: float) -> list[Gating]:
        """Right after a GNSS start, the range set heard just before it (within ``HOLD_UWB``
        seconds). A start fitted to 20 s of canyon fixes is metres off along the street; the
        ranges the tag is already hearing pull it in, and the first estimate reported should
        have them."""
        msg, self._held_uwb = self._held_uwb, None
        if msg is None or not self.initialised or not 0.0 <= t - msg.t <= HOLD_UWB:
            return []
        return self.uwb_ranges(msg)

    def begin(self, t: float, e: float, n: float, sd: float, note: str) -> list[Gating]:
        """Start at the operator's known point now, without waiting for fixes; a back-end
        already running is moved there (re-acquired), keeping the step scale and heading bias
        it has learned."""
        from fieldnav.estimators.gnss_policy import Start

        if not self.initialised:
            return self._start(Start(t, e, n, sd, source="start", note=note))
        scale, bias = self.calibration()
        return self._relocate(Start(t, e, n, sd, bias, scale, source="start", note=note))

    def integrity_here(self, t: float) -> tuple[float, float, float] | None:
        """The state for the integrity monitor (:class:`Relocator`): east, north and per-axis
        variance — None before the start, indoors, or while ranges from inside hold it."""
        est = self.estimate(t) if self.initialised else None
        if est is None or self.guard.indoors(est.e, est.n, t):
            return None
        if self.ranges_hold(t, est.e, est.n):
            return None
        return est.e, est.n, self.claimed_var

    def ranges_hold(self, t: float, e: float, n: float) -> bool:
        """Whether ranges hold a state at (e, n) now: a set was used within ``uwb_recent`` and
        the state is not outside the allowed building. Ranges from the street pass the envelope
        and are used one-sided (:meth:`outside`), so they hold nothing there: a state they were
        taken to hold kept its multipath error after the fixes recovered."""
        return t - self._ranges_at < self.guard.model.uwb_recent and not self.outside(e, n)

    def outside(self, e: float, n: float) -> bool:
        """Whether the map puts (e, n) outside the allowed building (False without a map). Its
        ranges to the anchors inside pass the building's envelope, whose excess (metres through
        concrete, metal-coated glass) no wall count predicts and which lasts as long as the
        walker stays on that side: such a range says only that the anchor is no farther than it
        (NLOS makes ranges long, never short), so the back-ends use it one-sided. Two-sided,
        10 Hz of them outweighed the fixes and held outdoor walks metres off."""
        return self.map is not None and self.guard.exposure(e, n) >= 0.0

    def walls_to(self, e: float, n: float, anchors: np.ndarray) -> np.ndarray:
        """Walls between (e, n) and each anchor (read-only)."""
        return self.walls.count(e, n, anchors)

    def set_walls(self, msg: UwbRanges, r: np.ndarray, a: np.ndarray, e: float, n: float) -> np.ndarray:
        """Walls between the state at (e, n) and each anchor of a range set, or fewer where
        the set's own fix (:func:`set_fix`, its ranges agreeing within ``uwb_init_residual``)
        has fewer in the way. A state in the wrong room counts that room's walls, and the
        sigmas they give the very ranges that would bring it back keep it there."""
        walls = self.walls_to(e, n, a)
        fix = set_fix(msg, r, a, self.ucfg)
        if fix is not None:
            res = np.asarray(fix.residuals, float)
            if float(np.sqrt(np.mean(res * res))) <= self.guard.model.uwb_init_residual:
                walls = np.minimum(walls, self.walls_to(fix.e, fix.n, a))
        return walls

    def walled(self, prev: tuple[float, float] | None, e: float, n: float, t: float) -> bool:
        """Whether the map's wall rule holds a move of the state from ``prev`` to (e, n): it went
        through a wall — unless it crosses the allowed building's outline the way the sensors
        say the walker went. Leaving while the receiver sees the sky: the walker is outside, and
        holding the state in would push a state that drifted into the building beside a walker
        on the sidewalk back in at every step. Entering while the receiver has lost the sky and a
        range set's own fix agrees inside: the walker is in, through a door the lossy map has
        elsewhere or a state a few metres beside it, and holding the state out would leave it
        pacing the façade while the ranges call from inside. Entering, too, while the ranges from
        the street fall short of the state by ``ENTER_SHORT`` beyond their noise
        (:meth:`bound_widening`): an anchor is closer than the state outside allows, as when the
        walker went in by a door where the receiver still sees the sky and no set has a fix of
        its own (the state held out at the façade slid metres along it). Less than that, a state
        a metre or two off along the façade of a walker still outside was let in, and the
        ranges, two-sided inside, took it metres further. Not for the PF's particles
        (:meth:`may_enter`): a cloud far off, after a start in multipath, is short of every
        anchor, and let in it spread into the building."""
        if prev is None or self.map is None or not self.map.crosses_wall(prev[0], prev[1], e, n):
            return False
        was, now = self.guard.exposure(prev[0], prev[1]), self.guard.exposure(e, n)
        if was < 0 <= now:
            return self.guard.indoors(prev[0], prev[1], t)
        return not (now < 0 <= was and (self.may_enter(t) or self.bound_widening(t) > ENTER_SHORT**2))

    def may_enter(self, t: float) -> bool:
        """Whether the sensors say the walker is inside the allowed building now: the receiver
        has lost the sky and a range set's own fix agreed inside (:meth:`walled`)."""
        m = self.guard.model
        return t - self.guard.sky_seen >= m.sky_recent and t - self._uwb_inside <= m.uwb_recent

    def map_fix(self, t: float, e: float, n: float) -> tuple[list[Gating], float, float, float, bool]:
        """The building map's verdict on a fix: (decisions, e, n, sigma scale, usable).

        A fix inside a forbidden building is projected to its nearest admissible boundary (or
        rejected when that is too far); without a map every fix passes as it is.
        """
        if self.map is None:
            return [], e, n, 1.0, True
        chk = self.map.check_fix(t, e, n, self.name)
        if not chk.usable:
            self.stats["gnss_rejected"] = self.stats.get("gnss_rejected", 0) + 1
            return [chk.gating], e, n, 1.0, False
        out = [chk.gating] if chk.gating.decision is Decision.PROJECTED else []
        return out, chk.e, chk.n, chk.sigma_scale, True

    def admissible(self, e: float, n: float) -> tuple[float, float]:
        """Where an estimate may be reported: a mean (of particles, or dead-reckoned from the
        last node) can fall inside a building that no hypothesis is in; report its nearest
        admissible point instead."""
        if self.map is not None and self.map.is_forbidden(e, n):
            return self.map.nearest_admissible(e, n)
        return e, n

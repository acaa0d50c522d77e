"""The engine's two field flows, each a small session of its own: a calibration walk (steps
counted over a measured line, until saved to an operator profile) and an anchor survey (ranges
collected at surveyed points, solved, saved into the site). The engine feeds them what its
pipeline sees and routes the operator's commands to them; they never touch a device."""

from __future__ import annotations

import math
from collections.abc import Callable

from fieldnav.core.messages import UwbRanges
from fieldnav.core.site import Site
from fieldnav.sensing.calibration import CalibrationError, Walk, add_walk
from fieldnav.sensing.survey import import_anchors, read_anchor_file, read_ties, save_anchors, solve_from_samples

Reply = dict
FixNear = Callable[[str, float], "tuple[float, float] | None"]  # (source, t) → mean fix before t


class CalibrationFlow:
    """Calibration walks: ``start``, walk the line, ``stop`` with its length (typed, or measured
    by GNSS or UWB fixes at its ends), again if wanted, then ``save`` into a profile."""

    def __init__(self, clock: Callable[[], float], fix_near: FixNear) -> None:
        self.clock, self.fix_near = clock, fix_near
        self.amplitudes: list[float] | None = None  # of the walk under way
        self.t0 = 0.0
        self.walks: list[Walk] = []
        self._confirmed = False  # the operator saw the doubts about these walks and saves again

    def step(self, amplitude: float) -> None:
        if self.amplitudes is not None:
            self.amplitudes.append(amplitude)

    def status(self) -> dict:
        return {"active": self.amplitudes is not None, "steps": len(self.amplitudes or []),
                "walks": [{"distance": w.distance, "steps": len(w.amplitudes), "k": w.k} for w in self.walks]}

    def start(self, cmd: dict) -> Reply:
        self.amplitudes = []
        self.t0 = self.clock()
        return {"ok": True, "message": "calibration walk started: walk the measured line, then stop"}

    def measured_distance(self, source: str) -> float:
        """The line's length from GNSS (≥ 50 m, in the open) or UWB fixes at its ends."""
        a, b = self.fix_near(source, self.t0), self.fix_near(source, self.clock())
        if a is None or b is None:
            raise CalibrationError(f"not enough {source.upper()} fixes at both ends: stand still 3 s at each")
        d = math.dist(a, b)
        if source == "gnss" and d < 50.0:
            raise CalibrationError(f"GNSS measured {d:.1f} m: a GNSS calibration walk must be 50 m or more")
        return d

    def stop(self, cmd: dict, k_unit: str) -> Reply:
        if self.amplitudes is None:
            return {"ok": False, "message": "no calibration walk under way"}
        try:
            dist = cmd.get("distance", 0.0)
            dist = self.measured_distance(dist) if dist in ("gnss", "uwb") else float(dist)
            walk = Walk(dist, tuple(self.amplitudes), k_unit)
            k = walk.k
        except CalibrationError as exc:
            return {"ok": False, "message": f"{exc}; the walk is still running"}
        self.amplitudes = None
        self.walks.append(walk)
        self._confirmed = False
        doubt = "; ".join(walk.doubts())
        return {"ok": True, "message": f"walk {len(self.walks)}: {len(walk.amplitudes)} steps over "
                                       f"{walk.distance:g} m → K = {k:.4f}" + (f" — warning: {doubt}" if doubt else ""),
                "k": k}

    def discard(self, cmd: dict) -> Reply:
        self.amplitudes, self.walks = None, []
        return {"ok": True, "message": "calibration walks discarded"}

    def save(self, cmd: dict) -> tuple[Reply, str | None]:
        """The reply, and the profile saved (None: nothing saved)."""
        name = str(cmd.get("profile") or "").strip()
        if not name or not self.walks:
            return {"ok": False, "message": "walk at least once and name the profile"}, None
        doubts = [f"walk {i + 1}: {d}" for i, w in enumerate(self.walks) for d in w.doubts()]
        if doubts and not (cmd.get("force") or self._confirmed):
            self._confirmed = True  # the next save keeps them: the operator was asked
            return {"ok": False, "message": "; ".join(doubts) + ". Save again to keep it anyway, or discard and walk again"}, None
        self._confirmed = False
        for w in self.walks:
            prof, res = add_walk(name, w.k, w.unit)
        self.walks = []
        msg = f"profile {name}: K = {prof.k:.4f} ({prof.k_unit}), {len(prof.walks)} walks, spread {res.spread:.4f}"
        if res.outliers:
            msg += f"; outlier walks {', '.join(str(i + 1) for i in res.outliers)} left out"
        return {"ok": True, "message": msg}, name


class SurveyFlow:
    """The anchor survey: ranges collected while the tag stands on a named point, solved
    against the points' coordinates (and taped distances), saved into the site."""

    def __init__(self) -> None:
        self.point: str | None = None  # where the tag stands while ranges are collected
        self.samples: dict[str, dict[str, list[float]]] = {}
        self.results: list = []

    def ranges(self, msg: UwbRanges) -> None:
        if self.point is not None:
            pt = self.samples.setdefault(self.point, {})
            for r in msg.ranges:
                pt.setdefault(r.anchor_id, []).append(r.range)

    def status(self) -> dict:
        return {"point": self.point, "counts": {p: {a: len(v) for a, v in d.items()} for p, d in self.samples.items()},
                "results": [vars(r) for r in self.results]}

    def start(self, cmd: dict) -> Reply:
        point = str(cmd.get("point") or "").strip()
        if not point:
            return {"ok": False, "message": "name the survey point the tag stands on"}
        self.point = point
        self.samples[point] = {}
        return {"ok": True, "message": f"collecting ranges at {point}: stand still"}

    def stop(self, cmd: dict) -> Reply:
        point, self.point = self.point, None
        if point is None:
            return {"ok": False, "message": "not collecting"}
        n = {a: len(v) for a, v in self.samples.get(point, {}).items()}
        return {"ok": True, "message": f"{point}: " + (", ".join(f"{a} {c}" for a, c in n.items()) or "no ranges")}

    def solve(self, cmd: dict, site: Site) -> Reply:
        points = {k: tuple(float(x) for x in v) for k, v in cmd.get("points", {}).items()}
        samples = {p: d for p, d in self.samples.items() if p in points and d}
        tapes = [(str(a), str(b), float(d)) for a, b, d in cmd.get("tapes", [])]
        self.results = solve_from_samples(points, samples, site, float(cmd.get("noise", 0.05)), tapes)
        flagged = [r.id for r in self.results if r.flag]
        return {"ok": True, "message": f"{len(self.results)} anchors solved"
                                       + (f"; check {', '.join(flagged)}" if flagged else "")}

    def save(self, site: Site) -> tuple[Reply, Site]:
        if not self.results:
            return {"ok": False, "message": "solve the survey first"}, site
        site = save_anchors(site, self.results)
        return {"ok": True, "message": f"anchors saved into {site.path}"}, site

    def clear(self, cmd: dict) -> Reply:
        self.point, self.samples, self.results = None, {}, []
        return {"ok": True, "message": "survey cleared"}


def import_anchor_file(site: Site, cmd: dict) -> tuple[Reply, Site]:
    """Anchors from a CSV (site metres, lat/lon, or a local grid tied by ≥ 2 known points)."""
    anchors, kind = read_anchor_file(cmd["file"], site.frame)
    ties = read_ties(cmd["tie"], site.frame) if cmd.get("tie") else None
    site, sim, changes = import_anchors(site, anchors, ties)
    added = sum(line.startswith("+") for line in changes)
    msg = (f"{added} anchors added, {len(changes) - added} changed ({kind}) in {site.path}" if changes
           else f"nothing to change: the anchors are already in {site.path}")
    if sim is not None:
        msg += (f"; tie: scale {sim.scale:.4f}, rotation {math.degrees(sim.rotation):.2f}°, residuals "
                + ", ".join(f"{r:.3f}" for r in sim.residuals) + " m")
    return {"ok": True, "message": msg}, site

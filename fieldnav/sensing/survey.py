"""UWB anchor surveying: tying local coordinates to the site frame, solving anchor positions from
tag ranges at known points, and the expected geometry (HDOP) over the building.

The tag-based solver is a robust (Huber) nonlinear least squares over every anchor's east,
north and range bias at once (heights as entered: points on one floor cannot see them), with
optional tape distances between anchors as extra equations. Each anchor's uncertainty comes
from the Jacobian at the solution scaled by the residual variance. An anchor is flagged when
its residuals are far above the range noise, or when the solution lies far from where the
site file says it is — a mis-entered anchor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

MIN_POINTS = 3


class SurveyError(ValueError):
    """Bad survey input (too few or collinear points, …); one line for the operator."""


# -- 2-D similarity transform ---------------------------------------------------------------------
@dataclass
class Similarity:
    scale: float
    rotation: float  # rad, counter-clockwise
    shift: tuple[float, float]
    residuals: np.ndarray  # m, per control point

    def apply(self, xy) -> np.ndarray:
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        return self.scale * xy @ np.array([[c, s], [-s, c]]) + np.asarray(self.shift)


def fit_similarity(local, enu) -> Similarity:
    """Local survey coordinates → site ENU from ≥ 2 points known in both (Umeyama, 2-D)."""
    a, b = np.asarray(local, float).reshape(-1, 2), np.asarray(enu, float).reshape(-1, 2)
    if len(a) != len(b) or len(a) < 2:
        raise SurveyError("a transform needs at least two points known in both coordinate systems")
    ca, cb = a.mean(0), b.mean(0)
    da, db = a - ca, b - cb
    var = float((da ** 2).sum())
    if var < 1e-6:
        raise SurveyError("the control points coincide: they must be apart")
    cov = db.T @ da / len(a)
    u, sv, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1.0, d]) @ vt
    scale = float((sv * [1.0, d]).sum() / (var / len(a)))
    shift = cb - scale * rot @ ca
    angle = math.atan2(rot[1, 0], rot[0, 0])
    sim = Similarity(scale, angle, (float(shift[0]), float(shift[1])), np.zeros(len(a)))
    sim.residuals = np.hypot(*(sim.apply(a) - b).T)
    return sim


# -- the tag survey ------------------------------------------------------------------------------
@dataclass
class AnchorResult:
    id: str
    e: float
    n: float
    u: float
    bias: float  # m, added to every range
    sigma: float  # m, 1-σ horizontal
    rms: float  # m, range residual RMS
    moved: float | None  # m from the position the site file had
    flag: str = ""  # why this anchor is suspect ("" = fine)


def _check_points(points: np.ndarray) -> None:
    if len(points) < MIN_POINTS:
        raise SurveyError(f"{len(points)} survey points: at least {MIN_POINTS} are needed (8 or more is good)")
    xy = points[:, :2] - points[:, :2].mean(0)
    sv = np.linalg.svd(xy, compute_uv=False)
    if sv[-1] < 0.05 * max(sv[0], 1e-9) or sv[-1] < 0.5:
        raise SurveyError("the survey points are (nearly) on one line: spread them over the area")


def solve_survey(points, ranges: dict[str, np.ndarray], heights: dict[str, float],
                 prior: dict[str, tuple[float, float]] | None = None, tapes: list[tuple[str, str, float]] = (),
                 noise: float = 0.05, flag_rms: float = 3.0, flag_moved: float = 0.5,
                 bias_sd: float = 0.05) -> list[AnchorResult]:
    """``points`` (k, 3) survey points (e, n, u); ``ranges[id]`` (k,) mean range from each point
    to anchor ``id`` (NaN where not heard); ``heights[id]`` the anchor's height; ``prior[id]`` the
    position the site file has (start value, and the reference for a mis-entry flag); ``noise``
    the 1-σ of the given ranges (a mean of k samples: σ/√k)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    _check_points(pts)
    ids = list(ranges)
    if not ids:
        raise SurveyError("no anchors heard at the survey points")
    for aid in ids:
        if np.isfinite(ranges[aid]).sum() < MIN_POINTS:
            raise SurveyError(f"anchor {aid} was heard from {int(np.isfinite(ranges[aid]).sum())} points: "
                              f"at least {MIN_POINTS} are needed")
    prior = prior or {}
    x0 = []
    for aid in ids:
        guess = prior.get(aid)
        if guess is None:  # start at the point that heard it nearest
            r = np.asarray(ranges[aid], float)
            guess = tuple(pts[int(np.nanargmin(r)), :2])
        x0 += [guess[0], guess[1], 0.0]
    index = {aid: i for i, aid in enumerate(ids)}

    def residuals(x):
        out = []
        for aid in ids:
            e, n, b = x[3 * index[aid]:3 * index[aid] + 3]
            r = np.asarray(ranges[aid], float)
            ok = np.isfinite(r)
            pred = np.sqrt((pts[ok, 0] - e) ** 2 + (pts[ok, 1] - n) ** 2 + (pts[ok, 2] - heights[aid]) ** 2) + b
            out.append(r[ok] - pred)
        # A prior on each bias (per-anchor DWM1001 bias ~ N(0, 5 cm), DESIGN.md §5): from points on
        # one side of a corner anchor, bias and distance to the anchor are nearly the same unknown.
        out.append(x[2::3] * (noise / bias_sd))
        for a1, a2, d in tapes:
            if a1 in index and a2 in index:
                p1, p2 = x[3 * index[a1]:3 * index[a1] + 2], x[3 * index[a2]:3 * index[a2] + 2]
                out.append(np.array([d - math.dist(p1, p2)]))
        return np.concatenate(out)

    sol = least_squares(residuals, np.array(x0), loss="huber", f_scale=2 * noise)
    return _anchor_results(ids, sol, residuals(sol.x), ranges, heights, prior, noise, flag_rms, flag_moved)


def _anchor_results(ids: list[str], sol, res: np.ndarray, ranges: dict, heights: dict, prior: dict,
                    noise: float, flag_rms: float, flag_moved: float) -> list[AnchorResult]:
    """Each anchor's solved position and bias, its sigma (the fit's covariance scaled by the
    residuals' spread, never below ``noise``), its ranges' RMS, and a flag for the operator."""
    dof = max(len(res) - len(sol.x), 1)
    s2 = max(float(res @ res) / dof, noise ** 2)
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * s2
    except np.linalg.LinAlgError:
        cov = np.full((len(sol.x), len(sol.x)), np.inf)
    out = []
    offset = 0
    for i, aid in enumerate(ids):
        e, n, b = sol.x[3 * i:3 * i + 3]
        k = int(np.isfinite(ranges[aid]).sum())
        r_a = res[offset:offset + k]
        offset += k
        rms = float(np.sqrt(np.mean(r_a ** 2)))
        sigma = float(math.sqrt(max(cov[3 * i, 3 * i] + cov[3 * i + 1, 3 * i + 1], 0.0)))
        moved = math.dist((e, n), prior[aid]) if aid in prior else None
        flag = ""
        if rms > flag_rms * noise:
            flag = f"ranges fit badly (RMS {rms:.2f} m): moved, blocked or faulty?"
        elif moved is not None and moved > flag_moved:
            flag = f"{moved:.2f} m from where the site file has it: mis-entered?"
        out.append(AnchorResult(aid, float(e), float(n), heights[aid], float(b), sigma, rms, moved, flag))
    return out


# -- geometry and live checks -------------------------------------------------------------------
def hdop_map(site, step: float = 1.0, max_range: float = 40.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """HDOP on a grid over the allowed building from the anchors in line of sight (walls
    block); inf where fewer than three anchors are usable. Returns (e grid, n grid, hdop)."""
    from fieldnav.core.geometry import count_crossings

    poly = site.allowed.polygon
    x0, y0, x1, y1 = poly.bounds
    es = np.arange(x0 + step / 2, x1, step)
    ns = np.arange(y0 + step / 2, y1, step)
    anchors = site.anchor_array()
    segs = site.wall_segments()
    import shapely

    ee, nn = np.meshgrid(es, ns)
    inside = shapely.contains_xy(poly, ee, nn)
    hd = np.full(ee.shape, np.inf)
    for (i, j) in zip(*np.nonzero(inside)):
        p = np.array([ee[i, j], nn[i, j]])
        d = anchors[:, :2] - p
        dist = np.hypot(d[:, 0], d[:, 1])
        walls = count_crossings(p[None, :].repeat(len(anchors), 0), anchors[:, :2], segs) if len(segs) else \
            np.zeros(len(anchors))
        use = (dist > 0.1) & (dist < max_range) & (np.asarray(walls) == 0)
        if use.sum() < 3:
            continue
        h = d[use] / dist[use, None]
        try:
            hd[i, j] = float(np.sqrt(np.trace(np.linalg.inv(h.T @ h))))
        except np.linalg.LinAlgError:
            continue
    return ee, nn, np.where(inside, hd, np.nan)


def live_check(position, measured: dict[str, float], site) -> list[tuple[str, float, float, float]]:
    """(anchor, measured, predicted, difference) for each range heard at ``position`` (e, n, u)."""
    e, n, u = position
    out = []
    for a in site.anchors:
        if a.id in measured:
            pred = math.dist((e, n, u), (a.e, a.n, a.u))
            out.append((a.id, measured[a.id], pred, measured[a.id] - pred))
    return out


# -- surveys recorded as sessions ----------------------------------------------------------------
def read_points(path) -> dict[str, tuple[float, float, float]]:
    """A survey points file: CSV ``name,e,n[,u]`` (local metres; u defaults to 1.2 m, a tag on a pole)."""
    from pathlib import Path

    out = {}
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as exc:
        raise SurveyError(f"{path}: {exc.strerror or exc}") from None
    for i, line in enumerate(lines, 1):
        f = [x.strip() for x in line.split(",")]
        if not line.strip() or line.lstrip().startswith("#") or f[0].lower() == "name":
            continue
        try:
            out[f[0]] = (float(f[1]), float(f[2]), float(f[3]) if len(f) > 3 and f[3] else 1.2)
        except (ValueError, IndexError):
            raise SurveyError(f"{path}: line {i} is not name,e,n[,u]") from None
    return out


def session_ranges(session, dwell_s: float = 60.0) -> dict[str, dict[str, list[float]]]:
    """Ranges heard at each survey point of a recorded session: the operator marks ``survey NAME``
    on arriving at a point; ranges until the next marker (at most ``dwell_s``) belong to it."""
    marks = []
    for _topic, d, t_ns in session.messages(topics=["/events"]):
        words = d["message"].split()
        if len(words) == 2 and words[0] == "survey":
            marks.append((t_ns / 1e9 - session.epoch_offset, words[1]))
    if not marks:
        raise SurveyError(f"{session.path.name}: no `survey NAME` markers: nothing says where the tag stood")
    marks.sort()
    out: dict[str, dict[str, list[float]]] = {}
    from fieldnav.core.messages import UwbRanges

    ends = [t for t, _ in marks[1:]] + [float("inf")]
    for msg in session.inputs():
        if not isinstance(msg, UwbRanges):
            continue
        for (t0, name), t1 in zip(marks, ends):
            if t0 <= msg.t < min(t1, t0 + dwell_s):
                for r in msg.ranges:
                    out.setdefault(name, {}).setdefault(r.anchor_id, []).append(r.range)
    return out


def solve_from_samples(points: dict[str, tuple[float, float, float]], samples: dict[str, dict[str, list[float]]],
                       site, noise: float = 0.05, tapes: list[tuple[str, str, float]] = ()) -> list[AnchorResult]:
    """Per-point range samples → robust means → the survey solution against ``site``'s anchors."""
    names = [n for n in points if n in samples]
    missing = [n for n in samples if n not in points]
    if missing:
        raise SurveyError(f"ranges recorded at {', '.join(missing)}, which the points file does not have")
    pts = np.array([points[n] for n in names], float)
    anchors = {a.id: a for a in site.anchors}
    ids = sorted({aid for n in names for aid in samples[n]} & anchors.keys())
    counts = [len(samples[n].get(aid, [])) for n in names for aid in ids]
    ranges = {aid: np.array([np.median(samples[n][aid]) if len(samples[n].get(aid, [])) >= 3 else np.nan
                             for n in names]) for aid in ids}
    per = max(1, int(np.median(counts))) if counts else 1
    return solve_survey(pts, ranges, {aid: anchors[aid].u for aid in ids},
                        {aid: (anchors[aid].e, anchors[aid].n) for aid in ids}, tapes=tapes,
                        noise=noise / math.sqrt(per))


def save_anchors(site, results: list[AnchorResult], path=None):
    """Write the surveyed anchor positions into the site file (heights kept as written; the file
    validated before it replaces the old one, which stays as ``*.bak``). Returns the new site."""
    from fieldnav.core.site import edit_anchors

    site_out, _ = edit_anchors(site.path, {r.id: (r.e, r.n, None) for r in results}, path)
    return site_out


def read_anchor_file(path, frame) -> tuple[dict[str, tuple[float, float, float | None]], str]:
    """Anchors from a CSV: ``id,e,n[,u]`` (local metres) or ``id,lat,lon[,u]`` (degrees, by the
    header); geodetic ones are converted to the site's ENU at once. A missing ``u`` is None (an
    anchor the site has keeps its height). A file without anchors is refused. Returns (anchors, kind)."""
    from pathlib import Path

    try:
        lines = [ln for ln in Path(path).read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    except OSError as exc:
        raise SurveyError(f"{path}: {exc.strerror or exc}") from None
    if not lines:
        raise SurveyError(f"{path}: empty")
    head = [h.strip().lower() for h in lines[0].split(",")]
    geo = "lat" in head and "lon" in head
    if not geo and not ("e" in head and "n" in head):
        raise SurveyError(f"{path}: the header must be id,e,n[,u] or id,lat,lon[,u]")
    col = {h: i for i, h in enumerate(head)}
    out = {}
    for i, ln in enumerate(lines[1:], 2):
        f = [x.strip() for x in ln.split(",")]
        try:
            a, b = float(f[col["lat" if geo else "e"]]), float(f[col["lon" if geo else "n"]])
            u = float(f[col["u"]]) if "u" in col and len(f) > col["u"] and f[col["u"]] else None
        except (ValueError, IndexError, KeyError):
            raise SurveyError(f"{path}: line {i} is not {','.join(head)}") from None
        if geo:
            e, n, _ = frame.to_enu(a, b)
            a, b = float(e), float(n)
        out[f[col.get("id", 0)]] = (a, b, u)
    if not out:
        raise SurveyError(f"{path}: a header but no anchors: nothing to write")
    return out, "geodetic" if geo else "local"


def read_ties(path, frame) -> tuple[np.ndarray, np.ndarray]:
    """Tie points ``name,x,y,lat,lon``: local survey coordinates and the same points' geodetic
    position (converted to site ENU) — for :func:`fit_similarity`."""
    from pathlib import Path

    local, enu = [], []
    for i, ln in enumerate(Path(path).read_text().splitlines(), 1):
        f = [x.strip() for x in ln.split(",")]
        if not ln.strip() or ln.startswith("#") or f[0].lower() == "name":
            continue
        try:
            x, y, lat, lon = (float(v) for v in f[1:5])
        except (ValueError, IndexError):
            raise SurveyError(f"{path}: line {i} is not name,x,y,lat,lon") from None
        e, n, _ = frame.to_enu(lat, lon)
        local.append((x, y))
        enu.append((float(e), float(n)))
    return np.array(local).reshape(-1, 2), np.array(enu).reshape(-1, 2)


def import_anchors(site, anchors: dict[str, tuple[float, float, float | None]], ties=None, path=None):
    """Put anchors (site ENU, or local coordinates tied by ``ties`` = (local, enu)) into the site
    file (see :func:`fieldnav.core.site.edit_anchors`); returns (site, the transform or None, the
    lines saying what was added or changed)."""
    from fieldnav.core.site import edit_anchors

    sim = None
    pts = dict(anchors)
    if ties is not None:
        sim = fit_similarity(*ties)
        for k, (e, n, u) in anchors.items():
            (x, y), = sim.apply([(e, n)])
            pts[k] = (float(x), float(y), u)
    new_site, changes = edit_anchors(site.path, pts, path)
    return new_site, sim, changes



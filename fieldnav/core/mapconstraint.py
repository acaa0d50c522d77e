"""The building constraint, one module for every back-end (DESIGN.md §1).

Every building interior is forbidden except the allowed (UWB) building. This module answers:
is a point forbidden (scalar, or vectorised for particles); what to do with a GNSS fix that
lands in a forbidden building (reject, or project to the nearest admissible boundary with
inflated noise); where to put a state that left the feasible region; how deep a point is inside
(a penalty for the factor graph); and how far the nearest façade is (multipath exposure).
Every decision comes back as a :class:`~fieldnav.core.messages.Gating` record.

Point tests use a raster (cells entirely free / entirely forbidden / on a boundary), with the
exact shapely test only for boundary cells, so a scalar test costs well under a microsecond.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.affinity
from scipy import ndimage
from shapely.geometry import Point
from shapely.geometry.base import BaseGeometry
from shapely.ops import nearest_points, unary_union

from fieldnav.core.geometry import count_crossings
from fieldnav.core.messages import Decision, Gating
from fieldnav.core.site import Site

_FREE, _FORBIDDEN, _EDGE, _ALLOWED = 0, 1, 2, 3


def _standard_samples(n: int = 512) -> np.ndarray:
    """Fixed 2-D samples with mean exactly 0 and covariance exactly I (symmetrised, then
    whitened), so a Gaussian that no building touches keeps its moments exactly."""
    z = np.random.default_rng(20261214).standard_normal((n, 2))
    z = np.vstack([z, -z])
    return z @ np.linalg.inv(np.linalg.cholesky(z.T @ z / len(z))).T


_STD_SAMPLES = _standard_samples()  # for MapConstraint.admissible_moments


@dataclass(frozen=True)
class FixCheck:
    """The outcome of checking one absolute fix against the map."""

    gating: Gating
    e: float
    n: float
    sigma_scale: float  # multiply the measurement sigma by this (1 if accepted)

    @property
    def usable(self) -> bool:
        return self.gating.decision is not Decision.REJECTED


class MapConstraint:
    """Feasibility tests and projections against the forbidden buildings of a site."""

    def __init__(
        self,
        site: Site,
        margin: float = 0.3,
        mode: str = "project",
        project_sigma_scale: float = 3.0,
        max_projection: float = 8.0,
        cell: float = 0.5,
    ) -> None:
        if mode not in ("reject", "project"):
            raise ValueError(f"map constraint mode must be 'reject' or 'project', not {mode!r}")
        self.mode = mode
        self.margin = margin
        self.project_sigma_scale = project_sigma_scale
        self.max_projection = max_projection
        polys = [b.polygon for b in site.forbidden]
        self.forbidden: BaseGeometry = unary_union(polys) if polys else shapely.geometry.Polygon()
        self.all_buildings: BaseGeometry = unary_union([b.polygon for b in site.buildings])
        shapely.prepare(self.forbidden)
        shapely.prepare(self.all_buildings)
        self._boundary = self.forbidden.boundary
        self._build_raster(cell)
        self._walls = site.wall_segments()  # outlines minus doorways, and interior walls
        self._wall_dist: np.ndarray | None = None  # built on first use (only the PF asks)

    # ----------------------------------------------------------------------------- raster
    def _build_raster(self, cell: float) -> None:
        if self.all_buildings.is_empty:
            self._grid = np.zeros((1, 1), np.uint8)
            self._which = np.zeros((1, 1), np.uint8)
            self._which_bytes = self._which.tobytes()
            self._dist = np.full((1, 1), 1e3)
            self._depth = np.zeros((1, 1))
            self._x0 = self._y0 = 0.0
            self._cell = 1e9
            return
        x0, y0, x1, y1 = self.all_buildings.bounds
        pad = 60.0
        extent = max(x1 - x0, y1 - y0) + 2 * pad
        cell = max(cell, extent / 3000.0)  # cap the raster at ~9 M cells for big maps
        self._x0, self._y0, self._cell = x0 - pad, y0 - pad, cell
        nx = int(math.ceil((x1 - x0 + 2 * pad) / cell))
        ny = int(math.ceil((y1 - y0 + 2 * pad) / cell))
        xs = self._x0 + (np.arange(nx) + 0.5) * cell
        ys = self._y0 + (np.arange(ny) + 0.5) * cell
        gx, gy = np.meshgrid(xs, ys)
        inside = shapely.contains_xy(self.forbidden, gx, gy)
        grid = np.where(inside, _FORBIDDEN, _FREE).astype(np.uint8)
        grid[self._edge_cells(grid.shape)] = _EDGE
        self._grid = grid
        any_building = shapely.contains_xy(self.all_buildings, gx, gy)
        which = np.where(inside, _FORBIDDEN, np.where(any_building, _ALLOWED, _FREE)).astype(np.uint8)
        which[(grid == _EDGE) | self._edge_cells(which.shape, self.all_buildings.boundary)] = _EDGE
        self._which = which  # which kind of building each cell is in (edge cells: the exact test)
        self._which_bytes = which.tobytes()  # the same for scalar lookups (a numpy scalar costs µs)
        self._dist = ndimage.distance_transform_edt(~any_building) * cell  # metres to any building
        self._depth = ndimage.distance_transform_edt(inside) * cell  # metres into a forbidden building

    def _edge_cells(self, shape: tuple[int, int], boundary: BaseGeometry | None = None) -> np.ndarray:
        """Cells an outline passes through or beside: the outlines' points every half cell,
        their cells, grown by one. Every other cell lies wholly on one side of every outline
        (its centre is more than a cell from any), so its centre's answer is exact; the edge
        cells get the exact test. (Testing each cell centre's distance to the outlines took
        84 s on the 446 buildings of central Helsinki; this takes a fraction of a second.)"""
        boundary = self._boundary if boundary is None else boundary
        mask = np.zeros(shape, bool)
        if boundary.is_empty:
            return mask
        pts = shapely.get_coordinates(shapely.segmentize(boundary, self._cell * 0.5))
        i, j = self._cell_index(pts[:, 0], pts[:, 1])
        ok = (i >= 0) & (i < shape[0]) & (j >= 0) & (j < shape[1])
        mask[i[ok], j[ok]] = True
        return ndimage.binary_dilation(mask, structure=np.ones((3, 3), bool))

    def _cell_index(self, e, n):
        i = np.floor((np.asarray(n) - self._y0) / self._cell).astype(np.int64)
        j = np.floor((np.asarray(e) - self._x0) / self._cell).astype(np.int64)
        return i, j

    # ----------------------------------------------------------------------------- tests
    def is_forbidden(self, e: float, n: float) -> bool:
        """True when (e, n) is inside a forbidden building."""
        i = int((n - self._y0) // self._cell)
        j = int((e - self._x0) // self._cell)
        if not (0 <= i < self._grid.shape[0] and 0 <= j < self._grid.shape[1]):
            return False
        g = self._grid[i, j]
        if g == _EDGE:
            return bool(shapely.contains_xy(self.forbidden, e, n))
        return bool(g == _FORBIDDEN)

    def forbidden_mask(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Vectorised :meth:`is_forbidden` for particle clouds."""
        e, n, g = self._codes(self._grid, e, n)
        out = g == _FORBIDDEN
        edge = g == _EDGE
        if edge.any():
            out[edge] = shapely.contains_xy(self.forbidden, e[edge], n[edge])
        return out

    def _codes(self, grid: np.ndarray, e, n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The points as float arrays and each one's code in ``grid`` (_FREE off the raster)."""
        e = np.asarray(e, dtype=float)
        n = np.asarray(n, dtype=float)
        i, j = self._cell_index(e, n)
        ok = (i >= 0) & (i < grid.shape[0]) & (j >= 0) & (j < grid.shape[1])
        g = np.zeros(e.shape, np.uint8)
        g[ok] = grid[i[ok], j[ok]]
        return e, n, g

    def depth_mask(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Metres each point lies inside a forbidden building (0 outside), at raster accuracy
        (half a cell): how sure the map is that a particle there is not where the walker is."""
        i, j = self._cell_index(np.asarray(e, dtype=float), np.asarray(n, dtype=float))
        h, w = self._depth.shape
        return self._depth[np.clip(i, 0, h - 1), np.clip(j, 0, w - 1)]

    def allowed_mask(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Inside the allowed building (a building, not a forbidden one); exact at the outlines
        as :meth:`forbidden_mask` is. (At raster accuracy the answer within half a cell of the
        outline differed from the exact test of :meth:`crossing_mask`: the wall rule asked at
        the very line a state was held on and took a walker leaving for one already outside.)"""
        e, n, g = self._codes(self._which, e, n)
        out = g == _ALLOWED
        edge = g == _EDGE
        if edge.any():
            ee, ne = e[edge], n[edge]
            out[edge] = shapely.contains_xy(self.all_buildings, ee, ne) & ~shapely.contains_xy(self.forbidden, ee, ne)
        return out

    def building_at(self, e: float, n: float) -> int:
        """1 inside a forbidden building, -1 inside the allowed one, 0 outside every building;
        exact at the outlines. Scalar, for the back-ends' every step and fix."""
        h, w = self._which.shape
        i = int((n - self._y0) // self._cell)
        j = int((e - self._x0) // self._cell)
        if not (0 <= i < h and 0 <= j < w):
            return 0
        g = self._which_bytes[i * w + j]
        if g == _EDGE:
            if shapely.contains_xy(self.forbidden, e, n):
                return 1
            return -1 if bool(shapely.contains_xy(self.all_buildings, e, n)) else 0
        return 1 if g == _FORBIDDEN else -1 if g == _ALLOWED else 0

    def crossing_mask(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """For steps p → q (N, 2): True where a step goes through a wall — a building's outline
        (its doorways are gaps) or an interior wall. People walk through doors, not walls.

        Vectorised for particle clouds: a step can only reach a wall if its two ends' distances
        to the nearest wall add up to no more than its length (triangle inequality, on a
        distance raster); only those steps are tested exactly, against the walls near them.
        """
        p = np.asarray(p, float).reshape(-1, 2)
        q = np.asarray(q, float).reshape(-1, 2)
        out = np.zeros(len(p), bool)
        if len(self._walls) == 0 or len(p) == 0:
            return out
        dist, x0, y0, cell = self._wall_distance()
        d = q - p
        reach = np.hypot(d[:, 0], d[:, 1]) + 2.0 * cell  # + the raster's error at both ends
        # Off the raster counts as its edge, which is the padding away from every wall.
        ends = np.concatenate([p, q])
        j = np.floor((ends[:, 0] - x0) * (1.0 / cell)).astype(np.int64)  # (np.floor_divide is 20× slower)
        i = np.floor((ends[:, 1] - y0) * (1.0 / cell)).astype(np.int64)
        at = dist[np.clip(i, 0, dist.shape[0] - 1), np.clip(j, 0, dist.shape[1] - 1)]
        cand = np.flatnonzero(at[: len(p)] + at[len(p):] <= reach)
        if len(cand) == 0:
            return out
        lo = np.minimum(p[cand], q[cand]).min(axis=0)
        hi = np.maximum(p[cand], q[cand]).max(axis=0)
        w = self._walls
        nearby = w[(np.maximum(w[:, 0], w[:, 2]) >= lo[0]) & (np.minimum(w[:, 0], w[:, 2]) <= hi[0])
                   & (np.maximum(w[:, 1], w[:, 3]) >= lo[1]) & (np.minimum(w[:, 1], w[:, 3]) <= hi[1])]
        if len(nearby):
            out[cand] = count_crossings(p[cand], q[cand], nearby) > 0
        return out

    def crosses_wall(self, e0: float, n0: float, e1: float, n1: float) -> bool:
        """Scalar :meth:`crossing_mask` for one step, with a fast exit when both ends are
        farther from every wall than the step is long (most steps of a walk)."""
        if len(self._walls) == 0:
            return False
        dist, x0, y0, cell = self._wall_distance()
        h, w = dist.shape
        i0, j0 = min(max(int((n0 - y0) // cell), 0), h - 1), min(max(int((e0 - x0) // cell), 0), w - 1)
        i1, j1 = min(max(int((n1 - y0) // cell), 0), h - 1), min(max(int((e1 - x0) // cell), 0), w - 1)
        if float(dist[i0, j0]) + float(dist[i1, j1]) > math.hypot(e1 - e0, n1 - n0) + 2.0 * cell:
            return False
        return bool(self.crossing_mask(np.array([e0, n0]), np.array([e1, n1]))[0])

    def _wall_distance(self) -> tuple[np.ndarray, float, float, float]:
        """Metres from each raster cell to the nearest wall (built on first use)."""
        if self._wall_dist is None:
            w = self._walls
            pad = 20.0
            x0, y0 = float(min(w[:, 0].min(), w[:, 2].min())) - pad, float(min(w[:, 1].min(), w[:, 3].min())) - pad
            x1, y1 = float(max(w[:, 0].max(), w[:, 2].max())) + pad, float(max(w[:, 1].max(), w[:, 3].max())) + pad
            cell = max(0.25, max(x1 - x0, y1 - y0) / 3000.0)
            grid = np.ones((int(math.ceil((y1 - y0) / cell)), int(math.ceil((x1 - x0) / cell))), bool)
            for ax, ay, bx, by in w:
                m = int(math.ceil(math.hypot(bx - ax, by - ay) / (0.5 * cell))) + 1
                tt = np.linspace(0.0, 1.0, m)
                grid[((ay + (by - ay) * tt - y0) // cell).astype(int), ((ax + (bx - ax) * tt - x0) // cell).astype(int)] = False
            self._wall_dist = (ndimage.distance_transform_edt(grid) * cell).astype(np.float32)
            self._wall_origin = (x0, y0, cell)
        return (self._wall_dist, *self._wall_origin)

    def facade_distance(self, e: float, n: float) -> float:
        """Metres from (e, n) to the nearest building of any kind (0 inside one), raster accuracy."""
        i = int((n - self._y0) // self._cell)
        j = int((e - self._x0) // self._cell)
        if not (0 <= i < self._dist.shape[0] and 0 <= j < self._dist.shape[1]):
            return 1e3
        return float(self._dist[i, j])

    def penetration(self, e: float, n: float) -> float:
        """How deep (metres) (e, n) lies inside a forbidden building; 0 outside. For FGO penalties."""
        if not self.is_forbidden(e, n):
            return 0.0
        return float(self._boundary.distance(Point(e, n)))

    # ----------------------------------------------------------------------------- actions
    def nearest_admissible(self, e: float, n: float) -> tuple[float, float]:
        """Nearest point outside every forbidden building, ``margin`` beyond its boundary."""
        p = Point(e, n)
        for _ in range(3):  # a push out of one building can land in a neighbour across an alley
            q = nearest_points(self._boundary, p)[0]
            dx, dy = q.x - p.x, q.y - p.y
            d = math.hypot(dx, dy)
            ux, uy = (dx / d, dy / d) if d > 1e-9 else (1.0, 0.0)
            cand = (q.x + ux * self.margin, q.y + uy * self.margin)
            if not self.is_forbidden(*cand):
                return cand
            p = Point(cand[0] + ux * self.margin, cand[1] + uy * self.margin)
        return (float(p.x), float(p.y))

    def constraint_for(self, e: float, n: float, cov: np.ndarray) -> tuple[np.ndarray, float] | None:
        """The half-plane a·p ≥ b a forbidden state should be moved onto, nearest in Mahalanobis terms.

        For a state inside a building, the boundary point nearest under the state's position
        covariance (not the Euclidean one) is where the walker most probably is: a filter whose
        along-track uncertainty is large slides along the façade instead of being pushed
        across it. Returns (a, b) with unit normal a, the margin included; None if not inside.
        """
        if not self.is_forbidden(e, n):
            return None
        try:
            chol = np.linalg.cholesky(np.asarray(cov, dtype=float) + 1e-9 * np.eye(2))
        except np.linalg.LinAlgError:
            return None
        w = np.linalg.inv(chol)
        poly = next((g for g in getattr(self.forbidden, "geoms", [self.forbidden]) if g.contains(Point(e, n))), None)
        if poly is None:
            return None
        whitened = shapely.affinity.affine_transform(poly.boundary, [w[0, 0], w[0, 1], w[1, 0], w[1, 1], 0.0, 0.0])
        pw = w @ np.array([e, n])
        qw = np.array(nearest_points(whitened, Point(*pw))[0].coords[0])
        nw = qw - pw
        if float(nw @ nw) < 1e-18:
            return None
        nw /= np.linalg.norm(nw)
        a = w.T @ nw  # the whitened half-plane nw·y ≥ nw·qw in world coordinates
        b = float(nw @ qw)
        norm = float(np.linalg.norm(a))
        return a / norm, b / norm + self.margin

    def admissible_moments(self, mean: np.ndarray, cov: np.ndarray, origin: np.ndarray | None = None,
                           min_share: float = 0.02) -> tuple[np.ndarray, np.ndarray] | None:
        """Mean and covariance of N(mean, cov) restricted to the admissible region, from a fixed
        set of :data:`_STD_SAMPLES` (deterministic, so runs repeat exactly). With ``origin``,
        also to what is reachable from it in a straight line without going through a wall: the
        side of a wall the walker was on.

        The admissible region is not convex: at a building's corner it is the union of the two
        half-planes beyond its faces, and a truncation on either face alone throws away the mass
        around the corner. A filter that turned a corner a few metres early kept walking into
        the building's end wall and was pushed back along its own track (GNSS-only walk, 7 m of
        along-track error in 7 s); the moments of what lies outside slide it round the corner.
        None when less than ``min_share`` of the mass is admissible (too few samples to trust).
        """
        try:
            chol = np.linalg.cholesky(np.asarray(cov, dtype=float) + 1e-9 * np.eye(2))
        except np.linalg.LinAlgError:
            return None
        pts = np.asarray(mean, dtype=float) + _STD_SAMPLES @ chol.T
        ok = ~self.forbidden_mask(pts[:, 0], pts[:, 1])
        if origin is not None:
            ok &= ~self.crossing_mask(np.broadcast_to(np.asarray(origin, float), pts.shape), pts)
        q = pts[ok]
        if len(q) < max(min_share * len(pts), 8):
            return None
        m = q.mean(axis=0)
        d = q - m
        return m, d.T @ d / len(q)

    def check_fix(self, t: float, e: float, n: float, estimator: str = "", source: str = "gnss") -> FixCheck:
        """Decide what to do with an absolute fix at (e, n).

        A fix inside a forbidden building is projected to the nearest admissible boundary, with
        inflated noise; one that would move too far is rejected. Nearest, not toward the
        estimator's own position: a fix moved toward the estimate confirms the estimate, so a
        filter on the wrong side of a building would keep itself there on its own projected fixes.
        """
        if not self.is_forbidden(e, n):
            return FixCheck(Gating(t, estimator, source, Decision.ACCEPTED, "outside forbidden buildings"), e, n, 1.0)
        if self.mode == "reject":
            return FixCheck(Gating(t, estimator, source, Decision.REJECTED, "fix inside a forbidden building"), e, n, 1.0)
        pe, pn = self.nearest_admissible(e, n)
        dist = math.hypot(pe - e, pn - n)
        if dist > self.max_projection:
            reason = f"fix {dist:.1f} m deep inside a forbidden building"
            return FixCheck(Gating(t, estimator, source, Decision.REJECTED, reason), e, n, 1.0)
        scale = self.project_sigma_scale * max(1.0, dist)
        reason = f"fix projected {dist:.1f} m out of a forbidden building"
        return FixCheck(Gating(t, estimator, source, Decision.PROJECTED, reason, extra={"distance": dist}), pe, pn, scale)

    def project_state(self, t: float, e: float, n: float, estimator: str = "") -> tuple[float, float, Gating | None]:
        """Move a state that left the feasible region back to its nearest admissible point."""
        if not self.is_forbidden(e, n):
            return e, n, None
        pe, pn = self.nearest_admissible(e, n)
        dist = math.hypot(pe - e, pn - n)
        g = Gating(t, estimator, "state", Decision.PROJECTED, f"state projected {dist:.2f} m out of a forbidden building",
                   extra={"distance": dist})
        return pe, pn, g

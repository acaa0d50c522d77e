"""The world a walk happens in, and the lossy map of it that the estimators get.

A :class:`World` holds the true geometry: buildings with heights and facade materials, the UWB
building's interior walls, pillars and shelving, its doorway and anchors, and the routes of the
three scenarios. :func:`random_world` draws one from a seed (DESIGN §5); :func:`world_from_site`
makes one around an existing site file (the demo site is one fixed world). :meth:`World.site`
is what a field team would have: OSM-style footprints off by 0.3-2 m, some interior walls and
every obstacle missing, anchors as surveyed. The simulator's own geometry lives here and in
:mod:`fieldnav.simulator.geometry`; it uses none of the estimators' map code.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from shapely import affinity
from shapely.geometry import LineString, Polygon, box

from fieldnav.core.frame import LocalFrame
from fieldnav.core.site import Anchor, Site, load_site, site_toml
from fieldnav.simulator.params import MATERIALS, SimParams, SiteParams

Waypoint = tuple[float, float, float]  # e, n, pause (s)


@dataclass
class Structure:
    """A building of the world: true footprint (ENU m), height and facade material."""

    id: str
    name: str
    polygon: Polygon
    height: float
    material: str = "concrete"


@dataclass
class World:
    """True geometry and routes; ``map_site`` is the site file the estimators get (or None: made)."""

    name: str
    seed: int | None
    frame: LocalFrame
    buildings: list[Structure]
    allowed: str
    walls: list[tuple[LineString, str]]  # interior walls and obstacle outlines, with material
    in_map: list[bool]  # per wall: does the site file have it
    doorways: list[LineString]
    anchors: list[Anchor]  # true positions
    routes: dict[str, list[Waypoint]]
    map_site: Site | None = None
    map_offsets: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # id -> de, dn, rot deg
    survey_error: np.ndarray | None = None  # (a, 3) site-file anchor minus true
    _cache: dict = field(default_factory=dict, repr=False, compare=False)  # geometry every walk shares

    @property
    def allowed_polygon(self) -> Polygon:
        return next(b.polygon for b in self.buildings if b.id == self.allowed)

    def doors(self) -> list[tuple[float, float]]:
        return [tuple(d.centroid.coords[0]) for d in self.doorways]

    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every radio-blocking segment (w, 4) with its attenuation and hard-NLOS flag: facades
        (minus doorways), interior walls and obstacles."""
        if "segments" not in self._cache:
            self._cache["segments"] = self._segments()
        return self._cache["segments"]

    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        segs, loss, hard = [], [], []

        def add(line: LineString, material: str) -> None:
            c = np.asarray(line.coords)
            att, kind = MATERIALS[material]
            for a, b in zip(c[:-1], c[1:]):
                segs.append((*a, *b))
                loss.append(att)
                hard.append(kind == "hard")

        for b in self.buildings:
            ring: LineString = LineString(b.polygon.exterior.coords)
            for d in self.doorways:
                ring = ring.difference(d.buffer(0.05, cap_style="flat"))
            material = "exterior" if b.id == self.allowed else b.material
            for part in getattr(ring, "geoms", [ring]):
                if isinstance(part, LineString) and not part.is_empty:
                    add(part, material)
        for line, material in self.walls:
            add(line, material)
        return np.array(segs, float).reshape(-1, 4), np.array(loss), np.array(hard, bool)

    def height_grid(self, cell: float = 1.0) -> HeightGrid:
        """Building heights on a grid, made once per world."""
        if ("grid", cell) not in self._cache:
            self._cache["grid", cell] = self._height_grid(cell)
        return self._cache["grid", cell]

    def _height_grid(self, cell: float) -> HeightGrid:
        polys = [b.polygon for b in self.buildings]
        x0, y0, x1, y1 = shapely.total_bounds(polys)
        pad = 150.0
        xs = np.arange(x0 - pad, x1 + pad, cell)
        ys = np.arange(y0 - pad, y1 + pad, cell)
        gx, gy = np.meshgrid(xs + cell / 2, ys + cell / 2)
        h = np.zeros(gx.shape)
        for b in self.buildings:
            inside = shapely.contains_xy(b.polygon, gx, gy)
            h = np.where(inside, np.maximum(h, b.height), h)
        return HeightGrid(xs[0], ys[0], cell, h)

    def indoor(self, e, n) -> np.ndarray:
        """Whether points are inside any building (the walker only enters the allowed one)."""
        return shapely.contains_xy(shapely.union_all([b.polygon for b in self.buildings]), e, n)

    def site(self) -> Site:
        """The site file the estimators get: made once per world, in a temporary folder."""
        if self.map_site is None:
            self.map_site = _write_map(self, Path(tempfile.mkdtemp(prefix="fieldnav-world-")))
        return self.map_site


@dataclass
class HeightGrid:
    """Building heights on a grid (metres): what blocks a satellite."""

    x0: float
    y0: float
    cell: float
    h: np.ndarray  # (ny, nx)

    def at(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        i = np.clip(((n - self.y0) / self.cell).astype(int), 0, self.h.shape[0] - 1)
        j = np.clip(((e - self.x0) / self.cell).astype(int), 0, self.h.shape[1] - 1)
        return self.h[i, j]


# -- the lossy map ------------------------------------------------------------------------------
def _write_map(world: World, folder: Path) -> Site:
    """Footprints as OSM has them (offset, rotated), kept walls, surveyed anchors; loaded back
    through the site loader, as a user's site would be."""
    rng = np.random.default_rng([world.seed if world.seed is not None else 7, 424242])
    p = SiteParams()
    feats = []
    for b in world.buildings:
        dist = rng.uniform(*p.map_offset)
        ang = rng.uniform(0, 2 * math.pi)
        rot = rng.uniform(-p.map_rotation_deg, p.map_rotation_deg)
        world.map_offsets[b.id] = (dist * math.sin(ang), dist * math.cos(ang), rot)
        poly = affinity.translate(affinity.rotate(b.polygon, rot, origin="centroid"),
                                  dist * math.sin(ang), dist * math.cos(ang))
        ring = np.asarray(poly.exterior.coords)
        lat, lon, _ = world.frame.to_geodetic(ring[:, 0], ring[:, 1], np.zeros(len(ring)))
        coords = [[round(float(x), 8), round(float(y), 8)] for x, y in zip(lon, lat)]
        feats.append({"type": "Feature", "id": b.id, "properties": {"@id": b.id, "building": "yes", "name": b.name},
                      "geometry": {"type": "Polygon", "coordinates": [coords]}})
    (folder / "buildings.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    err = rng.normal(0, p.anchor_survey_sd, (len(world.anchors), 3))
    world.survey_error = err
    anchors = [Anchor(a.id, float(a.e + d[0]), float(a.n + d[1]), float(a.u + d[2])) for a, d in zip(world.anchors, err)]
    walls = [w for (w, _m), keep in zip(world.walls, world.in_map) if keep and len(w.coords) == 2]
    # Survey points where the walks start, measured with the anchors (the same survey error).
    starts = [s for s in ("seamless", "outdoor", "indoor") if world.routes.get(s)]
    perr = rng.normal(0, p.anchor_survey_sd, (len(starts), 2))
    points = {f"{s}-start": (float(world.routes[s][0][0] + d[0]), float(world.routes[s][0][1] + d[1]))
              for s, d in zip(starts, perr)}
    lat, lon, h = world.frame.lat0, world.frame.lon0, world.frame.h0
    text = site_toml(world.name, lat, lon, h, "buildings.geojson", world.allowed, anchors, walls, world.doorways,
                     points)
    path = folder / "site.toml"
    path.write_text(text)
    return load_site(path)


# -- random worlds ------------------------------------------------------------------------------
def random_world(seed: int, params: SimParams | None = None) -> World:
    """A procedural city block around a UWB building (DESIGN §5), drawn from ``seed``."""
    p = (params or SimParams()).site
    rng = np.random.default_rng([seed, 1])
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    bw = [u(p.block_width) for _ in range(3)]
    bd = [u(p.block_depth) for _ in range(2)]
    s_ns = [u(p.street_width) for _ in range(2)]
    s_ew = u(p.street_width)
    xs = [0.0, bw[0] + s_ns[0], bw[0] + s_ns[0] + bw[1] + s_ns[1]]
    rows = [(-bd[0], 0.0), (s_ew, s_ew + bd[1])]
    shapes: list[tuple[Polygon, str, float, str]] = []  # polygon, name, height, material
    facade = lambda: str(rng.choice(["concrete", "brick", "glass", "concrete"]))  # noqa: E731
    # The UWB building: row 1, column 1, its front on the central street.
    uw = min(u(p.uwb_size), bw[1] - 1.0)
    ud = min(u(p.uwb_size), bd[1] - 1.0)
    ux0 = xs[1] + rng.uniform(0, bw[1] - uw)
    lab = box(ux0, s_ew, ux0 + uw, s_ew + ud)
    shapes.append((lab, "UWB building", u(p.uwb_height), "brick"))
    for part in _rest_of_block(box(xs[1], s_ew, xs[1] + bw[1], s_ew + bd[1]), lab, p, rng):
        shapes.append((part, "", u(p.height), facade()))
    plaza = rng.random() < 0.6
    for r, (y0, y1) in enumerate(rows):
        for c in range(3):
            if (r, c) == (1, 1) or ((r, c) == (0, 1) and plaza):
                continue
            for part in _split_block(box(xs[c], y0, xs[c] + bw[c], y1), p, rng):
                shapes.append((part, "", u(p.height), facade()))
    # The doorway: a gap in the Lab's street front.
    dw = u(p.door_width)
    dx = ux0 + rng.uniform(0.25, 0.75) * uw
    doorway = LineString([(dx - dw / 2, s_ew), (dx + dw / 2, s_ew)])
    inset = float(np.clip(0.15 * min(uw, ud), 2.5, 6.0))
    loop = (ux0 + inset, s_ew + inset, ux0 + uw - inset, s_ew + ud - inset)
    walls, in_map = _interior(lab, loop, p, rng)
    anchors = _anchors(lab, p, rng)
    side = u(p.sidewalk)
    routes = _routes(lab, loop, (dx, s_ew), rows, xs, bw, s_ew, side, plaza, rng)
    return _placed(seed, rng, shapes, walls, in_map, doorway, anchors, routes)


def _placed(seed: int, rng: np.random.Generator, shapes: list, walls: list, in_map: list, doorway: LineString,
            anchors: list, routes: dict) -> World:
    """The block rotated as a whole (streets are not north-aligned) and put on the globe."""
    theta = rng.uniform(-180.0, 180.0)
    tf = lambda g: affinity.rotate(g, theta, origin=(0, 0))  # noqa: E731
    c, s = math.cos(math.radians(theta)), math.sin(math.radians(theta))
    pt = lambda x, y: (c * x - s * y, s * x + c * y)  # noqa: E731
    frame = LocalFrame(float(rng.uniform(-55, 60)), float(rng.uniform(-170, 170)), float(rng.uniform(0, 300)))
    buildings = [Structure(f"way/{-(100 + i)}", name or f"Building {i}", tf(poly), h, m)
                 for i, (poly, name, h, m) in enumerate(shapes)]
    return World(
        name=f"world {seed}", seed=seed, frame=frame, buildings=buildings, allowed="way/-100",
        walls=[(tf(w), m) for w, m in walls], in_map=in_map, doorways=[tf(doorway)],
        anchors=[Anchor(a.id, *map(float, pt(a.e, a.n)), a.u) for a in anchors],
        routes={k: [(*pt(x, y), pause) for x, y, pause in v] for k, v in routes.items()})


def _split_block(block: Polygon, p: SiteParams, rng: np.random.Generator) -> list[Polygon]:
    x0, y0, x1, y1 = block.bounds
    if rng.random() >= p.split_chance or x1 - x0 < 35:
        return [block]
    cut = rng.uniform(x0 + 0.35 * (x1 - x0), x0 + 0.65 * (x1 - x0))
    gap = rng.uniform(*p.alley) / 2
    return [box(x0, y0, cut - gap, y1), box(cut + gap, y0, x1, y1)]


def _rest_of_block(block: Polygon, lab: Polygon, p: SiteParams, rng: np.random.Generator) -> list[Polygon]:
    """Neighbours of the Lab in its own block, with a passage between."""
    x0, y0, x1, y1 = block.bounds
    lx0, _, lx1, _ = lab.bounds
    out = []
    gap = rng.uniform(*p.alley)
    if lx0 - gap - x0 > 8:
        out.append(box(x0, y0, lx0 - gap, y1))
    if x1 - (lx1 + gap) > 8:
        out.append(box(lx1 + gap, y0, x1, y1))
    return out


def _interior(lab: Polygon, loop, p: SiteParams, rng: np.random.Generator):
    """Walls inside the loop (racks, partitions), pillars and shelving (never in the map)."""
    x0, y0, x1, y1 = loop
    ix0, iy0, ix1, iy1 = x0 + 1.5, y0 + 1.5, x1 - 1.5, y1 - 1.5
    walls: list[tuple[LineString, str]] = []
    in_map: list[bool] = []
    if ix1 - ix0 > 2 and iy1 - iy0 > 1:
        for _ in range(int(rng.integers(p.interior_walls[0], p.interior_walls[1] + 1))):
            y = rng.uniform(iy0, iy1)
            length = rng.uniform(0.4, 0.9) * (ix1 - ix0)
            xa = rng.uniform(ix0, ix1 - length)
            material = str(rng.choice(["drywall", "drywall", "steel", "concrete", "glass"]))
            walls.append((LineString([(xa, y), (xa + length, y)]), material))
            in_map.append(bool(rng.random() >= p.map_wall_missing))
        for _ in range(int(rng.integers(p.shelves[0], p.shelves[1] + 1))):
            ln = rng.uniform(3.0, 6.0)
            if ix1 - ix0 < ln + 0.5:
                continue
            xa, y = rng.uniform(ix0, ix1 - ln), rng.uniform(iy0, max(iy0, iy1 - 1.0))
            walls.append((LineString(box(xa, y, xa + ln, y + 0.8).exterior.coords), "steel"))
            in_map.append(False)
    lx0, ly0, lx1, ly1 = lab.bounds
    for _ in range(int(rng.integers(p.pillars[0], p.pillars[1] + 1))):
        s = rng.uniform(0.4, 0.6)
        for _try in range(20):
            cx, cy = rng.uniform(lx0 + 0.5, lx1 - 0.5), rng.uniform(ly0 + 0.5, ly1 - 0.5)
            ring = LineString([(x0, y0), (x1, y0), (x1, y1), (x0, y1), (x0, y0)])
            if ring.distance(shapely.Point(cx, cy)) > 1.2:
                walls.append((LineString(box(cx - s / 2, cy - s / 2, cx + s / 2, cy + s / 2).exterior.coords), "concrete"))
                in_map.append(False)
                break
    return walls, in_map


def _anchors(lab: Polygon, p: SiteParams, rng: np.random.Generator) -> list[Anchor]:
    """Anchors evenly round the walls just inside them, from a corner: as many as the site's
    count draws, and at least one per ``anchor_spacing`` of wall (an installer plans coverage)."""
    x0, y0, x1, y1 = lab.bounds
    m = 0.4
    ring = LineString([(x0 + m, y0 + m), (x1 - m, y0 + m), (x1 - m, y1 - m), (x0 + m, y1 - m), (x0 + m, y0 + m)])
    need = math.ceil(ring.length / p.anchor_spacing)
    n = int(np.clip(max(int(rng.integers(p.anchors[0], p.anchors[1] + 1)), need), p.anchors[0], p.anchors[1]))
    pts = [ring.interpolate(k * ring.length / n) for k in range(n)]
    return [Anchor(f"{0x0B01 + i:04X}", float(q.x), float(q.y), float(rng.uniform(*p.anchor_height)))
            for i, q in enumerate(pts)]


def _routes(lab, loop, door, rows, xs, bw, s_ew, side, plaza, rng) -> dict[str, list[Waypoint]]:
    x0, y0, x1, y1 = loop
    dx, dy = door
    inside = (dx, dy + min(3.0, (y0 - dy) + 0.5))
    ring = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    # Start the loop at the corner nearest the door, go round anticlockwise.
    k = int(np.argmin([math.hypot(x - dx, y - dy) for x, y in ring]))
    ring = ring[k:] + ring[:k]
    loop_pts = [(x, y, 0.0) for x, y in ring + ring[:1]]
    indoor = [(*ring[0], 0.0)] + loop_pts * 3
    # Outdoor: round a south-row block at sidewalk distance, twice (canyons on three sides).
    c = int(rng.choice([0, 2]))
    bx0, bx1 = xs[c] - side, xs[c] + bw[c] + side
    by0, by1 = rows[0][0] - side, rows[0][1] + side
    start_x = bx0 + 0.5 * (bx1 - bx0)
    around = [(bx1, by1, 0.0), (bx1, by0, 0.0), (bx0, by0, 0.0), (bx0, by1, 3.0), (start_x, by1, 0.0)]
    outdoor = [(start_x, by1, 0.0)] + around * 2
    # Seamless: the north sidewalk to the door, in, two loops, out, across the street, beyond.
    walk_in = float(rng.uniform(40.0, 60.0)) * (1 if rng.random() < 0.5 else -1)
    sy = s_ew - side
    seamless = [(dx - walk_in, sy, 0.0), (dx, sy, 0.0), (dx, dy, 0.0), (*inside, 0.0), (*ring[0], 0.0),
                *loop_pts[1:], (*inside, 2.0), (*ring[0], 0.0), *loop_pts[1:], (*inside, 0.0), (dx, dy, 0.0),
                (dx, sy, 0.0), (dx, side, 0.0)]
    if plaza:
        seamless += [(dx, rows[0][0] + 0.5 * (rows[0][1] - rows[0][0]), 0.0),
                     (xs[1] + 0.3 * bw[1], rows[0][0] + 0.5 * (rows[0][1] - rows[0][0]), 0.0)]
    else:
        seamless += [(dx + walk_in, side, 0.0)]
    line30 = [(xs[0], rows[0][0] - 15.0, 0.0), (xs[0] + 30.0, rows[0][0] - 15.0, 0.0)]
    return {"indoor": indoor, "outdoor": outdoor, "seamless": seamless, "line30": line30}


# -- the demo world -----------------------------------------------------------------------------
DEMO_HEIGHTS = {"way/-101": 8.0}  # the Lab; the halls and blocks get 14-30 m below


def world_from_site(site: Site, seed: int = 0) -> World:
    """A world around an existing site file: its buildings where the file says give or take a
    little (the file is the map), heights and facades drawn, a partition and pillars the file
    lacks. Routes are the demo site's hand-made ones (:mod:`fieldnav.simulator.scenarios`)."""
    from fieldnav.simulator.scenarios import demo_routes

    rng = np.random.default_rng([seed, 2])
    buildings = []
    for b in site.buildings:
        poly = b.polygon if isinstance(b.polygon, Polygon) else max(b.polygon.geoms, key=lambda g: g.area)
        shift = rng.uniform(0.2, 0.6)
        ang = rng.uniform(0, 2 * math.pi)
        true = affinity.translate(affinity.rotate(poly, rng.uniform(-0.5, 0.5), origin="centroid"),
                                  shift * math.sin(ang), shift * math.cos(ang))
        h = DEMO_HEIGHTS.get(b.osm_id) or float(rng.uniform(14.0, 30.0))
        buildings.append(Structure(b.osm_id, b.name, true, h, str(rng.choice(["concrete", "brick", "glass"]))))
    walls: list[tuple[LineString, str]] = [(w, "steel") for w in site.walls]
    in_map = [True] * len(walls)
    lab = next(x.polygon for x in buildings if x.id == site.allowed_id)
    lx0, ly0, lx1, ly1 = lab.bounds
    # A drywall partition near the back wall and pillars the site file does not know.
    walls.append((LineString([(lx0 + 0.3 * (lx1 - lx0), ly1 - 1.8), (lx0 + 0.7 * (lx1 - lx0), ly1 - 1.8)]), "drywall"))
    in_map.append(False)
    for cx, cy in ((lx0 + 0.5 * (lx1 - lx0), ly0 + 0.5 * (ly1 - ly0)), (lx0 + 2.0, ly0 + 0.5 * (ly1 - ly0))):
        walls.append((LineString(box(cx - 0.25, cy - 0.25, cx + 0.25, cy + 0.25).exterior.coords), "concrete"))
        in_map.append(False)
    survey = rng.normal(0, SiteParams().anchor_survey_sd, (len(site.anchors), 3))
    anchors = [Anchor(a.id, float(a.e - d[0]), float(a.n - d[1]), float(a.u - d[2])) for a, d in zip(site.anchors, survey)]
    return World(site.name, None, site.frame, buildings, site.allowed_id, walls, in_map, list(site.doorways),
                 anchors, demo_routes(), map_site=site, survey_error=survey)

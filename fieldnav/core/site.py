"""The site: ENU origin, building footprints, the one allowed building, UWB anchors, walls.

A site is a TOML file; footprints live beside it in any format :mod:`fieldnav.core.footprints`
reads. Everything here is converted once into the local ENU frame, so the rest of fieldnav
never sees lat/lon. Loading errors raise :class:`SiteError` with a one-line message.
"""

from __future__ import annotations

import math
import shutil
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Polygon
from shapely.geometry.base import BaseGeometry

from fieldnav.core.footprints import Footprint, MapFileError, load_footprints
from fieldnav.core.frame import LocalFrame
from fieldnav.core.paths import DEMO_SITE  # noqa: F401  (re-exported: where every caller looks for it)


class SiteError(ValueError):
    """A site file is unusable; the message is one line for the operator."""


@dataclass(frozen=True)
class Anchor:
    """A surveyed UWB anchor in the local frame (metres)."""

    id: str
    e: float
    n: float
    u: float

    @property
    def xyz(self) -> tuple[float, float, float]:
        return (self.e, self.n, self.u)


@dataclass(frozen=True)
class Building:
    """A footprint converted to ENU metres."""

    osm_id: str
    polygon: BaseGeometry  # Polygon or MultiPolygon, ENU metres
    name: str = ""


@dataclass
class Site:
    """Everything fieldnav knows about where the walk happens."""

    name: str
    frame: LocalFrame
    buildings: list[Building]
    allowed_id: str
    anchors: list[Anchor] = field(default_factory=list)
    walls: list[LineString] = field(default_factory=list)  # interior walls, ENU
    doorways: list[LineString] = field(default_factory=list)  # gaps in the allowed building's walls
    footprints: list[Footprint] = field(default_factory=list)  # lon/lat originals, for recording
    path: Path | None = None
    points: dict[str, tuple[float, float]] = field(default_factory=dict)  # named survey points, ENU

    @property
    def allowed(self) -> Building:
        return next(b for b in self.buildings if b.osm_id == self.allowed_id)

    @property
    def forbidden(self) -> list[Building]:
        return [b for b in self.buildings if b.osm_id != self.allowed_id]

    def anchor_array(self) -> np.ndarray:
        """Anchors as an (n, 3) array in site order."""
        return np.array([a.xyz for a in self.anchors], dtype=float).reshape(-1, 3)

    def blocking_walls(self) -> list[LineString]:
        """Lines that block UWB line of sight: building outlines (minus doorways) and interior walls."""
        lines: list[LineString] = list(self.walls)
        for b in self.buildings:
            for poly in getattr(b.polygon, "geoms", [b.polygon]):
                ring = LineString(poly.exterior.coords)
                for door in self.doorways:
                    ring = ring.difference(door.buffer(0.05, cap_style="flat"))
                lines.extend(getattr(ring, "geoms", [ring]))
        return [ln for ln in lines if isinstance(ln, LineString) and not ln.is_empty]

    def wall_segments(self) -> np.ndarray:
        """(w, 4) array of line-of-sight-blocking segments (x1, y1, x2, y2)."""
        segs = []
        for line in self.blocking_walls():
            c = np.asarray(line.coords)
            segs.extend(np.hstack([c[:-1], c[1:]]))
        return np.array(segs, dtype=float).reshape(-1, 4)


def load_site(path: str | Path) -> Site:
    """Load a site TOML (see maps/demo_site.toml for every key)."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SiteError(f"cannot read site file {path}: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise SiteError(f"{path.name}: not valid TOML ({exc})") from None
    try:
        origin = doc["origin"]
        frame = LocalFrame(float(origin["lat"]), float(origin["lon"]), float(origin.get("height", 0.0)))
        fp_conf = doc["footprints"]
        fp_path = path.parent / str(fp_conf["file"])
        allowed_id = str(fp_conf.get("allowed", "")).strip()
    except (KeyError, TypeError, ValueError) as exc:
        raise SiteError(f"{path.name}: missing or invalid key {exc}") from None
    try:
        footprints = load_footprints(fp_path)
    except MapFileError as exc:
        raise SiteError(f"{path.name}: {exc}") from None
    site = build_site(
        name=str(doc.get("site", {}).get("name", path.stem)),
        frame=frame,
        footprints=footprints,
        allowed_id=allowed_id,
        anchors=_parse_anchors(doc.get("anchors", []), path.name),
        walls=_parse_lines(doc.get("walls", []), path.name, "walls"),
        doorways=_parse_lines(doc.get("doorways", []), path.name, "doorways"),
    )
    site.path = path
    site.points = _parse_points(doc.get("points", []), path.name)
    return site


def build_site(
    name: str,
    frame: LocalFrame,
    footprints: list[Footprint],
    allowed_id: str,
    anchors: list[Anchor] | None = None,
    walls: list[LineString] | None = None,
    doorways: list[LineString] | None = None,
) -> Site:
    """Convert footprints to ENU and check the site makes sense."""
    if not allowed_id:
        raise SiteError(f"site {name!r} has no allowed building (set footprints.allowed)")
    buildings = [Building(f.osm_id, to_enu_geometry(frame, f.geometry), f.name) for f in footprints]
    if not any(b.osm_id == allowed_id for b in buildings):
        raise SiteError(f"site {name!r}: allowed building {allowed_id!r} is not among the footprints")
    return Site(name, frame, buildings, allowed_id, anchors or [], walls or [], doorways or [], footprints)


def to_enu_geometry(frame: LocalFrame, geom: BaseGeometry) -> BaseGeometry:
    """Project a lon/lat shapely geometry into the site's ENU metres."""

    def _fn(xy: np.ndarray) -> np.ndarray:
        e, n, _ = frame.to_enu(xy[:, 1], xy[:, 0])
        return np.column_stack([e, n])

    return shapely.transform(geom, _fn)


def _parse_anchors(items: list[dict], fname: str) -> list[Anchor]:
    anchors = []
    for i, a in enumerate(items):
        try:
            anchor = Anchor(str(a["id"]), float(a["e"]), float(a["n"]), float(a.get("u", 0.0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise SiteError(f"{fname}: anchor {i + 1} is incomplete or invalid ({exc})") from None
        if not all(math.isfinite(v) for v in anchor.xyz):
            raise SiteError(f"{fname}: anchor {anchor.id} has a non-finite coordinate")
        anchors.append(anchor)
    ids = [a.id for a in anchors]
    if len(set(ids)) != len(ids):
        raise SiteError(f"{fname}: duplicate anchor ids")
    return anchors


def _parse_points(items: list[dict], fname: str) -> dict[str, tuple[float, float]]:
    """Named survey points (``[[points]] name, e, n``): marks on the ground whose site
    coordinates are known, where a walk may start (``record --start NAME``)."""
    points: dict[str, tuple[float, float]] = {}
    for i, p in enumerate(items):
        try:
            name, e, n = str(p["name"]).strip(), float(p["e"]), float(p["n"])
        except (KeyError, TypeError, ValueError) as exc:
            raise SiteError(f"{fname}: survey point {i + 1} needs name, e and n ({exc})") from None
        if not name or not (math.isfinite(e) and math.isfinite(n)):
            raise SiteError(f"{fname}: survey point {i + 1} needs a name and finite e, n")
        if name in points:
            raise SiteError(f"{fname}: two survey points named {name!r}")
        points[name] = (e, n)
    return points


def _parse_lines(items: list[dict], fname: str, what: str) -> list[LineString]:
    lines = []
    for i, w in enumerate(items):
        try:
            a, b = (float(w["from"][0]), float(w["from"][1])), (float(w["to"][0]), float(w["to"][1]))
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise SiteError(f"{fname}: {what} entry {i + 1} needs from = [e, n] and to = [e, n] ({exc})") from None
        lines.append(LineString([a, b]))
    return lines


def polygons_of(geom: BaseGeometry) -> list[Polygon]:
    """The polygons of a Polygon or MultiPolygon."""
    if isinstance(geom, MultiPolygon):
        return list(geom.geoms)
    return [geom] if isinstance(geom, Polygon) else []


def site_toml(name: str, lat: float, lon: float, height: float, footprints_file: str, allowed: str,
              anchors: list[Anchor] = (), walls: list[LineString] = (), doorways: list[LineString] = (),
              points: dict[str, tuple[float, float]] | None = None) -> str:
    """A site file's text (the keys of maps/demo_site.toml)."""
    def q(s: str) -> str:
        return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'

    out = [f"[site]\nname = {q(name)}\n", f"[origin]\nlat = {lat!r}\nlon = {lon!r}\nheight = {height!r}\n",
           f"[footprints]\nfile = {q(footprints_file)}\nallowed = {q(allowed)}\n"]
    for what, lines in (("doorways", doorways), ("walls", walls)):
        for ln in lines:
            (a, b) = list(ln.coords)[:2]
            out.append(f"[[{what}]]\nfrom = [{a[0]!r}, {a[1]!r}]\nto = [{b[0]!r}, {b[1]!r}]\n")
    for a in anchors:
        out.append(f"[[anchors]]\nid = {q(a.id)}\ne = {a.e!r}\nn = {a.n!r}\nu = {a.u!r}\n")
    for pname, (e, n) in (points or {}).items():
        out.append(f"[[points]]\nname = {q(pname)}\ne = {e!r}\nn = {n!r}\n")
    return "\n".join(out)


DEFAULT_ANCHOR_HEIGHT = 2.5  # m: a new anchor given without a height (ceiling mount)


def edit_anchors(path: str | Path, anchors: dict[str, tuple[float, float, float | None]],
                 out: str | Path | None = None) -> tuple[Site, list[str]]:
    """Set anchors (id: e, n, u; u None keeps the anchor's height) in the site file at ``path``
    and write it to ``out`` (default: the same file), keeping everything else as the user wrote
    it — comments, order, layout (tomlkit round trip). An anchor the file has is changed in
    place; a new one is appended. The file replaced is kept as ``*.bak``; nothing is written
    when nothing changes. Returns the new site and one line per anchor added or changed."""
    import tomlkit

    path = Path(path)
    out = Path(out) if out is not None else path
    if not anchors:
        raise SiteError("no anchors given: nothing written")
    try:
        doc = tomlkit.parse(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise SiteError(f"cannot read site file {path}: {exc.strerror or exc}") from None
    except (tomlkit.exceptions.TOMLKitError, UnicodeDecodeError) as exc:
        raise SiteError(f"{path.name}: not valid TOML ({exc})") from None
    if "anchors" not in doc:
        doc.append("anchors", tomlkit.aot())
    table = {str(t.get("id")): t for t in doc["anchors"]}
    changes = []
    for aid, (e, n, u) in anchors.items():
        t = table.get(aid)
        if t is None:
            u = DEFAULT_ANCHOR_HEIGHT if u is None else u
            new = tomlkit.table()
            new.update({"id": aid, "e": round(float(e), 4), "n": round(float(n), 4), "u": round(float(u), 4)})
            doc["anchors"].append(new)
            changes.append(f"+ {aid:<8} e {e:8.3f}  n {n:8.3f}  u {u:5.2f}  (new)")
            continue
        old = (float(t.get("e", 0.0)), float(t.get("n", 0.0)), float(t.get("u", 0.0)))
        u = old[2] if u is None else u
        if max(abs(e - old[0]), abs(n - old[1]), abs(u - old[2])) < 5e-4:
            continue
        t["e"], t["n"], t["u"] = round(float(e), 4), round(float(n), 4), round(float(u), 4)
        moved = math.dist(old, (e, n, u))
        changes.append(f"~ {aid:<8} e {old[0]:8.3f} → {e:8.3f}  n {old[1]:8.3f} → {n:8.3f}  "
                       f"u {old[2]:5.2f} → {u:5.2f}  (moved {moved:.3f} m)")
    if not changes and out == path:
        return load_site(path), []
    if out.exists():
        shutil.copy2(out, out.with_name(out.name + ".bak"))
    return save_site(out, tomlkit.dumps(doc)), changes


def save_site(path: str | Path, text: str) -> Site:
    """Validate a site file's text by loading it, then write it (never a broken file in place)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise SiteError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        site = load_site(tmp)
    except SiteError:
        tmp.unlink(missing_ok=True)
        raise
    tmp.replace(path)
    site.path = path
    return site

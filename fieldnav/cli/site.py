"""`fieldnav site new | show`: a site file from the command line, and what one holds.

A site is a footprints file (GeoJSON, Overpass JSON or OSM XML), an origin, the one building the
walker may enter, and optionally anchors, walls and doorways (maps/demo_site.toml shows every
key). ``site new`` writes one after checking it loads; every refusal is one line and leaves no
file behind. ``site show`` lists it and draws it small.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("site", help="make a site file from footprints (site new), or show one (site show)")
    ss = p.add_subparsers(dest="site_action", required=True)
    n = ss.add_parser("new", help="write a site file: footprints, origin, the allowed building, anchors, walls")
    n.add_argument("output", help="the site file to write (.toml)")
    n.add_argument("--footprints", required=True, help="GeoJSON, Overpass JSON or OSM XML of the buildings")
    n.add_argument("--allowed", required=True, help="the building the walker may enter: its id or its name")
    n.add_argument("--origin", help="LAT,LON[,HEIGHT] of the local frame (default: the allowed building's centre)")
    n.add_argument("--name", help="the site's name (default: the file's stem)")
    n.add_argument("--anchors", help="CSV of anchors: id,e,n[,u] in site metres or id,lat,lon[,u]")
    n.add_argument("--doorway", action="append", default=[], metavar="E1,N1,E2,N2", help="a doorway (repeatable)")
    n.add_argument("--wall", action="append", default=[], metavar="E1,N1,E2,N2", help="an interior wall (repeatable)")
    n.add_argument("--force", action="store_true", help="replace an existing file (kept as .bak)")
    n.set_defaults(func=_cmd_new)
    s = ss.add_parser("show", help="a site's buildings, anchors, walls and doorways, and a small map")
    s.add_argument("site_file", metavar="SITE")
    s.set_defaults(func=_cmd_show)


class _Refused(Exception):
    """One line for the operator; nothing was written."""


def _cmd_new(args: argparse.Namespace) -> int:
    try:
        text, site = _build(args)
    except _Refused as exc:
        print(f"fieldnav site new: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.output}: {site.name}, {len(site.buildings)} buildings, allowed {site.allowed_id}"
          f" ({_named(site)}), {len(site.anchors)} anchors, {len(site.walls)} walls, {len(site.doorways)} doorways")
    return 0


def _build(args: argparse.Namespace):
    import shutil

    from fieldnav.core.footprints import MapFileError, load_footprints
    from fieldnav.core.frame import LocalFrame
    from fieldnav.core.site import Anchor, SiteError, save_site, site_toml

    out = Path(args.output)
    if out.is_dir():
        raise _Refused(f"{out} is a folder: give the site file's name")
    if out.exists() and not args.force:
        raise _Refused(f"{out} exists: give another name, or --force to replace it (the old one kept as .bak)")
    try:
        footprints = load_footprints(args.footprints)
    except MapFileError as exc:
        raise _Refused(str(exc)) from None
    if not footprints:
        raise _Refused(f"{args.footprints}: no building footprints in it")
    allowed = _pick(footprints, args.allowed)
    lat, lon, height = _origin(args.origin, allowed)
    frame = LocalFrame(lat, lon, height)
    anchors = _anchors(args.anchors, frame, footprints) if args.anchors else {}
    doorways = [_segment(v, "--doorway") for v in args.doorway]
    walls = [_segment(v, "--wall") for v in args.wall]
    fp = Path(args.footprints).resolve()
    try:
        fp = fp.relative_to(out.resolve().parent)
    except ValueError:
        pass
    text = site_toml(args.name or out.stem, lat, lon, height, str(fp), allowed.osm_id,
                     [Anchor(a, e, n, u) for a, (e, n, u) in anchors.items()], walls, doorways)
    if out.exists():
        shutil.copy2(out, out.with_name(out.name + ".bak"))
    try:
        site = save_site(out, text)
    except SiteError as exc:
        raise _Refused(str(exc)) from None
    return text, site


def _pick(footprints, key: str):
    """The allowed building by id (``way/12`` or ``12``) or by name (case-insensitive, unique)."""
    key = key.strip()
    by_id = [f for f in footprints if f.osm_id == key or f.osm_id.split("/")[-1] == key]
    if len(by_id) == 1:
        return by_id[0]
    by_name = [f for f in footprints if f.name and f.name.lower() == key.lower()]
    if len(by_name) == 1:
        return by_name[0]
    if len(by_name) > 1:
        raise _Refused(f"{len(by_name)} buildings are named {key!r}: give one's id ("
                       + ", ".join(f.osm_id for f in by_name[:6]) + ")")
    near = [f"{f.osm_id} {f.name}".strip() for f in footprints if key.lower() in f"{f.osm_id} {f.name}".lower()]
    hint = f"; did you mean {', '.join(near[:4])}?" if near else \
        f" ({len(footprints)} buildings: `fieldnav site show` on the footprints file lists them)"
    raise _Refused(f"no building {key!r} in the footprints{hint}")


def _origin(text: str | None, allowed) -> tuple[float, float, float]:
    from shapely.geometry import Point

    if text is None:
        c = allowed.geometry.representative_point()
        return round(c.y, 7), round(c.x, 7), 0.0
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals):
        raise _Refused(f"--origin {text!r}: give LAT,LON or LAT,LON,HEIGHT in degrees and metres")
    lat, lon = vals[0], vals[1]
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise _Refused(f"--origin {text!r}: latitude must be within ±90°, longitude within ±180°")
    b = allowed.geometry
    if b.distance(Point(lon, lat)) > 0.05:  # degrees: a few km — an origin nowhere near the site
        raise _Refused(f"--origin {text!r} is far from the allowed building (at {b.centroid.y:.5f}, "
                       f"{b.centroid.x:.5f}): latitude first, then longitude")
    return lat, lon, vals[2] if len(vals) == 3 else 0.0


def _anchors(path: str, frame, footprints) -> dict:
    from shapely.geometry import Point

    from fieldnav.core.site import DEFAULT_ANCHOR_HEIGHT, to_enu_geometry
    from fieldnav.sensing.survey import SurveyError, read_anchor_file

    try:
        found, _ = read_anchor_file(path, frame)
    except SurveyError as exc:
        raise _Refused(str(exc)) from None
    shapes = [to_enu_geometry(frame, f.geometry) for f in footprints]
    outside = [a for a, (e, n, _) in found.items() if not any(s.buffer(1.0).contains(Point(e, n)) for s in shapes)]
    if outside:
        raise _Refused(f"{path}: anchor{'s' if len(outside) > 1 else ''} {', '.join(outside[:6])} "
                       "outside every footprint (wrong columns, or lat/lon swapped?)")
    return {a: (e, n, DEFAULT_ANCHOR_HEIGHT if u is None else u) for a, (e, n, u) in found.items()}


def _segment(text: str, flag: str):
    from shapely.geometry import LineString

    try:
        e1, n1, e2, n2 = (float(v) for v in text.split(","))
    except ValueError:
        raise _Refused(f"{flag} {text!r}: give E1,N1,E2,N2 in site metres") from None
    if (e1, n1) == (e2, n2):
        raise _Refused(f"{flag} {text!r}: its two ends are the same point")
    return LineString([(e1, n1), (e2, n2)])


def _named(site) -> str:
    b = next(b for b in site.buildings if b.osm_id == site.allowed_id)
    return b.name or "no name"


def _cmd_show(args: argparse.Namespace) -> int:
    """A site file, or a footprints file (its buildings, to pick the allowed one from)."""
    from fieldnav.core.footprints import MapFileError, load_footprints
    from fieldnav.core.site import SiteError, load_site

    path = Path(args.site_file)
    try:
        if path.suffix.lower() == ".toml":
            print(show_text(load_site(path)))
        else:
            print(footprints_text(load_footprints(path), path.name))
    except (SiteError, MapFileError) as exc:
        print(f"fieldnav site show: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `fieldnav site show … | head`
        sys.stdout = open(os.devnull, "w")
    return 0


def footprints_text(footprints, name: str) -> str:
    """A footprints file's buildings: id, name and size, largest first."""
    from fieldnav.core.frame import LocalFrame
    from fieldnav.core.site import to_enu_geometry

    if not footprints:
        return f"{name}: no building footprints"
    c = footprints[0].geometry.representative_point()
    frame = LocalFrame(c.y, c.x)
    rows = []
    for f in footprints:
        g = to_enu_geometry(frame, f.geometry)
        x0, y0, x1, y1 = g.bounds
        rows.append((g.area, f"  {f.osm_id:<22} {(f.name or '–')[:26]:<26} {x1 - x0:6.1f} × {y1 - y0:<6.1f} {g.area:9.0f}"))
    rows.sort(key=lambda r: -r[0])
    return "\n".join([f"{name}: {len(footprints)} buildings (--allowed takes an id or a unique name)",
                      "  id                     name                        size (m)      area (m²)",
                      *(r for _, r in rows)])


def show_text(site, width: int = 64, height: int = 18) -> str:
    """The site as text: its frame, buildings (the allowed one marked ●), anchors, walls,
    doorways, and a Braille map of the allowed building and what is near it."""
    f = site.frame
    lines = [f"{site.name}: origin {f.lat0:.7f}, {f.lon0:.7f}, {f.h0:.1f} m; {len(site.buildings)} buildings",
             "", "  id                     name                        size (m)      area (m²)"]
    for b in sorted(site.buildings, key=lambda b: (b.osm_id != site.allowed_id, b.osm_id)):
        x0, y0, x1, y1 = b.polygon.bounds
        mark = "●" if b.osm_id == site.allowed_id else " "
        lines.append(f"{mark} {b.osm_id:<22} {(b.name or '–')[:26]:<26} {x1 - x0:6.1f} × {y1 - y0:<6.1f} "
                     f"{b.polygon.area:9.0f}")
    none = "anchors: none (fieldnav anchors ANCHORS.csv --site SITE adds them)"
    lines += ["", f"anchors ({len(site.anchors)}):" if site.anchors else none]
    lines += [f"  {a.id:<10} e {a.e:8.2f}  n {a.n:8.2f}  u {a.u:5.2f}" for a in site.anchors]
    for what, segs in (("walls", site.walls), ("doorways", site.doorways)):
        lines.append(f"{what} ({len(segs)}):" if segs else f"{what}: none")
        for s in segs:
            (a, b), length = list(s.coords)[:2], s.length
            lines.append(f"  ({a[0]:.2f}, {a[1]:.2f}) – ({b[0]:.2f}, {b[1]:.2f})  {length:.1f} m")
    return "\n".join(lines + ["", *_map(site, width, height)])


def _map(site, width: int, height: int) -> list[str]:
    import numpy as np

    from screens.braille import BrailleCanvas, outline_points, scale_bar

    allowed = next(b for b in site.buildings if b.osm_id == site.allowed_id)
    x0, y0, x1, y1 = allowed.polygon.buffer(15.0).bounds
    mpc = max((x1 - x0) / width, (y1 - y0) / (2 * height), 0.1)
    layers: dict[str, list] = {"building": [], "allowed": [], "wall": []}
    for b in site.buildings:
        for poly in getattr(b.polygon, "geoms", [b.polygon]):
            layers["allowed" if b is allowed else "building"].append(np.asarray(poly.exterior.coords)[:, :2])
    layers["wall"] = [np.asarray(w.coords)[:, :2] for w in site.walls]
    canvas = BrailleCanvas(width, height, ((x0 + x1) / 2, (y0 + y1) / 2), mpc)
    mark = allowed.polygon.representative_point()
    labels = [(mark.x, mark.y, "●", "allowed")] + [(a.e, a.n, "A", "anchor") for a in site.anchors]
    rows = canvas.render({k: outline_points(v) for k, v in layers.items()}, labels)
    return ["".join(text for text, _ in row).rstrip() for row in rows] + \
        [f"{scale_bar(mpc)}   ● the allowed building   A anchor   N ↑"]

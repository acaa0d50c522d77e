"""Building footprints from OpenStreetMap exports: GeoJSON, Overpass JSON and OSM XML.

Overpass Turbo exports GeoJSON; the Overpass API answers JSON (with or without inline
``geometry``) or XML. All three end up as :class:`Footprint` records in lon/lat. Multipolygon
relations are assembled from their member ways (outer and inner rings, so courtyards stay
holes). Anything unreadable raises :class:`MapFileError` with a one-line reason.
"""

from __future__ import annotations

import gzip
import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from shapely import make_valid
from shapely.geometry import LineString, MultiPolygon, Polygon, shape
from shapely.geometry.base import BaseGeometry
from shapely.ops import linemerge, polygonize, unary_union


class MapFileError(ValueError):
    """A map file could not be read; the message is one line meant for the operator."""


@dataclass(frozen=True)
class Footprint:
    """One building outline in lon/lat degrees (x = lon, y = lat)."""

    osm_id: str
    geometry: BaseGeometry  # Polygon or MultiPolygon
    name: str = ""
    tags: dict[str, str] = field(default_factory=dict, compare=False, repr=False)


def load_footprints(path: str | Path) -> list[Footprint]:
    """Read every building footprint from ``path`` (format sniffed from content, .gz allowed)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise MapFileError(f"cannot read map file {path}: {exc.strerror or exc}") from None
    if raw[:2] == b"\x1f\x8b":
        try:
            raw = gzip.decompress(raw)
        except (OSError, EOFError) as exc:
            raise MapFileError(f"{path.name}: corrupt gzip data ({exc})") from None
    return parse_footprints(raw, name=path.name)


def parse_footprints(raw: bytes, name: str = "map") -> list[Footprint]:
    """Parse footprints from bytes of GeoJSON, Overpass JSON or OSM XML."""
    text = raw.lstrip()
    if not text:
        raise MapFileError(f"{name}: the file is empty")
    if text[:1] == b"<":
        result = _from_osm_xml(text, name)
    elif text[:1] in (b"{", b"["):
        try:
            doc = json.loads(text)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise MapFileError(f"{name}: not valid JSON ({exc})") from None
        if isinstance(doc, dict) and "elements" in doc:
            result = _from_osm_elements(doc["elements"], name)
        elif isinstance(doc, dict) and doc.get("type") in ("FeatureCollection", "Feature"):
            result = _from_geojson(doc, name)
        else:
            raise MapFileError(f"{name}: JSON is neither GeoJSON nor an Overpass response")
    else:
        raise MapFileError(f"{name}: unknown map format (expected GeoJSON, Overpass JSON or OSM XML)")
    if not result:
        raise MapFileError(f"{name}: no building footprints found")
    return result


def _clean(geom: BaseGeometry) -> BaseGeometry | None:
    """Repair self-intersections and keep only the areal part."""
    if geom.is_empty:
        return None
    if not geom.is_valid:
        geom = make_valid(geom)
    polys = [g for g in getattr(geom, "geoms", [geom]) if isinstance(g, (Polygon, MultiPolygon))]
    if not polys:
        return None
    merged = unary_union(polys)
    return merged if not merged.is_empty and merged.area > 0 else None


def _is_building(tags: dict[str, Any]) -> bool:
    value = tags.get("building")
    return value is not None and str(value).lower() != "no"


def _from_geojson(doc: dict[str, Any], name: str) -> list[Footprint]:
    features = doc["features"] if doc.get("type") == "FeatureCollection" else [doc]
    if not isinstance(features, list):
        raise MapFileError(f"{name}: GeoJSON 'features' is not a list")
    out: list[Footprint] = []
    for i, feat in enumerate(features):
        if not isinstance(feat, dict) or not isinstance(feat.get("geometry"), dict):
            continue
        if feat["geometry"].get("type") not in ("Polygon", "MultiPolygon"):
            continue
        props = feat.get("properties") or {}
        # Overpass Turbo puts tags at top level of properties; some exporters nest them.
        tags = props.get("tags") if isinstance(props.get("tags"), dict) else props
        if "building" in tags and not _is_building(tags):
            continue
        try:
            geom = _clean(shape(feat["geometry"]))
        except (ValueError, TypeError, AttributeError, IndexError) as exc:
            raise MapFileError(f"{name}: feature {i} has broken geometry ({exc})") from None
        if geom is None:
            continue
        osm_id = feat.get("id") or props.get("@id") or props.get("id")
        out.append(Footprint(str(osm_id) if osm_id else f"feature/{i}", geom, str(tags.get("name", "")),
                             _str_tags(tags)))
    return _named_ids(out)


def _named_ids(footprints: list[Footprint]) -> list[Footprint]:
    """A feature without an id is known by its name when no other building has that name (a
    site file names its allowed building by id: ``Lab`` survives an edit of the file that moves
    features about, ``feature/7`` does not), else by its place in the file, ``feature/K``."""
    count: dict[str, int] = {}
    for f in footprints:
        count[f.name] = count.get(f.name, 0) + 1
    return [replace(f, osm_id=f.name) if f.osm_id.startswith("feature/") and f.name and count[f.name] == 1
            and not any(g.osm_id == f.name for g in footprints) else f for f in footprints]


def _str_tags(tags: dict[str, Any]) -> dict[str, str]:
    return {str(k): str(v) for k, v in tags.items() if not isinstance(v, (dict, list))}


def _from_osm_xml(text: bytes, name: str) -> list[Footprint]:
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise MapFileError(f"{name}: not valid OSM XML ({exc})") from None
    elements: list[dict[str, Any]] = []
    for el in root:
        tags = {t.get("k"): t.get("v") for t in el.findall("tag")}
        if el.tag == "node":
            elements.append({"type": "node", "id": el.get("id"), "lat": el.get("lat"), "lon": el.get("lon")})
        elif el.tag == "way":
            nds = [nd.get("ref") for nd in el.findall("nd")]
            elements.append({"type": "way", "id": el.get("id"), "nodes": nds, "tags": tags})
        elif el.tag == "relation":
            members = [
                {"type": m.get("type"), "ref": m.get("ref"), "role": m.get("role", "")}
                for m in el.findall("member")
            ]
            elements.append({"type": "relation", "id": el.get("id"), "members": members, "tags": tags})
    return _from_osm_elements(elements, name)


def _from_osm_elements(elements: list[Any], name: str) -> list[Footprint]:
    """Build footprints from OSM elements (Overpass JSON or the XML translated to it)."""
    if not isinstance(elements, list):
        raise MapFileError(f"{name}: 'elements' is not a list")
    nodes: dict[str, tuple[float, float]] = {}
    ways: dict[str, list[tuple[float, float]]] = {}
    try:
        for el in elements:
            if el.get("type") == "node":
                nodes[str(el["id"])] = (float(el["lon"]), float(el["lat"]))
        for el in elements:
            if el.get("type") == "way":
                ways[str(el["id"])] = _way_coords(el, nodes)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise MapFileError(f"{name}: malformed OSM element ({exc!r})") from None
    out: list[Footprint] = []
    for el in elements:
        tags = el.get("tags") or {}
        if not _is_building(tags):
            continue
        if el.get("type") == "way":
            coords = ways.get(str(el["id"]), [])
            if len(coords) >= 4 and coords[0] == coords[-1]:
                geom = _clean(Polygon(coords))
                if geom is not None:
                    out.append(Footprint(f"way/{el['id']}", geom, str(tags.get("name", "")), _str_tags(tags)))
        elif el.get("type") == "relation":
            geom = _assemble_relation(el, ways)
            if geom is not None:
                out.append(Footprint(f"relation/{el['id']}", geom, str(tags.get("name", "")), _str_tags(tags)))
    return out


def _way_coords(el: dict[str, Any], nodes: dict[str, tuple[float, float]]) -> list[tuple[float, float]]:
    if el.get("geometry"):
        return [(float(p["lon"]), float(p["lat"])) for p in el["geometry"] if p]
    return [nodes[str(n)] for n in el.get("nodes", []) if str(n) in nodes]


def _assemble_relation(el: dict[str, Any], ways: dict[str, list[tuple[float, float]]]) -> BaseGeometry | None:
    """Outer rings minus inner rings, from member ways that may each be a piece of a ring."""
    rings: dict[str, list[LineString]] = {"outer": [], "inner": []}
    for m in el.get("members", []):
        if m.get("type") != "way":
            continue
        coords = ways.get(str(m.get("ref")))
        if coords is None and m.get("geometry"):
            coords = [(float(p["lon"]), float(p["lat"])) for p in m["geometry"] if p]
        if coords and len(coords) >= 2:
            role = "inner" if m.get("role") == "inner" else "outer"
            rings[role].append(LineString(coords))
    if not rings["outer"]:
        return None
    outer = unary_union(list(polygonize(linemerge(rings["outer"]))))
    if rings["inner"]:
        inner = unary_union(list(polygonize(linemerge(rings["inner"]))))
        outer = outer.difference(inner)
    return _clean(outer)

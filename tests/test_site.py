import json

import pytest

from fieldnav.core.footprints import MapFileError, load_footprints, parse_footprints
from fieldnav.core.site import SiteError, load_site


def test_real_osm_files_load(realdata):
    d = realdata / "osm_buildings"
    hel = load_footprints(d / "helsinki_centre_buildings.geojson")
    assert len(hel) == 446
    holes = [f for f in hel if any(len(p.interiors) for p in getattr(f.geometry, "geoms", [f.geometry]))]
    assert len(holes) >= 61
    xml = load_footprints(d / "osmtogeojson" / "map.osm")
    js = load_footprints(d / "osmtogeojson" / "map.json")
    assert sorted(f.osm_id for f in xml) == sorted(f.osm_id for f in js)
    for a, b in zip(sorted(xml, key=lambda f: f.osm_id), sorted(js, key=lambda f: f.osm_id)):
        assert a.geometry.symmetric_difference(b.geometry).area < 1e-12
    sf = load_footprints(d / "osmnx" / "overpass-response-2.json.gz")
    assert len(sf) > 500 and any(f.osm_id.startswith("relation/") for f in sf)
    planet = load_footprints(next((d / "osmnx").glob("*.osm")))
    assert len(planet) >= 32


@pytest.mark.parametrize(
    "content, fragment",
    [
        (b"", "empty"),
        (b"{not json", "not valid JSON"),
        (b'{"foo": 1}', "neither GeoJSON"),
        (b"\x00\x01binary", "unknown map format"),
        (b"<osm><way id='1'><nd ref='9'/></osm>", "not valid OSM XML"),
        (b'{"type": "FeatureCollection", "features": []}', "no building"),
        (b'{"elements": [{"type": "node", "id": 1, "lat": "x", "lon": 2}]}', "malformed"),
    ],
)
def test_bad_map_files_give_one_line_errors(content, fragment):
    with pytest.raises(MapFileError) as exc:
        parse_footprints(content, "bad.json")
    assert fragment in str(exc.value) and "\n" not in str(exc.value)


def test_missing_map_file(tmp_path):
    with pytest.raises(MapFileError, match="cannot read"):
        load_footprints(tmp_path / "nope.geojson")


def test_demo_site(demo_site):
    assert demo_site.allowed.osm_id == "way/-101"
    assert 4 <= len(demo_site.anchors) <= 6
    assert len(demo_site.forbidden) >= 4
    assert demo_site.walls and demo_site.doorways
    # The doorway is a gap in the Lab's wall: line of sight passes through it.
    import numpy as np

    from fieldnav.core.geometry import count_crossings

    segs = demo_site.wall_segments()
    assert count_crossings(np.array([15.0, -3.0]), np.array([15.0, 3.0]), segs) == 0
    assert count_crossings(np.array([5.0, -3.0]), np.array([5.0, 3.0]), segs) == 1


def _site(tmp_path, allowed='"way/-101"', extra=""):
    from fieldnav.core.site import DEMO_SITE

    (tmp_path / "b.geojson").write_bytes((DEMO_SITE.parent / "demo_buildings.geojson").read_bytes())
    p = tmp_path / "s.toml"
    p.write_text(f'[origin]\nlat = 60.4\nlon = 22.2\n[footprints]\nfile = "b.geojson"\nallowed = {allowed}\n{extra}')
    return p


def test_site_errors(tmp_path):
    with pytest.raises(SiteError, match="no allowed building"):
        load_site(_site(tmp_path, '""'))
    with pytest.raises(SiteError, match="not among the footprints"):
        load_site(_site(tmp_path, '"way/1"'))
    with pytest.raises(SiteError, match="anchor 1"):
        load_site(_site(tmp_path, extra='[[anchors]]\nid = "A"\ne = 1\n'))
    bad = tmp_path / "bad.toml"
    bad.write_text("[origin\nlat=")
    with pytest.raises(SiteError, match="not valid TOML"):
        load_site(bad)
    (tmp_path / "b.geojson").write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    p = tmp_path / "s2.toml"
    p.write_text('[origin]\nlat = 60.4\nlon = 22.2\n[footprints]\nfile = "b.geojson"\nallowed = "x"\n')
    with pytest.raises(SiteError, match="no building footprints"):
        load_site(p)

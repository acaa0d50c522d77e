"""`fieldnav site new | show` as a person types them, on real OpenStreetMap files."""

import subprocess
import sys

import pytest

from fieldnav.core.footprints import parse_footprints
from fieldnav.core.site import load_site


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "fieldnav", *map(str, args)], capture_output=True, text=True, cwd=cwd)


def _largest(listing: str) -> str:
    return listing.splitlines()[2].split()[0]  # `site show FOOTPRINTS` lists the largest first


@pytest.mark.parametrize("name", ["helsinki_centre_buildings.geojson", "osmtogeojson/map.osm",
                                  "osmtogeojson/map.json", "osmnx/overpass-response-2.json.gz"])
def test_site_new_then_show_from_real_osm_files(realdata, tmp_path, name):
    fp = realdata / "osm_buildings" / name
    listing = _cli("site", "show", fp)
    assert listing.returncode == 0 and "buildings (--allowed takes an id" in listing.stdout, listing.stderr
    allowed = _largest(listing.stdout)
    out = tmp_path / "campus.toml"
    r = _cli("site", "new", out, "--footprints", fp, "--allowed", allowed, "--wall", "0,0,5,0", "--doorway", "0,1,1,1")
    assert r.returncode == 0 and f"allowed {allowed}" in r.stdout, r.stderr
    site = load_site(out)
    assert site.allowed_id == allowed and len(site.walls) == 1 and len(site.doorways) == 1
    shown = _cli("site", "show", out)
    assert shown.returncode == 0 and f"● {allowed}" in shown.stdout and "● the allowed building" in shown.stdout
    assert "walls (1):" in shown.stdout and "├" in shown.stdout and any(0x2800 < ord(c) < 0x2900 for c in shown.stdout)


def test_site_new_with_anchors_and_every_refusal(realdata, tmp_path):
    """Each refusal is one line, rc 2, and leaves no file (nor a half-written one) behind."""
    fp = realdata / "osm_buildings" / "osmtogeojson" / "map.osm"
    allowed = _largest(_cli("site", "show", fp).stdout)
    out = tmp_path / "s.toml"
    r = _cli("site", "new", out, "--footprints", fp, "--allowed", allowed)
    assert r.returncode == 0
    site = load_site(out)
    b = next(b for b in site.buildings if b.osm_id == allowed).polygon.representative_point()
    good = tmp_path / "anchors.csv"
    good.write_text(f"id,e,n,u\nA1,{b.x:.2f},{b.y:.2f},2.6\nA2,{b.x + 1:.2f},{b.y:.2f}\n")
    bad = tmp_path / "far.csv"
    bad.write_text(f"id,e,n\nA1,{b.x:.2f},{b.y:.2f}\nFAR,5000,5000\n")
    o = f"{site.frame.lat0},{site.frame.lon0}"
    r = _cli("site", "new", tmp_path / "a.toml", "--footprints", fp, "--allowed", allowed, "--origin", o, "--anchors", good)
    assert r.returncode == 0 and "2 anchors" in r.stdout, r.stderr
    assert [a.u for a in load_site(tmp_path / "a.toml").anchors] == [2.6, 2.5]  # no u: the ceiling default
    refusals = {
        "no building 'nowhere'": ["--allowed", "nowhere"],
        "latitude must be within": ["--allowed", allowed, "--origin", "123,10"],
        "far from the allowed building": ["--allowed", allowed, "--origin", f"{site.frame.lon0},{site.frame.lat0}"],
        "give LAT,LON": ["--allowed", allowed, "--origin", "north"],
        "anchor FAR outside every footprint": ["--allowed", allowed, "--origin", o, "--anchors", bad],
        "give E1,N1,E2,N2": ["--allowed", allowed, "--wall", "1,2,3"],
    }
    for said, extra in refusals.items():
        new = tmp_path / "refused.toml"
        r = _cli("site", "new", new, "--footprints", fp, *extra)
        assert r.returncode == 2 and said in r.stderr and len(r.stderr.strip().splitlines()) == 1, (said, r.stderr)
        assert "Traceback" not in r.stderr and not new.exists() and not list(tmp_path.glob("refused*"))
    r = _cli("site", "new", out, "--footprints", fp, "--allowed", allowed)
    assert r.returncode == 2 and "exists" in r.stderr and "--force" in r.stderr
    r = _cli("site", "new", out, "--footprints", fp, "--allowed", allowed, "--force")
    assert r.returncode == 0 and (tmp_path / "s.toml.bak").exists()
    r = _cli("site", "new", tmp_path / "x.toml", "--footprints", tmp_path / "missing.geojson", "--allowed", "1")
    assert r.returncode == 2 and "cannot read map file" in r.stderr


def test_geojson_features_without_an_id_are_known_by_a_unique_name():
    square = '{"type": "Polygon", "coordinates": [[[0,0],[0,0.001],[0.001,0.001],[0.001,0],[0,0]]]}'
    feats = [f'{{"type": "Feature", "properties": {{"building": "yes", "name": "{n}"}}, "geometry": {square}}}'
             for n in ("Lab", "Hall", "Hall", "")]
    fps = parse_footprints(('{"type": "FeatureCollection", "features": [' + ",".join(feats) + "]}").encode())
    assert [f.osm_id for f in fps] == ["Lab", "feature/1", "feature/2", "feature/3"]


def test_an_import_on_a_site_made_from_real_osm_buildings(realdata, tmp_path):
    """The third path a newcomer takes: a site from their OSM file, then their bag on it."""
    fp = realdata / "osm_buildings" / "helsinki_centre_buildings.geojson"
    allowed = _largest(_cli("site", "show", fp).stdout)
    site = tmp_path / "helsinki.toml"
    assert _cli("site", "new", site, "--footprints", fp, "--allowed", allowed).returncode == 0
    bag = realdata / "ros2_mcap" / "sparkfun_razor" / "sparkfun_razor.mcap"
    r = _cli("import", bag, "--site", site, "-o", tmp_path / "walk.mcap")
    assert r.returncode == 0, r.stderr
    assert "used as imu" in r.stdout and "used as mag" in r.stdout
    from fieldnav.io.sessions import open_session

    s = open_session(tmp_path / "walk.mcap")
    assert s.site().allowed_id == allowed and len(list(s.inputs())) > 2000

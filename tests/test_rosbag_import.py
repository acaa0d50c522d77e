"""Bags written here with rosbags' own writers (ROS 2 MCAP with two kinds of custom UWB
message, ROS 1) from a simulated walk import with their UWB and give the estimates of the same
walk run directly."""

import subprocess
import sys

import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from fieldnav.core.messages import GnssFix, ImuSample, UwbRange, UwbRanges
from fieldnav.engine.runner import run_into, simulated_inputs
from fieldnav.engine.settings import PipelineSettings
from fieldnav.io.recorder import Labels, Recorder
from fieldnav.io.rosbag import FIX_TYPE, IMU_TYPE, AnchorIds, imu_msg, navsat_msg, read_bag, uwb_layout
from fieldnav.io.sessions import SessionError, open_session

ARRAYS_TYPE, EACH_TYPE = "field_uwb/msg/RangeArray", "field_uwb/msg/AnchorRange"
ARRAYS_DEF = "std_msgs/Header header\nstring[] anchor_ids\nfloat64[] ranges\n"
EACH_DEF = "std_msgs/Header header\nuint16 id\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 distance\n"
EPOCH = 1.7e9
SECONDS = 45.0


@pytest.fixture(scope="module")
def walk():
    """A short seamless walk (outside, then into the UWB building) as a bag would carry it:
    no satellite count (NavSatFix has none), no tag position, times from the first message."""
    run, msgs = simulated_inputs("seamless", 3, SECONDS)
    kept = [m for m in msgs if isinstance(m, (ImuSample, GnssFix, UwbRanges))]
    t0 = kept[0].t
    out = []
    for m in kept:
        if isinstance(m, GnssFix):
            m = GnssFix(m.t, m.lat, m.lon, m.height, m.h_acc, m.fix_type, 0, m.t_device)
        elif isinstance(m, ImuSample):
            m = ImuSample(m.t, m.acc, m.gyr, None, m.quat, t_device=m.t_device)
        out.append(m)
    return run, t0, out


def _store(ros1: bool = False):
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    store.register(get_types_from_msg(ARRAYS_DEF, ARRAYS_TYPE) | get_types_from_msg(EACH_DEF, EACH_TYPE))
    return store


def _uwb_messages(store, when: float, m: UwbRanges, style: str, anchors: dict):
    """The epoch as the bag's UWB message(s), spelling the anchor ids another way."""
    from fieldnav.io.rosbag import _header

    hdr = _header(store, EPOCH + m.t_device, "uwb")
    if style == "arrays":
        return [(ARRAYS_TYPE, store.types[ARRAYS_TYPE](header=hdr, anchor_ids=[f"0x{r.anchor_id}" for r in m.ranges],
                                                        ranges=np.array([r.range for r in m.ranges])))]
    return [(EACH_TYPE, store.types[EACH_TYPE](header=hdr, id=int(r.anchor_id, 16), x=anchors[r.anchor_id][0],
                                                y=anchors[r.anchor_id][1], z=anchors[r.anchor_id][2], distance=r.range))
            for r in m.ranges]


def _write(path, walk, style: str, ros1: bool = False) -> None:
    run, t0, msgs = walk
    store = _store(ros1)
    anchors = {a.id: a.xyz for a in run.site.anchors}
    writer = Writer1(path) if ros1 else Writer2(path, version=9, storage_plugin=StoragePlugin.MCAP)
    ser = store.serialize_ros1 if ros1 else store.serialize_cdr
    with writer as w:
        conns = {}

        def put(topic, typ, msg, when):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=store)
            w.write(conns[topic], int(round((EPOCH + when) * 1e9)), ser(msg, typ))

        for m in msgs:
            when = m.t - t0
            if isinstance(m, ImuSample):
                put("/imu/data", IMU_TYPE, imu_msg(store, EPOCH + m.t_device, m), when)
            elif isinstance(m, GnssFix):
                var = m.h_acc**2 / 2
                put("/gnss/fix", FIX_TYPE, navsat_msg(store, EPOCH + m.t_device, "gnss", m.lat, m.lon, m.height,
                                                      (var, 0.0, var), True), when)
            else:
                for typ, msg in _uwb_messages(store, when, m, style, anchors):
                    put("/uwb/ranges", typ, msg, when)
        put("/diagnostics/cpu", "std_msgs/msg/Float64", store.types["std_msgs/msg/Float64"](data=1.0), 0.0)


def _direct(walk, tmp_path):
    """The same walk, run straight into a session, as the bag holds it."""
    run, t0, msgs = walk
    shifted = []
    for m in msgs:
        t = round((m.t - t0) * 1e9) / 1e9
        if isinstance(m, ImuSample):
            m = ImuSample(t, m.acc, m.gyr, None, m.quat, t_device=EPOCH + m.t_device)
        elif isinstance(m, GnssFix):
            m = GnssFix(t, m.lat, m.lon, m.height, m.h_acc, m.fix_type, 0, EPOCH + m.t_device)
        else:
            m = UwbRanges(t, tuple(UwbRange(r.anchor_id, r.range, 100, None) for r in m.ranges), EPOCH + m.t_device)
        shifted.append(m)
    settings = PipelineSettings(estimators=["eskf", "fgo", "pf"])
    rec = Recorder(tmp_path / "direct.mcap", run.site, settings, Labels("direct"), epoch_offset=EPOCH, start_t=0.0)
    run_into(shifted, settings.build(run.site), rec)
    return open_session(tmp_path / "direct.mcap")


def _site_file(run, tmp_path):
    """A copy of the walk's site file (and its footprints) the test may edit."""
    import shutil

    src = run.site.path
    shutil.copy(src.parent / "demo_buildings.geojson", tmp_path / "demo_buildings.geojson")
    shutil.copy(src, tmp_path / "site.toml")
    return tmp_path / "site.toml"


@pytest.mark.parametrize("style,ros1", [("arrays", False), ("each", False), ("arrays", True)])
def test_bags_with_custom_uwb_import_like_the_walk_run_directly(walk, tmp_path, style, ros1):
    run = walk[0]
    bag = tmp_path / ("walk.bag" if ros1 else "walk_ros2")
    _write(bag, walk, style, ros1)
    site = _site_file(run, tmp_path)
    res = subprocess.run([sys.executable, "-m", "fieldnav", "import", str(bag), "--site", str(site),
                          "-o", str(tmp_path / "imp.mcap")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "/uwb/ranges" in res.stdout and "used as uwb" in res.stdout
    assert "/diagnostics/cpu" in res.stdout and "ignored" in res.stdout
    imported = open_session(tmp_path / "imp.mcap")
    direct = _direct(walk, tmp_path)
    n_uwb = sum(isinstance(m, UwbRanges) for m in walk[2])
    assert sum(isinstance(m, UwbRanges) for m in imported.inputs()) == n_uwb
    a, b = imported.estimates(), direct.estimates()
    for name in ("eskf", "fgo", "pf"):
        ea, eb = a[name], b[name]
        assert len(ea) == len(eb) > 100
        err = max(np.hypot(x.e - y.e, x.n - y.n) for x, y in zip(ea, eb))
        assert err < 1e-3, (name, err)


def test_anchor_ids_match_whatever_their_spelling():
    ids = AnchorIds(["3", "A7", "0A01", "tag-x"])
    assert [ids.match(x) for x in ("3", "A3", "0x0003", "0003", "anchor_3")] == ["3"] * 5
    assert ids.match("7") == "A7" and ids.match(2561) == "0A01" and ids.match("0x0A01") == "0A01"
    assert ids.match("tag-x") == "tag-x" and ids.match("9") is None


def test_uwb_layouts_are_found_by_their_definitions():
    store = _store()
    store.register(get_types_from_msg("field_uwb/AnchorRange[] anchors\n", "field_uwb/msg/Anchors")
                   | get_types_from_msg("uint32 node\nint32 range_mm\n", "field_uwb/msg/Odd")
                   | get_types_from_msg("uint8 a\nfloat32 b\n", "field_uwb/msg/Named"))
    defs = store.fielddefs
    arr = uwb_layout(defs, ARRAYS_TYPE)
    assert (arr.kind, arr.ids, arr.ranges) == ("arrays", "anchor_ids", "ranges")
    each = uwb_layout(defs, EACH_TYPE)
    assert (each.kind, each.ids, each.ranges, each.pos) == ("each", "id", "distance", ("x", "y", "z"))
    nested = uwb_layout(defs, "field_uwb/msg/Anchors")
    assert (nested.kind, nested.seq) == ("nested", "anchors")
    odd = uwb_layout(defs, "field_uwb/msg/Odd")
    assert odd.mm and odd.ids == "node"
    assert uwb_layout(defs, "field_uwb/msg/Named") is None
    named = uwb_layout(defs, "field_uwb/msg/Named", "a", "b")
    assert (named.kind, named.ids, named.ranges) == ("each", "a", "b")
    assert uwb_layout(defs, IMU_TYPE) is None and uwb_layout(defs, FIX_TYPE) is None


def test_anchors_the_bag_places_but_the_site_lacks_are_listed_and_can_be_written(walk, tmp_path):
    run = walk[0]
    bag = tmp_path / "walk_ros2"
    _write(bag, walk, "each")
    site = _site_file(run, tmp_path)
    text = site.read_text(encoding="utf-8")
    kept = text.split("[[anchors]]")[0] + "# my comment\n"
    site.write_text(kept, encoding="utf-8")
    res = subprocess.run([sys.executable, "-m", "fieldnav", "import", str(bag), "--site", str(site),
                          "-o", str(tmp_path / "a.mcap")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "not in the site" in res.stdout and "--anchors-from-bag" in res.stdout
    res = subprocess.run([sys.executable, "-m", "fieldnav", "import", str(bag), "--site", str(site),
                          "--anchors-from-bag", "-o", str(tmp_path / "b.mcap")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    after = site.read_text(encoding="utf-8")
    heard = {r.anchor_id for m in walk[2] if isinstance(m, UwbRanges) for r in m.ranges}
    assert "# my comment" in after and after.count("[[anchors]]") == len(heard) and (site.parent / "site.toml.bak").exists()
    assert sum(isinstance(m, UwbRanges) for m in open_session(tmp_path / "b.mcap").inputs()) > 0


def test_bad_bags_and_names_are_one_line(walk, tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x89MCAP0\r\n" + b"garbage" * 10)
    with pytest.raises(SessionError):
        read_bag(junk)
    bag = tmp_path / "walk_ros2"
    _write(bag, walk, "arrays")
    for extra, words in ((["--uwb", "/nope"], "no topic /nope"), (["--uwb", "/imu/data"], "no anchor id"),
                         (["--gnss", "/imu/data"], "not a sensor_msgs/msg/NavSatFix")):
        res = subprocess.run([sys.executable, "-m", "fieldnav", "import", str(bag), *extra, "-o",
                              str(tmp_path / "x.mcap")], capture_output=True, text=True)
        assert res.returncode == 2 and words in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "x.mcap").exists()

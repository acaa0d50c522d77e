"""Evaluation, export and ROS 2 interop of sessions."""

import json
import subprocess
import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from fieldnav.bench.evaluation import metrics
from fieldnav.bench.review import evaluate, export
from fieldnav.bench.walks import online_estimators, run_walk
from fieldnav.engine.runner import replay, run_into, simulated_inputs
from fieldnav.engine.settings import PipelineSettings
from fieldnav.io.recorder import Labels, Recorder
from fieldnav.io.rosbag import read_bag
from fieldnav.io.sessions import open_session


@pytest.fixture(scope="module")
def indoor(tmp_path_factory):
    """The whole indoor walk of seed 0, recorded as `fieldnav record --simulate indoor --fast` does."""
    path = tmp_path_factory.mktemp("rev") / "indoor.mcap"
    res = subprocess.run([sys.executable, "-m", "fieldnav", "record", "--headless", "--simulate", "indoor",
                          "--seed", "0", "--fast", "--name", "indoor-0", "-o", str(path)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    return path


def test_eval_matches_bench_for_the_same_walk_and_seed(indoor, demo_site, demo_map):
    res = evaluate(open_session(indoor))
    walk = run_walk("indoor", 0, demo_site, make=online_estimators, ablation=False, baselines=False,
                    offline=False)
    for name in ("eskf", "fgo", "pf"):
        bench = metrics(walk.errors[name])
        got = res["estimators"][name]
        for key in ("mean", "median", "rmse", "std", "max", "p95"):
            assert got[key] == bench[key], (name, key, got[key], bench[key])
        assert got["nees"] == pytest.approx(float(np.mean(walk.nees[name])), rel=1e-12)


def test_eval_command_json_and_plots(indoor, tmp_path):
    out = tmp_path / "e.json"
    res = subprocess.run([sys.executable, "-m", "fieldnav", "eval", str(indoor), "--json", str(out), "--plots",
                          str(tmp_path)], capture_output=True, text=True, check=True)
    assert "rmse" in res.stdout and "E = eskf" in res.stdout
    data = json.loads(out.read_text())
    assert {"mean", "median", "rmse", "std", "max", "p95", "nees"} <= set(data["estimators"]["eskf"])
    for kind in ("cdf", "tracks", "errors"):  # the CDF, the tracks on the site map, the error over time
        png = tmp_path / f"indoor.{kind}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000, kind


def test_eval_without_matplotlib_gives_its_tables_and_a_one_line_hint(indoor, tmp_path):
    code = ("import sys; sys.modules['matplotlib'] = None; from fieldnav.cli.main import main; "
            f"sys.exit(main(['eval', {str(indoor)!r}, '--plots', {str(tmp_path)!r}]))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "rmse" in res.stdout and "pip install 'fieldnav[plots]'" in res.stdout
    assert not list(tmp_path.glob("*.png"))


def test_file_references_give_the_same_numbers(indoor, tmp_path):
    s = open_session(indoor)
    truth = [(d["t"], d["e"], d["n"]) for _, d, _ in s.messages(topics=["/truth"])]
    enu = tmp_path / "ref_enu.csv"
    enu.write_text("t,e,n\n" + "\n".join(f"{t!r},{e!r},{n!r}" for t, e, n in truth))
    tum = tmp_path / "ref.tum"
    tum.write_text("\n".join(f"{t + s.epoch_offset!r} {e!r} {n!r} 0 0 0 0 1" for t, e, n in truth))
    lat, lon, _ = s.site().frame.to_geodetic(*np.array(truth)[:, 1:].T)
    ll = tmp_path / "ref_ll.csv"
    ll.write_text("t,lat,lon\n" + "\n".join(f"{t!r},{a:.12f},{b:.12f}" for (t, _, _), a, b in zip(truth, lat, lon)))
    base = evaluate(s)["estimators"]["eskf"]["rmse"]
    assert evaluate(s, str(enu))["estimators"]["eskf"]["rmse"] == base
    assert evaluate(s, str(ll))["estimators"]["eskf"]["rmse"] == pytest.approx(base, abs=1e-6)
    assert evaluate(s, str(tum))["estimators"]["eskf"]["rmse"] == pytest.approx(base, abs=1e-5)  # UNIX-time rounding
    from fieldnav.io.sessions import SessionError

    with pytest.raises(SessionError, match="neither a file nor a topic"):
        evaluate(s, "/nosuch/ref.csv")  # an absolute path that is not there is not "an empty topic"
    bad = tmp_path / "bad.csv"
    bad.write_text("x,y\n1,2\n")
    res = subprocess.run([sys.executable, "-m", "fieldnav", "eval", str(indoor), "--reference", str(bad)],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "Traceback" not in res.stderr and "bad.csv" in res.stderr


def test_the_batch_smoother_as_the_reference(indoor, demo_site):
    """``--reference batch``: the batch smoother over the session's inputs. It is the bench's
    batch for the same walk (its track, not the truth), so each back-end's error against it is
    its distance from the batch's track."""
    s = open_session(indoor)
    out = subprocess.run([sys.executable, "-m", "fieldnav", "eval", str(indoor), "--reference", "batch",
                          "--json", str(indoor.parent / "batch.json")], capture_output=True, text=True)
    assert out.returncode == 0 and "against batch" in out.stdout, out.stderr
    res = json.loads((indoor.parent / "batch.json").read_text())
    assert res["reference"] == "batch"
    walk = run_walk("indoor", 0, demo_site, make=lambda site, mc: [], ablation=False, baselines=False)  # the batch only
    batch = walk.trajectories["batch"]
    from fieldnav.bench.evaluation import Reference, estimates_array, horizontal_errors

    want = horizontal_errors(estimates_array(s.estimates()["fgo"]), Reference(batch[:, 0], batch[:, 1], batch[:, 2]))
    assert res["estimators"]["fgo"]["rmse"] == pytest.approx(float(np.sqrt(np.mean(want**2))), rel=1e-6)
    assert 0.0 < res["estimators"]["fgo"]["rmse"] < 1.0


def test_exports_are_readable(indoor, tmp_path):
    s = open_session(indoor)
    n = {k: len(v) for k, v in s.estimates().items()}
    n["truth"] = sum(1 for _ in s.messages(topics=["/truth"]))
    for fmt in ("tum", "csv", "geojson", "gpx"):
        paths = export(s, fmt, tmp_path)
        assert len(paths) == (4 if fmt == "tum" else 3)  # TUM: the reference too, for evo_ape
        for p in paths:
            name = p.name.split(".")[-2]
            text = p.read_text()
            if fmt == "tum":
                rows = np.loadtxt(p)
                assert rows.shape == (n[name], 8) and np.all(np.diff(rows[:, 0]) >= 0)
            elif fmt == "csv":
                assert len(text.splitlines()) == n[name] + 1 and "np.float" not in text
            elif fmt == "geojson":
                assert len(json.loads(text)["features"][0]["geometry"]["coordinates"]) == n[name]
            else:
                trk = ET.fromstring(text)
                assert len(trk.findall(".//{http://www.topografix.com/GPX/1/1}trkpt")) == n[name]
    (ros,) = export(s, "ros2", tmp_path)
    from rosbags.highlevel import AnyReader

    with AnyReader([ros]) as reader:
        topics = {}
        for conn, _stamp, raw in reader.messages():
            topics[conn.topic] = topics.get(conn.topic, 0) + 1
            if conn.topic == "/fieldnav/eskf/fix":
                assert 50 < reader.deserialize(raw, conn.msgtype).latitude < 70
    assert topics["/imu"] > 10000 and topics["/fieldnav/eskf/fix"] == n["eskf"] and "/gnss/fix" in topics


@pytest.mark.parametrize("bag", ["sparkfun_razor", "ardrone_imu"])
def test_ros2_bags_import_and_replay(realdata, tmp_path, bag):
    path = realdata / "ros2_mcap" / bag / f"{bag}.mcap"
    bag = read_bag(path)
    msgs, start, mapping = bag.messages, bag.start, bag.mapping
    assert set(mapping) == {"imu", "mag"} and start > 1e9
    assert len(msgs) in (2144, 4308) and any(m.mag is not None for m in msgs)
    res = subprocess.run([sys.executable, "-m", "fieldnav", "import", str(path), "-o", str(tmp_path / "imp.mcap")],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    s = open_session(tmp_path / "imp.mcap")
    assert "imported from" in s.labels["notes"] and len(list(s.inputs())) == len(msgs)
    out = tmp_path / "re.mcap"
    r = replay(s, out)
    assert r.inputs == len(msgs)
    steps_a = [d for _, d, _ in s.messages(topics=["/pdr/steps"])]
    steps_b = [d for _, d, _ in open_session(out).messages(topics=["/pdr/steps"])]
    assert steps_a == steps_b


def test_ros2_import_with_navsatfix_round_trip(tmp_path):
    """A session exported as ROS 2 comes back in through `import` with its GNSS and IMU."""
    run, msgs = simulated_inputs("outdoor", 2, 40.0)
    settings = PipelineSettings(estimators=["eskf"])
    rec = Recorder(tmp_path / "a.mcap", run.site, settings, Labels("a"), epoch_offset=1.8e9, start_t=0.0)
    run_into(msgs, settings.build(run.site), rec)
    (ros,) = export(open_session(tmp_path / "a.mcap"), "ros2", tmp_path)
    got = read_bag(ros, gnss="/gnss/fix")
    back, mapping = got.messages, got.mapping
    assert mapping["gnss"] == "/gnss/fix"
    fixes = [m for m in back if type(m).__name__ == "GnssFix"]
    orig = [m for m in open_session(tmp_path / "a.mcap").inputs() if type(m).__name__ == "GnssFix"]
    assert len(fixes) == len(orig) and abs(fixes[5].lat - orig[5].lat) < 1e-12


def test_references_from_elsewhere_a_local_frame_an_rtk_bag_and_another_clock(indoor, tmp_path):
    """A CSV in a frame of its own (origin, rotation), an RTK receiver's NavSatFix in a ROS bag,
    and a reference on a clock 0.7 s off, found by --align-time, all give truth's numbers."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from fieldnav.core.frame import LocalFrame
    from fieldnav.io.rosbag import FIX_TYPE, navsat_msg
    from fieldnav.io.sessions import SessionError

    s = open_session(indoor)
    truth = np.array([(d["t"], d["e"], d["n"]) for _, d, _ in s.messages(topics=["/truth"])])
    base = evaluate(s)["estimators"]["eskf"]["rmse"]
    frame = s.site().frame
    lat, lon, _ = frame.to_geodetic(truth[:, 1], truth[:, 2])
    # A surveyor's frame 40 m away, its x axis 30° counter-clockwise from east.
    own = LocalFrame(*frame.to_geodetic(40.0, -25.0)[:2], frame.h0)
    de, dn, _ = own.to_enu(lat, lon)
    th = np.radians(30.0)
    x, y = de * np.cos(th) + dn * np.sin(th), -de * np.sin(th) + dn * np.cos(th)
    local = tmp_path / "local.csv"
    local.write_text("t,x,y\n" + "\n".join(f"{float(t)!r},{float(a)!r},{float(b)!r}" for t, a, b in zip(truth[:, 0], x, y)))
    origin = f"{own.lat0!r},{own.lon0!r}"
    res = subprocess.run([sys.executable, "-m", "fieldnav", "eval", str(indoor), "--reference", str(local),
                          "--ref-origin", origin, "--ref-rotation", "30", "--json", str(tmp_path / "l.json"),
                          "--plots", str(tmp_path)], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert json.loads((tmp_path / "l.json").read_text())["estimators"]["eskf"]["rmse"] == pytest.approx(base, abs=1e-4)
    res = subprocess.run([sys.executable, "-m", "fieldnav", "eval", str(indoor), "--reference", str(local)],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "--ref-origin" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    # An RTK receiver's NavSatFix, stamped in UNIX time, in a ROS 2 bag beside other topics.
    store = get_typestore(Stores.ROS2_HUMBLE)
    bag = tmp_path / "rtk"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/rtk/fix", FIX_TYPE, typestore=store)
        for t, a, b in zip(truth[:, 0], lat, lon):
            when = s.epoch_offset + t
            msg = navsat_msg(store, when, "rtk", a, b, 0.0, (1e-4, 0.0, 1e-4), True)
            msg.status.status = 2
            w.write(conn, int(when * 1e9), store.serialize_cdr(msg, FIX_TYPE))
    got = evaluate(s, f"{bag}:/rtk/fix")
    assert got["estimators"]["eskf"]["rmse"] == pytest.approx(base, abs=1e-4) and "GBAS/RTK" in got["reference"]
    # Another clock: the reference's times 0.7 s late.
    late = tmp_path / "late.csv"
    late.write_text("t,e,n\n" + "\n".join(f"{float(t) + 0.7!r},{float(e)!r},{float(n)!r}" for t, e, n in truth))
    assert evaluate(s, str(late))["estimators"]["eskf"]["rmse"] > base + 0.05
    from fieldnav.bench.evaluation import ReferenceFileError

    far = tmp_path / "far.csv"
    far.write_text("t,e,n\n" + "\n".join(f"{float(t) + 1000.0!r},{float(e)!r},{float(n)!r}" for t, e, n in truth))
    with pytest.raises(ReferenceFileError, match="overlaps no estimates"):
        evaluate(s, str(far), align=5.0)
    with pytest.raises(SessionError, match="covers none of the estimates"):
        evaluate(s, str(far))
    aligned, own = evaluate(s, str(late), align=5.0), evaluate(s, align=5.0)
    # The best offset against truth itself is the estimates' own lag (a few hundredths of a second).
    assert abs(own["time_offset"]) < 0.15
    assert aligned["time_offset"] == pytest.approx(own["time_offset"] - 0.7, abs=0.011)
    assert aligned["estimators"]["eskf"]["rmse"] == pytest.approx(own["estimators"]["eskf"]["rmse"], abs=0.005)

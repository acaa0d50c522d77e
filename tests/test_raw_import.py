"""Raw device bytes as sessions: captures written by the emulators from a simulated walk, and a
``--raw`` recording decoded again (``replay --from-raw``)."""

import dataclasses
import datetime as dt
import subprocess
import sys

import numpy as np
import pytest

from drivers.emulator import write_captures
from fieldnav.core.messages import GnssFix, ImuSample, UwbPosition, UwbRanges
from fieldnav.engine.runner import replay, run_into, simulated_inputs
from fieldnav.engine.settings import PipelineSettings
from fieldnav.io.recorder import Labels, Recorder
from fieldnav.io.sessions import open_session

KINDS = (ImuSample, GnssFix, UwbRanges, UwbPosition)


@pytest.fixture(scope="module")
def walk():
    run, msgs = simulated_inputs("seamless", 3, 45.0)
    return run, [m for m in msgs if isinstance(m, KINDS)]


def _by_kind(msgs):
    return {k: [m for m in msgs if type(m) is k] for k in KINDS}


def test_raw_captures_import_on_the_devices_clocks(walk, tmp_path):
    """Each capture is decoded by our drivers and timed by its device's clock, from 0 at its
    first record: the IMU by SampleTimeFine, the receiver by its UTC, the tag's lines at its
    update interval. The estimates are those of the walk's own values at those times, to the
    protocols' quantisation."""
    run, msgs = walk
    files = write_captures(msgs, tmp_path / "caps", dt.datetime(2026, 12, 18, 23, 59, 50))  # across midnight
    out = tmp_path / "imp.mcap"
    res = subprocess.run([sys.executable, "-m", "fieldnav", "import", "--ublox", str(files["ublox"]),
                          "--xsens", str(files["xsens"]), "--dwm1001", str(files["dwm1001"]), "-o", str(out)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "0 checksum errors" in res.stdout and "raw captures" in res.stdout
    got, sim = _by_kind(list(open_session(out).inputs())), _by_kind(msgs)
    for kind in KINDS:
        assert len(got[kind]) == len(sim[kind]) > 0, kind.__name__
    for kind, tol in ((ImuSample, 1e-4), (GnssFix, 0.01)):  # their device clocks, from the first record
        dev = np.array([m.t_device for m in sim[kind]])  # (the receiver's first: NMEA, time in 10 ms)
        assert np.max(np.abs(np.array([m.t for m in got[kind]]) - (dev - dev[0]))) <= tol + 1e-6, kind.__name__
    lag = np.array([g.t - s.t for g, s in zip(got[UwbRanges], sim[UwbRanges])])
    assert lag.max() - lag.min() < 0.03  # lines at the 0.1 s update rate: the tag's own jitter only
    # The walk's values at the imported times (the one difference left: the bytes' quantisation).
    restamped = sorted((dataclasses.replace(s, t=g.t) for kind in KINDS for s, g in zip(sim[kind], got[kind])),
                       key=lambda m: m.t)
    settings = PipelineSettings(estimators=["eskf", "fgo", "pf"])
    rec = Recorder(tmp_path / "ref.mcap", run.site, settings, Labels("ref"), start_t=0.0)
    run_into(restamped, settings.build(run.site), rec)
    a, b = open_session(out).estimates(), open_session(tmp_path / "ref.mcap").estimates()
    truth = run.truth
    for name in ("eskf", "fgo", "pf"):
        assert len(a[name]) == len(b[name]) > 100
        d = np.array([np.hypot(x.e - y.e, x.n - y.n) for x, y in zip(a[name], b[name])])
        err = [np.sqrt(np.mean(np.hypot(np.array([x.e for x in est]) - np.interp([x.t for x in est], truth.t - msgs[0].t, truth.e),
                                        np.array([x.n for x in est]) - np.interp([x.t for x in est], truth.t - msgs[0].t, truth.n)) ** 2))
               for est in (a[name], b[name])]
        print(f"{name}: max difference {d.max() * 1000:.1f} mm, rms {np.sqrt(np.mean(d**2)) * 1000:.1f} mm; "
              f"RMSE {err[0]:.3f} / {err[1]:.3f} m")
        if name == "eskf":
            assert d.max() < 0.05, (name, d.max())
        else:
            # The PF's resampling and the smoother's robust range factors (more than one nearby
            # minimum) turn the bytes' centimetres into decimetres at moments — not into accuracy.
            assert abs(err[0] - err[1]) < 0.1 * err[1] + 0.05, (name, err)


def test_raw_capture_refusals_are_one_line(walk, tmp_path):
    files = write_captures(walk[1][:3000], tmp_path / "caps", dt.datetime(2026, 12, 18, 10, 0, 0))
    for args, words in ((["--xsens", str(files["ublox"])], "no xsens messages"),
                        (["--ublox", str(tmp_path / "nope.bin")], "no such file"),
                        (["--ublox", str(files["ublox"]), "--offset", "imu=0.1"], "--offset imu=0.1"),
                        (["--ublox", str(files["ublox"]), "--offset", "ublox=nan"], "--offset ublox=nan"),
                        (["--ublox", str(files["ublox"]), "--offset", "xsens=0.1"], "no --xsens capture"),
                        ([], "nothing given"),
                        ([str(tmp_path), "--ublox", str(files["ublox"])], "not both")):
        res = subprocess.run([sys.executable, "-m", "fieldnav", "import", *args, "-o", str(tmp_path / "x.mcap")],
                             capture_output=True, text=True)
        assert res.returncode == 2 and words in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert not (tmp_path / "x.mcap").exists()


def test_a_raw_recording_decoded_again_reproduces_it(tmp_path):
    """`record --raw` through the emulated devices, then `replay --from-raw`: the drivers decode
    the recorded bytes at their recorded host times into exactly the messages the session holds."""
    s = tmp_path / "s.mcap"
    res = subprocess.run([sys.executable, "-m", "fieldnav", "record", "--headless", "--emulate", "--raw",
                          "--duration", "10", "-o", str(s)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    res = subprocess.run([sys.executable, "-m", "fieldnav", "replay", str(s), "--from-raw", "-o", str(tmp_path / "r.mcap")],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "decoded again from its raw bytes" in res.stdout and "xsens" in res.stdout
    a, b = open_session(s), open_session(tmp_path / "r.mcap")
    order = {ImuSample: 0, GnssFix: 1, UwbRanges: 2, UwbPosition: 3}
    recorded = sorted(a.inputs(), key=lambda m: (m.t, order.get(type(m), 4)))  # the pipeline's order: time
    ib = list(b.inputs())
    assert len(recorded) > 500 and sorted(ib, key=lambda m: (m.t, order.get(type(m), 4))) == recorded
    replay(a, tmp_path / "plain.mcap", inputs=recorded)  # the same inputs, as recorded, in time order
    assert open_session(tmp_path / "plain.mcap").estimates() == b.estimates()
    plain = subprocess.run([sys.executable, "-m", "fieldnav", "replay", str(tmp_path / "r.mcap"), "--from-raw",
                            "-o", str(tmp_path / "rr.mcap")], capture_output=True, text=True)
    assert plain.returncode == 2 and "no raw device bytes" in plain.stderr


def test_a_real_receivers_capture_far_from_the_site_is_refused_and_its_utc_kept(realdata, tmp_path):
    """A real ZED-F9P log (Austria) on the demo site (Finland): refused in one line, not
    estimated in another country's frame; its UTC dates the capture."""
    from drivers.capture import decode_capture

    log = realdata / "gnss" / "gpsd" / "ublox-zed-f9p-rtk.log"
    res = subprocess.run([sys.executable, "-m", "fieldnav", "import", "--ublox", str(log), "-o", str(tmp_path / "x.mcap")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "km from the site's origin" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "x.mcap").exists()
    cap = decode_capture("ublox", log.read_bytes())
    assert len(cap.messages) == 10 and dt.datetime.fromtimestamp(cap.utc0, dt.UTC).date() == dt.date(2022, 10, 11)

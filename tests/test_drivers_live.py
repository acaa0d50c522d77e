"""The whole driver stack on emulated devices: ptys → auto-detection → drivers → fusion."""

import dataclasses
import time

import numpy as np
import pytest

from drivers.emulator import Emulators
from drivers.serialio import DeviceLink, detect_all, discover
from fieldnav.bench.walks import online_estimators
from fieldnav.core.messages import Estimate, GnssFix, ImuSample, UwbPosition, UwbRanges
from fieldnav.engine.pipeline import Pipeline
from fieldnav.sensing.pdr import PdrConfig
from fieldnav.simulator import simulate

KINDS = (ImuSample, GnssFix, UwbRanges, UwbPosition)


@pytest.fixture()
def runtime(tmp_path, monkeypatch):
    monkeypatch.setenv("FIELDNAV_RUNTIME_DIR", str(tmp_path))
    return tmp_path


@pytest.fixture(scope="module")
def walk():
    run = simulate("indoor", 0)  # all three devices: UWB, a degraded GNSS indoors, the IMU
    return run, [m for m in run.messages() if m.t < 30.0]


def _by_kind(msgs):
    return {k: [m for m in msgs if isinstance(m, k)] for k in KINDS}


def _connect(emu):
    dets = detect_all(discover())
    assert sorted(d.kind for d in dets) == ["dwm1001", "ublox", "xsens"]
    links = {d.kind: DeviceLink(d).start() for d in dets}
    deadline = time.monotonic() + 10
    while any(lk.health().state in ("connecting", "configuring") for lk in links.values()):
        assert time.monotonic() < deadline, [lk.health() for lk in links.values()]
        time.sleep(0.05)
    return links


def _fused(frame, msgs, run, site, mc):
    ests = [e for e in online_estimators(site, mc) if e.name in ("eskf", "fgo")]
    pipe = Pipeline(frame, ests, PdrConfig(k=0.43))
    out = {"eskf": [], "fgo": []}
    for o in pipe.run(msgs):
        if isinstance(o, Estimate):
            out[o.estimator].append((o.t, o.e, o.n))
    return {k: np.array(v) for k, v in out.items()}


def test_emulated_devices_through_drivers_fuse_like_the_simulator(runtime, walk, demo_site, demo_map):
    run, msgs = walk
    # 4 × real time: the ptys drop what a reader that falls behind does not take (a serial line
    # overruns); at 8 × a machine under heavy load lost 6 % of the IMU packets.
    with Emulators(msgs, speed=4.0) as emu:
        links = _connect(emu)
        for lk in links.values():
            assert lk.health().setup, lk.kind
        assert links["ublox"].health().setup == ["CFG-VALSET 5 Hz, NAV-PVT, pedestrian: ACK"]
        assert all(s.endswith("ack") for s in links["xsens"].health().setup)
        emu.start_streaming()
        assert emu.finished.wait(60)
        got, quiet_since = [], time.monotonic()
        while time.monotonic() - quiet_since < 1.0:  # until the readers have taken everything
            new = [m for lk in links.values() for m in lk.drain()]
            got += new
            quiet_since = time.monotonic() if new else quiet_since
            time.sleep(0.1)
        for lk in links.values():
            lk.stop()
        assert not any(p.dropped for p in emu.ptys.values() if p is not None), "a reader fell behind"
    sim, dec = _by_kind(msgs), _by_kind(got)
    for kind in KINDS:
        assert len(dec[kind]) == len(sim[kind]), kind.__name__
    # values survive the bytes: float32 IMU, 1e-7° NAV-PVT, centimetre `lec` ranges
    a = np.array([m.acc for m in sim[ImuSample]])
    b = np.array([m.acc for m in dec[ImuSample]])
    assert np.max(np.abs(a - b)) < 1e-5
    assert [m.counter for m in dec[ImuSample]] == [m.counter for m in sim[ImuSample]]
    assert max(abs(x.lat - y.lat) for x, y in zip(sim[GnssFix], dec[GnssFix])) < 2e-7
    assert max(abs(x.range - y.range) for xs, ys in zip(sim[UwbRanges], dec[UwbRanges])
               for x, y in zip(xs.ranges, ys.ranges)) <= 0.005 + 1e-9
    # Host stamps: one clock, monotonic per device.
    for kind in KINDS:
        ts = [m.t for m in dec[kind]]
        assert ts == sorted(ts)
    # The drivers' messages on the simulator's clock (time stamping is the link's job, tested
    # apart): the fused tracks match those from the simulator's own messages.
    restamped = []
    for kind in KINDS:
        restamped += [dataclasses.replace(d, t=s.t) for s, d in zip(sim[kind], dec[kind])]
    order = {ImuSample: 0, GnssFix: 1, UwbRanges: 2, UwbPosition: 3}
    restamped.sort(key=lambda m: (m.t, order[type(m)]))
    direct = _fused(demo_site.frame, msgs, run, demo_site, demo_map)
    via = _fused(demo_site.frame, restamped, run, demo_site, demo_map)
    for name in direct:
        assert direct[name].shape == via[name].shape
        diff = np.hypot(direct[name][:, 1] - via[name][:, 1], direct[name][:, 2] - via[name][:, 2])
        print(f"{name}: {len(diff)} estimates, max difference {diff.max() * 1000:.2f} mm")
        assert diff.max() < 0.03, (name, diff.max())  # centimetre quantisation of the protocols


def test_unplugged_device_reconnects_while_the_others_keep_flowing(runtime, walk):
    _, msgs = walk
    msgs = [m for m in msgs if m.t < 20.0]
    with Emulators(msgs, speed=4.0) as emu:
        links = _connect(emu)
        emu.start_streaming()
        time.sleep(1.0)
        emu.unplug("xsens")
        t_unplug = time.monotonic()
        time.sleep(0.8)
        assert links["xsens"].health().state == "lost"
        emu.replug("xsens")
        t_replug = time.monotonic()
        while links["xsens"].health().reconnects == 0:
            assert time.monotonic() - t_replug < 2.0, "no reconnect within 2 s"
            time.sleep(0.02)
        reconnect_s = time.monotonic() - t_replug
        assert emu.finished.wait(20)
        time.sleep(0.5)
        health = {k: lk.health() for k, lk in links.items()}
        got = {k: lk.drain() for k, lk in links.items()}
        for lk in links.values():
            lk.stop()
    sim = _by_kind(msgs)
    assert len([m for m in got["dwm1001"] if isinstance(m, UwbRanges)]) == len(sim[UwbRanges])
    assert len(got["ublox"]) == len(sim[GnssFix])
    imu = got["xsens"]
    h = health["xsens"]
    assert h.reconnects == 1 and len(h.gaps) == 1 and h.gaps[0][1] is not None
    assert h.gaps[0][1] - h.gaps[0][0] > 0.5
    assert h.status["counter_gaps"] >= 1 and h.status["missed_packets"] > 100
    assert 0 < len(imu) < len(sim[ImuSample])
    assert imu[-1].counter == sim[ImuSample][-1].counter  # the stream came back to the end
    print(f"xsens reconnected {reconnect_s:.2f} s after replug; gap {h.gaps[0][1] - h.gaps[0][0]:.2f} s, "
          f"{h.status['missed_packets']} packets missed")
    assert reconnect_s < 2.0 and t_unplug < t_replug


def test_nmea_only_receiver_and_dwm_tlv_polling(runtime, walk):
    """A receiver that ignores UBX still delivers fixes (GGA, accuracy from GST); the DWM1001
    polled over its TLV API delivers the same epochs as the shell would."""
    from drivers.devices import DwmDriver

    _, msgs = walk
    msgs = [m for m in msgs if m.t < 10.0]
    with Emulators(msgs, speed=4.0, nmea_only=True, kinds=("ublox", "dwm1001")) as emu:
        dets = {d.kind: d for d in detect_all(discover())}
        assert dets["dwm1001"].detail == "TLV API"
        gnss = DeviceLink(dets["ublox"]).start()
        uwb = DeviceLink(dets["dwm1001"], DwmDriver(mode="tlv", interval_s=0.1 / 4)).start()  # speed 4
        deadline = time.monotonic() + 5
        while not (gnss.health().setup and uwb.health().setup):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        emu.start_streaming()
        assert emu.finished.wait(10)
        time.sleep(0.3)
        fixes, ranges = gnss.drain(), uwb.drain()
        g, u = gnss.health(), uwb.health()
        gnss.stop()
        uwb.stop()
    assert "NMEA-only" in g.setup[0] and g.status["protocol"] == "NMEA"
    sim = _by_kind(msgs)
    assert len(fixes) == len(sim[GnssFix])
    # GST follows GGA within an epoch and no fix waits for it: the accuracy is the last epoch's
    assert all(abs(f.h_acc - s.h_acc) < 0.01 for f, s in zip(fixes[1:], sim[GnssFix]))
    assert max(abs(f.lat - s.lat) for f, s in zip(fixes, sim[GnssFix])) < 1e-6  # NMEA's 1e-5 minutes
    assert u.setup[0].endswith("ok")
    got = [m for m in ranges if isinstance(m, UwbRanges)]
    # polling at the update rate samples the latest epoch: most epochs, none invented
    assert 0.7 * len(sim[UwbRanges]) <= len(got) <= len(sim[UwbRanges]) + 2


def test_silent_port_is_not_identified(runtime):
    import os
    import pty

    from drivers.serialio import PortInfo, probe

    master, slave = pty.openpty()
    try:
        assert probe(PortInfo(os.ttyname(slave), emulated=True), listen=0.3) is None
    finally:
        os.close(master)
        os.close(slave)

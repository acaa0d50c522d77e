"""The protocol decoders against real captures and their oracles (gpsd's .chk, xsens-go's golden)."""

import datetime as dt
import json
import math
import struct
import subprocess
import sys

import pytest

from drivers.capture import decode_bytes, decode_file, strip_comment_header
from drivers.dwm1001 import (
    DwmDecoder,
    DwmReport,
    LecDecoder,
    TlvDecoder,
    encode_loc_get,
    format_lec,
    parse_lec,
)
from drivers.framing import ParseStats
from drivers.ublox import GnssDecoder, config_message, is_ack_for
from drivers.xsens import XsensDecoder, decode_mtdata2, frame
from fieldnav.core.messages import UwbRange


def _gpsd_logs(realdata):
    return sorted((realdata / "gnss" / "gpsd").glob("*.log"))


def test_every_gnss_capture_decodes(realdata):
    files = sorted(p for p in (realdata / "gnss").rglob("*") if p.is_file() and not p.name.endswith(".chk"))
    assert len(files) >= 40
    total = 0
    for path in files:
        stats = ParseStats()
        recs = list(decode_file("ublox", path, stats))
        assert stats.frames > 0, path.name
        total += len(recs)
    assert total > 1000


@pytest.mark.parametrize("name", ["neo-m8n", "nmea-rtk", "ublox-f9p-hpnmea", "ublox-f9p-rtcm", "ublox-neo-m8n",
                                  "ublox-zed-f9p-nmea", "ublox-zed-f9p-rtk"])
def test_gpsd_tpv_fixes_are_reproduced(realdata, name):
    """Every TPV gpsd reports: lat/lon within 2e-7°, time of day exact (gpsd's own date may be
    week-rollover corrected, so only the clock is compared)."""
    log = realdata / "gnss" / "gpsd" / f"{name}.log"
    lines = log.with_suffix(".log.chk").read_text().splitlines()
    tpvs = [json.loads(x) for x in lines if x.startswith("{\"class\":\"TPV\"")]
    tpvs = [t for t in tpvs if "lat" in t]
    assert tpvs
    recs = list(decode_file("ublox", log))

    def clock(rec):
        return rec["time"][-13:-1] if rec["time"] and rec["time"].endswith("Z") else rec["time"]

    for tpv in tpvs:
        want_clock = tpv["time"][11:23] if "time" in tpv else None
        hits = [r for r in recs if abs(r["lat"] - tpv["lat"]) <= 2e-7 and abs(r["lon"] - tpv["lon"]) <= 2e-7
                and (want_clock is None or clock(r) == want_clock)]
        assert hits, f"{name}: TPV {tpv.get('time')} {tpv['lat']} {tpv['lon']} not reproduced"


def _without_nav_pvt(data: bytes) -> bytes:
    """The capture as a receiver that sends no NAV-PVT would have sent it."""
    from drivers.ublox import GnssFramer

    return b"".join(f for kind, f in GnssFramer(ParseStats()).feed(strip_comment_header(data))
                    if not (kind == "ubx" and f[2:4] == b"\x01\x07"))


def test_a_receiver_without_nav_pvt_still_gives_gpsds_fixes(realdata):
    """The F9P capture with its NAV-PVT frames removed: NAV-POSECEF and NAV-TIMEGPS alone give
    every TPV gpsd decoded from the whole capture (lat/lon within 2e-7°, UTC clock exact)."""
    log = realdata / "gnss" / "gpsd" / "ublox-zed-f9p-rtk.log"
    tpvs = [json.loads(x) for x in log.with_suffix(".log.chk").read_text().splitlines() if x.startswith('{"class":"TPV"')]
    recs = [r for r in decode_bytes("ublox", _without_nav_pvt(log.read_bytes())) if r["lat"] is not None]
    assert len(recs) >= len(tpvs) >= 5
    for tpv in tpvs:
        assert any(abs(r["lat"] - tpv["lat"]) <= 2e-7 and abs(r["lon"] - tpv["lon"]) <= 2e-7
                   and r["time"] == tpv["time"] for r in recs), tpv["time"]


def _ubx_nav(name: str, **fields) -> bytes:
    from pyubx2 import GET, UBXMessage

    return UBXMessage("NAV", name, GET, **fields).serialize()


def test_legacy_nav_messages_make_one_fix_per_epoch():
    """An M8 set-up: NAV-POSLLH + NAV-STATUS + NAV-TIMEUTC per epoch (a fix as soon as position
    and status are in), NAV-SOL alone (time from its week and iTOW less the leap seconds), a lost
    fix, and NAV-PVT taking over without a duplicate once the receiver sends it."""
    dec = GnssDecoder()
    itow = 388_818_000  # Thursday 12:00:18 GPS of week 2300: 12:00:00 UTC
    out = dec.feed(_ubx_nav("NAV-POSLLH", iTOW=itow, lon=15.2, lat=47.1, height=869000, hMSL=826000, hAcc=1500, vAcc=2000)
                   + _ubx_nav("NAV-STATUS", iTOW=itow, gpsFix=3, gpsFixOk=1)
                   + _ubx_nav("NAV-TIMEUTC", iTOW=itow, year=2024, month=2, day=8, hour=12, min=0, sec=0,
                              validUTC=1, validTOW=1, validWKN=1))
    assert [(r.source, r.lat, r.lon, r.height, r.h_acc, r.fix) for r in out] == [("NAV-POSLLH", 47.1, 15.2, 869.0, 1.5, 3)]
    assert out[0].time == "12:00:00.000"  # from the iTOW: the status came before NAV-TIMEUTC, no week yet
    sol = dec.feed(_ubx_nav("NAV-TIMEGPS", iTOW=itow + 1000, week=2300, leapS=18, towValid=1, weekValid=1, leapSValid=1)
                   + _ubx_nav("NAV-SOL", iTOW=itow + 1000, week=2300, gpsFix=3, gpsfixOK=1, ecefX=419543203,
                              ecefY=114082066, ecefZ=465217770, pAcc=85, numSV=17))
    assert len(sol) == 1 and sol[0].source == "NAV-SOL" and sol[0].num_sv == 17 and sol[0].h_acc == 0.85
    assert abs(sol[0].lat - 47.1290927) < 2e-7 and abs(sol[0].lon - 15.2120432) < 2e-7
    assert sol[0].time == "2024-02-08T12:00:01.000Z"
    lost = dec.feed(_ubx_nav("NAV-SOL", iTOW=itow + 2000, week=2300, gpsFix=0, gpsfixOK=0, ecefX=419543203,
                             ecefY=114082066, ecefZ=465217770, pAcc=5000, numSV=2))
    assert [r.fix for r in lost] == [0] and dec.no_fix
    pvt = dec.feed(_ubx_nav("NAV-PVT", iTOW=itow + 3000, fixType=3, gnssFixOk=1, lon=15.2, lat=47.1, numSV=12)
                   + _ubx_nav("NAV-POSLLH", iTOW=itow + 3000, lon=15.2, lat=47.1, height=0, hMSL=0, hAcc=1500, vAcc=2000)
                   + _ubx_nav("NAV-EOE", iTOW=itow + 3000))
    assert [r.source for r in pvt] == ["NAV-PVT"]


def test_a_position_without_status_waits_for_the_end_of_its_epoch():
    dec = GnssDecoder()
    first = dec.feed(_ubx_nav("NAV-HPPOSLLH", iTOW=1000, lon=15.2, lat=47.1, height=869000, hMSL=826000, hAcc=150, vAcc=200))
    assert first == []
    ended = dec.feed(_ubx_nav("NAV-TIMEUTC", iTOW=1000, year=2024, month=2, day=8, hour=9, min=30, sec=5, nano=-2000,
                              validUTC=1, validTOW=1, validWKN=1) + _ubx_nav("NAV-EOE", iTOW=1000))
    assert [(r.source, r.fix, r.h_acc, r.time) for r in ended] == [("NAV-HPPOSLLH", 3, 0.15, "2024-02-08T09:30:05.000Z")]
    # Without NAV-EOE the next epoch's first message ends it; a 90 m claim is no fix.
    dec.feed(_ubx_nav("NAV-POSLLH", iTOW=2000, lon=15.2, lat=47.1, height=0, hMSL=0, hAcc=90_000, vAcc=2000))
    nxt = dec.feed(_ubx_nav("NAV-POSLLH", iTOW=3000, lon=15.2, lat=47.1, height=0, hMSL=0, hAcc=1500, vAcc=2000))
    assert [(r.itow, r.fix) for r in nxt] == [(2.0, 0)]


def _nmea(body: str) -> bytes:
    from pynmeagps import calc_checksum

    return f"${body}*{calc_checksum(body)}\r\n".encode()


def test_gnss_record_schema_and_date(realdata):
    recs = list(decode_file("ublox", realdata / "gnss" / "gpsd" / "ublox-zed-f9p-nmea.log"))
    r = recs[0]
    assert set(r) == {"type", "time", "lat", "lon", "height", "h_acc", "fix", "rtk", "num_sv"}
    assert r["time"] == "2019-04-12T00:39:56.000Z"
    assert any(x["h_acc"] is not None for x in recs)  # GST accuracy attached
    nodate = GnssDecoder().feed(_nmea("GPGGA,123519.25,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"))
    assert nodate[0].time == "12:35:19.250"


def test_rtk_float_and_fixed_are_told_apart_from_a_plain_3d_fix():
    """GGA quality 4/5, the GNS/RMC mode letters R/F and NAV-PVT's carrSoln: a decoded fix says
    which carrier-phase solution it is, beside fix 3."""
    def one(frame):
        recs = GnssDecoder().feed(frame)
        return recs[0].fix, recs[0].to_json()["rtk"]

    gga = "GPGGA,123519.00,4807.038,N,01131.000,E,{},12,0.9,545.4,M,46.9,M,,"
    assert one(_nmea(gga.format(1))) == (3, None)
    assert one(_nmea(gga.format(4))) == (3, "fixed")
    assert one(_nmea(gga.format(5))) == (3, "float")
    assert one(_nmea("GNGNS,123519.00,4807.038,N,01131.000,E,RFNN,12,0.9,545.4,46.9,,,V")) == (3, "fixed")
    pvt = dict(iTOW=100_000, fixType=3, gnssFixOk=1, lon=15.2, lat=47.1, numSV=20)
    assert one(_ubx_nav("NAV-PVT", **pvt)) == (3, None)
    assert one(_ubx_nav("NAV-PVT", carrSoln=1, **pvt)) == (3, "float")
    assert one(_ubx_nav("NAV-PVT", carrSoln=2, **pvt)) == (3, "fixed")


def test_corrupted_pyubx2_captures_count_errors(realdata):
    for name, kind in [("pygpsdata-BADCK2.log", "checksum_errors"), ("pygpsdata-MIXED-RTCM3BADCRC.log", "checksum_errors"),
                       ("pygpsdata-MIXED3BADCK.log", "checksum_errors")]:
        stats = ParseStats()
        list(decode_file("ublox", realdata / "gnss" / "pyubx2" / name, stats))
        assert getattr(stats, kind) >= 1, name


def test_ack_is_recognised():
    from pyubx2 import UBXMessage

    msg = config_message(5, "USB")
    dec = GnssDecoder()
    dec.feed(UBXMessage("ACK", "ACK-ACK", 0, clsID=0x06, msgID=0x8A).serialize())
    assert dec.acks and dec.acks[0].ok and is_ack_for(dec.acks[0], msg)


# -- Xsens -------------------------------------------------------------------------------------
_GOLDEN_NAMES = {
    "PacketCounter": "counter", "SampleTimeFine": "sample_time_fine", "SampleTimeCoarse": "sample_time_coarse",
    "UTCTime": "utc", "StatusWord": "status_word", "StatusByte": "status_byte", "Acceleration": "acc",
    "DeltaV": "delta_v", "RateOfTurn": "gyr", "DeltaQ": "delta_q", "MagneticField": "mag", "Quaternion": "quat",
    "RotationMatrix": "rotation_matrix", "EulerAngles": "euler", "FreeAcceleration": "free_acc",
    "Temperature": "temperature", "BaroPressure": "baro_pressure", "AltitudeEllipsoid": "altitude_ellipsoid",
    "LatLon": "lat_lon", "VelocityXYZ": "velocity", "PositionECEF": "position_ecef",
}
_NOT_DECODED = {"GNSSPVTData", "GNSSSatInfo"}  # skipped by size: fieldnav takes GNSS from the u-blox


def _golden(path):
    out = []
    for block in path.read_text().strip().split("\n\n"):
        items, name = {}, None
        for line in block.splitlines():
            if line.startswith("  "):
                items[name].append(line.strip())
            else:
                name = line.rstrip(":")
                items[name] = []
        out.append(items)
    return out


def _utc(text):
    return dt.datetime.fromisoformat(text.rstrip("Z"))


@pytest.mark.parametrize("case", ["1", "2", "3", "5"])
def test_xsens_matches_einride_golden(realdata, case):
    folder = realdata / "imu_xsens" / "einride_xsens-go" / case
    dec = XsensDecoder()
    packets = dec.feed((folder / "output.bin").read_bytes())
    golden = _golden(folder / "output.golden")
    assert len(packets) == len(golden) == 100
    assert dec.stats.checksum_errors == dec.stats.parse_errors == 0
    hex_msgs = (folder / "messages.golden").read_text().split()
    assert len(hex_msgs) == 100
    for pkt, want, raw in zip(packets, golden, hex_msgs):
        assert decode_mtdata2(bytes.fromhex(raw)[4:-1]).fields == pkt.fields
        for key, vals in want.items():
            base = key.split("(")[0]
            if base in _NOT_DECODED:
                continue
            got = pkt.get(_GOLDEN_NAMES[base])
            if base in ("StatusWord", "StatusByte"):
                assert got == int(vals[0], 2)
            elif base == "UTCTime":
                assert _utc(got) == _utc(vals[0])
            elif base in ("PacketCounter", "SampleTimeFine", "SampleTimeCoarse", "BaroPressure"):
                assert got == int(vals[0])
            else:
                assert list(got) == [float(v.split(":")[-1]) for v in vals], key
            if "(" in key and "EastNorthUp" in key:
                assert pkt.frame == "ENU"


def test_markvilar_recording_starts_mid_frame_and_has_a_gap(realdata):
    dec = XsensDecoder()
    data = (realdata / "imu_xsens" / "markvilar_xsensmti-py" / "20260412_xsens_mti_recording.bin").read_bytes()
    packets = []
    for i in range(0, len(data), 1000):
        packets += dec.feed(data[i:i + 1000])
    assert len(packets) == 8015
    assert dec.stats.checksum_errors == 0
    assert dec.counter_gaps >= 1
    assert all(p.get("quat") is not None and p.get("acc") is None for p in packets)
    rec = packets[0].to_json()
    assert rec["acc"] is None and len(rec["quat"]) == 4 and isinstance(rec["sample_time_fine"], int)


def test_xsens_precisions_and_frames_decode():
    q = (0.9, 0.1, -0.2, 0.3)
    for prec, pack in [(0, lambda v: struct.pack(">4f", *v)), (3, lambda v: struct.pack(">4d", *v)),
                       (1, lambda v: struct.pack(">4i", *(round(x * 2**20) for x in v)))]:
        for frame_bits, name in [(0, "ENU"), (4, "NED"), (8, "NWU")]:
            data = pack(q)
            payload = struct.pack(">HB", 0x2010 | prec | frame_bits, len(data)) + data
            pkt = decode_mtdata2(payload)
            assert pkt.frame == name
            assert all(abs(a - b) < 1e-6 for a, b in zip(pkt.get("quat"), q))
    v = -7.25
    whole, frac = math.floor(v), round((v - math.floor(v)) * 2**32)
    data = b"".join(struct.pack(">Ih", frac, whole) for _ in range(3))
    assert decode_mtdata2(struct.pack(">HB", 0x4022, 18) + data).get("acc") == (v, v, v)


def test_xsens_extended_length_frame():
    payload = b"".join(struct.pack(">HB", 0x1020, 2) + struct.pack(">H", i) for i in range(100))  # 500 bytes
    msg = frame(0x36, payload)
    assert msg[3] == 0xFF
    dec = XsensDecoder()
    assert len(dec.feed(msg)) == 1


# -- DWM1001 -----------------------------------------------------------------------------------
LEC = ("DIST,4,AN0,1151,5.00,8.00,2.25,6.44,AN1,0CA8,0.00,8.00,2.25,6.50,AN2,111C,5.00,0.00,2.25,3.24,"
       "AN3,1150,0.00,0.00,2.25,3.89,POS,2.05,3.05,0.78,48")


def test_lec_line_parses():
    rep = parse_lec(LEC)
    assert [r.anchor_id for r in rep.ranges] == ["1151", "0CA8", "111C", "1150"]
    assert rep.ranges[1].range == 6.50 and rep.ranges[0].anchor == (5.0, 8.0, 2.25)
    assert rep.pos == (2.05, 3.05, 0.78, 48)
    assert parse_lec(LEC.split(",POS")[0]).pos is None


@pytest.mark.parametrize("bad", [
    LEC.replace("AN2", "AN1"),  # broken sequence
    LEC[:60],  # truncated
    LEC.replace("DIST,4", "DIST,5"),  # wrong count
    LEC[:40] + LEC,  # interleaved
    LEC.replace("6.44", "nan"),
    LEC.replace("6.44", "-1.0"),
    "DIST,x",
])
def test_garbled_lec_lines_are_dropped_and_counted(bad):
    dec = LecDecoder()
    assert dec.feed((bad + "\r\n" + LEC + "\r\n").encode()) == [parse_lec(LEC)]
    assert dec.stats.parse_errors == 1 and dec.stats.messages == 1


def test_shell_prompts_are_not_errors():
    dec = LecDecoder()
    out = dec.feed(b"\r\ndwm> lec\r\n" + LEC.encode() + b"\r\ndwm> ")
    assert len(out) == 1 and dec.stats.parse_errors == 0


def test_tlv_round_trip_and_resync():
    rep = DwmReport((UwbRange("0A01", 3.456, 100, (0.5, 0.5, 2.3)), UwbRange("0A02", 12.0, 80, (29.5, 0.5, 2.3))),
                    (1.234, 5.678, 1.2, 55))
    raw = encode_loc_get(rep)
    dec = TlvDecoder()
    out = dec.feed(b"\x00\xff" + raw[:10]) + dec.feed(raw[10:] + b"\x40\x01\x00" + raw)
    assert len(out) == 2
    assert out[0].ranges[0].range == 3.456 and out[0].ranges[1].anchor_id == "0A02"
    assert out[0].pos == (1.234, 5.678, 1.2, 55)


def test_dwm_auto_mode_and_json():
    rep = parse_lec(LEC)
    lines = (format_lec(rep) * 3).encode()
    recs = list(decode_bytes("dwm1001", lines))
    assert len(recs) == 3 and recs[0]["ranges"][0] == {"id": "1151", "range": 6.44, "anchor": [5.0, 8.0, 2.25]}
    assert recs[0]["pos"] == [2.05, 3.05, 0.78, 48]
    tlv = list(decode_bytes("dwm1001", encode_loc_get(rep) * 5))
    assert len(tlv) == 5 and tlv[0]["ranges"][0]["range"] == 6.44
    dec = DwmDecoder(mode="tlv")
    assert len(dec.feed(encode_loc_get(rep))) == 1


def test_comment_header_is_stripped():
    assert strip_comment_header(b"# a\r\n# b\n$GPGGA") == b"$GPGGA"
    assert strip_comment_header(b"# only") == b""


def test_decode_command(realdata, tmp_path):
    log = realdata / "gnss" / "gpsd" / "ublox-zed-f9p-rtk.log"
    res = subprocess.run([sys.executable, "-m", "fieldnav", "decode", "--device", "ublox", str(log)],
                         capture_output=True, text=True, check=True)
    lines = [json.loads(x) for x in res.stdout.splitlines()]
    assert len(lines) == 10 and all(x["type"] == "gnss" for x in lines)
    assert "10 gnss" in res.stderr and "checksum errors" in res.stderr
    res = subprocess.run([sys.executable, "-m", "fieldnav", "decode", "--device", "xsens", str(tmp_path / "none")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "no such file" in res.stderr and "Traceback" not in res.stderr


@pytest.mark.parametrize("frame_name", ["ENU", "NED", "NWU"])
def test_xsens_orientation_frames_come_out_as_enu(frame_name):
    """An MTi set to NED or NWU: the driver's ImuSample quaternion is still sensor→ENU."""
    from drivers.emulator import encode_mtdata2
    from fieldnav.core.messages import ImuSample
    from fieldnav.core.orientation import quat_from_euler_enu, quat_to_matrix

    bits = {"ENU": 0, "NED": 4, "NWU": 8}[frame_name]
    q = tuple(float(v) for v in quat_from_euler_enu(0.1, -0.2, 2.0))
    s = ImuSample(t=0.0, acc=(0.0, 0.0, 9.81), gyr=(0.0, 0.0, 0.0), quat=q, counter=1, t_device=1.0)
    raw = encode_mtdata2(s, [(0x1020, 0xFFFF), (0x2010 | bits, 100), (0x4020, 100), (0x8020, 100)], 0)
    pkt = XsensDecoder().feed(raw)[0]
    assert pkt.frame == frame_name
    got = pkt.to_message(5.0).quat
    assert abs(abs(sum(a * b for a, b in zip(got, q))) - 1) < 1e-6
    up = quat_to_matrix(got) @ [0, 0, 1.0]
    assert abs(up[2] - quat_to_matrix(q)[2, 2]) < 1e-6

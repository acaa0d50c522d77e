"""u-blox receivers (ZED-F9P and friends): UBX, NMEA and RTCM3 in one byte stream.

Decoding of each message is pyubx2's (and pynmeagps's, which it uses for NMEA); what is ours is
the push framer in front of it. pyubx2's own stream reader pulls a fixed number of bytes per
field from a blocking stream, so a short read from a serial port loses the frame, and a bit flip
in a length field swallows up to 64 KiB of good data. The framer here is fed whatever bytes
arrive, checks each frame's checksum itself, and on a failure resynchronises one byte later.

Fixes come from NAV-PVT (one atomic message per epoch, DESIGN.md §4); from the older per-topic
messages where a receiver sends no NAV-PVT (M8 timing and HNR set-ups: NAV-POSLLH / NAV-HPPOSLLH /
NAV-SOL / NAV-POSECEF with NAV-STATUS, time from NAV-TIMEUTC or NAV-TIMEGPS, gathered per epoch by
:class:`_Epoch`, as gpsd does); or, on NMEA-only receivers, from GGA / RMC / GNS / GLL with the
accuracy from GST. A NAV-PVT fix never waits for a second message of its epoch.
"""

from __future__ import annotations

import datetime as dt
import math
import re
from dataclasses import dataclass

from pynmeagps import NMEAReader
from pynmeagps import calc_checksum as calc_nmea_checksum
from pyrtcm import RTCMReader, calc_crc24q
from pyubx2 import SET, UBXMessage, UBXReader
from pyubx2 import calc_checksum as calc_ubx_checksum

from drivers.framing import Framer, ParseStats
from fieldnav.core.messages import GnssFix

_START = re.compile(rb"\xb5b|[$!]|\xd3")
_MAX_UBX = 8192  # longest UBX payload we accept (MON-VER / RXM-RAWX fit easily)
_MAX_NMEA = 255  # NMEA 0183 says 82; u-blox high-precision and proprietary lines run longer
_UBX_CLASSES = frozenset((0x01, 0x02, 0x04, 0x05, 0x06, 0x09, 0x0A, 0x0B, 0x0C, 0x0D, 0x10, 0x13, 0x21, 0x27, 0x28, 0x29))
_FIX_FROM_GGA = {0: 0, 1: 3, 2: 3, 3: 3, 4: 3, 5: 3, 6: 1, 7: 0, 8: 0}
_RTK_FROM_GGA = {4: "fixed", 5: "float"}  # GGA quality 4 RTK fixed, 5 RTK float
_RTK_FROM_MODE = {"R": "fixed", "F": "float"}  # RMC / GNS / GLL position mode letters
_RTK_FROM_CARR = {1: "float", 2: "fixed"}  # NAV-PVT carrSoln


def _rtk(msg) -> str | None:
    """The carrier-phase (RTK) solution an NMEA position sentence reports, if any."""
    if msg.msgID == "GGA":
        return _RTK_FROM_GGA.get(msg.quality) if isinstance(msg.quality, int) else None
    mode = str(getattr(msg, "posMode", "") or "")
    for letter in ("R", "F"):  # GNS: a letter per constellation; the best one counts
        if letter in mode:
            return _RTK_FROM_MODE[letter]
    return None


@dataclass(frozen=True, slots=True)
class GnssRecord:
    """One decoded position: what ``fieldnav decode`` prints and what becomes a :class:`GnssFix`."""

    source: str  # "NAV-PVT", "GGA", "RMC", ...
    tod: float | None  # UTC seconds of day, None when the message carries no time
    date: dt.date | None
    lat: float
    lon: float
    height: float | None  # metres above the ellipsoid where known, else above mean sea level
    h_acc: float | None  # metres, the receiver's claim
    fix: int  # u-blox fixType: 0 none, 1 dead reckoning, 2 2-D, 3 3-D, 4 GNSS+DR, 5 time only
    num_sv: int | None
    itow: float | None = None  # GPS time of week, seconds (UBX only)
    rtk: str | None = None  # carrier-phase solution: "float", "fixed", or None (none, or not said)

    @property
    def time(self) -> str | None:
        """UTC as ISO 8601 with a ``Z`` when the date is known, else ``HH:MM:SS.sss``."""
        if self.tod is None:
            return None
        ms = round(self.tod * 1000)
        day_ms = 86_400_000
        date = self.date
        if ms >= day_ms:  # 23:59:59.9996 rounds into tomorrow
            ms -= day_ms
            date = date + dt.timedelta(days=1) if date else None
        h, rem = divmod(ms, 3_600_000)
        m, rem = divmod(rem, 60_000)
        s, milli = divmod(rem, 1000)
        clock = f"{h:02d}:{m:02d}:{s:02d}.{milli:03d}"
        return f"{date.isoformat()}T{clock}Z" if date else clock

    def to_json(self) -> dict:
        return {"type": "gnss", "time": self.time, "lat": self.lat, "lon": self.lon, "height": self.height,
                "h_acc": self.h_acc, "fix": self.fix, "rtk": self.rtk, "num_sv": self.num_sv}

    def to_message(self, t_host: float) -> GnssFix:
        return GnssFix(t=t_host, lat=self.lat, lon=self.lon, height=self.height if self.height is not None else 0.0,
                       h_acc=self.h_acc if self.h_acc is not None else math.nan, fix_type=self.fix,
                       num_sv=self.num_sv or 0, t_device=self.itow if self.itow is not None else self.tod)


@dataclass(frozen=True, slots=True)
class Ack:
    """UBX ACK-ACK / ACK-NAK for one configuration message."""

    cls_id: int
    msg_id: int
    ok: bool


def _nmea_checksum_ok(line: bytes) -> bool:
    """A sentence's ``*HH`` against the XOR of what lies between ``$`` and ``*`` (pynmeagps's);
    the line is printable ASCII already (see ``GnssFramer._frame_at_start``)."""
    star = line.rfind(b"*")
    if star < 0 or len(line) < star + 3:
        return False
    return line[star + 1:star + 3].upper() == calc_nmea_checksum(line[1:star].decode("ascii")).encode()


_PRINTABLE = bytes(range(32, 127))


def _printable(b: bytes) -> bool:
    return not b.translate(None, _PRINTABLE)


class GnssFramer(Framer[tuple[str, bytes]]):
    """Splits a u-blox byte stream into checksummed ``("ubx"|"nmea"|"rtcm3", frame)`` pairs."""

    def _frames(self, out: list[tuple[str, bytes]]) -> None:
        data = self.buf.data
        while data:
            m = _START.search(data)
            if m is None:
                self.buf.skip(len(data) - (1 if data[-1:] == b"\xb5" else 0))
                break
            if m.start():
                self.buf.skip(m.start())
            kind, size = self._frame_at_start()
            if size == 0:  # incomplete: wait for more bytes
                break
            if kind is None:  # bad frame: resynchronise one byte later
                self.buf.skip(1)
                continue
            out.append((kind, bytes(data[:size])))
            self.buf.consume(size)
            self.stats.frames += 1

    def _frame_at_start(self) -> tuple[str | None, int]:
        """(kind, size) of the frame at the buffer's start; size 0 = need more; kind None = bad."""
        data = self.buf.data
        first = data[0]
        if first == 0xB5:
            if len(data) < 6:
                return None, 0
            length = data[4] | data[5] << 8
            if length > _MAX_UBX or data[2] not in _UBX_CLASSES:
                return None, 1
            size = 8 + length
            if len(data) < size:
                return None, 0
            if calc_ubx_checksum(bytes(data[2:size - 2])) != data[size - 2:size]:
                self.stats.checksum_errors += 1
                return None, 1
            return "ubx", size
        if first == 0xD3:
            if len(data) < 3:
                return None, 0
            if data[1] & 0xFC:
                return None, 1
            size = 6 + ((data[1] & 0x03) << 8 | data[2])
            if len(data) < size:
                return None, 0
            if calc_crc24q(bytes(data[:size])) != 0:  # over the frame with its CRC: 0 when intact
                self.stats.checksum_errors += 1
                return None, 1
            return "rtcm3", size
        end = data.find(b"\n", 1, _MAX_NMEA + 1)
        head = bytes(data[:end if end >= 0 else _MAX_NMEA + 1]).rstrip(b"\r")
        if not _printable(head):
            return None, 1  # a '$' inside binary data, not a sentence: do not wait for a newline
        if end < 0:
            return (None, 1) if len(data) > _MAX_NMEA else (None, 0)
        line = bytes(data[:end + 1])
        if not _nmea_checksum_ok(line.rstrip(b"\r\n")):
            self.stats.checksum_errors += 1
            return None, 1
        return "nmea", end + 1


def _tod(t: dt.time | str | None) -> float | None:
    if not isinstance(t, dt.time):
        return None
    return t.hour * 3600 + t.minute * 60 + t.second + t.microsecond * 1e-6


# GPS − UTC, for a receiver that has not yet said (NAV-TIMEGPS leapS): 18 s since 2017-01-01.
DEFAULT_LEAP_SECONDS = 18
_GPS_EPOCH = dt.datetime(1980, 1, 6)
# A position with no fix status in its epoch (NAV-POSLLH alone) counts as 3-D when it claims
# this accuracy or better; u-blox keeps sending the last position, with a growing hAcc, once lost.
_NO_STATUS_MAX_ACC = 50.0  # m
_LEGACY_NAV = frozenset(("NAV-POSLLH", "NAV-HPPOSLLH", "NAV-SOL", "NAV-POSECEF", "NAV-STATUS", "NAV-TIMEUTC",
                         "NAV-TIMEGPS", "NAV-EOE"))
_ECEF_TO_LLH = None


def _ecef_to_llh(x: float, y: float, z: float) -> tuple[float, float, float]:
    """WGS-84 ECEF (m) -> latitude, longitude (deg), ellipsoidal height (m), through pyproj."""
    global _ECEF_TO_LLH
    if _ECEF_TO_LLH is None:
        from pyproj import Transformer

        _ECEF_TO_LLH = Transformer.from_crs("EPSG:4978", "EPSG:4979", always_xy=True)
    lon, lat, h = _ECEF_TO_LLH.transform(x, y, z)
    return float(lat), float(lon), float(h)


@dataclass
class _Epoch:
    """What the per-topic NAV messages of one receiver epoch (one iTOW) said so far."""

    itow: int  # ms
    source: str = ""
    llh: tuple[float, float, float | None, float | None] | None = None  # lat, lon, height (m), h_acc (m)
    fix: int | None = None
    num_sv: int | None = None
    utc: tuple[dt.date | None, float] | None = None  # from NAV-TIMEUTC
    week: int | None = None
    done: bool = False

    def take(self, msg: UBXMessage) -> None:
        ident = msg.identity
        if ident == "NAV-HPPOSLLH" and not msg.invalidLlh:
            self.source, self.llh = ident, (float(msg.lat), float(msg.lon), msg.height / 1000.0, msg.hAcc / 1000.0)
        elif ident == "NAV-POSLLH" and self.source != "NAV-HPPOSLLH":
            self.source, self.llh = ident, (float(msg.lat), float(msg.lon), msg.height / 1000.0, msg.hAcc / 1000.0)
        elif ident in ("NAV-SOL", "NAV-POSECEF") and self.llh is None:
            if (msg.ecefX, msg.ecefY, msg.ecefZ) != (0, 0, 0):
                lat, lon, h = _ecef_to_llh(msg.ecefX / 100.0, msg.ecefY / 100.0, msg.ecefZ / 100.0)
                self.source, self.llh = ident, (lat, lon, h, msg.pAcc / 100.0)  # 3-D accuracy: conservative
        if ident == "NAV-SOL":
            self.fix, self.num_sv, self.week = int(msg.gpsFix) if msg.gpsfixOK else 0, int(msg.numSV), int(msg.week)
        elif ident == "NAV-STATUS":
            self.fix = int(msg.gpsFix) if msg.gpsFixOk else 0
        elif ident == "NAV-TIMEUTC" and msg.validUTC:
            tod = msg.hour * 3600 + msg.min * 60 + msg.sec + msg.nano * 1e-9
            self.utc = (dt.date(msg.year, msg.month, msg.day) if msg.validWKN else None, tod)
        elif ident == "NAV-TIMEGPS" and msg.weekValid:
            self.week = int(msg.week)

    def complete(self) -> bool:
        """A position with its fix status: nothing later in the epoch changes the fix."""
        return self.llh is not None and self.fix is not None

    def record(self, leap: int) -> GnssRecord | None:
        if self.llh is None:
            return None
        lat, lon, height, h_acc = self.llh
        fix = self.fix if self.fix is not None else (3 if h_acc is not None and h_acc <= _NO_STATUS_MAX_ACC else 0)
        if self.utc is not None:
            date, tod = self.utc
        else:  # GPS time of week, less the leap seconds, is UTC
            utc = self.itow / 1000.0 - leap
            tod = utc % 86_400.0
            date = (_GPS_EPOCH + dt.timedelta(weeks=self.week, seconds=utc)).date() if self.week is not None else None
        return GnssRecord(self.source, tod, date, lat, lon, height, h_acc, fix, self.num_sv, itow=self.itow / 1000.0)


def _num(v: object) -> float | None:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


class GnssDecoder:
    """Frames and decodes a u-blox stream; keeps the little state NMEA needs (date, 2-D/3-D, GST)."""

    def __init__(self, stats: ParseStats | None = None) -> None:
        self.stats = stats or ParseStats()
        self.framer = GnssFramer(self.stats)
        self.acks: list[Ack] = []
        self.seen: set[str] = set()  # protocols framed so far: "ubx", "nmea", "rtcm3"
        self.no_fix = False
        self._date: dt.date | None = None
        self._date_tod: float = 0.0
        self._nav_mode: int | None = None  # from GSA: 1 none, 2 2-D, 3 3-D
        self._gst: tuple[float, float] | None = None  # (tod, h_acc)
        self._pvt = False  # the receiver sends NAV-PVT: the per-topic NAV messages are ignored
        self._epoch: _Epoch | None = None
        self._leap = DEFAULT_LEAP_SECONDS
        self._ready: list[GnssRecord] = []  # legacy-epoch fixes not yet returned

    def feed(self, chunk: bytes) -> list[GnssRecord]:
        out: list[GnssRecord] = []
        for kind, frame in self.framer.feed(chunk):
            self.seen.add(kind)
            try:
                rec = self._decode(kind, frame)
            except Exception:  # noqa: BLE001 - pyubx2/pynmeagps raise many types on odd content
                self.stats.parse_errors += 1
                continue
            for r in [rec, *self._ready] if rec is not None else self._ready:
                self.stats.messages += 1
                out.append(r)
            self._ready.clear()
        return out

    def _decode(self, kind: str, frame: bytes) -> GnssRecord | None:
        if kind == "ubx":
            return self._ubx(UBXReader.parse(frame, msgmode=SET if frame[2:4] == b"\x06\x8a" else 0))
        if kind == "nmea":
            return self._nmea(NMEAReader.parse(frame))
        RTCMReader.parse(frame)  # corrections pass through; decoding proves the frame is sane
        return None

    # -- UBX ---------------------------------------------------------------------------------
    def _ubx(self, msg: UBXMessage) -> GnssRecord | None:
        ident = msg.identity
        if ident in ("ACK-ACK", "ACK-NAK"):
            self.acks.append(Ack(msg.clsID, msg.msgID, ident == "ACK-ACK"))
            del self.acks[:-32]
            return None
        if ident in _LEGACY_NAV and not self._pvt:
            return self._legacy(msg)
        if ident != "NAV-PVT":
            return None
        self._pvt, self._epoch = True, None
        date = None
        if msg.validDate:
            date = dt.date(msg.year, msg.month, msg.day)
        tod = msg.hour * 3600 + msg.min * 60 + msg.second + msg.nano * 1e-9 if msg.validTime else None
        fix = int(msg.fixType) if msg.gnssFixOk else 0
        self.no_fix = fix == 0
        return GnssRecord("NAV-PVT", tod, date, float(msg.lat), float(msg.lon), msg.height / 1000.0,
                          msg.hAcc / 1000.0, fix, int(msg.numSV), itow=msg.iTOW / 1000.0,
                          rtk=_RTK_FROM_CARR.get(int(getattr(msg, "carrSoln", 0) or 0)) if fix else None)

    def _legacy(self, msg: UBXMessage) -> GnssRecord | None:
        """Gather one epoch's per-topic NAV messages; its fix as soon as position and status are
        in, else when the epoch ends (NAV-EOE, or the first message of the next iTOW). A message
        can end one epoch and complete the next: the earlier fix waits in ``_ready``."""
        if msg.identity == "NAV-TIMEGPS" and msg.leapSValid:
            self._leap = int(msg.leapS)
        ep = self._epoch
        if ep is not None and ep.itow != msg.iTOW:
            self._finish(ep)
            ep = None
        if ep is None:
            ep = self._epoch = _Epoch(int(msg.iTOW))
        if msg.identity == "NAV-EOE":
            self._finish(ep)
        elif not ep.done:
            ep.take(msg)
            if ep.complete():
                self._finish(ep)
        return self._ready.pop(0) if self._ready else None

    def _finish(self, ep: _Epoch) -> None:
        if ep.done:
            return
        ep.done = True
        rec = ep.record(self._leap)
        if rec is not None:
            self.no_fix = rec.fix == 0
            self._ready.append(rec)
        elif ep.fix == 0:
            self.no_fix = True

    # -- NMEA --------------------------------------------------------------------------------
    def _nmea(self, msg) -> GnssRecord | None:
        mid = msg.msgID
        tod = _tod(getattr(msg, "time", None))
        if mid == "GSA":
            self._nav_mode = int(msg.navMode) if isinstance(msg.navMode, int) else None
            return None
        if mid == "GST":
            lat_e, lon_e = _num(msg.stdLat), _num(msg.stdLong)
            if lat_e is not None and lon_e is not None and tod is not None:
                self._gst = (tod, math.hypot(lat_e, lon_e))
            return None
        if mid in ("RMC", "ZDA"):
            self._remember_date(msg, tod)
        if mid not in ("GGA", "RMC", "GNS", "GLL"):
            return None
        lat, lon = _num(msg.lat), _num(msg.lon)
        if lat is None or lon is None or (lat == 0.0 and lon == 0.0):
            self.no_fix = True  # the receiver talks but has no position (cold start, indoors)
            return None
        self.no_fix = False
        return GnssRecord(mid, tod, self._date_for(tod), lat, lon, self._height(msg), self._h_acc(tod),
                          self._fix(msg), int(msg.numSV) if isinstance(getattr(msg, "numSV", None), int) else None,
                          rtk=_rtk(msg))

    def _remember_date(self, msg, tod: float | None) -> None:
        if msg.msgID == "RMC" and isinstance(msg.date, dt.date):
            self._date = msg.date
        elif msg.msgID == "ZDA" and all(isinstance(getattr(msg, k, None), int) and getattr(msg, k) for k in ("day", "month", "year")):
            try:
                self._date = dt.date(msg.year, msg.month, msg.day)
            except ValueError:
                return
        else:
            return
        self._date_tod = tod or 0.0

    def _date_for(self, tod: float | None) -> dt.date | None:
        if self._date is None or tod is None:
            return None
        if tod < self._date_tod - 43_200:  # crossed midnight since the date was read
            return self._date + dt.timedelta(days=1)
        return self._date

    def _height(self, msg) -> float | None:
        alt = _num(getattr(msg, "alt", None))
        if alt is None:
            return None
        sep = _num(getattr(msg, "sep", None))
        return alt + sep if sep is not None else alt

    def _h_acc(self, tod: float | None) -> float | None:
        if self._gst is None or tod is None or abs(tod - self._gst[0]) > 2.0:
            return None
        return self._gst[1]

    def _fix(self, msg) -> int:
        mid = msg.msgID
        if mid == "GGA":
            base = _FIX_FROM_GGA.get(msg.quality if isinstance(msg.quality, int) else 0, 0)
        elif mid in ("RMC", "GLL"):
            base = 3 if msg.status == "A" else 0
        else:  # GNS: posMode is a string of one letter per constellation
            base = 0 if set(str(msg.posMode)) <= {"N", ""} else 3
        if base == 3 and self._nav_mode in (1, 2):
            return 0 if self._nav_mode == 1 else 2
        return base


class EpochFilter:
    """Passes one fix per receiver epoch to the estimators, UBX in preference to NMEA.

    ``fieldnav decode`` prints every message; the estimators must see each epoch once, or a
    GGA and an RMC of the same second would count as two independent measurements.
    """

    def __init__(self, prefer_ubx_for: float = 2.0) -> None:
        self.prefer_ubx_for = prefer_ubx_for
        self._last_tod: float | None = None
        self._last_ubx_host = -math.inf

    def accept(self, rec: GnssRecord, t_host: float) -> bool:
        if rec.fix < 2:
            return False
        if rec.source.startswith("NAV-"):
            self._last_ubx_host = t_host
        elif t_host - self._last_ubx_host < self.prefer_ubx_for:
            return False
        if rec.tod is not None and self._last_tod is not None and abs(rec.tod - self._last_tod) < 0.05:
            return False
        self._last_tod = rec.tod
        return True


# -- configuration ---------------------------------------------------------------------------
DYNMODEL_PEDESTRIAN = 3


def port_key(port_name: str) -> str:
    """Which receiver interface a host port reaches: USB CDC-ACM is the F9P's USB, else UART1."""
    return "USB" if "ACM" in port_name or "usbmodem" in port_name else "UART1"


def config_message(rate_hz: float, interface: str) -> UBXMessage:
    """CFG-VALSET (RAM layer): measurement rate, NAV-PVT on ``interface`` every epoch, pedestrian model."""
    period_ms = max(25, round(1000.0 / rate_hz))
    return UBXMessage.config_set(1, 0, [
        ("CFG_RATE_MEAS", period_ms),
        (f"CFG_MSGOUT_UBX_NAV_PVT_{interface}", 1),
        ("CFG_NAVSPG_DYNMODEL", DYNMODEL_PEDESTRIAN),
    ])


def is_ack_for(ack: Ack, msg: UBXMessage) -> bool:
    return ack.cls_id == msg.msg_cls[0] and ack.msg_id == msg.msg_id[0]

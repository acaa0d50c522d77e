"""Xsens MTi (MTi-300 and the MTi-G family): Xbus framing, the MTData2 decoder, configuration.

No maintained Python parser exists (DESIGN.md §4), so this is ours, kept small: a framer that
checks every checksum and resynchronises one byte after a bad frame, and a table-driven MTData2
decoder for the data identifiers fieldnav uses or the health panel shows. Identifiers it does not
know (GNSS PVT blobs and the like) are skipped by their size field, never an error.

Frame: ``FA FF MID LEN [LEN u16 BE when LEN = 0xFF] payload CS`` with sum(FF..CS) ≡ 0 (mod 256).
MTData2 payload: repeated ``XDI u16 BE, size u8, data BE``; XDI & 0x3 is the precision of real
values, XDI & 0xC the orientation frame.
"""

from __future__ import annotations

import datetime as dt
import struct
from dataclasses import dataclass, field

from drivers.framing import Framer, ParseStats
from fieldnav.core.messages import ImuSample
from fieldnav.core.orientation import quat_to_enu

PREAMBLE = 0xFA
BID = 0xFF
MID_MTDATA2 = 0x36
MID_GOTO_CONFIG, MID_GOTO_CONFIG_ACK = 0x30, 0x31
MID_GOTO_MEASUREMENT, MID_GOTO_MEASUREMENT_ACK = 0x10, 0x11
MID_SET_OUTPUT_CONFIG, MID_SET_OUTPUT_CONFIG_ACK = 0xC0, 0xC1
MID_REQ_DID, MID_DEVICE_ID = 0x00, 0x01
MID_WAKEUP, MID_WAKEUP_ACK = 0x3E, 0x3F
MID_ERROR = 0x42
_MAX_LEN = 2048

FRAMES = {0x0: "ENU", 0x4: "NED", 0x8: "NWU"}
PRECISIONS = ("Float32", "FP1220", "FP1632", "Float64")

# XDI (precision and frame bits cleared) -> (name, number of real values); None = integer type
REAL_TYPES: dict[int, tuple[str, int]] = {
    0x0810: ("temperature", 1),
    0x2010: ("quat", 4),
    0x2020: ("rotation_matrix", 9),
    0x2030: ("euler", 3),
    0x4010: ("delta_v", 3),
    0x4020: ("acc", 3),
    0x4030: ("free_acc", 3),
    0x5020: ("altitude_ellipsoid", 1),
    0x5030: ("position_ecef", 3),
    0x5040: ("lat_lon", 2),
    0x8020: ("gyr", 3),
    0x8030: ("delta_q", 4),
    0xC020: ("mag", 3),
    0xD010: ("velocity", 3),
}
INT_TYPES: dict[int, tuple[str, str]] = {
    0x1020: ("counter", ">H"),
    0x1060: ("sample_time_fine", ">I"),
    0x1070: ("sample_time_coarse", ">I"),
    0x3010: ("baro_pressure", ">I"),
    0xE010: ("status_byte", ">B"),
    0xE020: ("status_word", ">I"),
}
XDI_UTC = 0x1010


def checksum(body: bytes) -> int:
    """The byte that makes sum(BID..CS) ≡ 0 mod 256; ``body`` starts at BID."""
    return (-sum(body)) & 0xFF


def frame(mid: int, payload: bytes = b"") -> bytes:
    """One Xbus message, extended length when the payload is 255 bytes or more."""
    n = len(payload)
    head = bytes((BID, mid, n)) if n < 255 else bytes((BID, mid, 0xFF)) + struct.pack(">H", n)
    body = head + payload
    return bytes((PREAMBLE,)) + body + bytes((checksum(body),))


class XbusFramer(Framer[tuple[int, bytes]]):
    """Splits an Xbus byte stream into checksummed ``(mid, payload)`` messages."""

    def _frames(self, out: list[tuple[int, bytes]]) -> None:
        data = self.buf.data
        while True:
            start = data.find(b"\xfa\xff")
            if start < 0:
                self.buf.skip(len(data) - (1 if data[-1:] == b"\xfa" else 0))
                return
            if start:
                self.buf.skip(start)
            if len(data) < 4:
                return
            n, head = data[3], 4
            if n == 0xFF:
                if len(data) < 6:
                    return
                n, head = data[4] << 8 | data[5], 6
            if n > _MAX_LEN:
                self.buf.skip(1)
                continue
            size = head + n + 1
            if len(data) < size:
                return
            if sum(data[1:size]) & 0xFF:
                self.stats.checksum_errors += 1
                self.buf.skip(1)
                continue
            out.append((data[2], bytes(data[head:head + n])))
            self.buf.consume(size)
            self.stats.frames += 1


@dataclass(slots=True)
class XsensPacket:
    """One decoded MTData2 message: every known field by name, real values as floats."""

    fields: dict[str, object] = field(default_factory=dict)
    frame: str = "ENU"  # the orientation frame the quaternion is expressed in
    precision: str = "Float32"
    unknown: int = 0  # data identifiers skipped

    def get(self, name: str):
        return self.fields.get(name)

    def to_json(self) -> dict:
        quat = self.get("quat")
        return {"type": "imu", "counter": self.get("counter"), "sample_time_fine": self.get("sample_time_fine"),
                "quat": list(quat) if quat else None, "acc": _list(self.get("acc")),
                "gyr": _list(self.get("gyr")), "mag": _list(self.get("mag"))}

    def to_message(self, t_host: float) -> ImuSample | None:
        """An ImuSample for the PDR, or None when the packet lacks acceleration or rate of turn."""
        acc, gyr = self.get("acc"), self.get("gyr")
        if acc is None or gyr is None:
            return None
        quat = self.get("quat")
        stf = self.get("sample_time_fine")
        return ImuSample(t=t_host, acc=acc, gyr=gyr, mag=self.get("mag"),
                         quat=quat_to_enu(quat, self.frame) if quat is not None else None,
                         counter=self.get("counter"), t_device=stf / 10_000.0 if stf is not None else None)


def _list(v):
    return list(v) if v is not None else None


def _reals(data: bytes, count: int, precision: int) -> tuple[float, ...] | None:
    if precision == 0:
        return struct.unpack(f">{count}f", data) if len(data) == 4 * count else None
    if precision == 3:
        return struct.unpack(f">{count}d", data) if len(data) == 8 * count else None
    if precision == 1:
        return tuple(v / 1048576.0 for v in struct.unpack(f">{count}i", data)) if len(data) == 4 * count else None
    if len(data) != 6 * count:  # 16.32: 32-bit fraction, then 16-bit signed integer part
        return None
    out = []
    for i in range(count):
        frac, whole = struct.unpack_from(">Ih", data, 6 * i)
        out.append(((whole << 32) | frac) / 4294967296.0)
    return tuple(out)


def _utc(data: bytes) -> str | None:
    if len(data) != 12:
        return None
    ns, year, month, day, hour, minute, second, _flags = struct.unpack(">IHBBBBBB", data)
    try:
        stamp = dt.datetime(year, month, day, hour, minute, second)
    except ValueError:
        return None
    return stamp.isoformat() + f".{ns // 100_000:04d}Z"


def decode_mtdata2(payload: bytes) -> XsensPacket | None:
    """Decode one MTData2 payload, or None when its items do not tile it exactly."""
    pkt = XsensPacket()
    i, n = 0, len(payload)
    while i < n:
        if i + 3 > n:
            return None
        xdi = payload[i] << 8 | payload[i + 1]
        size = payload[i + 2]
        data = payload[i + 3:i + 3 + size]
        i += 3 + size
        if len(data) != size:
            return None
        base = xdi & 0xFFF0
        if base in REAL_TYPES:
            name, count = REAL_TYPES[base]
            values = _reals(data, count, xdi & 0x3)
            if values is None:
                return None
            pkt.fields[name] = values
            if name == "quat":
                pkt.frame = FRAMES.get(xdi & 0xC, "ENU")
                pkt.precision = PRECISIONS[xdi & 0x3]
            elif name == "acc":
                pkt.precision = PRECISIONS[xdi & 0x3]
        elif xdi in INT_TYPES:
            name, fmt = INT_TYPES[xdi]
            if size != struct.calcsize(fmt):
                return None
            pkt.fields[name] = struct.unpack(fmt, data)[0]
        elif xdi == XDI_UTC:
            pkt.fields["utc"] = _utc(data)
        else:
            pkt.unknown += 1
    return pkt


class XsensDecoder:
    """Frames and decodes an MTi stream; counts packet-counter gaps and remembers replies."""

    def __init__(self, stats: ParseStats | None = None) -> None:
        self.stats = stats or ParseStats()
        self.framer = XbusFramer(self.stats)
        self.replies: list[tuple[int, bytes]] = []  # non-data messages: acks, errors, device id
        self.counter_gaps = 0  # gaps seen
        self.missed_packets = 0  # packets those gaps lost
        self.last_status: int | None = None
        self._last_counter: int | None = None

    def feed(self, chunk: bytes) -> list[XsensPacket]:
        out: list[XsensPacket] = []
        for mid, payload in self.framer.feed(chunk):
            if mid != MID_MTDATA2:
                self.replies.append((mid, payload))
                del self.replies[:-32]
                continue
            pkt = decode_mtdata2(payload)
            if pkt is None:
                self.stats.parse_errors += 1
                continue
            self._track(pkt)
            self.stats.messages += 1
            out.append(pkt)
        return out

    def _track(self, pkt: XsensPacket) -> None:
        status = pkt.get("status_word")
        if status is not None:
            self.last_status = status
        counter = pkt.get("counter")
        if counter is None:
            return
        if self._last_counter is not None:
            missed = (counter - self._last_counter - 1) % 65536
            if missed:
                self.counter_gaps += 1
                self.missed_packets += missed
        self._last_counter = counter


# -- configuration ---------------------------------------------------------------------------
XDI_OUTPUTS = (0x1020, 0x1060, 0x2010, 0x4020, 0x8020, 0xC020, 0xE020)  # counter .. status word
_MAX_RATE = 0xFFFF  # "every sample" for counters and time stamps


def output_configuration(rate_hz: int = 100, precision: int = 0, frame_bits: int = 0) -> bytes:
    """SetOutputConfiguration payload: quaternion, acceleration, rate of turn, magnetic field at
    ``rate_hz``; packet counter, SampleTimeFine and status word with every packet."""
    out = b""
    for xdi in XDI_OUTPUTS:
        if xdi & 0xFFF0 in REAL_TYPES:
            code = xdi | precision | (frame_bits if xdi == 0x2010 else 0)
            out += struct.pack(">HH", code, rate_hz)
        else:
            out += struct.pack(">HH", xdi, _MAX_RATE)
    return out

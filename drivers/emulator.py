"""Emulated chest-plate devices: the simulator's streams as real protocol bytes on pseudo-terminals.

Each emulated device owns a pty whose slave path a driver opens exactly as it would open
/dev/ttyACM0. It sends what the real device sends (NMEA, then UBX NAV-PVT once configured;
Xbus MTData2; DWM1001 TLV answers or shell ``lec`` lines) and answers the configuration the
drivers write (UBX ACKs, Xbus mode switches and acknowledgements, the PANS shell). ``unplug``
closes the pty, as pulling the cable makes the port vanish; ``replug`` opens a new one (a new
path, as a re-enumerated USB device gets) with the same serial number, which is what the
drivers' reconnect matches on. Running emulators are listed in a registry file so that
``fieldnav devices`` in another terminal finds them.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import select
import struct
import threading
import time
import tty
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from pynmeagps import NMEAMessage
from pynmeagps import calc_checksum as calc_nmea_checksum
from pyubx2 import GET, UBXMessage, UBXReader

from drivers import dwm1001, xsens
from drivers.dwm1001 import DwmReport
from fieldnav.core.messages import GnssFix, ImuSample, UwbPosition, UwbRanges
from fieldnav.core.orientation import quat_to_enu
from fieldnav.core.paths import runtime_dir

GPS_EPOCH = dt.datetime(1980, 1, 6)
LEAP_SECONDS = 18
REGISTRY = "emulated-devices.json"


# -- encoders: one message → the bytes the real device would send --------------------------------
def encode_nav_pvt(fix: GnssFix, utc: dt.datetime) -> bytes:
    itow = round(((utc - GPS_EPOCH).total_seconds() + LEAP_SECONDS) * 1000) % (7 * 86_400_000)
    whole = utc.replace(microsecond=0)
    nano = round((utc - whole).total_seconds() * 1e9)
    ok = int(fix.fix_type >= 2)
    return UBXMessage("NAV", "NAV-PVT", GET, iTOW=itow, year=whole.year, month=whole.month, day=whole.day,
                      hour=whole.hour, min=whole.minute, second=whole.second, validDate=1, validTime=1,
                      fullyResolved=1, tAcc=30, nano=nano, fixType=fix.fix_type, gnssFixOk=ok, numSV=fix.num_sv,
                      lat=round(fix.lat, 7), lon=round(fix.lon, 7), height=round(fix.height * 1000),
                      hMSL=round(fix.height * 1000), hAcc=round(fix.h_acc * 1000), vAcc=round(fix.h_acc * 1500),
                      pDOP=150).serialize()


def encode_nmea(fix: GnssFix, utc: dt.datetime) -> bytes:
    """GGA + RMC + GST of one epoch, as an NMEA-only receiver sends them."""
    t = utc.time()
    ns, ew = ("N" if fix.lat >= 0 else "S"), ("E" if fix.lon >= 0 else "W")
    lat, lon = abs(fix.lat), abs(fix.lon)
    quality = 1 if fix.fix_type >= 2 else 0
    acc = fix.h_acc / 2**0.5
    msgs = [
        NMEAMessage("GN", "GGA", GET, time=t, lat=lat, NS=ns, lon=lon, EW=ew, quality=quality, numSV=fix.num_sv,
                    HDOP=1.0, alt=round(fix.height, 1), altUnit="M", sep=0.0, sepUnit="M"),
        NMEAMessage("GN", "RMC", GET, time=t, status="A" if quality else "V", lat=lat, NS=ns, lon=lon, EW=ew,
                    spd=0.0, cog=0.0, date=utc.date(), posMode="A" if quality else "N"),
        NMEAMessage("GN", "GST", GET, time=t, rangeRms=acc, stdMajor=acc, stdMinor=acc, orient=0.0,
                    stdLat=round(acc, 3), stdLong=round(acc, 3), stdAlt=round(2 * acc, 3)),
    ]
    return b"".join(m.serialize() for m in msgs)


def _with_checksum(body: str) -> bytes:
    return f"${body}*{calc_nmea_checksum(body)}\r\n".encode()


NO_FIX_NMEA = _with_checksum("GNGGA,,,,,,0,00,99.99,,,,,,") + _with_checksum("GNRMC,,V,,,,,,,,,,N,V")

_ENU_TO = {"ENU": 0x0, "NED": 0x4, "NWU": 0x8}


def quat_from_enu(q: tuple[float, float, float, float], frame: str) -> tuple[float, float, float, float]:
    """Inverse of :func:`fieldnav.core.orientation.quat_to_enu` (what an MTi set to NED/NWU reports)."""
    r = quat_to_enu((1.0, 0.0, 0.0, 0.0), frame)  # the frame→ENU rotation itself
    a0, a1, a2, a3 = r[0], -r[1], -r[2], -r[3]
    b0, b1, b2, b3 = q
    return (a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3, a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1, a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0)


def _real(values: Iterable[float], precision: int) -> bytes:
    values = list(values)
    if precision == 0:
        return struct.pack(f">{len(values)}f", *values)
    if precision == 3:
        return struct.pack(f">{len(values)}d", *values)
    if precision == 1:
        return struct.pack(f">{len(values)}i", *(round(v * 1048576) for v in values))
    out = b""
    for v in values:
        raw = round(v * 4294967296)
        out += struct.pack(">Ih", raw & 0xFFFFFFFF, raw >> 32)
    return out


def encode_mtdata2(s: ImuSample, outputs: list[tuple[int, int]], index: int, rate: float = 100.0) -> bytes:
    """One MTData2 frame with the configured outputs (``(xdi, rate_hz)``; 0xFFFF = every packet)."""
    payload = b""
    counter = s.counter if s.counter is not None else index % 65536
    stf = round((s.t_device if s.t_device is not None else s.t) * 10_000) & 0xFFFFFFFF
    for xdi, hz in outputs:
        if hz != 0xFFFF and hz < rate and index % max(1, round(rate / max(hz, 1))):
            continue
        base, prec = xdi & 0xFFF0, xdi & 0x3
        if xdi == 0x1020:
            data = struct.pack(">H", counter)
        elif xdi == 0x1060:
            data = struct.pack(">I", stf)
        elif xdi == 0xE020:
            data = struct.pack(">I", 0x00000007)  # self-test, filter valid, GNSS fix
        elif base == 0x2010 and s.quat is not None:
            frame = {v: k for k, v in _ENU_TO.items()}.get(xdi & 0xC, "ENU")
            data = _real(quat_from_enu(s.quat, frame) if frame != "ENU" else s.quat, prec)
        elif base == 0x4020:
            data = _real(s.acc, prec)
        elif base == 0x8020:
            data = _real(s.gyr, prec)
        elif base == 0xC020 and s.mag is not None:
            data = _real(s.mag, prec)
        else:
            continue
        payload += struct.pack(">HB", xdi, len(data)) + data
    return xsens.frame(xsens.MID_MTDATA2, payload)


# -- the devices' behaviour ---------------------------------------------------------------------
@dataclass
class Identity:
    kind: str
    serial_number: str
    description: str
    vid: int
    pid: int


class EmulatedUblox:
    """ZED-F9P: NMEA GGA/RMC/GST out of the box; NAV-PVT once CFG-VALSET enables it (ACKed)."""

    identity = Identity("ublox", "EMU-F9P-0001", "u-blox GNSS receiver (emulated ZED-F9P)", 0x1546, 0x01A9)

    def __init__(self, utc0: dt.datetime, nmea_only: bool = False) -> None:
        self.utc0 = utc0
        self.nmea_only = nmea_only
        self.nav_pvt = False
        self.nmea = True
        self.rate_ms = 200
        self.dynmodel = 0
        self._inbuf = b""

    def encode(self, msg: GnssFix) -> bytes:
        utc = self.utc0 + dt.timedelta(seconds=msg.t_device if msg.t_device is not None else msg.t)
        out = encode_nmea(msg, utc) if self.nmea else b""
        if self.nav_pvt:
            out += encode_nav_pvt(msg, utc)
        return out

    def handle(self, data: bytes) -> bytes:
        self._inbuf = (self._inbuf + data)[-4096:]
        replies = b""
        while True:
            i = self._inbuf.find(b"\xb5b")
            if i < 0 or len(self._inbuf) < i + 8:
                return replies
            n = self._inbuf[i + 4] | self._inbuf[i + 5] << 8
            if len(self._inbuf) < i + 8 + n:
                return replies
            raw, self._inbuf = self._inbuf[i:i + 8 + n], self._inbuf[i + 8 + n:]
            if self.nmea_only:
                continue  # an NMEA-only receiver ignores UBX
            replies += self._configure(raw)

    def _configure(self, raw: bytes) -> bytes:
        try:
            msg = UBXReader.parse(raw, msgmode=1)
        except Exception:  # noqa: BLE001 - a garbled command is NAKed, as the receiver does
            return UBXMessage("ACK", "ACK-NAK", GET, clsID=raw[2], msgID=raw[3]).serialize()
        if msg.identity == "CFG-VALSET":
            for key, value in vars(msg).items():
                if key.startswith("CFG_MSGOUT_UBX_NAV_PVT_"):
                    self.nav_pvt = bool(value)
                elif key == "CFG_RATE_MEAS":
                    self.rate_ms = int(value)
                elif key == "CFG_NAVSPG_DYNMODEL":
                    self.dynmodel = int(value)
                elif key.startswith("CFG_MSGOUT_NMEA_ID_GGA_"):
                    self.nmea = bool(value)
        return UBXMessage("ACK", "ACK-ACK", GET, clsID=raw[2], msgID=raw[3]).serialize()


class EmulatedXsens:
    """MTi-300: streams MTData2 in measurement mode; GoToConfig / SetOutputConfiguration /
    GoToMeasurement / ReqDID answered as the device does."""

    identity = Identity("xsens", "EMU-MTI-0300", "Xsens MTi-300 (emulated)", 0x2639, 0x0300)
    DEVICE_ID = 0x03700001

    def __init__(self) -> None:
        self.measuring = True
        self.outputs: list[tuple[int, int]] = [(x, 0xFFFF if x & 0xFFF0 not in xsens.REAL_TYPES else 100)
                                               for x in xsens.XDI_OUTPUTS]
        self._framer = xsens.XbusFramer()
        self._index = 0

    def encode(self, msg: ImuSample) -> bytes:
        self._index += 1
        return encode_mtdata2(msg, self.outputs, self._index - 1) if self.measuring else b""

    def handle(self, data: bytes) -> bytes:
        out = b""
        for mid, payload in self._framer.feed(data):
            if mid == xsens.MID_GOTO_CONFIG:
                self.measuring = False
                out += xsens.frame(xsens.MID_GOTO_CONFIG_ACK)
            elif mid == xsens.MID_GOTO_MEASUREMENT:
                self.measuring = True
                out += xsens.frame(xsens.MID_GOTO_MEASUREMENT_ACK)
            elif mid == xsens.MID_REQ_DID:
                out += xsens.frame(xsens.MID_DEVICE_ID, struct.pack(">I", self.DEVICE_ID))
            elif mid == xsens.MID_SET_OUTPUT_CONFIG and not self.measuring:
                pairs = [struct.unpack_from(">HH", payload, i) for i in range(0, len(payload) - 3, 4)]
                self.outputs = pairs
                out += xsens.frame(xsens.MID_SET_OUTPUT_CONFIG_ACK, payload)
            elif mid == xsens.MID_SET_OUTPUT_CONFIG:
                out += xsens.frame(xsens.MID_ERROR, b"\x04")  # not in config mode
        return out


class EmulatedDwm:
    """DWM1001 tag with PANS: TLV API after reset; two ``\\r`` within a second open the shell."""

    identity = Identity("dwm1001", "EMU-DWM-1001", "SEGGER J-Link (emulated DWM1001-DEV)", 0x1366, 0x0105)

    def __init__(self) -> None:
        self.shell = False
        self.lec = False
        self.latest: DwmReport | None = None
        self.rates = (1, 50)  # 100 ms units: moving, stationary
        self._last_cr = -10.0
        self._last_rx = -10.0
        self._line = b""
        self._tlv = b""

    def encode(self, report: DwmReport) -> bytes:
        self.latest = report
        return dwm1001.format_lec(report).encode() if self.shell and self.lec else b""

    def handle(self, data: bytes, now: float) -> bytes:
        return self._shell(data) if self.shell else self._tlv_mode(data, now)

    def _tlv_mode(self, data: bytes, now: float) -> bytes:
        out = b""
        if now - self._last_rx > 0.2:  # the firmware drops a half-received command after a pause
            self._tlv = b""
        self._last_rx = now
        self._tlv += data
        while self._tlv:
            if self._tlv[0] == 0x0D:  # Enter: two within a second switch to the shell
                self._tlv = self._tlv[1:]
                if now - self._last_cr < 1.0:
                    self.shell, self._last_cr = True, -10.0
                    return out + b"\r\ndwm> " + (self._shell(self._tlv) if self._tlv else b"")
                self._last_cr = now
                continue
            if len(self._tlv) < 2 or len(self._tlv) < 2 + self._tlv[1]:
                break
            t, n = self._tlv[0], self._tlv[1]
            body, self._tlv = self._tlv[2:2 + n], self._tlv[2 + n:]
            if t == 0x0C:
                out += dwm1001.encode_loc_get(self.latest or DwmReport(()))
            elif t == 0x03 and n == 4:
                self.rates = struct.unpack("<HH", body)
                out += bytes((0x40, 1, 0))
            else:
                out += bytes((0x40, 1, 2))  # unknown command
        return out

    def _shell(self, data: bytes) -> bytes:
        out = b""
        self._line += data
        while b"\r" in self._line:
            cmd, self._line = self._line.split(b"\r", 1)
            cmd = cmd.strip().decode("ascii", "replace")
            out += cmd.encode() + b"\r\n"  # the shell echoes
            if cmd == "lec":
                self.lec = not self.lec
            elif cmd.startswith("aurs"):
                parts = cmd.split()
                if len(parts) == 3 and all(p.isdigit() for p in parts[1:]):
                    self.rates = (int(parts[1]), int(parts[2]))
                    out += b"err code: 0\r\n"
            elif cmd == "quit":
                self.shell = self.lec = False
                return out
            out += b"dwm> "
        return out


# -- ptys and the player --------------------------------------------------------------------------
class Pty:
    """One pseudo-terminal pair; the slave path is the device's port. Writes never block: a
    full buffer drops bytes, as a serial line overruns."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.dropped = 0

    def write(self, data: bytes) -> None:
        try:
            n = os.write(self.master, data)
            self.dropped += len(data) - n
        except BlockingIOError:
            self.dropped += len(data)
        except OSError:
            self.dropped += len(data)

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            return b""

    def close(self) -> None:
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


class Emulators:
    """The three devices on ptys, fed from one simulated walk paced at ``speed`` × real time."""

    def __init__(self, messages: Iterable, speed: float = 1.0, utc0: dt.datetime | None = None,
                 kinds: Iterable[str] = ("ublox", "xsens", "dwm1001"), registry: Path | None = None,
                 nmea_only: bool = False) -> None:
        utc0 = utc0 or dt.datetime.now(dt.UTC).replace(tzinfo=None, microsecond=0)
        all_devices = {"ublox": EmulatedUblox(utc0, nmea_only), "xsens": EmulatedXsens(), "dwm1001": EmulatedDwm()}
        self.devices = {k: all_devices[k] for k in kinds}
        self.ptys: dict[str, Pty | None] = {k: Pty() for k in self.devices}
        self.sent = {k: 0 for k in self.devices}
        self.speed = speed
        self.registry = registry or runtime_dir() / REGISTRY
        self._messages = messages
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._go = threading.Event()
        self.finished = threading.Event()
        self._threads = [threading.Thread(target=self._serve, daemon=True, name="emu-serve"),
                         threading.Thread(target=self._play, daemon=True, name="emu-play")]
        for t in self._threads:
            t.start()
        self._write_registry()

    # public ----------------------------------------------------------------------------------
    @property
    def paths(self) -> dict[str, str | None]:
        with self._lock:
            return {k: p.path if p else None for k, p in self.ptys.items()}

    def start_streaming(self) -> None:
        """Begin the walk (devices answer configuration before this, but send no data)."""
        self._go.set()

    def unplug(self, kind: str) -> None:
        with self._lock:
            pty = self.ptys[kind]
            self.ptys[kind] = None
        if pty:
            pty.close()
        self._write_registry()

    def replug(self, kind: str) -> None:
        with self._lock:
            if self.ptys[kind] is None:
                self.ptys[kind] = Pty()
        self._write_registry()

    def close(self) -> None:
        self._stop.set()
        self._go.set()
        for t in self._threads:
            t.join(timeout=2)
        for kind in list(self.ptys):
            self.unplug(kind)
        try:
            data = json.loads(self.registry.read_text())
            if data.get("pid") == os.getpid():
                self.registry.unlink()
        except (OSError, ValueError):
            pass

    def __enter__(self) -> Emulators:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # internals -------------------------------------------------------------------------------
    def _write_registry(self) -> None:
        entries = []
        for kind, path in self.paths.items():
            if path:
                ident = self.devices[kind].identity
                entries.append({"kind": kind, "path": path, "serial_number": ident.serial_number,
                                "description": ident.description, "vid": ident.vid, "pid": ident.pid})
        tmp = self.registry.with_suffix(".tmp")
        tmp.write_text(json.dumps({"pid": os.getpid(), "devices": entries}))
        tmp.replace(self.registry)

    def _send(self, kind: str, data: bytes) -> None:
        if not data:
            return
        with self._lock:
            pty = self.ptys.get(kind)
            if pty:
                pty.write(data)

    def _serve(self) -> None:
        """Answer whatever the drivers write to any device."""
        while not self._stop.is_set():
            with self._lock:
                fds = {p.master: k for k, p in self.ptys.items() if p}
            if not fds:
                time.sleep(0.02)
                continue
            try:
                ready, _, _ = select.select(list(fds), [], [], 0.02)
            except (OSError, ValueError):
                continue
            for fd in ready:
                kind = fds[fd]
                with self._lock:
                    pty = self.ptys.get(kind)
                    data = pty.read() if pty and pty.master == fd else b""
                if not data:
                    continue
                dev = self.devices[kind]
                reply = dev.handle(data, time.monotonic()) if kind == "dwm1001" else dev.handle(data)
                self._send(kind, reply)

    def _play(self) -> None:
        while not self._go.wait(1.0):  # before the walk: what a receiver without a fix sends
            if "ublox" in self.devices and self.devices["ublox"].nmea:
                self._send("ublox", NO_FIX_NMEA)
        start = time.monotonic()
        for kind, t, data, epoch in device_bytes(self._messages, self.devices):
            if self._stop.is_set():
                return
            delay = start + t / self.speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if data and epoch:
                self.sent[kind] += 1
            self._send(kind, data)
        self.finished.set()


def device_bytes(messages: Iterable, devices: dict) -> Iterator[tuple[str, float, bytes, bool]]:
    """(device, host time, bytes, whether it is a measurement epoch) as the emulated ``devices``
    send them during a walk: each epoch encoded as configured, and what the devices say between
    — a receiver without a fix indoors talks once a second, a tag out of range prints empty
    epochs at its update rate."""
    last_gnss = last_uwb = None
    for kind, msg, t in device_epochs(messages):
        if kind not in devices:
            continue
        if "ublox" in devices:
            last_gnss = t if last_gnss is None or kind == "ublox" else last_gnss
            if t - last_gnss >= 1.0 and devices["ublox"].nmea:
                yield "ublox", t, NO_FIX_NMEA, False
                last_gnss = t
        if "dwm1001" in devices:
            last_uwb = t if last_uwb is None or kind == "dwm1001" else last_uwb
            dwm = devices["dwm1001"]
            while t - last_uwb >= 0.15 and dwm.shell and dwm.lec:  # an epoch overdue: none came
                last_uwb += 0.1
                yield "dwm1001", last_uwb, b"DIST,0\r\n", False
        yield kind, t, devices[kind].encode(msg), True


def write_captures(messages: Iterable, folder: Path, utc0: dt.datetime) -> dict[str, Path]:
    """A walk as the three devices' byte streams, one capture file each (``ublox.bin``,
    ``xsens.bin``, ``dwm1001.txt``), the devices set up as fieldnav's drivers leave them:
    NAV-PVT and NMEA at 5 Hz, MTData2 at 100 Hz, the tag's shell printing ``lec``."""
    ublox, dwm = EmulatedUblox(utc0), EmulatedDwm()
    ublox.nav_pvt, dwm.shell, dwm.lec = True, True, True
    devices = {"ublox": ublox, "xsens": EmulatedXsens(), "dwm1001": dwm}
    names = {"ublox": "ublox.bin", "xsens": "xsens.bin", "dwm1001": "dwm1001.txt"}
    folder.mkdir(parents=True, exist_ok=True)
    files = {k: open(folder / names[k], "wb") for k in devices}
    try:
        for kind, _t, data, _epoch in device_bytes(messages, devices):
            files[kind].write(data)
    finally:
        for f in files.values():
            f.close()
    return {k: folder / n for k, n in names.items()}


def device_epochs(messages: Iterable) -> Iterator[tuple[str, object, float]]:
    """Sensor messages → (device, message, host time); UWB ranges and the PANS position of one
    epoch become one DWM report (one ``lec`` line)."""
    pending: UwbRanges | None = None
    for msg in messages:
        if isinstance(msg, UwbPosition) and pending is not None and msg.t == pending.t:
            yield "dwm1001", DwmReport(pending.ranges, (msg.e, msg.n, msg.u, msg.quality)), pending.t
            pending = None
            continue
        if pending is not None:
            yield "dwm1001", DwmReport(pending.ranges), pending.t
            pending = None
        if isinstance(msg, UwbRanges):
            pending = msg
        elif isinstance(msg, ImuSample):
            yield "xsens", msg, msg.t
        elif isinstance(msg, GnssFix):
            yield "ublox", msg, msg.t
        elif isinstance(msg, UwbPosition):
            yield "dwm1001", DwmReport((), (msg.e, msg.n, msg.u, msg.quality)), msg.t
    if pending is not None:
        yield "dwm1001", DwmReport(pending.ranges), pending.t


def endless_walk(scenario: str = "seamless", seed: int = 0) -> Iterator:
    """The simulator's messages for ever: walk after walk (seed, seed + 1, …), clocks continued,
    the IMU packet counter running on across walks as the real one does."""
    import dataclasses

    from fieldnav.simulator import simulate

    offset, counter, k = 0.0, 0, 0
    while True:
        run = simulate(scenario, seed + k)
        end = offset
        for msg in run.messages():
            changes: dict[str, object] = {"t": msg.t + offset}
            if isinstance(msg, ImuSample):
                changes["counter"] = counter % 65536
                counter += 1
            if getattr(msg, "t_device", None) is not None:
                changes["t_device"] = msg.t_device + offset
            out = dataclasses.replace(msg, **changes)
            end = out.t
            yield out
        offset, k = end + 1.0, k + 1

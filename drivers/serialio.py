"""The serial layer: port discovery, auto-detection, and one reader thread per device that
survives the cable being pulled.

Discovery lists what pyserial sees (USB VID/PID, serial number, description) plus the emulated
devices registered by ``fieldnav devices --emulate``. Detection listens at each likely baud rate
and recognises the device by valid frames (UBX / NMEA, Xbus, ``lec`` lines); a silent port gets
three harmless queries (DWM1001 ``dwm_loc_get``, Xbus ReqDID, UBX MON-VER poll). A
:class:`DeviceLink` owns the port: its thread reads, decodes, stamps host time and hands messages
to a queue, and after an unplug it looks every 0.2 s for a port with the same serial number
(the new path a re-enumerated USB device gets) and carries on.
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import serial
from serial.tools import list_ports

from drivers import dwm1001, xsens
from drivers.devices import DRIVERS, Driver, Setup, convert
from drivers.dwm1001 import LecDecoder, TlvDecoder
from drivers.ublox import GnssDecoder
from drivers.udev import STABLE, stable_kinds
from drivers.xsens import XsensDecoder
from fieldnav.core.messages import SensorMessage
from fieldnav.core.paths import runtime_dir

VID_HINTS = {0x1546: "ublox", 0x2639: "xsens", 0x1366: "dwm1001"}  # u-blox, Xsens, SEGGER J-Link (DWM1001-DEV)
BAUDS = {"ublox": (38400, 9600, 115200, 230400, 460800, 921600), "xsens": (115200, 921600, 460800, 230400),
         "dwm1001": (115200,)}
ALL_BAUDS = (115200, 38400, 9600, 921600, 460800, 230400)
UBX_MON_VER_POLL = bytes.fromhex("b5620a0400000e34")


@dataclass(frozen=True)
class PortInfo:
    device: str
    serial_number: str | None = None
    description: str = ""
    vid: int | None = None
    pid: int | None = None
    emulated: bool = False
    link: str | None = None  # the stable name udev gave it (drivers.udev), e.g. /dev/fieldnav-gnss

    @property
    def hint(self) -> str | None:
        """The kind this port probably holds: its stable link's, else its USB vendor's."""
        if self.link:
            return next(k for k, name in STABLE.items() if self.link.endswith(name))
        return VID_HINTS.get(self.vid) if self.vid is not None else None

    @property
    def baud_free(self) -> bool:
        """USB CDC-ACM and ptys ignore the baud rate: one try is enough."""
        return self.emulated or "ACM" in self.device or "usbmodem" in self.device


def _registry_ports() -> list[PortInfo]:
    try:
        data = json.loads((runtime_dir() / "emulated-devices.json").read_text())
        os.kill(int(data["pid"]), 0)  # a stale file from an emulator that died
    except (OSError, ValueError, KeyError, TypeError):
        return []
    return [PortInfo(d["path"], d.get("serial_number"), d.get("description", ""), d.get("vid"), d.get("pid"), True)
            for d in data.get("devices", []) if os.path.exists(d.get("path", ""))]


def discover(include_emulated: bool = True) -> list[PortInfo]:
    """Serial ports with a device behind them (USB and on-board UARTs), emulated ones included."""
    links = {path: f"/dev/{STABLE[kind]}" for path, kind in stable_kinds().items()}
    ports = [PortInfo(p.device, p.serial_number, p.description or "", p.vid, p.pid,
                      link=links.get(os.path.realpath(p.device)))
             for p in list_ports.comports() if p.vid is not None or "AMA" in p.device or "serial" in p.device]
    return ports + (_registry_ports() if include_emulated else [])


@dataclass(frozen=True)
class Detection:
    port: PortInfo
    kind: str
    baud: int
    detail: str


def _listen(ser: serial.Serial, seconds: float) -> tuple[str, str] | None:
    decoders = {"ublox": GnssDecoder(), "xsens": XsensDecoder(), "dwm1001": LecDecoder()}
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        data = ser.read(max(1, ser.in_waiting))
        if not data:
            continue
        for dec in decoders.values():
            dec.feed(data)
        if decoders["xsens"].stats.frames >= 2:
            return "xsens", "MTData2 streaming"
        if decoders["dwm1001"].stats.messages >= 1:
            return "dwm1001", "shell, lec streaming"
        g = decoders["ublox"]
        if g.stats.frames >= 2:
            return "ublox", "+".join(sorted(g.seen)).upper()
    return None


def _query(ser: serial.Serial, timeout: float = 0.4) -> tuple[str, str] | None:
    """Ask a silent port who it is, in an order none of the three devices minds."""
    tlv = TlvDecoder()
    ser.reset_input_buffer()
    ser.write(dwm1001.LOC_GET)
    if _read_until(ser, lambda d: (tlv.feed(d), tlv.stats.messages > 0)[1], timeout):
        return "dwm1001", "TLV API"
    xb = XsensDecoder()
    ser.write(xsens.frame(xsens.MID_REQ_DID))
    if _read_until(ser, lambda d: (xb.feed(d), any(m == xsens.MID_DEVICE_ID for m, _ in xb.replies))[1], timeout):
        return "xsens", "config mode"
    g = GnssDecoder()
    ser.write(UBX_MON_VER_POLL)
    if _read_until(ser, lambda d: (g.feed(d), g.stats.frames > 0)[1], timeout):
        return "ublox", "UBX (polled)"
    return None


def _read_until(ser: serial.Serial, done: Callable[[bytes], bool], timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        data = ser.read(max(1, ser.in_waiting))
        if data and done(data):
            return True
    return False


def probe(port: PortInfo, listen: float = 1.2) -> Detection | None:
    """Identify the device on ``port`` (None when nothing recognisable answers)."""
    bauds = (ALL_BAUDS[0],) if port.baud_free else BAUDS.get(port.hint or "", ALL_BAUDS)
    for baud in bauds:
        try:
            with serial.Serial(port.device, baud, timeout=0.05, write_timeout=0.5) as ser:
                found = _listen(ser, listen) or _query(ser)
        except (serial.SerialException, OSError, ValueError):
            return None
        if found:
            return Detection(port, found[0], baud, found[1])
    return None


def detect_all(ports: list[PortInfo] | None = None, listen: float = 1.2) -> list[Detection]:
    """Probe every port in parallel (each can take seconds at several baud rates)."""
    ports = discover() if ports is None else ports
    results: list[Detection | None] = [None] * len(ports)

    def run(i: int) -> None:
        results[i] = probe(ports[i], listen)

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(len(ports))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return [r for r in results if r is not None]


# -- the link ---------------------------------------------------------------------------------
@dataclass
class Health:
    kind: str
    port: str
    state: str = "connecting"  # connecting, configuring, ok, degraded, lost
    rate_hz: float = 0.0
    last_age: float = float("inf")  # seconds since the last valid frame
    bytes: int = 0
    messages: int = 0
    checksum_errors: int = 0
    parse_errors: int = 0
    dropped_bytes: int = 0
    reconnects: int = 0
    queue_drops: int = 0
    gaps: list[tuple[float, float | None]] = field(default_factory=list)  # (lost at, back at) host times
    setup: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)  # unexpected reader failures (it carried on)
    status: dict[str, object] = field(default_factory=dict)


class DeviceLink:
    """One device's reader thread. ``get()``/``drain()`` never block; messages carry host time."""

    RESCAN_S = 0.2

    def __init__(self, detection: Detection, driver: Driver | None = None,
                 sink: Callable[[SensorMessage], None] | None = None,
                 on_bytes: Callable[[float, bytes], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, configure: bool = True, maxsize: int = 200_000) -> None:
        self.port = detection.port
        self.baud = detection.baud
        self.driver = driver or DRIVERS[detection.kind]()
        self.kind = self.driver.kind
        self.name = self.port.device
        self.queue: queue.Queue[SensorMessage] = queue.Queue(maxsize)
        self._sink = sink
        self._on_bytes = on_bytes
        self._clock = clock
        self._configure = configure
        self._ser: serial.Serial | None = None
        self._stop = threading.Event()
        self._reconfigure = threading.Event()
        self._lock = threading.Lock()
        self._times: deque[float] = deque()
        self._last = -float("inf")
        self._health = Health(self.kind, self.name)
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"link-{self.kind}")

    # caller side ---------------------------------------------------------------------------
    def start(self) -> DeviceLink:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=3)
        self._close()

    def reconfigure(self) -> None:
        """Run the device's set-up again (from any thread), e.g. after staging new settings."""
        self._reconfigure.set()

    def drain(self, limit: int = 100_000) -> list[SensorMessage]:
        out = []
        try:
            while len(out) < limit:
                out.append(self.queue.get_nowait())
        except queue.Empty:
            pass
        return out

    def health(self) -> Health:
        now = self._clock()
        with self._lock:
            h = replace(self._health, gaps=list(self._health.gaps), setup=list(self._health.setup),
                        errors=list(self._health.errors), status=dict(self.driver.status))
            while self._times and self._times[0] < now - 2.0:
                self._times.popleft()
            h.rate_hz = len(self._times) / 2.0
        s = self.driver.stats
        h.bytes, h.messages, h.checksum_errors = s.bytes, s.messages, s.checksum_errors
        h.parse_errors, h.dropped_bytes = s.parse_errors, s.dropped_bytes
        h.last_age = now - self._last
        if h.state == "ok" and (h.last_age > 2.0):
            h.state = "lost"
        elif h.state == "ok" and (h.rate_hz < 0.5 * self.driver.expected_rate or h.last_age > 0.5
                                  or (self.kind == "ublox" and (h.status.get("fix") or 0) < 3)):
            h.state = "degraded"
        return h

    # Port protocol for the set-up dialogue (reader thread only) ------------------------------
    def write(self, data: bytes) -> None:
        if self._ser is not None:
            self._ser.write(data)

    def wait_for(self, done: Callable[[], bool], timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if done():
                return True
            self._read_once()
            if self._ser is None:
                return False
        return done()

    # reader thread -------------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._step()
            except Exception as exc:  # noqa: BLE001 - the reader must outlive any one bad moment
                with self._lock:
                    self._health.errors.append(f"{type(exc).__name__}: {exc}")
                    del self._health.errors[:-8]
                self._lost()
                self._stop.wait(self.RESCAN_S)

    def _step(self) -> None:
        """One turn of the reader: (re)connect, or read, decode and poll."""
        if self._ser is None:
            if not self._connect():
                self._stop.wait(self.RESCAN_S)
            return
        if self._reconfigure.is_set():
            self._reconfigure.clear()
            self._setup()
        self._read_once()
        if self._ser is not None:
            try:
                self.driver.poll(self, self._clock())
            except (serial.SerialException, OSError):
                self._lost()

    def _read_once(self) -> None:
        ser = self._ser
        if ser is None:
            return
        try:
            data = ser.read(max(1, ser.in_waiting))
        except (serial.SerialException, OSError, TypeError, AttributeError):
            self._lost()
            return
        if data:
            self._deliver(self._clock(), data)

    def _deliver(self, now: float, data: bytes) -> None:
        if self._on_bytes:
            self._on_bytes(now, data)
        stats = self.driver.stats
        frames = stats.frames
        records = self.driver.decoder.feed(data)
        if stats.frames != frames:  # the device is talking (a receiver without a fix, too)
            self._last = now
        for rec in records:
            msgs = convert(self.driver, rec, now)
            if msgs:  # the rate counts what reaches the estimators, not repeats
                with self._lock:
                    self._times.append(now)
            for msg in msgs:
                if self._sink is not None:
                    self._sink(msg)
                    continue
                try:
                    self.queue.put_nowait(msg)
                except queue.Full:
                    self._health.queue_drops += 1

    def _find_path(self) -> str | None:
        ports = discover()
        if self.port.serial_number:
            for p in ports:
                if p.serial_number == self.port.serial_number:
                    return p.device
            return None
        return self.port.device if os.path.exists(self.port.device) else None

    def _connect(self) -> bool:
        path = self._find_path()
        if path is None:
            return False
        try:
            ser = serial.Serial(path, self.baud, timeout=0.01, write_timeout=0.5)  # 10 ms: TLV polling
        except (serial.SerialException, OSError, ValueError):
            return False
        self._ser = ser
        self.name = path
        with self._lock:
            h = self._health
            h.port = path
            if h.gaps and h.gaps[-1][1] is None:
                h.gaps[-1] = (h.gaps[-1][0], self._clock())
                h.reconnects += 1
        self._setup()
        return True

    def _setup(self) -> None:
        with self._lock:
            self._health.state = "configuring"
        try:
            result = self.driver.setup(self) if self._configure else Setup(True, ["not configured (as found)"])
        except (serial.SerialException, OSError) as exc:
            self._lost()
            result = Setup(False, [f"set-up failed: {exc}"])
        with self._lock:
            self._health.setup = result.steps
            if self._ser is not None:
                self._health.state = "ok"

    def _lost(self) -> None:
        self._close()
        with self._lock:
            self._health.state = "lost"
            if not self._health.gaps or self._health.gaps[-1][1] is not None:
                self._health.gaps.append((self._clock(), None))

    def _close(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

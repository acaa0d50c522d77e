"""Decoding a recorded byte capture (``fieldnav decode``): one decoder per device kind.

Captures are what a device sent, byte for byte; gpsd's test logs (gpsfake format) add ``#``
comment lines in front, which are skipped.
"""

from __future__ import annotations

import datetime as dt
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

from drivers.devices import DRIVERS, convert
from drivers.dwm1001 import DwmDecoder
from drivers.framing import ParseStats
from drivers.ublox import GnssDecoder
from drivers.xsens import XsensDecoder

DECODERS = {"ublox": GnssDecoder, "xsens": XsensDecoder, "dwm1001": DwmDecoder}
CHUNK = 4096  # what a serial read typically hands over


def strip_comment_header(data: bytes) -> bytes:
    """Drop leading ``#`` lines (the gpsfake header); device bytes never start with ``#``."""
    i = 0
    while data[i:i + 1] == b"#":
        nl = data.find(b"\n", i)
        if nl < 0:
            return b""
        i = nl + 1
    return data[i:]


def decode_bytes(device: str, data: bytes, stats: ParseStats | None = None) -> Iterator[dict]:
    """Every decoded record of a capture as the JSON-ready dict ``fieldnav decode`` prints."""
    decoder = DECODERS[device](stats)
    data = strip_comment_header(data)
    for i in range(0, len(data), CHUNK):
        for rec in decoder.feed(data[i:i + CHUNK]):
            yield rec.to_json()


def decode_file(device: str, path: Path, stats: ParseStats | None = None) -> Iterator[dict]:
    return decode_bytes(device, path.read_bytes(), stats)


# -- captures as fieldnav messages ----------------------------------------------------------------
def decode_timed(kind: str, chunks: Iterable[tuple[float, bytes]], settings: dict | None = None) -> Iterator:
    """Bytes with the host time each chunk was read at (a session's ``/raw/<device>``), through
    the device's driver exactly as the live link took them: the messages the session recorded
    (a driver fixed since then reaches old recordings this way)."""
    driver = _driver(kind, settings)
    for t, data in chunks:
        for rec in driver.decoder.feed(data):
            yield from convert(driver, rec, t)


@dataclass
class Capture:
    """A capture as fieldnav messages: their decoder's counts, the UNIX time of session time 0
    where the device knows the date (a receiver's UTC), and why there are none, when so."""

    messages: list
    stats: ParseStats
    utc0: float | None = None
    why_empty: str = ""


WHY_EMPTY = {"ublox": "no position fix in its {n} frames", "dwm1001": "no ranges or positions in its {n} lines",
             "xsens": "its {n} frames carry no acceleration and rate of turn (MTData2 with those outputs)"}


def decode_capture(kind: str, data: bytes, settings: dict | None = None, offset: float = 0.0) -> Capture:
    """A capture file without host times as fieldnav messages, each record timed from the
    device's own clock — u-blox UTC (NAV-PVT or NMEA), Xsens SampleTimeFine (unwrapped; the
    packet counter when it is absent), DWM1001 ``lec`` lines at the configured update interval
    — from 0 at its first record, plus ``offset`` seconds. Streams captured together are thus
    aligned at their first records (to within a device's first interval: 0.2 s u-blox, 10 ms
    Xsens, 0.1 s DWM1001)."""
    driver = _driver(kind, settings)
    clock = DeviceClock(kind, driver)
    data = strip_comment_header(data)
    out: list = []
    utc0 = None
    for i in range(0, len(data), CHUNK):
        for rec in driver.decoder.feed(data[i:i + CHUNK]):
            t = clock.time(rec)
            if t is None:
                continue
            if utc0 is None and kind == "ublox" and rec.date is not None:
                midnight = dt.datetime.combine(rec.date, dt.time(), tzinfo=dt.UTC).timestamp()
                utc0 = midnight + rec.tod - t
            out += convert(driver, rec, t + offset)
    frames = driver.stats.frames
    why = WHY_EMPTY[kind].format(n=frames) if frames and not out else ""
    return Capture(out, driver.stats, utc0, why)


def _driver(kind: str, settings: dict | None):
    if kind not in DRIVERS:
        raise ValueError(f"unknown device kind {kind!r} (choose from {', '.join(DRIVERS)})")
    driver = DRIVERS[kind]()
    if settings:
        driver.apply(settings)
    if kind == "dwm1001" and not settings:
        driver.decoder.mode = "auto"  # a capture says by its bytes whether it is lec text or TLV
    return driver


class DeviceClock:
    """Seconds since a capture's first record, from the device's own time keeping."""

    def __init__(self, kind: str, driver) -> None:
        self.kind, self.driver = kind, driver
        self._first: float | None = None
        self._last_raw: float | None = None
        self._wraps = 0.0
        self._index = 0

    def time(self, rec) -> float | None:
        if self.kind == "ublox":
            raw, period = rec.tod, 86_400.0  # UTC seconds of day: wraps at midnight
        elif self.kind == "xsens":
            stf = rec.get("sample_time_fine")
            raw, period = (stf / 10_000.0, 2**32 / 10_000.0) if stf is not None else \
                (rec.get("counter") / self.driver.expected_rate if rec.get("counter") is not None else None,
                 65_536 / self.driver.expected_rate)
        else:
            raw, period = self._index * self.driver.interval_s, math.inf
            self._index += 1
        if raw is None:
            return None
        if self._last_raw is not None and raw < self._last_raw - period / 2:
            self._wraps += period
        self._last_raw = raw
        t = raw + self._wraps
        self._first = t if self._first is None else self._first
        return t - self._first


RAW_WARMUP = 3.0  # s
RAW_KINDS = {"ublox": ("GnssFix",), "xsens": ("ImuSample",), "dwm1001": ("UwbRanges", "UwbPosition")}


def inputs_from_raw(session) -> tuple[list, dict[str, int]]:
    """A ``--raw`` session's inputs decoded again from its ``/raw/<device>`` bytes (at the host
    times they were read), with its ground truth, in time order. Per device, the inputs of the
    pre-roll (before the raw bytes) and of the first ``RAW_WARMUP`` s of bytes are kept as
    recorded: those bytes bring the fresh decoder to the live one's state (the frame in flight
    when the recording began; the receiver's preference for UBX over NMEA looks 2 s back).
    Returns the inputs and the number of messages decoded per device."""
    import base64
    import json

    from fieldnav.io.sessions import SessionError

    chunks: dict[str, list[tuple[float, bytes]]] = {}
    for _topic, data, _ in session.messages(topics=[f"/raw/{k}" for k in RAW_KINDS]):
        chunks.setdefault(data["device"], []).append((data["t"], base64.b64decode(data["data_base64"])))
    if not chunks:
        raise SessionError(f"{session.path.name}: no raw device bytes (record with --raw to keep them)")
    try:
        devices = json.loads(session.labels.get("devices") or "{}")
    except ValueError:
        devices = {}
    settings = {k: v.get("settings") for k, v in devices.items() if isinstance(v, dict)}
    recorded_until = {k: c[0][0] + RAW_WARMUP for k, c in chunks.items()}
    owner = {name: k for k, names in RAW_KINDS.items() for name in names}
    out, counts = [], {}
    for msg in session.inputs():
        kind = owner.get(type(msg).__name__)
        if kind not in recorded_until or msg.t <= recorded_until[kind]:
            out.append(msg)
    for kind, cs in chunks.items():
        got = [m for m in decode_timed(kind, cs, settings.get(kind)) if m.t > recorded_until[kind]]
        counts[kind] = len(got)
        out += got
    out.sort(key=lambda m: m.t)
    return out, counts

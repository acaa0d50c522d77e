"""Decoding a recorded byte capture (``fieldnav decode``): one decoder per device kind.

Captures are what a device sent, byte for byte; gpsd's test logs (gpsfake format) add ``#``
comment lines in front, which are skipped.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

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

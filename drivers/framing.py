"""Byte-stream bookkeeping shared by every protocol: counters and a bounded receive buffer.

A serial port hands over bytes in arbitrary pieces; each protocol's framer keeps what it has not
yet framed in a :class:`ByteBuffer` that never grows past ``limit`` (a device spewing garbage must
not eat the Pi's memory), and counts what it threw away in :class:`ParseStats`, the numbers the
health panel shows.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from typing import Generic, TypeVar

F = TypeVar("F")


@dataclass
class ParseStats:
    """What one decoder has seen: decoded messages, bytes, and every kind of rejection."""

    bytes: int = 0
    frames: int = 0  # frames that passed framing and checksum
    messages: int = 0  # records decoded from those frames
    checksum_errors: int = 0
    parse_errors: int = 0  # framed and checksummed, but the content made no sense
    dropped_bytes: int = 0  # bytes skipped while hunting for a frame start

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


class ByteBuffer:
    """A bytearray that keeps at most ``limit`` bytes, dropping (and counting) the oldest."""

    def __init__(self, stats: ParseStats, limit: int = 16384) -> None:
        self.data = bytearray()
        self.stats = stats
        self.limit = limit

    def extend(self, chunk: bytes) -> None:
        self.stats.bytes += len(chunk)
        self.data += chunk
        excess = len(self.data) - self.limit
        if excess > 0:
            del self.data[:excess]
            self.stats.dropped_bytes += excess

    def consume(self, n: int) -> None:
        del self.data[:n]

    def skip(self, n: int) -> None:
        """Throw away ``n`` bytes that belong to no frame."""
        del self.data[:n]
        self.stats.dropped_bytes += n


class Framer(ABC, Generic[F]):
    """Base of the binary framers: feeds the buffer in pieces no larger than a quarter of its
    limit (so one big read never pushes unframed bytes out) and collects what ``_frames`` finds."""

    def __init__(self, stats: ParseStats | None = None, limit: int = 16384) -> None:
        self.stats = stats or ParseStats()
        self.buf = ByteBuffer(self.stats, limit)

    def feed(self, chunk: bytes) -> list[F]:
        out: list[F] = []
        step = self.buf.limit // 4
        for i in range(0, len(chunk), step):
            self.buf.extend(chunk[i:i + step])
            self._frames(out)
        return out

    @abstractmethod
    def _frames(self, out: list[F]) -> None:
        """Append every complete frame at the buffer's start to ``out``, consuming it; skip
        (and count) bytes that start no frame; stop when only an incomplete frame is left."""

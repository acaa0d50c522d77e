"""Decawave/Qorvo DWM1001 tag running PANS: the shell's ``lec`` lines and the binary TLV API.

After reset the module speaks TLV; two ``\\r`` within a second switch it to the shell
(``dwm> ``), where ``lec`` streams one CSV line per ranging epoch (DESIGN.md §4). At high rates
lines arrive garbled or two interleaved, so every line is validated (field count, the
``AN0, AN1, …`` sequence, numbers that are numbers) and dropped, counted, when it fails. What we
fuse are the per-anchor ranges; the module's own POS is kept as a secondary output.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass

from drivers.framing import Framer, ParseStats
from fieldnav.core.messages import UwbPosition, UwbRange, UwbRanges

MAX_ANCHORS = 15  # a tag reports at most 4 in practice; the TLV format allows up to 15
_MAX_LINE = 512
_MAX_RANGE = 1000.0  # metres; anything longer is corruption


@dataclass(frozen=True, slots=True)
class DwmReport:
    """One ranging epoch: ranges (anchor id, metres, anchor position) and the optional PANS fix."""

    ranges: tuple[UwbRange, ...]
    pos: tuple[float, float, float, int] | None = None

    def to_json(self) -> dict:
        return {"type": "uwb",
                "ranges": [{"id": r.anchor_id, "range": r.range, "anchor": list(r.anchor) if r.anchor else None}
                           for r in self.ranges],
                "pos": list(self.pos) if self.pos else None}

    def to_messages(self, t_host: float) -> list[UwbRanges | UwbPosition]:
        out: list[UwbRanges | UwbPosition] = []
        if self.ranges:
            out.append(UwbRanges(t=t_host, ranges=self.ranges))
        if self.pos is not None:
            x, y, z, qf = self.pos
            out.append(UwbPosition(t=t_host, e=x, n=y, u=z, quality=qf, source="pans"))
        return out


def _finite(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise ValueError(text)
    return v


def parse_lec(line: str) -> DwmReport | None:
    """One ``lec`` (or ``lep``) line → report; None (a rejection) when it is not exactly well formed."""
    f = line.strip().split(",")
    try:
        if f[0] == "POS":  # lep: position only
            return DwmReport((), _pos(f[1:])) if len(f) == 5 else None
        if f[0] != "DIST":
            return None
        n = int(f[1])
        if not 0 <= n <= MAX_ANCHORS or len(f) not in (2 + 6 * n, 2 + 6 * n + 5):
            return None
        ranges = []
        for k in range(n):
            a = f[2 + 6 * k:8 + 6 * k]
            if a[0] != f"AN{k}" or len(a[1]) != 4:
                return None
            int(a[1], 16)
            d = _finite(a[5])
            if not 0.0 <= d < _MAX_RANGE:
                return None
            ranges.append(UwbRange(a[1].upper(), d, 100, (_finite(a[2]), _finite(a[3]), _finite(a[4]))))
        pos = None
        if len(f) == 2 + 6 * n + 5:
            if f[2 + 6 * n] != "POS":
                return None
            pos = _pos(f[3 + 6 * n:])
        return DwmReport(tuple(ranges), pos)
    except (ValueError, IndexError):
        return None


def _pos(f: list[str]) -> tuple[float, float, float, int]:
    qf = int(f[3])
    if not 0 <= qf <= 100:
        raise ValueError(f[3])
    return (_finite(f[0]), _finite(f[1]), _finite(f[2]), qf)


def format_lec(report: DwmReport) -> str:
    """The line a PANS tag prints for ``report`` (two decimals, as the firmware does)."""
    parts = ["DIST", str(len(report.ranges))]
    for k, r in enumerate(report.ranges):
        ax, ay, az = r.anchor or (0.0, 0.0, 0.0)
        parts += [f"AN{k}", r.anchor_id, f"{ax:.2f}", f"{ay:.2f}", f"{az:.2f}", f"{r.range:.2f}"]
    if report.pos is not None:
        x, y, z, qf = report.pos
        parts += ["POS", f"{x:.2f}", f"{y:.2f}", f"{z:.2f}", str(qf)]
    return ",".join(parts) + "\r\n"


class LecDecoder(Framer[DwmReport]):
    """Shell-mode stream: complete lines → reports; prompts and echoes are ignored, not errors."""

    def __init__(self, stats: ParseStats | None = None) -> None:
        super().__init__(stats, 4096)
        self.text: deque[str] = deque(maxlen=16)  # recent non-report lines: echoes, answers

    def shell_text(self) -> str:
        """What the shell said lately besides reports, the unfinished line (a prompt) included."""
        return "\n".join(self.text) + "\n" + bytes(self.buf.data[-64:]).decode("ascii", "replace")

    def _frames(self, out: list[DwmReport]) -> None:
        data = self.buf.data
        while True:
            end = data.find(b"\n")
            if end < 0:
                if len(data) > _MAX_LINE:
                    self.buf.skip(len(data))
                    self.stats.parse_errors += 1
                return
            line = bytes(data[:end]).decode("ascii", "replace").strip().removeprefix("dwm> ")
            self.buf.consume(end + 1)
            if not line.startswith(("DIST", "POS")) and "DIST," not in line:
                self.text.append(line)  # prompt, echo, banner, command answer
                continue
            self.stats.frames += 1
            rep = parse_lec(line)
            if rep is None:
                self.stats.parse_errors += 1
                continue
            self.stats.messages += 1
            out.append(rep)


# -- TLV API ---------------------------------------------------------------------------------
LOC_GET = bytes((0x0C, 0x00))
T_ERR, T_POS, T_RANGES = 0x40, 0x41, 0x49


def update_rate_set(moving_s: float, stationary_s: float) -> bytes:
    """dwm_upd_rate_set: both intervals in 100 ms units (the tag drops to ~0.1 Hz when
    stationary unless the stationary rate is set too)."""
    return bytes((0x03, 0x04)) + struct.pack("<HH", max(1, round(moving_s * 10)), max(1, round(stationary_s * 10)))


def encode_loc_get(report: DwmReport, err: int = 0) -> bytes:
    """The TLV response to ``dwm_loc_get`` for a tag (what the emulator sends, and tests use)."""
    x, y, z, qf = report.pos if report.pos is not None else (0.0, 0.0, 0.0, 0)
    out = bytes((T_ERR, 1, err, T_POS, 13)) + struct.pack("<iiiB", round(x * 1000), round(y * 1000), round(z * 1000), qf)
    body = bytes((len(report.ranges),))
    for r in report.ranges:
        ax, ay, az = r.anchor or (0.0, 0.0, 0.0)
        body += struct.pack("<HIBiiiB", int(r.anchor_id, 16), round(r.range * 1000), r.quality,
                            round(ax * 1000), round(ay * 1000), round(az * 1000), r.quality)
    return out + bytes((T_RANGES, len(body))) + body


class TlvDecoder(Framer[DwmReport]):
    """TLV-mode stream of ``dwm_loc_get`` responses: ``40 01 err, 41 0D pos, 49 len ranges``."""

    def __init__(self, stats: ParseStats | None = None) -> None:
        super().__init__(stats, 4096)
        self.errors: list[int] = []  # non-zero error codes the module answered with

    def _frames(self, out: list[DwmReport]) -> None:
        data = self.buf.data
        while True:
            start = data.find(bytes((T_ERR, 1)))
            if start < 0:
                self.buf.skip(max(0, len(data) - 1))
                return
            if start:
                self.buf.skip(start)
            if len(data) < 3:
                return
            if data[2] != 0 or len(data) < 5 or data[3] != T_POS:
                if data[2] != 0:
                    self.errors.append(data[2])
                    del self.errors[:-16]
                if len(data) < 5 and data[2] == 0:
                    return
                self.buf.consume(3)  # a bare status reply (e.g. to a rate change)
                continue
            size = self._size()
            if size == 0:
                return
            if size < 0:
                self.stats.parse_errors += 1
                self.buf.skip(1)
                continue
            rep = self._decode(bytes(data[:size]))
            self.buf.consume(size)
            self.stats.frames += 1
            if rep is None:
                self.stats.parse_errors += 1
            else:
                self.stats.messages += 1
                out.append(rep)

    def _size(self) -> int:
        """Bytes of the response at the buffer start: 0 = need more, -1 = not a valid response."""
        data = self.buf.data
        if data[4] != 13:
            return -1
        if len(data) < 20:
            return 0
        if data[18] != T_RANGES:
            return 18  # an anchor, or a tag without range TLV: position only
        n = data[19]
        if len(data) < 21:
            return 0
        if n != 1 + 20 * data[20] or data[20] > MAX_ANCHORS:
            return -1
        return 20 + n if len(data) >= 20 + n else 0

    @staticmethod
    def _decode(resp: bytes) -> DwmReport | None:
        x, y, z, qf = struct.unpack_from("<iiiB", resp, 5)
        if qf > 100:
            return None
        ranges = []
        if len(resp) > 18:
            for k in range(resp[20]):
                addr, dist, rqf, ax, ay, az, _aqf = struct.unpack_from("<HIBiiiB", resp, 21 + 20 * k)
                if dist / 1000.0 >= _MAX_RANGE:
                    return None
                ranges.append(UwbRange(f"{addr:04X}", dist / 1000.0, rqf, (ax / 1000.0, ay / 1000.0, az / 1000.0)))
        pos = (x / 1000.0, y / 1000.0, z / 1000.0, qf) if qf else None  # quality 0: the tag has no fix
        return DwmReport(tuple(ranges), pos)


class DwmDecoder:
    """Either mode: ``"lec"``, ``"tlv"``, or ``"auto"`` (decide from the first bytes, for captures)."""

    def __init__(self, stats: ParseStats | None = None, mode: str = "auto") -> None:
        self.stats = stats or ParseStats()
        self.mode = mode
        self._lec = LecDecoder(self.stats)
        self._tlv = TlvDecoder(self.stats)
        self._sniff = b""

    def feed(self, chunk: bytes) -> list[DwmReport]:
        if self.mode == "auto":
            self._sniff += chunk
            if len(self._sniff) < 64 and b"\n" not in self._sniff:
                return []
            text = sum(32 <= c < 127 or c in (9, 10, 13) for c in self._sniff[:256])
            self.mode = "lec" if text >= 0.9 * min(len(self._sniff), 256) else "tlv"
            chunk, self._sniff = self._sniff, b""
        return (self._lec if self.mode == "lec" else self._tlv).feed(chunk)

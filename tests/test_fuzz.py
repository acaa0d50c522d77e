"""Fuzzing every parser: random bytes, truncations, bit flips, splices of real traffic.

Nothing may escape as an exception, nothing may hang, the receive buffers stay bounded, and
checksum failures are counted, never fatal.
"""


import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pynmeagps import calc_checksum

from drivers.dwm1001 import (
    DwmDecoder,
    DwmReport,
    LecDecoder,
    TlvDecoder,
    encode_loc_get,
    format_lec,
)
from drivers.ublox import GnssDecoder, config_message
from drivers.xsens import XsensDecoder, frame
from fieldnav.core.messages import UwbRange
from tests.conftest import REALDATA

DECODERS = {"ublox": GnssDecoder, "xsens": XsensDecoder, "lec": LecDecoder, "tlv": TlvDecoder, "dwm": DwmDecoder}


def _samples() -> dict[str, bytes]:
    """Valid traffic for each protocol: real captures when present, always our own encodings too."""
    rep = DwmReport((UwbRange("0A01", 3.5, 100, (0.5, 0.5, 2.3)), UwbRange("0A02", 9.25, 100, (29.5, 0.5, 2.3))),
                    (1.0, 2.0, 0.0, 50))
    gga = b"$GPGGA,123519.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,*"
    cs = int(calc_checksum(gga[1:-1].decode()), 16)
    out = {
        "ublox": gga + f"{cs:02X}\r\n".encode() + config_message(5, "USB").serialize(),
        "xsens": frame(0x36, bytes.fromhex("102002ab16106004031559b5")) * 3,
        "lec": format_lec(rep).encode() * 3,
        "tlv": encode_loc_get(rep) * 3,
    }
    out["dwm"] = out["lec"]
    if REALDATA.is_dir():
        out["ublox"] += (REALDATA / "gnss" / "gpsd" / "ublox-zed-f9p-rtk.log").read_bytes()[:6000]
        out["ublox"] += (REALDATA / "gnss" / "pyubx2" / "pygpsdata-MIXED-RTCM3.log").read_bytes()
        out["xsens"] += (REALDATA / "imu_xsens" / "einride_xsens-go" / "5" / "output.bin").read_bytes()[:4000]
    return out


SAMPLES = _samples()
FUZZ = settings(max_examples=150, deadline=2000, suppress_health_check=[HealthCheck.too_slow])


def _run(kind: str, chunks: list[bytes]) -> None:
    dec = DECODERS[kind]()
    for chunk in chunks:
        dec.feed(chunk)
        for buf in _buffers(dec):
            assert len(buf.data) <= buf.limit
    stats = dec.stats
    total = sum(map(len, chunks))
    assert total - (64 if kind == "dwm" else 0) <= stats.bytes <= total  # dwm holds 64 bytes to sniff the mode
    for v in stats.as_dict().values():
        assert v >= 0


def _buffers(dec):
    for name in ("framer", "_lec", "_tlv"):
        sub = getattr(dec, name, None)
        if sub is not None:
            yield from _buffers(sub)
    if hasattr(dec, "buf"):
        yield dec.buf


@pytest.mark.parametrize("kind", sorted(DECODERS))
@FUZZ
@given(data=st.binary(max_size=3000), cut=st.integers(1, 64))
def test_random_bytes(kind, data, cut):
    _run(kind, [data[i:i + cut] for i in range(0, len(data), cut)])


@pytest.mark.parametrize("kind", sorted(DECODERS))
@FUZZ
@given(flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), max_size=20),
       cut=st.integers(0, 10**6), size=st.integers(1, 512))
def test_bit_flips_and_truncation(kind, flips, cut, size):
    data = bytearray(SAMPLES[kind])
    for pos, bit in flips:
        data[pos % len(data)] ^= 1 << bit
    data = bytes(data[: cut % (len(data) + 1)])
    _run(kind, [data[i:i + size] for i in range(0, len(data), size)])


@pytest.mark.parametrize("kind", sorted(DECODERS))
@FUZZ
@given(cuts=st.lists(st.integers(0, 10**6), min_size=2, max_size=12), junk=st.binary(max_size=40))
def test_splices_of_real_traffic(kind, cuts, junk):
    """Pieces of valid streams glued together in random order with junk between them."""
    data = SAMPLES[kind]
    points = sorted(c % len(data) for c in cuts)
    pieces = [data[a:b] for a, b in zip(points, points[1:])]
    spliced = junk.join(reversed(pieces))
    _run(kind, [spliced[i:i + 97] for i in range(0, len(spliced), 97)])


def test_bad_checksums_are_counted_not_fatal():
    good = SAMPLES["xsens"][:17]
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    dec = XsensDecoder()
    out = dec.feed(bytes(bad) + good)
    assert len(out) == 1 and dec.stats.checksum_errors == 1
    ubx = config_message(5, "USB").serialize()
    broken = ubx[:-1] + bytes([ubx[-1] ^ 1])
    g = GnssDecoder()
    g.feed(broken + ubx)
    assert g.stats.checksum_errors == 1 and g.stats.frames == 1


def test_endless_garbage_stays_bounded():
    for kind, cls in DECODERS.items():
        dec = cls()
        for _ in range(200):
            dec.feed(b"\xb5b\xff\xff" + b"$" + b"A" * 1000 + b"\xfa\xff\x36\xff")
        assert all(len(b.data) <= b.limit for b in _buffers(dec)), kind

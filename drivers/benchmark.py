"""``fieldnav bench --drivers``: parse throughput of each protocol on one core.

The bytes are what the emulated devices send for a simulated walk (the real encodings: UBX
NAV-PVT plus NMEA GGA/RMC/GST, Xbus MTData2, ``lec`` lines); the work timed is the whole driver
path from bytes to fieldnav messages, in 4 KiB reads as from a serial port.
"""

from __future__ import annotations

import datetime as dt
import os
import time

from drivers import dwm1001
from drivers.devices import DRIVERS
from drivers.emulator import device_epochs, encode_mtdata2, encode_nav_pvt, encode_nmea
from drivers.xsens import REAL_TYPES, XDI_OUTPUTS
from fieldnav.core.messages import GnssFix, ImuSample
from fieldnav.simulator import simulate

REAL_RATES = {"ublox": 10.0, "xsens": 100.0, "dwm1001": 10.0}  # the fastest each is run at on the plate
TARGET = 20.0


def _streams(seconds: float) -> dict[str, tuple[bytes, int]]:
    run = simulate("seamless", 0, distance=seconds * 1.5)
    utc0 = dt.datetime(2026, 1, 1)
    outputs = [(x, 0xFFFF if x & 0xFFF0 not in REAL_TYPES else 100) for x in XDI_OUTPUTS]
    parts: dict[str, list[bytes]] = {"ublox": [], "xsens": [], "dwm1001": []}
    for kind, msg, t in device_epochs(run.messages()):
        if t > seconds:
            break
        if kind == "ublox" and isinstance(msg, GnssFix):
            utc = utc0 + dt.timedelta(seconds=t)
            parts[kind].append(encode_nmea(msg, utc) + encode_nav_pvt(msg, utc))
        elif kind == "xsens" and isinstance(msg, ImuSample):
            parts[kind].append(encode_mtdata2(msg, outputs, len(parts[kind])))
        elif kind == "dwm1001":
            parts[kind].append(dwm1001.format_lec(msg).encode())
    return {k: (b"".join(v), len(v)) for k, v in parts.items()}


def _time(kind: str, data: bytes, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        driver = DRIVERS[kind]()
        t0 = time.perf_counter()
        for i in range(0, len(data), 4096):
            for rec in driver.decoder.feed(data[i:i + 4096]):
                driver.messages(rec, 0.0)
        best = min(best, time.perf_counter() - t0)
    return best


def bench_drivers(seconds: float = 120.0, repeat: int = 3) -> dict[str, dict[str, float]]:
    """Epochs per second each driver decodes, against the device's real rate."""
    try:
        affinity = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {min(affinity)})  # one core, as the issue asks
    except (AttributeError, OSError):
        affinity = None
    try:
        out = {}
        for kind, (data, epochs) in _streams(seconds).items():
            wall = _time(kind, data, repeat)
            rate = epochs / wall
            out[kind] = {"epochs": epochs, "bytes": len(data), "seconds": wall, "epochs_per_s": rate,
                         "mib_per_s": len(data) / wall / 2**20, "real_rate_hz": REAL_RATES[kind],
                         "factor": rate / REAL_RATES[kind]}
        return out
    finally:
        if affinity:
            os.sched_setaffinity(0, affinity)


def format_drivers(res: dict[str, dict[str, float]]) -> str:
    lines = ["Driver parse throughput, one core (bytes → fieldnav messages, 4 KiB reads)",
             f"{'device':<9} {'epochs':>7} {'bytes':>9} {'epochs/s':>10} {'MiB/s':>7} {'real':>7} {'× real':>8}  ≥{TARGET:g}×"]
    for kind, r in res.items():
        ok = "yes" if r["factor"] >= TARGET else "NO"
        lines.append(f"{kind:<9} {r['epochs']:>7.0f} {r['bytes']:>9.0f} {r['epochs_per_s']:>10.0f} {r['mib_per_s']:>7.2f} "
                     f"{r['real_rate_hz']:>5.0f}Hz {r['factor']:>8.0f}  {ok}")
    lines.append("ublox epoch = NAV-PVT + GGA + RMC + GST; xsens = one MTData2 packet; dwm1001 = one lec line")
    return "\n".join(lines)

"""Stable device names on the Pi: udev rules that link each of the kit's three devices, by USB
vendor, product and serial number, to ``/dev/fieldnav-gnss``, ``-imu`` and ``-uwb``.

A USB serial device gets whichever ``/dev/ttyACMn`` or ``ttyUSBn`` is free when it enumerates,
so after a reboot or a replug the GNSS receiver may sit where the UWB tag was. The links give
each a name that does not move, and discovery reads the kind from the link (no guessing from
the vendor, no probing needed to know which is which).
"""

from __future__ import annotations

import os
from pathlib import Path

STABLE = {"ublox": "fieldnav-gnss", "xsens": "fieldnav-imu", "dwm1001": "fieldnav-uwb"}
# The vendor each device shows over USB, for a rule written before the device was plugged in:
# u-blox (ZED-F9P's own USB), Xsens (MTi USB), SEGGER (the J-Link on the DWM1001-DEV board).
VENDORS = {"ublox": 0x1546, "xsens": 0x2639, "dwm1001": 0x1366}
RULES_NAME = "99-fieldnav.rules"


def rule(kind: str, vid: int | None = None, pid: int | None = None, serial: str | None = None) -> str:
    """One udev rule: the tty of this device gets the kind's stable link, readable by dialout."""
    match = ['SUBSYSTEM=="tty"', f'ATTRS{{idVendor}}=="{(vid if vid is not None else VENDORS[kind]):04x}"']
    if pid is not None:
        match.append(f'ATTRS{{idProduct}}=="{pid:04x}"')
    if serial:
        match.append(f'ATTRS{{serial}}=="{serial}"')
    return ", ".join(match + [f'SYMLINK+="{STABLE[kind]}"', 'GROUP="dialout"', 'MODE="0660"'])


def rules_text(found: dict[str, tuple[int | None, int | None, str | None]]) -> str:
    """The rules file: a device found (kind → vid, pid, serial) is matched by its serial number;
    one not found by its vendor only (any device of that vendor gets the name: plug in one)."""
    lines = ["# fieldnav: stable names for the kit's devices (written by `fieldnav install --service`).",
             "# Install: sudo install -m 644 THIS_FILE /etc/udev/rules.d/ && sudo udevadm control --reload"
             " && sudo udevadm trigger"]
    for kind in STABLE:
        if kind in found:
            vid, pid, serial = found[kind]
            lines.append(f"# {kind}: the one found when this file was written")
            lines.append(rule(kind, vid, pid, serial))
        else:
            lines.append(f"# {kind}: not found when this file was written; matched by its vendor only")
            lines.append(rule(kind))
    return "\n".join(lines) + "\n"


def parse_rules(text: str) -> list[dict[str, str]]:
    """Each rule's keys and values (``ATTRS{serial}`` → value), for checking a written file; a
    line that is neither a comment nor ``KEY op "value"`` pairs raises ValueError."""
    import re

    pair = re.compile(r'\s*([A-Z_]+(?:\{[^}]+\})?)\s*(==|!=|\+=|=|:=)\s*"([^"]*)"\s*(?:,|$)')
    out = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        pos, keys = 0, {}
        while pos < len(line):
            m = pair.match(line, pos)
            if m is None:
                raise ValueError(f"line {number}: not a udev rule: {line[pos:]!r}")
            keys[m.group(1)] = m.group(3)
            pos = m.end()
        out.append(keys)
    return out


def stable_kinds(dev: Path = Path("/dev")) -> dict[str, str]:
    """The real device path behind each stable link present → the kind it names."""
    out = {}
    for kind, name in STABLE.items():
        link = dev / name
        if link.exists():
            out[os.path.realpath(link)] = kind
    return out

"""The engine's device side: detected devices as engine sources, re-assignment, configuration.

The engine (headless core) knows sources only by their ``drain()`` / ``health()``; this module,
wired in by the CLI, builds them from the serial layer — from real ports, or from emulated
devices on ptys for ``fieldnav --demo``.
"""

from __future__ import annotations

import dataclasses
import queue

from drivers.devices import DRIVERS
from drivers.serialio import Detection, DeviceLink, PortInfo, detect_all, discover
from fieldnav.core.codec import encode
from fieldnav.core.messages import RawBytes


class LinkSource:
    """A DeviceLink as the engine sees it."""

    def __init__(self, link: DeviceLink) -> None:
        self.link = link
        self.kind = link.kind

    def drain(self) -> list:
        return self.link.drain()

    def health(self) -> dict:
        h = encode(dataclasses.asdict(self.link.health()))
        h["settings"] = self.link.driver.settings()
        return h


class RawSource:
    """The devices' raw bytes as RawBytes messages, while a recording wants them."""

    kind = "raw"

    def __init__(self) -> None:
        self.enabled = False
        self.queue: queue.SimpleQueue = queue.SimpleQueue()

    def tap(self, kind: str):
        def on_bytes(t: float, data: bytes) -> None:
            if self.enabled:
                self.queue.put(RawBytes(t, kind, data))
        return on_bytes

    def drain(self) -> list:
        out = []
        while not self.queue.empty():
            out.append(self.queue.get())
        return out


class DriverManager:
    """Finds the devices (emulating them first when asked) and keeps one link per device kind."""

    def __init__(self, emulate: bool = False, scenario: str = "seamless", seed: int = 0) -> None:
        self.emu = None
        if emulate:
            from drivers.emulator import Emulators, endless_walk

            self.emu = Emulators(endless_walk(scenario, seed))
        self.links: dict[str, DeviceLink] = {}
        self.detections: dict[str, Detection] = {}
        self.raw = RawSource()
        for det in detect_all(discover()):
            if det.kind not in self.links:
                self.links[det.kind] = DeviceLink(det, on_bytes=self.raw.tap(det.kind)).start()
                self.detections[det.port.device] = det
        if self.emu is not None:
            self.emu.start_streaming()

    def sources(self) -> list[LinkSource]:
        return [LinkSource(lk) for lk in self.links.values()]

    def keep_raw(self, on: bool) -> None:
        self.raw.enabled = on

    def raw_source(self) -> RawSource:
        return self.raw

    def scan(self) -> list[dict]:
        """Every port, with what was detected on it and which link (if any) uses it."""
        in_use = {lk.port.device: k for k, lk in self.links.items()}
        out = []
        for p in discover():
            det = self.detections.get(p.device)
            out.append({"port": p.device, "serial_number": p.serial_number, "description": p.description,
                        "vid": p.vid, "pid": p.pid, "found": det.kind if det else None,
                        "detail": det.detail if det else "", "assigned": in_use.get(p.device)})
        return out

    def assign(self, port: str, kind: str) -> str:
        """Use ``port`` for device ``kind`` (an operator's override of auto-detection)."""
        if kind not in DRIVERS:
            raise ValueError(f"unknown device kind {kind!r} (choose from {', '.join(DRIVERS)})")
        info = next((p for p in discover() if p.device == port), None) or PortInfo(port)
        old = self.links.pop(kind, None)
        if old is not None:
            old.stop()
        for k, lk in list(self.links.items()):
            if lk.port.device == port:  # the port was another device's: that link goes
                lk.stop()
                del self.links[k]
        det = Detection(info, kind, self.detections.get(port, Detection(info, kind, 115200, "")).baud, "assigned")
        self.detections[port] = det
        self.links[kind] = DeviceLink(det, on_bytes=self.raw.tap(kind)).start()
        return f"{kind} now on {port}"

    def configure(self, kind: str, settings: dict) -> str:
        """Write staged settings to a device: the driver takes them and runs its set-up again;
        the device's answer appears in its health (``setup``)."""
        link = self.links.get(kind)
        if link is None:
            raise ValueError(f"no {kind} connected")
        link.driver.apply(settings)
        link.reconfigure()
        return f"{kind}: writing {', '.join(f'{k}={v}' for k, v in settings.items())}"

    def close(self) -> None:
        for lk in self.links.values():
            lk.stop()
        if self.emu is not None:
            self.emu.close()

"""What each chest-plate device needs from its link: a decoder, a set-up dialogue, and a mapping
from decoded records to fieldnav messages and health status.

The set-up runs in the link's reader thread (the only reader of the port) through a
:class:`Port` handle, so answers to configuration commands are never stolen by another reader.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from drivers import dwm1001, ublox, xsens
from drivers.framing import ParseStats
from fieldnav.core.messages import SensorMessage


class Port(Protocol):
    """The link's side of a set-up dialogue."""

    name: str

    def write(self, data: bytes) -> None: ...

    def wait_for(self, done: Callable[[], bool], timeout: float) -> bool:
        """Keep reading (and delivering data messages) until ``done()`` or the timeout."""
        ...


@dataclass
class Setup:
    """The device's answer to configuration, shown to the operator."""

    ok: bool
    steps: list[str] = field(default_factory=list)


class Driver(Protocol):
    kind: str
    decoder: object
    status: dict[str, object]
    expected_rate: float

    def setup(self, port: Port) -> Setup: ...

    def settings(self) -> dict: ...

    def apply(self, settings: dict) -> None: ...

    def poll(self, port: Port, now: float) -> None: ...

    def messages(self, record, t_host: float) -> list[SensorMessage]: ...


class UbloxDriver:
    """ZED-F9P: CFG-VALSET (rate, NAV-PVT on the port in use, pedestrian model), verified by ACK;
    a receiver that never answers is run as NMEA-only."""

    kind = "ublox"

    def __init__(self, rate_hz: float = 5.0, interface: str | None = None) -> None:
        self.rate_hz = rate_hz
        self.interface = interface
        self.expected_rate = rate_hz
        self.stats = ParseStats()
        self.decoder = ublox.GnssDecoder(self.stats)
        self.epochs = ublox.EpochFilter()
        self._status: dict[str, object] = {"fix": None, "num_sv": None, "h_acc": None, "protocol": None}

    @property
    def status(self) -> dict[str, object]:
        """Fix, satellites, accuracy of the last fix — or no fix, when the receiver says so."""
        return {**self._status, "fix": 0, "h_acc": None} if self.decoder.no_fix else self._status

    def setup(self, port: Port) -> Setup:
        msg = ublox.config_message(self.rate_hz, self.interface or ublox.port_key(port.name))
        self.decoder.acks.clear()
        port.write(msg.serialize())
        answered = port.wait_for(lambda: any(ublox.is_ack_for(a, msg) for a in self.decoder.acks), 1.5)
        if not answered:
            self._status["protocol"] = "NMEA"
            return Setup(True, [f"CFG-VALSET {self.rate_hz:g} Hz, NAV-PVT, pedestrian: no answer — running NMEA-only"])
        ack = next(a for a in self.decoder.acks if ublox.is_ack_for(a, msg))
        self._status["protocol"] = "UBX" if ack.ok else "NMEA"
        return Setup(ack.ok, [f"CFG-VALSET {self.rate_hz:g} Hz, NAV-PVT, pedestrian: {'ACK' if ack.ok else 'NAK'}"])

    def settings(self) -> dict:
        return {"rate_hz": self.rate_hz, "interface": self.interface or "auto"}

    def apply(self, settings: dict) -> None:
        rate = float(settings.get("rate_hz", self.rate_hz))
        if not 0.1 <= rate <= 25:
            raise ValueError("u-blox rate must be 0.1–25 Hz")
        self.rate_hz = self.expected_rate = rate
        iface = settings.get("interface", self.interface or "auto")
        self.interface = None if iface == "auto" else str(iface)

    def poll(self, port: Port, now: float) -> None:
        return None

    def messages(self, rec: ublox.GnssRecord, t_host: float) -> list[SensorMessage]:
        self._status.update(fix=rec.fix, num_sv=rec.num_sv, h_acc=rec.h_acc)
        if rec.source.startswith("NAV-"):
            self._status["protocol"] = "UBX"
        return [rec.to_message(t_host)] if self.epochs.accept(rec, t_host) else []


class XsensDriver:
    """MTi: GoToConfig → SetOutputConfiguration (100 Hz quaternion, acceleration, rate of turn,
    magnetic field; counter, SampleTimeFine, status word) → GoToMeasurement, each acknowledged."""

    kind = "xsens"

    def __init__(self, rate_hz: int = 100) -> None:
        self.rate_hz = rate_hz
        self.expected_rate = float(rate_hz)
        self.stats = ParseStats()
        self.decoder = xsens.XsensDecoder(self.stats)
        self.status: dict[str, object] = {"status_word": None, "counter_gaps": 0, "missed_packets": 0}

    def _command(self, port: Port, mid: int, payload: bytes, ack: int, timeout: float = 1.0) -> bool:
        self.decoder.replies.clear()
        port.write(xsens.frame(mid, payload))
        return port.wait_for(lambda: any(m in (ack, xsens.MID_ERROR) for m, _ in self.decoder.replies), timeout) and \
            any(m == ack for m, _ in self.decoder.replies)

    def setup(self, port: Port) -> Setup:
        steps, ok = [], True
        for name, mid, payload, ack in [
            ("GoToConfig", xsens.MID_GOTO_CONFIG, b"", xsens.MID_GOTO_CONFIG_ACK),
            ("SetOutputConfiguration", xsens.MID_SET_OUTPUT_CONFIG, xsens.output_configuration(self.rate_hz),
             xsens.MID_SET_OUTPUT_CONFIG_ACK),
            ("GoToMeasurement", xsens.MID_GOTO_MEASUREMENT, b"", xsens.MID_GOTO_MEASUREMENT_ACK),
        ]:
            answered = self._command(port, mid, payload, ack)
            steps.append(f"{name}: {'ack' if answered else 'no answer'}")
            ok &= answered
            if not answered and mid != xsens.MID_GOTO_MEASUREMENT:
                self._command(port, xsens.MID_GOTO_MEASUREMENT, b"", xsens.MID_GOTO_MEASUREMENT_ACK)
                steps.append("GoToMeasurement (to keep the stream running)")
                break
        return Setup(ok, steps)

    def settings(self) -> dict:
        return {"rate_hz": self.rate_hz}

    def apply(self, settings: dict) -> None:
        rate = int(settings.get("rate_hz", self.rate_hz))
        if rate not in (1, 2, 5, 10, 20, 25, 40, 50, 80, 100, 200, 400):
            raise ValueError("MTi output rate must divide 400 Hz (e.g. 50, 100, 200)")
        self.rate_hz, self.expected_rate = rate, float(rate)

    def poll(self, port: Port, now: float) -> None:
        return None

    def messages(self, pkt: xsens.XsensPacket, t_host: float) -> list[SensorMessage]:
        self.status.update(status_word=self.decoder.last_status, counter_gaps=self.decoder.counter_gaps,
                           missed_packets=self.decoder.missed_packets)
        msg = pkt.to_message(t_host)
        return [msg] if msg is not None else []


class DwmDriver:
    """DWM1001 tag. ``mode="shell"``: open the shell (two CR), set the update rate for moving and
    stationary (``aurs``) and start ``lec``. ``mode="tlv"``: set the rate by TLV and poll
    ``dwm_loc_get`` at twice the update rate (polling at the rate itself aliases and loses
    epochs), dropping the repeats."""

    kind = "dwm1001"

    def __init__(self, mode: str = "shell", interval_s: float = 0.1) -> None:
        self.mode = mode
        self.interval_s = interval_s
        self.expected_rate = 1.0 / interval_s
        self.stats = ParseStats()
        self.decoder = dwm1001.DwmDecoder(self.stats, mode="lec" if mode == "shell" else "tlv")
        self.status: dict[str, object] = {"anchors": [], "quality": None, "mode": mode}
        self._next_poll = 0.0
        self._last: dwm1001.DwmReport | None = None

    def setup(self, port: Port) -> Setup:
        return self._setup_shell(port) if self.mode == "shell" else self._setup_tlv(port)

    def _setup_shell(self, port: Port) -> Setup:
        before = self.stats.messages
        if port.wait_for(lambda: self.stats.messages > before, 0.3):
            return Setup(True, ["lec already streaming"])
        lec = self.decoder._lec
        port.write(b"\r")
        time.sleep(0.05)
        port.write(b"\r")
        prompt = port.wait_for(lambda: "dwm>" in lec.shell_text(), 1.5)
        units = max(1, round(self.interval_s * 10))
        lec.text.clear()
        port.write(f"aurs {units} {units}\r".encode())
        rate = port.wait_for(lambda: "err code: 0" in lec.shell_text(), 1.0)
        before = self.stats.messages
        port.write(b"lec\r")
        streaming = port.wait_for(lambda: self.stats.messages > before, 1.5)
        steps = [f"shell: {'prompt' if prompt else 'no prompt'}",
                 f"aurs {units} {units} (moving/stationary {self.interval_s:g} s): {'ok' if rate else 'no answer'}",
                 f"lec: {'streaming' if streaming else 'no lines'}"]
        return Setup(prompt and streaming, steps)

    def _setup_tlv(self, port: Port) -> Setup:
        tlv = self.decoder._tlv
        before = self.stats.bytes
        port.write(dwm1001.update_rate_set(self.interval_s, self.interval_s))
        ok = port.wait_for(lambda: self.stats.bytes >= before + 3, 1.0) and not tlv.errors
        return Setup(ok, [f"dwm_upd_rate_set {self.interval_s:g} s / {self.interval_s:g} s: {'ok' if ok else 'no answer'}"])

    def settings(self) -> dict:
        return {"mode": self.mode, "interval_s": self.interval_s}

    def apply(self, settings: dict) -> None:
        mode = str(settings.get("mode", self.mode))
        interval = float(settings.get("interval_s", self.interval_s))
        if mode not in ("shell", "tlv") or not 0.1 <= interval <= 60:
            raise ValueError("DWM1001 mode is shell or tlv; interval 0.1–60 s")
        self.mode, self.interval_s, self.expected_rate = mode, interval, 1.0 / interval
        self.decoder.mode = "lec" if mode == "shell" else "tlv"
        self.status["mode"] = mode

    def poll(self, port: Port, now: float) -> None:
        if self.mode == "tlv" and now >= self._next_poll:
            self._next_poll = now + self.interval_s / 2  # twice per epoch, duplicates dropped
            port.write(dwm1001.LOC_GET)

    def messages(self, rep: dwm1001.DwmReport, t_host: float) -> list[SensorMessage]:
        if self.mode == "tlv":
            if rep == self._last:  # polled again before the tag ranged again: the same epoch
                return []
            self._last = rep
        self.status["anchors"] = [r.anchor_id for r in rep.ranges]
        self.status["quality"] = rep.pos[3] if rep.pos else None
        return rep.to_messages(t_host)


DRIVERS: dict[str, Callable[[], Driver]] = {"ublox": UbloxDriver, "xsens": XsensDriver, "dwm1001": DwmDriver}


def convert(driver: Driver, rec, t: float) -> list[SensorMessage]:
    """A decoded record as fieldnav messages at time ``t``; a record the converter cannot take
    is counted as a parse error (the live link and the decoding of recorded bytes alike)."""
    try:
        return driver.messages(rec, t)
    except (ValueError, TypeError, ArithmeticError):
        driver.stats.parse_errors += 1
        return []

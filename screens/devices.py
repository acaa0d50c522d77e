"""Devices: which device is on which port, live health, staged configuration written explicitly."""

from __future__ import annotations

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.widgets import DataTable, Input, Label, Select, Static

from fieldnav.engine.health import status_text
from screens.common import STATE_MARK, EngineScreen, KeyHints

KINDS = ("ublox", "xsens", "dwm1001")


class DevicesScreen(EngineScreen):
    POLL_S = 0.5  # slow-changing: twice a second is plenty
    BINDINGS = [
        Binding("ctrl+w", "write", "write config", priority=True),
        Binding("a", "assign", "assign port"),
        Binding("ctrl+f", "scan", "rescan ports", priority=True),
    ]

    def __init__(self) -> None:
        super().__init__(name="devices")
        self._ports: list[dict] = []
        self._last_setup: tuple | None = None
        self._rows: list[tuple] = []

    def compose(self) -> ComposeResult:
        yield Static(id="status", classes="status", markup=False)
        yield DataTable(id="health", cursor_type="row")
        with Horizontal(id="config"):
            with Vertical():
                yield Label("u-blox rate (Hz)")
                yield Input("5", id="ublox_rate")
            with Vertical():
                yield Label("MTi rate (Hz)")
                yield Input("100", id="xsens_rate")
            with Vertical():
                yield Label("DWM1001 mode")
                yield Select([("shell (lec)", "shell"), ("TLV polling", "tlv")], value="shell", id="dwm_mode",
                             allow_blank=False)
            with Vertical():
                yield Label("DWM interval (s)")
                yield Input("0.1", id="dwm_interval")
        yield Static("staged: nothing written yet — ctrl+w writes the settings to the selected device",
                     id="answer", markup=False)
        yield DataTable(id="ports", cursor_type="row")
        yield KeyHints(markup=False)

    def on_mount(self) -> None:
        super().on_mount()
        t = self.query_one("#health", DataTable)
        t.add_columns("device", "port", "state", "rate", "age", "msgs", "cksum", "parse", "reconn", "status")
        p = self.query_one("#ports", DataTable)
        p.add_columns("port", "VID:PID", "serial", "found", "used as", "description")

    def show(self, snap: dict, tracks: dict) -> None:
        t = self.query_one("#health", DataTable)
        rows = []
        for d in snap["devices"]:
            age = d.get("last_age")
            rows.append((d["kind"], d.get("port", ""), STATE_MARK.get(d.get("state"), d.get("state", "?")),
                         f"{d.get('rate_hz', 0):.0f} Hz", "never" if age is None else f"{age:.1f}s",
                         str(d.get("messages", 0)), str(d.get("checksum_errors", 0)), str(d.get("parse_errors", 0)),
                         str(d.get("reconnects", 0)), status_text(d["kind"], d.get("status", {}))))
        if rows != self._rows:  # rebuild the table only when something changed
            self._rows = rows
            row = t.cursor_row
            t.clear()
            for r in rows:
                t.add_row(*r, key=r[0])
            if t.row_count:
                t.move_cursor(row=min(row, t.row_count - 1))
        sel = self._selected(snap)
        setup = (sel["kind"], tuple(sel.get("setup") or ())) if sel else None
        if setup and setup[1] and setup != self._last_setup:  # a new answer from the device
            self._last_setup = setup
            self.query_one("#answer", Static).update(f"{sel['kind']} answered: " + "; ".join(setup[1]))

    def _selected(self, snap: dict) -> dict | None:
        t = self.query_one("#health", DataTable)
        devs = snap["devices"]
        return devs[t.cursor_row] if devs and 0 <= t.cursor_row < len(devs) else None

    def _staged(self, kind: str) -> dict:
        if kind == "ublox":
            return {"rate_hz": float(self.query_one("#ublox_rate", Input).value)}
        if kind == "xsens":
            return {"rate_hz": int(self.query_one("#xsens_rate", Input).value)}
        return {"mode": self.query_one("#dwm_mode", Select).value,
                "interval_s": float(self.query_one("#dwm_interval", Input).value)}

    def action_write(self) -> None:
        snap, _ = self.app.client.snapshot()
        sel = self._selected(snap) if snap else None
        if sel is None:
            self.notify("no device selected", severity="warning")
            return
        try:
            settings = self._staged(sel["kind"])
        except ValueError:
            self.notify("a staged value is not a number", severity="error")
            return
        self.app.command({"cmd": "configure", "kind": sel["kind"], "settings": settings},
                         then=lambda reply: self.query_one("#answer", Static).update(reply.get("message", "")))

    def action_scan(self) -> None:
        self.app.command({"cmd": "scan"}, then=self._show_ports)

    def _show_ports(self, reply: dict) -> None:
        self._ports = reply.get("ports", [])
        p = self.query_one("#ports", DataTable)
        p.clear()
        for port in self._ports:
            vid = f"{port['vid']:04x}:{port['pid']:04x}" if port.get("vid") is not None else "-"
            p.add_row(port["port"], vid, port.get("serial_number") or "-", port.get("found") or "nothing",
                      port.get("assigned") or "-", port.get("description", "")[:30])
        self.notify(scan_summary(self._ports), timeout=6)

    def action_assign(self) -> None:
        """Assign the selected port to the next device kind (override auto-detection)."""
        p = self.query_one("#ports", DataTable)
        if not self._ports or not 0 <= p.cursor_row < len(self._ports):
            self.notify("rescan (ctrl+f) and pick a port first", severity="warning")
            return
        port = self._ports[p.cursor_row]
        cur = port.get("assigned") or port.get("found")
        kind = KINDS[(KINDS.index(cur) + 1) % len(KINDS)] if cur in KINDS else KINDS[0]
        self.app.command({"cmd": "assign", "port": port["port"], "kind": kind}, then=lambda _reply: self.action_scan())


def scan_summary(ports: list[dict]) -> str:
    """One line on what a rescan found (the table below says which port is which)."""
    if not ports:
        return ("no serial ports found: plug the devices in (USB), check that you are in the dialout "
                "group, or quit and run fieldnav --demo")
    kinds = sorted({p["found"] for p in ports if p.get("found")})
    found = f"answering: {', '.join(kinds)}" if kinds else "none answering as a u-blox, an Xsens or a DWM1001"
    return f"{len(ports)} serial port{'s' if len(ports) != 1 else ''}, {found}"


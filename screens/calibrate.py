"""Calibrate: guided step-length calibration walks, saved into an operator profile."""

from __future__ import annotations

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal
from textual.widgets import Input, Label, Static

from fieldnav.sensing.calibration import CalibrationError, combine_ks
from screens.common import EngineScreen, KeyHints

GUIDE = """Walk a line of known length at your normal pace: a taped straight line (enter its length);
  or type  uwb  to measure it from UWB fixes at its ends (inside the anchors), or  gnss  outdoors
  over 50 m or more (stand still 3 s at each end).
  ctrl+b at the start line · walk · ctrl+e at the end line (the length must be filled in)
  Walk it three times or more; the median K is kept, walks far from the others are flagged.
  ctrl+s saves the walks into the operator profile and uses its K from now on."""


class CalibrateScreen(EngineScreen):
    POLL_S = 0.25
    BINDINGS = [
        Binding("ctrl+b", "begin", "begin walk", priority=True),
        Binding("ctrl+e", "end", "end walk", priority=True),
        Binding("ctrl+s", "save", "save profile", priority=True),
        Binding("ctrl+d", "discard", "discard walks", priority=True),
    ]

    def __init__(self) -> None:
        super().__init__(name="calibrate")

    def compose(self) -> ComposeResult:
        yield Static(id="status", classes="status", markup=False)
        yield Static(GUIDE, classes="hint", markup=False)
        with Horizontal(classes="row"):
            yield Label("distance (m) ")
            yield Input(placeholder="e.g. 30, or uwb / gnss", id="distance")
        with Horizontal(classes="row"):
            yield Label("profile      ")
            yield Input(placeholder="operator name", id="profile")
        yield Static(id="calib_state", markup=False)
        yield KeyHints(markup=False)

    def show(self, snap: dict, tracks: dict) -> None:
        cal, k = snap.get("calibration", {}), snap.get("k", {})
        lines = [f"K in use: {k.get('k', 0):.4f} ({k.get('unit')})"
                 + (f", profile {k['profile']}" if k.get("profile") else ", no profile")]
        if cal.get("active"):
            lines.append(f"● walking: {cal['steps']} steps so far")
        walks = cal.get("walks", [])
        for i, w in enumerate(walks, 1):
            lines.append(f"  walk {i}: {w['steps']} steps over {w['distance']:g} m → K = {w['k']:.4f}")
        if walks:
            try:
                lines.append("  " + combine_ks([w["k"] for w in walks], k.get("unit", "m/s2")).describe())
            except CalibrationError as exc:
                lines.append(f"  {exc}")
        self.query_one("#calib_state", Static).update("\n".join(lines))

    def action_begin(self) -> None:
        self.app.command({"cmd": "calib_start"})

    def action_end(self) -> None:
        text = self.query_one("#distance", Input).value.strip().lower()
        if text in ("uwb", "gnss"):
            self.app.command({"cmd": "calib_stop", "distance": text})
            return
        try:
            distance = float(text)
        except ValueError:
            self.notify(f"the walk's length: metres, uwb or gnss — not {text!r}", severity="error")
            return
        self.app.command({"cmd": "calib_stop", "distance": distance})

    def action_save(self) -> None:
        self.app.command({"cmd": "calib_save", "profile": self.query_one("#profile", Input).value})

    def action_discard(self) -> None:
        self.app.command({"cmd": "calib_discard"})

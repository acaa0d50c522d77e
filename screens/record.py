"""Record: start and stop a labelled recording; markers with one key while walking."""

from __future__ import annotations

from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.widgets import Input, Label, Select, Static

from screens.common import EngineScreen, KeyHints

SCENARIOS = [("indoor", "indoor"), ("outdoor", "outdoor"), ("seamless", "seamless"), ("other", "other")]


class RecordScreen(EngineScreen):
    POLL_S = 0.5  # slow-changing: twice a second is plenty
    BINDINGS = [
        Binding("ctrl+r", "start", "start", priority=True),
        Binding("ctrl+x", "stop", "stop", priority=True),
        Binding("ctrl+m", "app.marker", "marker", priority=True),
    ]

    def __init__(self) -> None:
        super().__init__(name="record")

    def compose(self) -> ComposeResult:
        yield Static(id="status", classes="status", markup=False)
        with Vertical(id="labels"):
            with Horizontal():
                yield Label("name      ")
                yield Input(placeholder="e.g. lab-loop-1", id="name")
            with Horizontal():
                yield Label("scenario  ")
                yield Select(SCENARIOS, value="seamless", id="scenario", allow_blank=False)
            with Horizontal():
                yield Label("operator  ")
                yield Input(id="operator")
            with Horizontal():
                yield Label("notes     ")
                yield Input(id="notes")
            with Horizontal():
                yield Label("start at  ")
                yield Input(placeholder="a survey point of the site, or E,N in metres (blank: from the fixes)", id="start")
        yield Static(id="rec_state", markup=False)
        yield Static("ctrl+r starts · ctrl+x stops · m (on Live) or ctrl+m here adds an event marker", classes="hint")
        yield KeyHints(markup=False)

    _locked = False

    def show(self, snap: dict, tracks: dict) -> None:
        rec = snap["recording"]
        self._lock_labels(rec)
        if rec.get("active"):
            text = (f"● RECORDING {rec['name']} ({rec['scenario']})\n  {rec['path']}\n"
                    f"  {rec.get('duration', 0):.0f} s   {rec.get('size_mib', 0):.2f} MiB   "
                    f"free {rec.get('free_mib', 0):,} MiB   (started with {rec.get('preroll_s', 0):.0f} s pre-roll)")
        elif rec.get("last_path"):
            why = f" — {rec['stop_reason']}" if rec.get("stop_reason") else ""
            text = f"not recording. Last: {rec['last_path']}{why}\n  free {rec.get('free_mib', 0):,} MiB"
        else:
            text = f"not recording   free {rec.get('free_mib', 0):,} MiB"
        self.query_one("#rec_state", Static).update(text)

    def _lock_labels(self, rec: dict) -> None:
        """While a recording runs its labels are the file's (written when it started): the fields
        show them and cannot be edited — an edit there was silently lost. After re-attaching to a
        running recording they show its labels, not empty fields."""
        active = bool(rec.get("active"))
        if active == self._locked:
            return
        self._locked = active
        fields = {"name": self.query_one("#name", Input), "operator": self.query_one("#operator", Input),
                  "notes": self.query_one("#notes", Input), "start": self.query_one("#start", Input)}
        if active:
            for key, box in fields.items():
                box.value = str(rec.get(key, box.value))
            if rec.get("scenario") in dict(SCENARIOS):
                self.query_one("#scenario", Select).value = rec["scenario"]
        for w in [*fields.values(), self.query_one("#scenario", Select)]:
            w.disabled = active
            w.tooltip = "the running recording's label (stop it to change)" if active else None

    def labels(self) -> dict:
        return {"name": self.query_one("#name", Input).value.strip() or "session",
                "scenario": self.query_one("#scenario", Select).value,
                "operator": self.query_one("#operator", Input).value.strip(),
                "notes": self.query_one("#notes", Input).value.strip()}

    def action_start(self) -> None:
        cmd = {"cmd": "start_recording", "labels": self.labels()}
        start = self.query_one("#start", Input).value.strip()
        if start:
            cmd["start"] = start  # the engine says so when it is neither a survey point nor E,N
        self.app.command(cmd, then=lambda _reply: self.refresh_state())

    def action_stop(self) -> None:
        self.app.command({"cmd": "stop_recording"}, then=lambda _reply: self.refresh_state())

"""Sessions: browse recordings, evaluate one against a chosen reference (table and ASCII CDF),
recover a damaged one. Listing, evaluating and recovering run in worker threads: a long session,
or the batch smoother as the reference, takes seconds, and the app must keep answering keys
meanwhile."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from textual import work
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import VerticalScroll
from textual.widgets import DataTable, Input, Static

from fieldnav.bench.evaluation import ReferenceFileError, ascii_cdf
from fieldnav.bench.review import REFERENCES, evaluate_apart, format_eval
from fieldnav.io.sessions import SessionError, list_sessions, open_session, recover
from screens.braille import BrailleMap
from screens.common import EngineScreen, KeyHints


class SessionsScreen(EngineScreen):
    POLL_S = 0.5  # slow-changing: twice a second is plenty
    BINDINGS = [
        Binding("enter", "evaluate", "evaluate"),
        Binding("g", "next_reference", "reference"),
        Binding("t", "toggle_map", "table / map"),
        Binding("R", "recover", "recover"),
        Binding("ctrl+l", "reload", "reload", priority=True),
    ]

    def __init__(self, folder: Path = Path("sessions")) -> None:
        super().__init__(name="sessions")
        self.folder = folder
        self.infos = []
        self._evaluated = False
        self._fit_to = None

    def compose(self) -> ComposeResult:
        yield Static(id="status", classes="status", markup=False)
        yield DataTable(id="list", cursor_type="row")
        box = Input(value="truth", id="reference", placeholder="reference: truth, batch, or a CSV / TUM file")
        box.border_title = "reference: g switches truth / batch; tab here to type a CSV or TUM file"
        yield box
        with VerticalScroll(id="result_box"):
            yield Static("select a session and press enter to evaluate it", id="result", markup=False)
            yield BrailleMap(id="tracks")
        yield KeyHints(markup=False)

    def on_mount(self) -> None:
        super().on_mount()
        self.query_one("#tracks", BrailleMap).display = False
        self.query_one("#list", DataTable).add_columns("file", "name", "scenario", "operator", "dur", "MiB", "health")
        self.action_reload()

    def on_screen_resume(self) -> None:
        self.action_reload()  # recordings may have landed since the last visit

    def action_reload(self) -> None:
        self._list(self.folder)

    @work(thread=True, exclusive=True, group="list")
    def _list(self, folder: Path) -> None:
        """Reading every session's header is file work: off the UI thread."""
        infos = list_sessions(folder) if folder.is_dir() else []
        self.app.call_from_thread(self._fill, infos)

    def _fill(self, infos: list) -> None:
        t = self.query_one("#list", DataTable)
        t.clear()
        self.infos = infos
        for i in self.infos:
            t.add_row(i.path.name[:28], i.name[:16], i.scenario, i.operator[:10], f"{i.duration:.0f}s",
                      f"{i.size / 2**20:.1f}", _health(i.health))
        if not self.infos:
            self.query_one("#result", Static).update(f"no sessions in {self.folder}/ yet — record one (r)")

    def show(self, snap: dict, tracks: dict) -> None:
        folder = Path(snap.get("sessions_dir") or self.folder)
        if folder != self.folder:  # the engine's folder, wherever the app was started
            self.folder = folder
            self.action_reload()

    def _current(self):
        t = self.query_one("#list", DataTable)
        return self.infos[t.cursor_row] if self.infos and 0 <= t.cursor_row < len(self.infos) else None

    def action_next_reference(self) -> None:
        """``g``: the next named reference (truth, batch); a file is typed in the field."""
        box = self.query_one("#reference", Input)
        i = REFERENCES.index(box.value) + 1 if box.value in REFERENCES else 0
        box.value = REFERENCES[i % len(REFERENCES)]

    def on_input_submitted(self, event: Input.Submitted) -> None:
        self.action_evaluate()

    def action_evaluate(self) -> None:
        info = self._current()
        if info is None:
            return
        ref = self.query_one("#reference", Input).value.strip() or "truth"
        self.query_one("#result", Static).update(f"evaluating {info.path.name} against {ref}…")
        self._evaluate(info.path, ref)

    @work(thread=True, exclusive=True, group="evaluate")
    def _evaluate(self, path: Path, ref: str) -> None:
        """In a process of its own (:func:`evaluate_apart`), which this worker thread waits for."""
        try:
            site = open_session(path).site()
            res = evaluate_apart(path, ref)
        except (SessionError, ReferenceFileError, RuntimeError) as exc:
            self.app.call_from_thread(self._show, f"cannot evaluate: {exc}", None, None)
            return
        text = format_eval(res) + "\n\n" + ascii_cdf(res["_errors"], width=50, height=8)
        self.app.call_from_thread(self._show, text, site, res)

    def action_toggle_map(self) -> None:
        """``t``: the evaluated tracks on the map in place of the table (and back): on a small
        terminal the two do not fit one above the other."""
        m = self.query_one("#tracks", BrailleMap)
        if not self._evaluated:
            self.notify("evaluate a session first (enter)", severity="warning")
            return
        m.display = not m.display
        self.query_one("#result", Static).display = not m.display
        if m.display:
            self.call_after_refresh(m.fit, self._fit_to)

    def _show(self, text: str, site, res: dict | None) -> None:
        """The evaluation's table and CDF; its tracks with the reference (T) on the map (``t``)."""
        result = self.query_one("#result", Static)
        m = self.query_one("#tracks", BrailleMap)
        m.display, result.display = False, True
        self._evaluated = res is not None
        if res is None:
            result.update(text)
            return
        result.update(text + "\n\nt: the tracks on the map")
        ref = res["_reference"]
        layers = {name: traj[:, 1:3] for name, traj in res["_tracks"].items() if len(traj)}
        layers["truth"] = np.c_[ref.e, ref.n]
        m.show_site(site)
        m.set_layers(layers, {name: tuple(v[-1]) for name, v in layers.items()})
        self._fit_to = layers["truth"]  # fitted when shown, once the map has its size on screen

    def on_data_table_row_selected(self, event: DataTable.RowSelected) -> None:
        self.action_evaluate()  # enter on a row

    def action_recover(self) -> None:
        info = self._current()
        if info is not None:
            self._recover(info.path)

    @work(thread=True, exclusive=True, group="recover")
    def _recover(self, path: Path) -> None:
        """Stream-reading a damaged session back is file work: off the UI thread."""
        try:
            r = recover(path)
        except SessionError as exc:
            self.app.call_from_thread(self.notify, str(exc), severity="warning")
            return
        self.app.call_from_thread(
            self.notify, f"recovered {r.messages} messages ({r.seconds:.0f} s); original kept as {r.backup.name}")
        self.app.call_from_thread(self._list, self.folder)


def _health(health: str) -> str:
    """The health column, short: ok, DAMAGED (recover it) or what is wrong with an unreadable file."""
    if health == "ok" or "DAMAGED" in health:
        return health.split(":")[0]
    return "empty" if "empty file" in health else "not a session" if "no fieldnav labels" in health else "unreadable"

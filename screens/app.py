"""The fieldnav terminal app: a client of the engine (DESIGN.md §2, §8).

Keyboard first, usable at 80×24 over SSH, readable without colour. It never owns a device or a
recording: quitting, or losing the terminal, leaves the engine running.
"""

from __future__ import annotations

import asyncio
import gc
import math
import queue
import time
from collections.abc import Callable
from pathlib import Path

from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Vertical
from textual.message import Message
from textual.screen import ModalScreen, Screen
from textual.widgets import Footer, Header, Static
from textual.worker import get_current_worker

from screens.calibrate import CalibrateScreen
from screens.devices import DevicesScreen
from screens.live import LiveScreen
from screens.record import RecordScreen
from screens.sessions import SessionsScreen
from screens.site import SiteScreen
from screens.survey import SurveyScreen

HELP = """fieldnav — keys

  l F2  Live      map, estimators, gating, NIS    d F3  Devices   ports, health, configuration
  s F4  Site      load, footprints, allowed bldg  r F5  Record    labels, start / stop
  b F6  Sessions  browse, evaluate, recover       k F7  Calibrate step length (K, profiles)
  v F8  Survey    anchors, geometry, live check   ? F1  this help     q F10  quit
  In a text field the letters type; escape leaves the field, F-keys always work.

Live:     + / -  zoom   arrows  pan   f  follow on/off   1 2 3  ESKF / FGO / PF on/off
          p  next primary estimator   m  event marker (while recording)
Devices:  ctrl+f rescan ports   a  assign the selected port   ctrl+w  write staged settings
Site:     ctrl+o load the site file   enter on footprints: import   enter on a building: allowed
          ctrl+s validate and save
Record:   ctrl+r start   ctrl+x stop   ctrl+m marker
Sessions: enter evaluate   g reference   t table / map   R recover   ctrl+l reload
Calibrate: ctrl+b begin walk  ctrl+e end walk  ctrl+s save to profile  ctrl+d discard
Survey:   ctrl+b at point  ctrl+e done  ctrl+o solve  ctrl+s save anchors  ctrl+g geometry
          ctrl+t import anchors (site metres, lat/lon, or a local grid with a tie file)

Map letters: E ESKF  G FGO  P PF  T truth  A anchor; red dots GNSS, magenta UWB fixes.
The engine keeps running (and recording) when the app quits or the SSH link drops.

press escape to close"""


class HelpScreen(ModalScreen):
    BINDINGS = [Binding("escape,question_mark,q", "app.pop_screen", "close")]

    def compose(self) -> ComposeResult:
        yield Static(HELP, id="help")


class QuitScreen(ModalScreen[str]):
    """Asked when quitting during a recording."""

    BINDINGS = [Binding("l", "choose('leave')", "leave it running"), Binding("s", "choose('stop')", "stop it"),
                Binding("escape", "choose('cancel')", "cancel")]

    def compose(self) -> ComposeResult:
        with Vertical(id="quit"):
            yield Static("A recording is running in the engine.\n\n"
                         "  l  leave it running (the engine keeps recording; `fieldnav` attaches again)\n"
                         "  s  stop the recording, then quit\n"
                         "  escape  stay")

    def action_choose(self, what: str) -> None:
        self.dismiss(what)


class StartingScreen(Screen):
    """A cold start: the app is up at once and says what the engine it started is doing
    (emulating or finding the devices, starting the estimators: seconds on a Pi)."""

    def compose(self) -> ComposeResult:
        yield Header()
        yield Static("starting the engine", id="stage")
        yield Footer()

    def say(self, text: str) -> None:
        self.query_one("#stage", Static).update(text)


class FieldnavApp(App):
    CSS_PATH = "app.tcss"
    TITLE = "fieldnav"
    # Letters when no text field has focus; F-keys always, a field included (priority: a text
    # box must not swallow them; escape leaves a field). The screen keys stay out of the footer
    # (its key widgets are rebuilt on every switch, which made switching slow); the status line
    # names them and ? lists everything.
    AUTO_FOCUS = None  # a screen is entered with nothing focused: see EngineScreen.on_screen_resume
    BINDINGS = [
        Binding("l", "show('live')", "live", show=False), Binding("d", "show('devices')", "devices", show=False),
        Binding("s", "show('site')", "site", show=False), Binding("r", "show('record')", "record", show=False),
        Binding("b", "show('sessions')", "sessions", show=False),
        Binding("k", "show('calibrate')", "calibrate", show=False),
        Binding("v", "show('survey')", "survey", show=False),
        Binding("f2", "show('live')", "live", show=False, priority=True),
        Binding("f3", "show('devices')", "devices", show=False, priority=True),
        Binding("f4", "show('site')", "site", show=False, priority=True),
        Binding("f5", "show('record')", "record", show=False, priority=True),
        Binding("f6", "show('sessions')", "sessions", show=False, priority=True),
        Binding("f7", "show('calibrate')", "calibrate", show=False, priority=True),
        Binding("f8", "show('survey')", "survey", show=False, priority=True),
        Binding("question_mark", "help", "help", key_display="?"),
        Binding("f1", "help", "help", show=False, priority=True),
        Binding("q", "quit_app", "quit", key_display="q"),
        Binding("f10", "quit_app", "quit", show=False, priority=True),
        Binding("escape", "blur", "leave field", show=False),
    ]

    def __init__(self, client=None, sessions_dir: Path = Path("sessions"),
                 connect: Callable[[Callable[[str], None]], object] | None = None) -> None:
        """``client``: an engine's; or ``connect(say)``, run in a worker thread, starts one
        (telling ``say`` its stages) and returns its client, while a starting screen shows."""
        super().__init__()
        self.client = client
        self._connect = connect
        self.sessions_dir = sessions_dir
        self.last_events: list[dict] = []
        self._engine_gone = False  # told once, not at every poll
        self._toasts: dict[str, tuple[float, int]] = {}  # text: (when last shown, repeats since)
        self.ready = False
        self._asked: queue.Queue[tuple[dict, Callable[[dict], None] | None]] = queue.Queue()  # not yet sent
        self.pending = 0  # commands given and not yet answered (UI thread only)

    async def on_mount(self) -> None:
        if self.client is None and self._connect is not None:
            await self.push_screen(StartingScreen())
            self.run_worker(self._start_engine, thread=True, exclusive=True)
            return
        await self._attach()

    def _start_engine(self) -> None:
        """Worker thread: start the engine, then attach the screens to it (or leave, saying why)."""
        screen = self.screen
        try:
            client = self._connect(lambda text: self.call_from_thread(screen.say, text))
        except Exception as exc:  # noqa: BLE001 - EngineStartError and whatever a broken start raises: one line
            self.call_from_thread(self.exit, None, 2, f"fieldnav: {exc}")
            return
        self.call_from_thread(self._attach, client)

    async def _attach(self, client=None) -> None:
        if client is not None:
            self.client = client
            await self.pop_screen()
        self.run_worker(self._send_commands, thread=True, group="engine", name="commands")
        self.install_screen(LiveScreen(), "live")
        self.install_screen(DevicesScreen(), "devices")
        self.install_screen(SiteScreen(), "site")
        self.install_screen(RecordScreen(), "record")
        self.install_screen(SessionsScreen(self.sessions_dir), "sessions")
        self.install_screen(CalibrateScreen(), "calibrate")
        self.install_screen(SurveyScreen(), "survey")
        await self.push_screen("live")
        for name in ("devices", "site", "record", "sessions", "calibrate", "survey"):  # compose each once now, so the
            await self.push_screen(name)  # first visit to a screen is as quick as the others
            await self.pop_screen()
        gc.freeze()  # the app's long-lived objects need no more collecting: shorter GC pauses
        self.ready = True  # every screen composed, Live on top (tests wait for this)

    # -- talking to the engine ----------------------------------------------------------------
    class Answered(Message):
        """The engine's reply to a command (posted from the commands' worker thread)."""

        def __init__(self, reply: dict, then: Callable[[dict], None] | None) -> None:
            super().__init__()
            self.reply, self.then = reply, then

    def command(self, cmd: dict, then: Callable[[dict], None] | None = None) -> None:
        """Send ``cmd`` to the engine from the commands' worker thread — an engine busy for
        seconds (a site loading, a survey solving) never holds a key up. The reply comes back
        as an :class:`Answered` message: toasted, then handed to ``then`` on the UI thread.
        Commands reach the engine one at a time, in the order they were given."""
        self.pending += 1
        self._asked.put((cmd, then))

    def _send_commands(self) -> None:
        """The commands' worker thread, for the app's life (it stops within 0.2 s of being cancelled at exit)."""
        worker = get_current_worker()
        while not worker.is_cancelled:
            try:
                cmd, then = self._asked.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                reply = self.client.request(cmd)
            except Exception as exc:  # noqa: BLE001 - whatever breaks in a request is one toast, not a traceback
                reply = {"ok": False, "message": f"{cmd.get('cmd')}: no answer from the engine ({exc})"}
            self.post_message(self.Answered(reply, then))  # thread-safe, never blocks

    def on_fieldnav_app_answered(self, msg: Answered) -> None:
        self.pending -= 1
        reply = msg.reply
        self.notify(reply.get("message", ""), severity="information" if reply.get("ok") else "error", timeout=4)
        if msg.then is None:
            return
        try:
            msg.then(reply)
        except Exception as exc:  # noqa: BLE001 - a screen failing on a reply is one toast, not the app's end
            self.notify(f"{reply.get('message', '')} — could not be shown: {exc}", severity="error", timeout=8)

    async def answered(self) -> None:
        """Until every command given so far has been answered (for tests: a screen never waits)."""
        while self.pending:
            await asyncio.sleep(0.01)

    REPEAT_S = 30.0  # the same toast again within this long is counted, not shown

    def toast(self, text: str, severity: str = "information", timeout: float = 4.0) -> None:
        """A toast, unless the same one was shown less than ``REPEAT_S`` ago: a GNSS fix lost and
        found every few seconds would otherwise stack toasts over the screen. The next one shown
        says how often it repeated meanwhile."""
        now = time.monotonic()
        shown, repeats = self._toasts.get(text, (-math.inf, 0))
        if now - shown < self.REPEAT_S:
            self._toasts[text] = (shown, repeats + 1)
            return
        self._toasts[text] = (now, 0)
        more = f" (and {repeats} more times in the last {self.REPEAT_S:.0f} s)" if repeats else ""
        self.notify(text + more, severity=severity, timeout=timeout)

    def note_events(self) -> None:
        """Device lost / back, fix lost, recording started / stopped: toasts as they happen."""
        for ev in self.client.events():
            self.last_events = (self.last_events + [ev])[-50:]
            if ev["kind"] in ("device_lost", "fix_lost"):
                self.toast(ev["text"], severity="warning", timeout=6)
            elif ev["kind"] == "error":
                self.toast(ev["text"] + " (details in the engine's log)", severity="error", timeout=15)
            elif ev["kind"] in ("device_back", "recording_started", "recording_stopped"):
                self.toast(ev["text"], timeout=4)
        if not self.client.connected and not self._engine_gone:
            self._engine_gone = True
            self.notify("the engine is gone (stopped or killed). A recording it had is kept up to about its last "
                        "second (fieldnav sessions recover closes the file). Quit and run fieldnav again.", severity="error", timeout=30)

    # -- actions ------------------------------------------------------------------------------
    def action_show(self, name: str) -> None:
        if self.screen.name != name:
            self.switch_screen(name)

    def action_blur(self) -> None:
        self.screen.set_focus(None)

    def action_help(self) -> None:
        self.push_screen(HelpScreen())

    def action_marker(self) -> None:
        self.command({"cmd": "marker", "text": "marker"})

    def action_quit_app(self) -> None:
        if self.client is None:  # still starting: the engine goes on starting, detached
            self.exit()
            return
        snap, _ = self.client.snapshot()
        if snap and snap.get("recording", {}).get("active"):
            def done(choice: str | None) -> None:
                if choice == "stop":
                    self.command({"cmd": "stop_recording"}, then=lambda _reply: self.exit())
                elif choice == "leave":
                    self.exit()

            self.push_screen(QuitScreen(), done)
        else:
            self.exit()

"""The terminal app driven by Pilot against an engine fed canned data.

No wall clock: the test advances the canned clock, pumps the engine and asks the screen to
refresh (what its 10 Hz timer would do), then asserts on state and on the screen's text.
"""

import asyncio
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from textual.widgets import Sparkline

from fieldnav.engine.engine import CannedSource, Engine
from fieldnav.engine.runner import simulated_inputs
from fieldnav.engine.server import LocalClient
from fieldnav.io.sessions import open_session
from screens.app import FieldnavApp, HelpScreen, QuitScreen
from screens.braille import BrailleMap


class FakeDevices:
    """A device manager that remembers what the app asked of it."""

    def __init__(self, source) -> None:
        self.source = source
        self.calls: list[tuple] = []

    def sources(self):
        return [self.source]

    def scan(self):
        return [{"port": "/dev/ttyACM0", "serial_number": "F9P-1", "description": "u-blox GNSS receiver",
                 "vid": 0x1546, "pid": 0x01A9, "found": "ublox", "detail": "UBX+NMEA", "assigned": "ublox"},
                {"port": "/dev/ttyUSB0", "serial_number": "MTI-1", "description": "Xsens", "vid": 0x2639,
                 "pid": 0x0300, "found": None, "detail": "", "assigned": None}]

    def assign(self, port, kind):
        self.calls.append(("assign", port, kind))
        return f"{kind} now on {port}"

    def configure(self, kind, settings):
        self.calls.append(("configure", kind, settings))
        return f"{kind}: writing {settings}"

    def close(self):
        pass


class FlakySource(CannedSource):
    """Canned data whose device can be 'unplugged'."""

    lost = False

    def health(self):
        h = super().health()
        h.update(kind="xsens", state="lost" if self.lost else "ok")
        return h


class Rig:
    def __init__(self, tmp_path: Path, devices: bool = False) -> None:
        run, msgs = simulated_inputs("indoor", 0, 90.0)
        self.t = 0.0
        self.source = FlakySource("sim", list(msgs), lambda: self.t)
        self.devices = FakeDevices(self.source) if devices else None
        self.engine = Engine(run.site, sources=[self.source], devices=self.devices, clock=lambda: self.t,
                             mode="canned", sessions_dir=tmp_path / "sessions")
        self.app = FieldnavApp(LocalClient(self.engine), sessions_dir=tmp_path / "sessions")

    def advance(self, seconds: float) -> None:
        for _ in range(int(seconds * 10)):
            self.t += 0.1
            self.app.client.pump()

    async def tick(self, pilot, seconds: float = 0.0) -> None:
        """Every command answered, ``seconds`` of canned input pumped, the screen refreshed."""
        await self.settled(pilot)
        await self.answer(pilot)
        self.advance(seconds)
        self.app.screen.refresh_state()
        await pilot.pause()

    async def answer(self, pilot) -> None:
        """Until the commands the keys sent have their replies (sent from a worker thread) and
        the site files they asked for are read (in workers too)."""
        end = time.monotonic() + 60.0
        while time.monotonic() < end and (self.app.pending or any(
                not w.is_finished for w in self.app.workers if w.group == "site_read")):
            await pilot.pause(0.02)
        assert not self.app.pending, f"{self.app.pending} commands unanswered"
        await pilot.pause()

    async def settled(self, pilot, deadline: float = 60.0) -> None:
        """Until the app has composed every screen (it cycles through them once at start; a
        test that pumps meanwhile may refresh a screen about to be covered)."""
        end = time.monotonic() + deadline
        while not self.app.ready and time.monotonic() < end:
            await pilot.pause(0.05)
        assert self.app.ready, "the app did not finish starting"

    async def until(self, pilot, done, deadline: float = 120.0) -> str:
        """The screen's text once ``done(text)`` holds (work in a worker thread), failing after a
        generous deadline rather than after a guess at this machine's speed."""
        end = time.monotonic() + deadline
        while not done(text := self.text()) and time.monotonic() < end:
            await pilot.pause(0.05)
        assert done(text), text[-400:]
        return text

    def text(self) -> str:
        """Everything the screen shows, as text."""
        scr = self.app.screen
        parts = [str(w.content) for w in scr.query("Static")]  # what update() set, not yet-to-render visuals
        parts += ["\n".join(m.text_rows()) for m in scr.query(BrailleMap)]
        for t in scr.query("DataTable"):
            parts += [" ".join(str(c) for c in t.get_row_at(i)) for i in range(t.row_count)]
        return "\n".join(parts)


def run_app(coro):
    return asyncio.run(coro)


async def press_timed(pilot, keys) -> list[float]:
    """Each key's time through the Pilot, in ms: what the operator waits for a key's answer."""
    lat = []
    for key in keys:
        t0 = time.perf_counter()
        await pilot.press(key)
        lat.append((time.perf_counter() - t0) * 1000.0)
    return lat


def assert_not_held_up(busy: list[float], idle: list[float], held_ms: float) -> None:
    """Keys pressed while work runs are answered about as fast as the same app answers them idle.

    A loaded test machine slows both alike, so the bound is relative to the idle keys measured
    just before on the same machine; held up by the work, a key would take `held_ms`, far beyond
    it either way."""
    idle_ms = sorted(idle)[len(idle) // 2]
    ms = sorted(busy)
    p90 = ms[int(0.9 * (len(ms) - 1))]
    assert p90 < 3.0 * idle_ms + 50.0 and ms[-1] < held_ms / 2, (idle_ms, [round(x) for x in ms])


@pytest.fixture()
def rig(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return Rig(tmp_path)


def test_live_screen_shows_estimators_map_and_gating(rig):
    async def go():
        async with rig.app.run_test(size=(80, 24)) as pilot:
            await rig.tick(pilot, 0.1)
            assert list(rig.app.screen.query_one("#nis", Sparkline).data) == []  # nothing to show yet, not full bars
            # Before a back-end starts it says what it waits for, not a bare "initialising…".
            text = rig.text()
            assert "initialising…" not in text and text.count("waiting") + text.count("start:") >= 3
            await rig.tick(pilot, 25)
            assert len(rig.app.screen.query_one("#nis", Sparkline).data) > 1
            text = rig.text()
            assert "ESKF" in text and "FGO" in text and "PF" in text and "primary" in text
            assert "steps" in text and "gating" in text
            m = rig.app.screen.query_one(BrailleMap)
            rows = m.text_rows()
            assert any("E" in r for r in rows) and any("A" in r for r in rows)  # heads and anchors, no colour needed
            assert rows[0].endswith("N↑") and rows[-1].startswith("├")  # north mark, scale bar
            from screens.braille import scale_bar

            bar = scale_bar(m.mpc)  # a round length whose cells match the map's scale
            metres = float(bar.split()[-2])
            assert rows[-1].startswith(bar) and abs((len(bar.split()[0])) * m.mpc - metres) <= m.mpc
            await pilot.press("plus")  # zoomed in, the bar stands for fewer metres
            assert float(scale_bar(m.mpc).split()[-2]) <= metres
            await pilot.press("minus")
            await pilot.press("2")  # FGO off
            await rig.tick(pilot, 1)
            assert rig.engine.settings.estimators == ["eskf", "pf"]
            assert "[ ] 2 G FGO" in rig.text()
            await pilot.press("p")
            await rig.answer(pilot)
            assert rig.engine.settings.primary == "pf"
            before = rig.app.screen.query_one(BrailleMap).mpc
            await pilot.press("plus")
            assert rig.app.screen.query_one(BrailleMap).mpc < before
            await pilot.press("left")
            assert rig.app.screen.query_one(BrailleMap).follow is None
            rows = rig.app.screen.query_one(BrailleMap).text_rows()
            assert rows[len(rows) // 2][len(rows[0]) // 2] == "+"  # the free map's centre
            await pilot.press("x")  # the walk starts there
            ce, cn = rig.app.screen.query_one(BrailleMap).center
            assert rig.app.get_screen("record").query_one("#start").value == f"{ce:.1f},{cn:.1f}"
            # Live Foxglove: on (a free port here; the key uses 8765), then `w` turns it off.
            reply = rig.engine.command({"cmd": "foxglove", "on": True, "port": 0})
            assert reply["ok"] and "ssh -L" in reply["message"] and rig.engine.live is not None
            await pilot.press("w")
            await rig.tick(pilot, 0.2)
            assert rig.engine.live is None
    run_app(go())


def test_record_label_marker_stop_then_browse_and_evaluate(rig):
    async def go():
        async with rig.app.run_test(size=(80, 24)) as pilot:
            await rig.tick(pilot, 35)
            await pilot.press("r")
            await pilot.pause()
            assert rig.app.screen.name == "record"
            await pilot.click("#name")
            await pilot.press(*"lab-loop", "tab")
            rig.app.screen.query_one("#start").value = "seamless-start"  # where the walker stands
            await pilot.press("ctrl+r")
            await rig.tick(pilot, 5)
            assert rig.engine.recorder is not None and rig.engine.rec_info["name"] == "lab-loop"
            assert "RECORDING lab-loop" in rig.text()
            # While recording the labels are the file's: shown, and locked (an edit was lost).
            from textual.widgets import Input

            name = rig.app.screen.query_one("#name", Input)
            assert name.disabled and name.value == "lab-loop"
            name.value = ""  # as a fresh app re-attaching to the recording finds it
            rig.app.screen._locked = False
            await rig.tick(pilot)
            assert name.value == "lab-loop" and name.disabled
            await pilot.press("ctrl+m")
            await rig.tick(pilot, 5)
            await pilot.press("ctrl+x")
            await rig.tick(pilot)
            assert rig.engine.recorder is None and "Last:" in rig.text()
            assert not name.disabled
            path = Path(rig.engine.rec_info["last_path"])
            s = open_session(path)
            assert s.labels["name"] == "lab-loop" and s.labels["start"].startswith("seamless-start (-45.00, -2.50)")
            assert s.settings["start"]["name"] == "seamless-start" and rig.engine.settings.start is None
            assert [d["message"] for _, d, _ in s.messages(topics=["/events"])] == ["marker"]
            (path.parent / "empty.mcap").write_bytes(b"")
            (path.parent / "junk.mcap").write_bytes(b"junk")
            await pilot.press("escape", "b")
            await rig.tick(pilot)
            assert rig.app.screen.name == "sessions"
            await rig.until(pilot, lambda t: "lab-loop" in t)  # listed in a worker thread
            assert "empty" in rig.text() and "unreadable" in rig.text()  # what is wrong, not "?"
            await pilot.press("enter")
            text = await rig.until(pilot, lambda t: "rmse" in t)  # evaluated in a worker thread
            assert "against /truth" in text and "eskf" in text and "E = eskf" in text
            from screens.braille import BrailleMap

            tracks = rig.app.screen.query_one("#tracks", BrailleMap)
            assert not tracks.display and "t: the tracks on the map" in text  # the table first ...
            await pilot.press("t")  # ... the map in its place: at 80x24 the two do not fit together
            await pilot.pause()
            assert tracks.display and not rig.app.screen.query_one("#result").display
            assert {"eskf", "fgo", "pf", "truth"} <= set(tracks.live_layers)
            assert any("T" in row for row in tracks.text_rows())
            await pilot.press("t")
            await pilot.pause()
            assert not tracks.display and rig.app.screen.query_one("#result").display
            await pilot.press("g", "enter")  # the batch smoother as the reference
            text = await rig.until(pilot, lambda t: "against batch" in t and "rmse" in t)
            assert "evaluating" not in text
    run_app(go())


def test_a_lost_engine_is_told_once(rig, monkeypatch):
    """The engine killed under the app: one toast that says what happened and what to do, not
    one more at every refresh (they stacked up over the screen)."""
    told = []
    monkeypatch.setattr(rig.app, "notify", lambda msg, **kw: told.append(msg))

    async def go():
        async with rig.app.run_test(size=(80, 24)) as pilot:
            await rig.tick(pilot, 2)
            rig.app.client.connected = False
            for _ in range(5):
                await rig.tick(pilot, 1)
    run_app(go())
    gone = [m for m in told if "engine is gone" in m]
    assert len(gone) == 1 and "recover" in gone[0]


def test_quitting_while_recording_asks(rig):
    async def go():
        async with rig.app.run_test(size=(80, 24)) as pilot:
            await rig.tick(pilot, 2)
            rig.app.client.request({"cmd": "start_recording", "labels": {"name": "q"}})
            await pilot.press("q")
            await pilot.pause()
            assert isinstance(rig.app.screen, QuitScreen)
            await pilot.press("escape")
            await pilot.pause()
            assert rig.engine.recorder is not None
            await pilot.press("q")
            await pilot.pause()
            await pilot.press("l")  # leave it running
            await pilot.pause()
        assert rig.engine.recorder is not None  # the app is gone, the recording is not
        rig.engine.command({"cmd": "stop_recording"})
    run_app(go())


def test_devices_screen_shows_health_and_refuses_without_manager(rig):
    async def go():
        async with rig.app.run_test(size=(80, 24)) as pilot:
            await rig.tick(pilot, 2)
            await pilot.press("d")
            await rig.tick(pilot)
            text = rig.text()
            assert "xsens" in text and "OK" in text
            await pilot.press("ctrl+w")
            await rig.answer(pilot)
            assert "no device manager" in rig.text()
    run_app(go())


def test_site_screen_loads_picks_and_saves(rig, tmp_path):
    async def go():
        async with rig.app.run_test(size=(100, 30)) as pilot:
            await rig.tick(pilot)
            await pilot.press("s")
            await rig.tick(pilot)
            scr = rig.app.screen
            assert scr.name == "site" and "Demo campus" in rig.text()
            assert "way/-101" in rig.text()
            site_in = scr.query_one("#site_path")
            site_in.value = str(tmp_path / "mysite.toml")
            ol = scr.query_one("#buildings")
            ol.focus()
            await pilot.pause()
            ol.highlighted = 1
            await pilot.press("enter")
            await pilot.pause()
            chosen = str(ol.get_option_at_index(1).prompt).split()[1]
            await pilot.press("ctrl+s")
            await rig.answer(pilot)
            assert "saved" in rig.text(), rig.text()
            assert (tmp_path / "mysite.toml").exists()
            assert rig.engine.site.allowed_id == chosen
            scr.query_one("#origin").value = "not, numbers"
            await pilot.press("ctrl+s")
            await pilot.pause()
            assert "not saved" in rig.text()
    run_app(go())


def test_pick_devices_and_write_configuration(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rig = Rig(tmp_path, devices=True)

    async def go():
        async with rig.app.run_test(size=(100, 30)) as pilot:
            await rig.tick(pilot, 2)
            await pilot.press("d")
            await rig.tick(pilot)
            await pilot.press("ctrl+f")
            await rig.answer(pilot)
            assert "/dev/ttyUSB0" in rig.text() and "F9P-1" in rig.text()
            assert "2 serial ports, answering: ublox" in [n.message for n in rig.app._notifications]
            ports = rig.app.screen.query_one("#ports")
            ports.focus()
            ports.move_cursor(row=1)
            await pilot.press("a")
            await rig.answer(pilot)
            await rig.answer(pilot)  # the assignment, then the rescan it asks for
            assert ("assign", "/dev/ttyUSB0", "ublox") in rig.devices.calls
            rig.app.screen.query_one("#health").focus()
            await pilot.press("ctrl+w")
            await rig.answer(pilot)
            assert rig.devices.calls[-1][0] == "configure" and "writing" in rig.text()
            rig.source.lost = True  # the cable is pulled
            await rig.tick(pilot, 0.5)
            assert "LOST" in rig.text()
            assert any(e["kind"] == "device_lost" for e in rig.app.last_events)
            rig.source.lost = False
            await rig.tick(pilot, 0.5)
            assert "LOST" not in rig.text()
    run_app(go())


def test_help_resize_and_no_color(tmp_path, monkeypatch):
    monkeypatch.setenv("NO_COLOR", "1")
    monkeypatch.chdir(tmp_path)
    rig = Rig(tmp_path)  # built after NO_COLOR is set: Textual reads it when the app is made

    async def go():
        async with rig.app.run_test(size=(80, 24)) as pilot:
            await rig.tick(pilot, 10)
            await pilot.press("question_mark")
            await pilot.pause()
            assert isinstance(rig.app.screen, HelpScreen)
            await pilot.press("escape")
            for size in ((60, 20), (120, 40), (80, 24)):
                await pilot.resize_terminal(*size)
                await rig.tick(pilot, 0.5)
            svg = rig.app.export_screenshot()
            assert rig.app.no_color and "ESKF" in svg and "primary" in svg
            for key in "dsrbl":
                await pilot.press(key)
                await rig.tick(pilot)
                assert rig.app.export_screenshot()  # every main screen renders at 80×24
    run_app(go())


@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed")
def test_real_terminal_smoke(tmp_path):
    """`fieldnav --demo` in tmux: the live screen comes up, keys switch screens, q quits."""
    env_rt = tmp_path / "rt"
    name = f"fn{int(time.time() * 1000) % 10**8}"
    cmd = f"cd {tmp_path} && FIELDNAV_RUNTIME_DIR={env_rt} {sys.executable} -m fieldnav --demo"
    subprocess.run(["tmux", "new-session", "-d", "-s", name, "-x", "100", "-y", "30", cmd], check=True)

    def screen() -> str:
        return subprocess.run(["tmux", "capture-pane", "-p", "-t", name], capture_output=True, text=True).stdout

    def wait_for(text: str, timeout: float = 40.0) -> str:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            s = screen()
            if text in s:
                return s
            time.sleep(0.2)
        raise AssertionError(f"{text!r} never appeared:\n{screen()}")

    try:
        wait_for("fieldnav · demo")  # the status line comes first; the panels a moment later under load
        wait_for("ESKF")
        wait_for("steps")
        subprocess.run(["tmux", "send-keys", "-t", name, "d"], check=True)
        wait_for("ublox")
        subprocess.run(["tmux", "send-keys", "-t", name, "?"], check=True)
        wait_for("this help")
        subprocess.run(["tmux", "send-keys", "-t", name, "Escape"], check=True)
        time.sleep(0.5)
        subprocess.run(["tmux", "send-keys", "-t", name, "q"], check=True)
        end = time.monotonic() + 10
        while subprocess.run(["tmux", "has-session", "-t", name], capture_output=True).returncode == 0:
            assert time.monotonic() < end, screen()
            time.sleep(0.2)
    finally:
        subprocess.run(["tmux", "kill-session", "-t", name], capture_output=True)
        subprocess.run([sys.executable, "-c", "from fieldnav.engine.server import EngineClient as C;"
                        "C(subscribe=False).request({'cmd': 'shutdown'})"], env={**__import__("os").environ,
                       "FIELDNAV_RUNTIME_DIR": str(env_rt)}, capture_output=True, timeout=20)


def test_letter_keys_reach_the_app_on_arrival_and_f_keys_work_in_every_field(rig):
    """Site, Record and Calibrate focused a text field on arrival, so `r` typed into the site
    path and `q` into a label; F6/F7 did nothing in Survey's points box."""
    from textual.widgets import Input, TextArea

    async def go():
        async with rig.app.run_test(size=(100, 30)) as pilot:
            await rig.tick(pilot, 1)
            for key, name in (("s", "site"), ("r", "record"), ("k", "calibrate"), ("v", "survey")):
                await pilot.press(key)
                await pilot.pause()
                assert rig.app.screen.name == name
                assert not isinstance(rig.app.focused, (Input, TextArea)), (name, rig.app.focused)
                await rig.tick(pilot)  # the screen fills its fields from the engine
                before = {w.id: w.value for w in rig.app.screen.query(Input)}
                await pilot.press("l")  # a letter goes to the app: back to Live, no field typed into
                await pilot.pause()
                assert rig.app.screen.name == "live"
                await pilot.press(key)
                await rig.tick(pilot)
                assert {w.id: w.value for w in rig.app.screen.query(Input)} == before
            boxes = list(rig.app.screen.query(TextArea)) + list(rig.app.screen.query(Input))
            assert boxes
            for box in boxes:  # survey: every field, F-keys leave it
                await pilot.press("v")
                await pilot.pause()
                box.focus()
                await pilot.pause()
                await pilot.press("f6")
                await pilot.pause()
                assert rig.app.screen.name == "sessions", box
    run_app(go())


def test_repeated_toasts_are_counted_not_stacked(rig):
    """Six "GNSS: no fix for 3 s" toasts covered the Record screen."""
    async def go():
        async with rig.app.run_test(size=(100, 30)) as pilot:
            await rig.tick(pilot, 1)
            rig.app.clear_notifications()
            for _ in range(6):
                rig.engine._event("fix_lost", "GNSS: no fix for 3 s")
                await rig.tick(pilot)
            rig.engine._event("device_lost", "IMU: no data for 2 s")
            await rig.tick(pilot)
            texts = [n.message for n in rig.app._notifications]
            assert texts.count("GNSS: no fix for 3 s") == 1 and "IMU: no data for 2 s" in texts
            rig.app._toasts["GNSS: no fix for 3 s"] = (-1e9, 5)  # as if 30 s had gone by, 5 repeats unseen
            rig.engine._event("fix_lost", "GNSS: no fix for 3 s")
            await rig.tick(pilot)
            assert any("and 5 more times" in n.message for n in rig.app._notifications)
    run_app(go())


def test_no_devices_is_a_banner_and_an_empty_rescan_says_what_to_do():
    from screens.common import status_line
    from screens.devices import scan_summary

    snap = {"mode": "devices", "site": {"name": "campus"}, "recording": {}}
    assert "NO DEVICES answering" in status_line({**snap, "devices": []})
    assert "NO DEVICES answering" in status_line({**snap, "devices": [{"kind": "ublox", "state": "lost"}]})
    assert "NO DEVICES" not in status_line({**snap, "devices": [{"kind": "ublox", "state": "ok"}]})
    assert "NO DEVICES" not in status_line({**snap, "mode": "demo", "devices": []})
    assert "dialout" in scan_summary([]) and "fieldnav --demo" in scan_summary([])
    assert scan_summary([{"port": "/dev/ttyS0", "found": None}]) == \
        "1 serial port, none answering as a u-blox, an Xsens or a DWM1001"


def test_a_cold_start_shows_the_app_at_once_with_the_engines_stages(tmp_path, monkeypatch):
    """With no engine running, the app is up before the engine: a starting screen says what the
    engine is doing; once it answers, the screens attach. A start that fails ends the app with
    its one-line reason and rc 2."""
    import threading

    from screens.app import StartingScreen

    monkeypatch.chdir(tmp_path)
    rig = Rig(tmp_path)
    go_on = threading.Event()

    def connect(say):
        say("starting the engine on emulated devices: starting the estimators (3 s)")
        go_on.wait(30)
        return LocalClient(rig.engine)

    app = FieldnavApp(connect=connect, sessions_dir=tmp_path / "sessions")
    rig.app = app

    async def go():
        async with app.run_test(size=(100, 30)) as pilot:
            await rig.until(pilot, lambda text: "starting the estimators" in text, deadline=30)
            assert isinstance(app.screen, StartingScreen) and not app.ready
            go_on.set()
            await rig.settled(pilot)
            await rig.tick(pilot, 1)
            assert app.screen.name == "live" and "ESKF" in rig.text()
    run_app(go())

    def broken(say):
        raise RuntimeError("the engine did not start: bad.toml: not valid TOML")

    bad = FieldnavApp(connect=broken, sessions_dir=tmp_path / "sessions")

    async def fail():
        async with bad.run_test(size=(100, 30)) as pilot:
            end = time.monotonic() + 30
            while bad.is_running and time.monotonic() < end:
                await pilot.pause(0.05)
    run_app(fail())
    assert bad.return_code == 2


@pytest.fixture(scope="module")
def long_session(tmp_path_factory) -> Path:
    """A four-minute seamless walk with every back-end: evaluating it against the batch smoother
    takes seconds."""
    folder = tmp_path_factory.mktemp("long") / "sessions"
    folder.mkdir()
    r = subprocess.run([sys.executable, "-m", "fieldnav", "record", "--headless", "--simulate", "seamless", "--fast",
                        "--duration", "240", "-o", str(folder / "long.mcap")], capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    return folder


def test_the_sessions_screen_answers_keys_while_a_long_session_is_evaluated(long_session, tmp_path, monkeypatch):
    """Evaluating against the batch smoother takes seconds; meanwhile keys are answered."""
    monkeypatch.chdir(tmp_path)
    rig = Rig(tmp_path)
    rig.engine.sessions_dir = long_session  # the Sessions screen lists the engine's folder

    async def go():
        async with rig.app.run_test(size=(100, 30)) as pilot:
            await rig.settled(pilot)
            await pilot.press("b")
            await rig.tick(pilot)
            await rig.until(pilot, lambda t: "long.mcap" in t)
            idle = await press_timed(pilot, ["down", "up"] * 4)
            await pilot.press("g", "enter")  # the batch smoother as the reference: seconds of work
            lat = []
            while not lat or any(w.is_running for w in rig.app.workers if w.group == "evaluate"):
                lat += await press_timed(pilot, ["t" if len(lat) % 2 else "down"])  # the map (a notice) / the list
                await pilot.pause(0.05)
            assert len(lat) >= 5, f"the evaluation ended after {len(lat)} keys: not long enough to tell"
            # In a thread of the app's process the evaluation held each key up 2 s.
            assert_not_held_up(lat, idle, held_ms=2000.0)
    run_app(go())


def test_keys_are_answered_while_the_engine_takes_seconds_over_a_command(rig, monkeypatch):
    """A site load or a survey solve can keep the engine busy for seconds: the command waits in
    the commands' worker thread, the keys do not, and the replies land in order (toast and
    screen) once the engine answers."""
    import threading

    slow, times, release = rig.app.client.request, [], threading.Event()

    def request(cmd, timeout=10.0):  # the engine is another process: the client waits on its socket
        start = time.monotonic()
        if cmd["cmd"] == "load_site":
            release.wait(30.0)  # busy until the test has pressed its keys
        reply = slow(cmd, timeout)
        times.append((cmd["cmd"], start, time.monotonic()))
        return reply

    monkeypatch.setattr(rig.app.client, "request", request)

    async def go():
        async with rig.app.run_test(size=(100, 30)) as pilot:
            await rig.tick(pilot)
            idle = await press_timed(pilot, ["plus", "minus"] * 4)  # Live's zoom, nothing waiting
            await pilot.press("s")
            await rig.tick(pilot)
            rig.app.screen.query_one("#site_path").value = "nowhere.toml"
            lat = await press_timed(pilot, ["ctrl+o", "l"] + ["plus", "minus"] * 3 + ["m"])  # load (held), then Live
            assert rig.app.screen.name == "live" and rig.app.pending == 2 and not times  # both still waiting
            # Held up by the engine a key would wait for the release, up to 30 s.
            assert_not_held_up(lat, idle, held_ms=30000.0)
            release.set()
            await rig.answer(pilot)
            assert [c for c, _, _ in times] == ["load_site", "marker"] and times[1][1] >= times[0][2]  # one at a time
            assert any("nowhere.toml" in n.message for n in rig.app._notifications)
            assert "nowhere.toml" in str(rig.app.get_screen("site").query_one("#site_msg").render())  # the screen's own line
    run_app(go())


def test_two_quick_presses_of_an_estimator_key_turn_it_off_and_on_again(rig):
    """The second press must not be computed from a snapshot that does not show the first yet."""
    async def go():
        async with rig.app.run_test(size=(100, 30)) as pilot:
            await rig.tick(pilot, 2)
            assert "fgo" in rig.engine.settings.estimators
            await pilot.press("2", "2")
            await rig.tick(pilot, 0.5)
            assert "fgo" in rig.engine.settings.estimators
            await pilot.press("2")
            await rig.tick(pilot, 0.5)
            assert "fgo" not in rig.engine.settings.estimators
    run_app(go())

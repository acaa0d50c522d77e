"""The engine: commands, snapshots, recordings that outlive their client, the socket's guard."""

import os
import re
import stat
import subprocess
import sys
import time

import pytest

from fieldnav.engine.engine import CannedSource, Engine
from fieldnav.engine.runner import replay, simulated_inputs
from fieldnav.engine.server import (
    EngineClient,
    LocalClient,
    Server,
    engine_alive,
    peer_uid,
)
from fieldnav.io.sessions import open_session


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture()
def canned(tmp_path):
    run, msgs = simulated_inputs("indoor", 0, 80.0)
    clock = Clock()
    eng = Engine(run.site, sources=[CannedSource("sim", list(msgs), clock)], clock=clock, mode="canned",
                 sessions_dir=tmp_path / "sessions")
    return eng, clock


def advance(eng, clock, seconds):
    for _ in range(int(seconds * 10)):
        clock.t += 0.1
        eng.pump()


def test_snapshot_tracks_and_estimates(canned):
    eng, clock = canned
    client = LocalClient(eng)
    advance(eng, clock, 20)
    snap, tracks = client.snapshot()
    assert set(snap["estimators"]["state"]) == {"eskf", "fgo", "pf"}
    assert snap["steps"] > 20 and snap["distance"] > 10
    assert len(tracks["eskf"]) > 20 and len(tracks["uwb"]) > 50
    n = len(tracks["eskf"])
    advance(eng, clock, 5)
    _, tracks = client.snapshot()
    assert len(tracks["eskf"]) > n  # incremental: only new points travel, the client accumulates
    assert snap["estimators"]["state"]["eskf"]["error"] is not None  # simulator truth: a live error


def test_commands_and_their_refusals(canned):
    eng, clock = canned
    c = LocalClient(eng)
    assert c.request({"cmd": "select_estimators", "estimators": ["pf", "eskf"]})["ok"]
    advance(eng, clock, 10)
    snap, _ = c.snapshot()
    assert snap["estimators"]["selected"] == ["pf", "eskf"] and set(snap["estimators"]["state"]) <= {"pf", "eskf"}
    assert not c.request({"cmd": "select_estimators", "estimators": ["kalman"]})["ok"]
    assert not c.request({"cmd": "marker", "text": "x"})["ok"]
    assert not c.request({"cmd": "stop_recording"})["ok"]
    assert not c.request({"cmd": "nonsense"})["ok"]
    assert not c.request({"cmd": "load_site", "path": "/nonexistent.toml"})["ok"]
    assert c.request({"cmd": "set_primary", "estimator": "pf"})["ok"]
    assert not c.request({"cmd": "set_primary", "estimator": "fgo"})["ok"]


def test_recording_with_preroll_replays_exactly(canned, tmp_path):
    eng, clock = canned
    c = LocalClient(eng)
    advance(eng, clock, 35)
    r = c.request({"cmd": "start_recording", "labels": {"name": "lab", "scenario": "indoor", "operator": "op"}})
    assert r["ok"]
    assert not c.request({"cmd": "select_estimators", "estimators": ["eskf"]})["ok"]  # one set per session
    advance(eng, clock, 10)
    assert c.request({"cmd": "marker", "text": "doorway"})["ok"]
    advance(eng, clock, 5)
    snap, _ = c.snapshot()
    assert snap["recording"]["active"] and snap["recording"]["duration"] == pytest.approx(15.0, abs=0.2)
    assert c.request({"cmd": "stop_recording"})["ok"]
    kinds = [e["kind"] for e in c.events()]
    assert "recording_started" in kinds and "marker" in kinds and "recording_stopped" in kinds
    s = open_session(r["path"])
    assert s.complete and s.labels["operator"] == "op"
    events = [d["message"] for _, d, _ in s.messages(topics=["/events"])]
    assert events == ["doorway"]
    inputs = list(s.inputs())
    assert inputs[-1].t - inputs[0].t > 40  # 30 s pre-roll + 15 s recorded
    out = tmp_path / "replay.mcap"
    replay(s, out)
    a, b = s.estimates(), open_session(out).estimates()
    for name in a:
        assert [(x.t, x.e, x.n) for x in a[name]] == [(x.t, x.e, x.n) for x in b[name]]


def test_server_socket_is_private_and_serves_clients(canned, tmp_path, monkeypatch):
    monkeypatch.setenv("FIELDNAV_RUNTIME_DIR", str(tmp_path / "rt"))
    eng, clock = canned
    advance(eng, clock, 5)
    path = tmp_path / "rt" / "engine.sock"
    (tmp_path / "rt").mkdir(mode=0o700)
    server = Server(eng, path)
    import threading

    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    deadline = time.monotonic() + 5
    while not engine_alive(path):
        assert time.monotonic() < deadline
        time.sleep(0.02)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    client = EngineClient(path)
    assert client.request({"cmd": "status"})["ok"]
    # A command that raises what Engine.command does not expect (a bug) answers, and the
    # client stays connected: the exception used to end the connection's handler.
    monkeypatch.setitem(eng.commands, "marker", lambda cmd: 1 / 0)
    bad = client.request({"cmd": "marker", "text": "x"})
    assert not bad["ok"] and "ZeroDivisionError" in bad["message"]
    assert client.request({"cmd": "status"})["ok"] and client.connected
    deadline = time.monotonic() + 5
    while client.snapshot()[0] is None:
        assert time.monotonic() < deadline
        time.sleep(0.02)
    import socket

    s = socket.socket(socket.AF_UNIX)
    s.connect(str(path))
    assert peer_uid(s) == os.getuid()
    s.close()
    assert client.request({"cmd": "shutdown"})["ok"]
    th.join(5)
    assert not th.is_alive() and not path.exists()
    client.close()


def test_other_users_are_refused():
    """As root, connect from a child running as 'nobody' to a socket made like the engine's, in a
    directory anyone may enter: the socket's own mode (0600) refuses it."""
    import pwd
    import shutil
    import socket
    import tempfile

    py = shutil.which("python3", path="/usr/bin:/bin")
    if os.getuid() != 0 or py is None:
        pytest.skip("needs root (to act as another user) and a system python3")
    nobody = pwd.getpwnam("nobody")
    rt = tempfile.mkdtemp(prefix="fieldnav-peer-")
    os.chmod(rt, 0o755)  # only the socket's mode stands in the way
    try:
        sock = os.path.join(rt, "engine.sock")
        srv = socket.socket(socket.AF_UNIX)
        old = os.umask(0o177)
        srv.bind(sock)
        os.umask(old)
        srv.listen(1)
        assert stat.S_IMODE(os.stat(sock).st_mode) == 0o600
        code = ("import socket,sys\ns=socket.socket(socket.AF_UNIX)\n"
                f"try:\n s.connect({sock!r})\n sys.exit(0)\nexcept OSError:\n sys.exit(3)\n")
        res = subprocess.run([py, "-c", code], user=nobody.pw_uid, group=nobody.pw_gid, cwd="/")
        srv.close()
        assert res.returncode == 3
    finally:
        shutil.rmtree(rt, ignore_errors=True)


def test_recording_survives_its_client(tmp_path):
    """A real demo engine: start a recording from one client, drop it, attach again, stop."""
    env = {**os.environ, "FIELDNAV_RUNTIME_DIR": str(tmp_path / "rt")}
    eng = subprocess.Popen([sys.executable, "-m", "fieldnav", "engine", "--foreground", "--demo"], cwd=tmp_path,
                           env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        lines = [eng.stdout.readline()]
        while lines[-1].startswith("fieldnav: "):  # the stages a waiting `fieldnav` shows
            lines.append(eng.stdout.readline())
        assert "engine (demo)" in lines[-1], lines
        assert lines[:-1] == ["fieldnav: emulating the devices\n", "fieldnav: starting the estimators\n"], lines
        path = tmp_path / "rt" / "engine.sock"
        deadline = time.monotonic() + 60
        while not engine_alive(path):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        first = EngineClient(path)
        deadline = time.monotonic() + 60  # the demo's devices may take a while on a loaded machine
        while (first.snapshot()[0] or {}).get("steps", 0) < 3:  # inputs are flowing: the pre-roll has data
            assert time.monotonic() < deadline, "no steps from the demo engine in 60 s"
            time.sleep(0.1)
        r = first.request({"cmd": "start_recording", "labels": {"name": "survivor"}})
        assert r["ok"], r
        first.sock.close()  # the app dies mid-walk
        time.sleep(1.5)
        second = EngineClient(path)
        deadline = time.monotonic() + 60
        while (second.snapshot()[0] or {}).get("recording", {}).get("duration", 0) < 1.0:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        snap, _ = second.snapshot()
        assert snap["recording"]["active"] and snap["recording"]["name"] == "survivor"
        assert second.request({"cmd": "stop_recording"})["ok"]
        s = open_session(tmp_path / r["path"])
        assert s.complete and len(list(s.inputs())) > 100
        second.request({"cmd": "shutdown"})
        eng.wait(10)
    finally:
        if eng.poll() is None:
            eng.kill()


def test_a_broken_site_stops_the_engine_start_with_its_reason(tmp_path):
    """`fieldnav record --headless` (and the app) start an engine; one that cannot load its site
    exits at once, and the command says why in one line instead of waiting and a traceback."""
    bad = tmp_path / "broken.toml"
    bad.write_text("name = [unclosed\n")
    env = {**os.environ, "FIELDNAV_RUNTIME_DIR": str(tmp_path / "rt")}
    t0 = time.monotonic()
    try:
        res = subprocess.run([sys.executable, "-m", "fieldnav", "--site", str(bad), "record", "--headless", "--duration",
                              "1"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    finally:
        sock = tmp_path / "rt" / "engine.sock"
        if engine_alive(sock):  # the bug this guards against: an engine on the demo site instead
            EngineClient(sock).request({"cmd": "shutdown"})
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert "the engine did not start" in res.stderr and "broken.toml" in res.stderr and "TOML" in res.stderr
    assert time.monotonic() - t0 < 20  # not the whole 30-s wait
    assert not (tmp_path / "sessions").exists() or not list((tmp_path / "sessions").iterdir())


def test_options_before_the_command_reach_it():
    """`fieldnav --site S record` records on S: a command's own --site / --demo default must not
    overwrite what was given before the command (argparse's sub-parser defaults do)."""
    from fieldnav.cli.main import build_parser
    from fieldnav.core.site import DEMO_SITE

    p = build_parser()
    assert p.parse_args(["--site", "campus.toml", "record", "--headless"]).site == "campus.toml"
    assert p.parse_args(["record", "--site", "lab.toml"]).site == "lab.toml"
    assert p.parse_args(["record"]).site == str(DEMO_SITE)
    assert p.parse_args(["--site", "campus.toml", "engine", "--foreground"]).site == "campus.toml"
    assert p.parse_args(["--site", "campus.toml", "bench"]).site == "campus.toml"
    assert p.parse_args(["--site", "campus.toml", "import", "bag.mcap"]).site == "campus.toml"
    assert p.parse_args(["--demo", "engine", "--foreground"]).demo
    assert p.parse_args(["engine", "--demo"]).demo and not p.parse_args(["engine"]).demo


class _Unplugged(CannedSource):
    """A canned device whose cable is pulled for a while (its health says lost, its port closed
    and reconnected as a serial link's does) — or, ``stall``, whose open port goes silent."""

    def __init__(self, *a, gone=(3.0, 6.0), stall=False) -> None:
        super().__init__(*a)
        self.gone, self.stall = gone, stall

    def health(self) -> dict:
        h = super().health()
        now = self._clock()
        h["state"] = "lost" if self.gone[0] <= now < self.gone[1] else "ok"
        if now >= self.gone[0] and not self.stall:
            h["gaps"] = [[self.gone[0], None if now < self.gone[1] else self.gone[1]]]
            h["reconnects"] = int(now >= self.gone[1])
        h["last_age"] = now - self.gone[0] if h["state"] == "lost" else 0.0
        return h


def test_a_pulled_cable_is_in_the_recording(tmp_path):
    """Reviewing a walk, the file says when a device was gone and when it came back."""
    run, msgs = simulated_inputs("indoor", 0, 30.0)
    clock = Clock()
    eng = Engine(run.site, sources=[_Unplugged("xsens", list(msgs), clock, gone=(4.0, 7.0))], clock=clock,
                 mode="canned", sessions_dir=tmp_path / "sessions")
    advance(eng, clock, 1)
    r = eng.command({"cmd": "start_recording", "labels": {"name": "pull"}})
    advance(eng, clock, 9)
    eng.command({"cmd": "stop_recording"})
    logs = [(d["name"], d["level"], d["message"]) for _, d, _ in open_session(r["path"]).messages(topics=["/events"])]
    assert logs[0] == ("device_lost", 3, "xsens lost: its port closed (unplugged?); reconnecting")
    assert len(logs) == 2 and logs[1][:2] == ("device_back", 2)
    assert re.fullmatch(r"xsens back after 3\.\d s: reconnected on canned", logs[1][2])


def test_a_stalled_device_is_told_apart_from_a_pulled_cable(tmp_path):
    """An open port that goes silent (the device or a loaded host stalled) is not a reconnect."""
    run, msgs = simulated_inputs("indoor", 0, 30.0)
    clock = Clock()
    eng = Engine(run.site, sources=[_Unplugged("xsens", list(msgs), clock, gone=(4.0, 7.0), stall=True)],
                 clock=clock, mode="canned", sessions_dir=tmp_path / "sessions")
    advance(eng, clock, 9)
    said = [e["text"] for e in eng.events if e["kind"].startswith("device_")]
    assert said[0].startswith("xsens lost: no data for") and "on an open port (device or host stalled)" in said[0]
    assert re.fullmatch(r"xsens back after 3\.\d s: data resumed on the same port \(no reconnect\)", said[1])


def test_a_pump_that_raises_does_not_stop_the_engine(canned, tmp_path, monkeypatch, capsys):
    """One bad pump (a bug) is logged once and told to the clients; the next pumps go on. The
    pump task used to die unseen: the engine kept serving snapshots, with no inputs, for good."""
    eng, clock = canned
    real, calls = eng.pump, []

    def pump(*a, **kw):
        calls.append(clock.t)
        clock.t += 0.1
        if len(calls) in (3, 4):
            raise AttributeError("'Recorder' object has no attribute 'event'")
        if len(calls) >= 40:
            eng.running = False
        return real(*a, **kw)

    monkeypatch.setattr(eng, "pump", pump)
    (tmp_path / "rt").mkdir(mode=0o700)
    server = Server(eng, tmp_path / "rt" / "engine.sock")
    import threading

    th = threading.Thread(target=server.run, daemon=True)  # returns when the engine stops running
    th.start()
    th.join(20)
    if th.is_alive():
        server.stop()
    assert not th.is_alive() and len(calls) >= 40 and eng.inputs > 0
    errors = [e for e in eng.events if e["kind"] == "error"]
    assert len(errors) == 1 and "no attribute 'event'" in errors[0]["text"]
    assert capsys.readouterr().err.count("Traceback") == 1


def test_recording_without_devices_is_refused(tmp_path):
    """`record --headless` with nothing plugged in: one line that says so and what to do, no
    empty file (the engine takes the devices that answer when it starts)."""
    env = {**os.environ, "FIELDNAV_RUNTIME_DIR": str(tmp_path / "rt")}
    try:
        res = subprocess.run([sys.executable, "-m", "fieldnav", "record", "--headless", "--duration", "2"],
                             cwd=tmp_path, env=env, capture_output=True, text=True, timeout=90)
    finally:
        sock = tmp_path / "rt" / "engine.sock"
        if engine_alive(sock):
            EngineClient(sock).request({"cmd": "shutdown"})
    assert res.returncode == 2 and "no devices answered" in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert not (tmp_path / "sessions").exists() or not list((tmp_path / "sessions").glob("*.mcap"))
    time.sleep(0.5)
    assert not engine_alive(tmp_path / "rt" / "engine.sock")  # the engine it started is gone again


def test_a_headless_recording_ends_the_engine_it_started_but_not_one_the_app_uses(tmp_path):
    """`record --headless --emulate` started the engine: once the recording is stopped the engine
    goes too (it used to walk the demo on for hours). One another client holds stays up."""
    sock = tmp_path / "rt" / "engine.sock"
    env = {**os.environ, "FIELDNAV_RUNTIME_DIR": str(tmp_path / "rt")}
    cmd = [sys.executable, "-m", "fieldnav", "record", "--headless", "--emulate", "--duration", "3",
           "-o", str(tmp_path / "a.mcap")]
    try:
        res = subprocess.run(cmd, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        time.sleep(0.5)
        assert not engine_alive(sock)
        assert (tmp_path / "a.mcap").stat().st_size > 0
        app = subprocess.Popen(cmd[:6] + ["--duration", "12", "-o", str(tmp_path / "b.mcap")], cwd=tmp_path, env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while not engine_alive(sock) and time.monotonic() < deadline:
            time.sleep(0.2)
        other = EngineClient(sock)  # as the app would be: attached while the recording runs
        assert app.wait(timeout=90) == 0
        time.sleep(0.5)
        assert engine_alive(sock)
        other.close()
    finally:
        if engine_alive(sock):
            EngineClient(sock).request({"cmd": "shutdown"})


def test_no_devices_no_recording(tmp_path):
    """The app used to record with no devices answering (a 0-s session listed as ok), where
    `record --headless` refuses."""
    from fieldnav.core.site import DEMO_SITE, load_site
    from fieldnav.engine.engine import Engine

    eng = Engine(load_site(DEMO_SITE), sources=[], sessions_dir=tmp_path)
    reply = eng.command({"cmd": "start_recording", "labels": {"name": "x"}})
    assert not reply["ok"] and "no devices answered" in reply["message"]
    assert eng.recorder is None and not list(tmp_path.glob("*.mcap"))


def test_an_implausible_calibration_walk_is_questioned_before_it_is_saved(tmp_path, monkeypatch):
    """A 60-s loop saved as 30 m gave K 0.17, saved and made active without a word."""
    from fieldnav.core.site import DEMO_SITE, load_site
    from fieldnav.engine.engine import Engine

    monkeypatch.setenv("FIELDNAV_CONFIG_DIR", str(tmp_path / "cfg"))
    eng = Engine(load_site(DEMO_SITE), sources=[], sessions_dir=tmp_path)
    eng.calibration.amplitudes = [3.0] * 40  # 40 steps of 3 m/s²: 30 m gives K 0.57, 12 m an implausible 0.23
    reply = eng.command({"cmd": "calib_stop", "distance": 12.0})
    assert reply["ok"] and "warning" in reply["message"] and "outside" in reply["message"]
    first = eng.command({"cmd": "calib_save", "profile": "ann"})
    assert not first["ok"] and "Save again" in first["message"]
    assert not (tmp_path / "cfg" / "profiles.toml").exists()
    again = eng.command({"cmd": "calib_save", "profile": "ann"})
    assert again["ok"] and (tmp_path / "cfg" / "profiles.toml").exists()


def test_a_cold_start_says_what_it_is_waiting_for(tmp_path, monkeypatch):
    """`fieldnav --demo` waits seconds for a cold engine: the terminal hears each stage."""
    from fieldnav.engine.server import spawn_engine

    monkeypatch.setenv("FIELDNAV_RUNTIME_DIR", str(tmp_path / "rt"))
    monkeypatch.chdir(tmp_path)
    lines: list[str] = []
    t0 = time.monotonic()
    sock = spawn_engine(["--demo", "--sessions", str(tmp_path / "sessions")], say=lines.append)
    took = time.monotonic() - t0
    EngineClient(sock).request({"cmd": "shutdown"})
    stages = {"loading", "emulating the devices", "starting the estimators", "opening its socket"}
    for line in lines:
        head, _, tail = line.partition(": ")
        assert head == "starting the engine on emulated devices" and tail.rsplit(" (", 1)[0] in stages, line
    assert len(lines) >= int(took / 0.5) - 2  # about twice a second

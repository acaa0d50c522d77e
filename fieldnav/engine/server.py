"""The engine on a Unix-domain socket, and the clients that talk to it.

The socket lives in the user's runtime directory (mode 0700) and is itself mode 0600; the
server also checks each peer's uid (SO_PEERCRED) and closes connections from anyone else. No
TCP port. The protocol is one JSON object per line: a client sends ``{"id": n, "cmd": ...}``
and gets ``{"id": n, "reply": {...}}``; a subscribed client also receives ``{"snapshot": ...}``
about ten times a second and ``{"event": ...}`` as events happen.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from fieldnav.core.codec import encode
from fieldnav.core.paths import runtime_dir

if TYPE_CHECKING:  # the engine (estimators, scipy) is imported by whoever makes one, not by its clients
    from fieldnav.engine.engine import Engine

SNAPSHOT_HZ = 10.0
PUMP_S = 0.01
LIVE_S = 0.1  # live Foxglove publishing period


def socket_path() -> Path:
    return runtime_dir() / "engine.sock"


def engine_alive(path: Path | None = None) -> bool:
    path = path or socket_path()
    if not path.exists():
        return False
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(1.0)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


def peer_uid(sock: socket.socket) -> int | None:
    """The connecting process's uid (Linux SO_PEERCRED), None where the OS cannot say."""
    try:
        creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    except (AttributeError, OSError):
        return None
    _pid, uid, _gid = struct.unpack("3i", creds)
    return uid


class Server:
    """Serves one engine; ``run()`` blocks until a shutdown command or ``stop()``."""

    def __init__(self, engine: Engine, path: Path | None = None) -> None:
        self.engine = engine
        self.path = path or socket_path()
        self._stop: asyncio.Event | None = None
        self._clients: set[asyncio.StreamWriter] = set()
        self.loop: asyncio.AbstractEventLoop | None = None
        self.cpu_pump_s = 0.0  # engine work, for the benchmark
        self.cpu_live_s = 0.0  # publishing to live Foxglove clients

    def run(self) -> None:
        asyncio.run(self._main())

    def stop(self) -> None:
        if self.loop is not None and self._stop is not None:
            self.loop.call_soon_threadsafe(self._stop.set)

    async def _main(self) -> None:
        self.loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        if self.path.exists():
            if engine_alive(self.path):
                raise RuntimeError(f"an engine is already running on {self.path}")
            self.path.unlink()
        old = os.umask(0o177)  # the socket is born 0600: no window where others could connect
        try:
            server = await asyncio.start_unix_server(self._client, path=str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, 0o600)
        pump = asyncio.create_task(self._pump())
        live = asyncio.create_task(self._live())
        try:
            await self._stop.wait()
        finally:
            pump.cancel()
            live.cancel()
            server.close()
            for w in list(self._clients):
                w.close()
            self.engine.close()
            with contextlib.suppress(OSError):
                self.path.unlink()

    async def _pump(self) -> None:
        """Pump the engine until it stops. A bug that raises in one pump must not stop the
        inputs for good (the task died unseen, and the engine served snapshots of nothing):
        it is logged with its traceback once, told to the clients as an event, and the next
        pump goes on."""
        failing = ""
        while self.engine.running:
            t0 = time.process_time()
            try:
                self.engine.pump()
                failing = ""
            except Exception as exc:  # noqa: BLE001 - see the docstring
                what = f"{type(exc).__name__}: {exc}"
                if what != failing:
                    traceback.print_exc(file=sys.stderr)
                    self.engine.report_error(what)
                failing = what
            self.cpu_pump_s += time.process_time() - t0
            await asyncio.sleep(PUMP_S)
        self._stop.set()

    async def _live(self) -> None:
        """Publish what the engine offered the live Foxglove server, ten times a second, between
        pumps (the SDK's own threads send it; a slow client loses its oldest messages)."""
        while self.engine.running:
            if self.engine.live is None:  # off (`engine --foxglove` or the app's key turns it on)
                await asyncio.sleep(LIVE_S)
                continue
            t0 = time.process_time()
            try:
                self.engine.live.publish()
            except Exception:  # noqa: BLE001 - a live view must never stop the engine
                traceback.print_exc(file=sys.stderr)
            self.cpu_live_s += time.process_time() - t0
            await asyncio.sleep(LIVE_S)

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        sock = writer.get_extra_info("socket")
        uid = peer_uid(sock) if sock is not None else None
        if uid is not None and uid != os.getuid():
            writer.close()  # another user: the socket's mode should already have stopped them
            return
        self._clients.add(writer)
        feeder: asyncio.Task | None = None
        try:
            while not reader.at_eof():
                line = await reader.readline()
                if not line:
                    break
                try:
                    req = json.loads(line)
                except ValueError:
                    await self._send(writer, {"reply": {"ok": False, "message": "not JSON"}})
                    continue
                if req.get("cmd") == "subscribe" and feeder is None:
                    feeder = asyncio.create_task(self._feed(writer))
                    await self._send(writer, {"id": req.get("id"), "reply": {"ok": True, "message": "subscribed"}})
                    continue
                if req.get("cmd") == "shutdown" and req.get("alone") and len(self._clients) > 1:
                    # "unless someone else uses it": `record` ends the engine it started, not the app's
                    await self._send(writer, {"id": req.get("id"), "reply": {
                        "ok": False, "message": "the engine is left running: another client is attached"}})
                    continue
                try:
                    reply = self.engine.command(req)
                except Exception as exc:  # noqa: BLE001 - a bug in one command must not drop the client
                    traceback.print_exc(file=sys.stderr)
                    reply = {"ok": False, "message": f"engine error: {type(exc).__name__}: {exc}"}
                await self._send(writer, {"id": req.get("id"), "reply": reply})
                if req.get("cmd") == "shutdown":
                    self._stop.set()
        except (ConnectionError, asyncio.IncompleteReadError, ValueError):
            pass
        except asyncio.CancelledError:
            # The engine is shutting down with this client attached. Ended as cancelled, the
            # handler made asyncio print a traceback into the engine's log at every stop.
            pass
        finally:
            if feeder is not None:
                feeder.cancel()
            self._clients.discard(writer)
            writer.close()

    async def _feed(self, writer: asyncio.StreamWriter) -> None:
        cursors: dict[str, int] = {}
        seen = self.engine.event_seq
        try:
            while True:
                for ev in [e for e in self.engine.events if e["seq"] > seen]:
                    await self._send(writer, {"event": ev})
                    seen = ev["seq"]
                snap, cursors = self.engine.snapshot(cursors)
                await self._send(writer, {"snapshot": snap})
                await asyncio.sleep(1.0 / SNAPSHOT_HZ)
        except (ConnectionError, OSError):
            return

    @staticmethod
    async def _send(writer: asyncio.StreamWriter, obj: dict) -> None:
        writer.write((json.dumps(encode(obj), separators=(",", ":"), default=str) + "\n").encode())
        await writer.drain()


# -- clients -----------------------------------------------------------------------------------
class EngineClient:
    """A client over the socket: a reader thread keeps the latest snapshot and the events, so
    the app's UI thread never waits on the engine except for an explicit command."""

    def __init__(self, path: Path | None = None, subscribe: bool = True, timeout: float = 5.0) -> None:
        self.path = path or socket_path()
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.sock.settimeout(timeout)
        self.sock.connect(str(self.path))
        self.sock.settimeout(None)
        self._file = self.sock.makefile("rb")
        self._lock = threading.Lock()
        self._replies: dict[int, dict] = {}
        self._reply_ready = threading.Condition(self._lock)
        self._events: deque[dict] = deque(maxlen=200)
        self._snapshot: dict | None = None
        self._tracks: dict[str, np.ndarray] = {}
        self._next_id = 0
        self.connected = True
        threading.Thread(target=self._read, daemon=True, name="engine-client").start()
        if subscribe:
            self.request({"cmd": "subscribe"})

    def _read(self) -> None:
        try:
            for line in self._file:
                msg = json.loads(line)
                with self._lock:
                    if "snapshot" in msg:
                        snap = msg["snapshot"]
                        _extend(self._tracks, snap.pop("tracks", {}))
                        self._snapshot = snap
                    elif "event" in msg:
                        self._events.append(msg["event"])
                    elif "reply" in msg:
                        self._replies[msg.get("id")] = msg["reply"]
                        self._reply_ready.notify_all()
        except (OSError, ValueError):
            pass
        with self._lock:
            self.connected = False
            self._reply_ready.notify_all()

    def request(self, cmd: dict, timeout: float = 10.0) -> dict:
        with self._lock:
            self._next_id += 1
            rid = self._next_id
        try:
            self.sock.sendall((json.dumps({**cmd, "id": rid}) + "\n").encode())
        except OSError as exc:
            return {"ok": False, "message": f"engine gone: {exc}"}
        end = time.monotonic() + timeout
        with self._lock:
            while rid not in self._replies:
                left = end - time.monotonic()
                if left <= 0 or not self.connected:
                    return {"ok": False, "message": "no answer from the engine"}
                self._reply_ready.wait(left)
            return self._replies.pop(rid)

    def snapshot(self) -> tuple[dict | None, dict[str, np.ndarray]]:
        """The latest snapshot and every track so far as (k, 2) arrays (never modified in place)."""
        with self._lock:
            return self._snapshot, dict(self._tracks)

    def events(self) -> list[dict]:
        with self._lock:
            out = list(self._events)
            self._events.clear()
            return out

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()


class LocalClient:
    """The same interface straight onto an in-process engine: for tests (deterministic — the
    test decides when the engine pumps, through :meth:`pump`) and for single-process tools.
    One lock around the engine: the app asks from worker threads."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine
        self.connected = True
        self._cursors: dict[str, int] = {}
        self._tracks: dict[str, np.ndarray] = {}
        self._seen = engine.event_seq
        self._lock = threading.RLock()

    def request(self, cmd: dict, timeout: float = 10.0) -> dict:
        with self._lock:
            return self.engine.command(cmd)

    def pump(self) -> None:
        with self._lock:
            self.engine.pump()

    def snapshot(self) -> tuple[dict | None, dict[str, list]]:
        with self._lock:
            snap, self._cursors = self.engine.snapshot(self._cursors)
        _extend(self._tracks, snap.pop("tracks"))
        return json.loads(json.dumps(encode(snap), default=str)), dict(self._tracks)

    def events(self) -> list[dict]:
        with self._lock:
            out = [e for e in self.engine.events if e["seq"] > self._seen]
        if out:
            self._seen = out[-1]["seq"]
        return out

    def close(self) -> None:
        self.connected = False


TRACK_KEEP = 6000


def _extend(tracks: dict[str, np.ndarray], new: dict[str, list]) -> None:
    """Append new track points; arrays, not lists of lists (tens of thousands of small lists
    made the garbage collector pause the UI)."""
    for name, pts in new.items():
        if not pts:
            tracks.setdefault(name, np.zeros((0, 2)))
            continue
        arr = np.asarray(pts, dtype=float).reshape(-1, 2)
        old = tracks.get(name)
        tracks[name] = (np.concatenate([old, arr]) if old is not None and len(old) else arr)[-TRACK_KEEP:]


class EngineStartError(RuntimeError):
    """The engine could not be started; the message says why (the last line it logged)."""


def spawn_engine(args: list[str], wait: float = 30.0, say: Callable[[str], None] | None = None) -> Path:
    """Start ``fieldnav engine --foreground ARGS`` detached (its own session, so closing the
    terminal or the SSH link does not stop it) and wait until its socket answers. An engine
    that exits first (a broken site file) ends the wait at once, with its own one-line reason.
    ``say`` hears, about twice a second, what it is waiting for and for how long (a cold start
    imports the estimators and starts their worker processes: seconds on a Pi)."""
    path = socket_path()
    log_path = runtime_dir() / "engine.log"
    start = log_path.stat().st_size if log_path.exists() else 0
    with open(log_path, "ab") as log:
        child = subprocess.Popen([sys.executable, "-m", "fieldnav", "engine", "--foreground", *args],
                                 stdin=subprocess.DEVNULL, stdout=log, stderr=log, start_new_session=True,
                                 cwd=os.getcwd())
    t0 = time.monotonic()
    told = t0
    while time.monotonic() < t0 + wait:
        if engine_alive(path):
            return path
        if child.poll() is not None:
            break
        time.sleep(0.1)
        if say is not None and time.monotonic() - told >= 0.5:
            told = time.monotonic()
            stage = _last_word(log_path, start, "loading")
            if stage.startswith("fieldnav engine"):  # its ready line, logged just before the socket answers
                stage = "opening its socket"
            say(f"starting the engine{' on emulated devices' if '--demo' in args else ''}: {stage} ({told - t0:.0f} s)")
    raise EngineStartError(f"the engine did not start: {_last_word(log_path, start)} (log: {log_path})")


def _last_word(log_path: Path, start: int, silent: str = "it said nothing") -> str:
    """The last line the engine logged since ``start`` (byte offset), without its prefix
    (``silent`` when it logged nothing yet)."""
    try:
        with open(log_path, "rb") as f:
            f.seek(start)
            text = f.read().decode("utf-8", errors="replace")
    except OSError:
        text = ""
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    if not lines:
        return silent
    last = lines[-1]
    return last.removeprefix("fieldnav: ")

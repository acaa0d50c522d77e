"""``fieldnav bench --app``: the app and the engine at full demo rates, measured from outside.

A demo engine (emulated devices on ptys: IMU 100 Hz, UWB 10 Hz, GNSS 5 Hz, all three
estimators) runs in its own process, the app in a second one on a pseudo-terminal, as over SSH.
Measured: each process's CPU share of one core (from /proc), how long the app takes to show a
new screen after a key, and how late sensor samples are stamped — the IMU's host time against
its own SampleTimeFine, from a recording made meanwhile — first without the app, then with it.
"""

from __future__ import annotations

import fcntl
import math
import os
import struct
import subprocess
import sys
import tempfile
import termios
import threading
import time
from pathlib import Path

import numpy as np

from fieldnav.engine.server import EngineClient, engine_alive
from fieldnav.io.sessions import open_session


def _cpu_s(pid: int) -> float:
    """CPU seconds of a process and of its live descendants: the engine's back-end workers
    (fieldnav.engine.parallel) are its work too."""
    stats = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                f = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue  # it ended meanwhile
            stats[int(d.name)] = (int(f[1]), int(f[11]) + int(f[12]))  # parent, utime + stime
    todo, total = [pid], 0
    while todo:
        p = todo.pop()
        total += stats.get(p, (0, 0))[1]
        todo += [c for c, (parent, _) in stats.items() if parent == p]
    return total / os.sysconf("SC_CLK_TCK")


def _stamp_delays(path: Path, since: float) -> np.ndarray:
    """Host stamp minus device time of each IMU sample from host time ``since`` on (the
    recording's own start, not its pre-roll), less the smallest: lateness in ms."""
    rows = [(d["t"], d["t_device"]) for _, d, _ in open_session(path).messages(topics=["/imu"])
            if d.get("t_device") is not None]
    arr = np.array(rows, float)
    arr = arr[arr[:, 0] >= since]
    d = arr[:, 0] - arr[:, 1]
    return (d - d.min()) * 1000.0


class _Pty:
    """The app on a pseudo-terminal; output is drained (and searched) by a thread."""

    def __init__(self, env: dict, cwd: Path, cols: int = 100, rows: int = 30) -> None:
        self.master, slave = os.openpty()
        fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))
        self.proc = subprocess.Popen([sys.executable, "-m", "fieldnav"], stdin=slave, stdout=slave, stderr=slave,
                                     env={**env, "TERM": "xterm-256color"}, cwd=cwd, start_new_session=True)
        os.close(slave)
        self.buf = bytearray()
        self.lock = threading.Lock()
        threading.Thread(target=self._drain, daemon=True).start()

    def _drain(self) -> None:
        while True:
            try:
                data = os.read(self.master, 65536)
            except OSError:
                return
            if not data:
                return
            with self.lock:
                self.buf += data
                del self.buf[:-200_000]

    def key_latency(self, key: bytes, marker: bytes, timeout: float = 2.0) -> float:
        with self.lock:
            self.buf.clear()
        t0 = time.perf_counter()
        os.write(self.master, key)
        while time.perf_counter() - t0 < timeout:
            with self.lock:
                if marker in self.buf:
                    return time.perf_counter() - t0
            time.sleep(0.001)
        return float("inf")

    def close(self) -> None:
        self.proc.kill()
        self.proc.wait(5)
        os.close(self.master)


def bench_app(seconds: float = 30.0) -> dict:
    """The demo engine recording: alone, with the app switching screens once a second, and
    serving live Foxglove (:func:`_with_live_client`), each phase ``seconds`` long."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = {**os.environ, "FIELDNAV_RUNTIME_DIR": str(tmp / "rt")}
        eng = subprocess.Popen([sys.executable, "-m", "fieldnav", "engine", "--foreground", "--demo"], cwd=tmp,
                               env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        sock = tmp / "rt" / "engine.sock"
        try:
            end = time.monotonic() + 60
            while not engine_alive(sock):
                if time.monotonic() > end or eng.poll() is not None:
                    raise RuntimeError("the demo engine did not start")
                time.sleep(0.1)
            client = EngineClient(sock, subscribe=False)
            time.sleep(3.0)
            out: dict = {"seconds": seconds}
            alone = _engine_alone(client, eng.pid, seconds, tmp, out)
            with_app, lat = _engine_with_app(client, eng.pid, seconds, tmp, env, out)
            out.update(_with_live_client(client, eng.pid, seconds))
            lat_ms = np.array(lat) * 1000
            out.update(key_ms_median=float(np.median(lat_ms)), key_ms_max=float(lat_ms.max()), keys=len(lat),
                       key_ms_all=[round(float(v)) for v in lat_ms],
                       stamp_ms_alone_p99=float(np.percentile(alone, 99)), stamp_ms_alone_max=float(alone.max()),
                       stamp_ms_app_p99=float(np.percentile(with_app, 99)), stamp_ms_app_max=float(with_app.max()),
                       imu_samples=int(len(with_app)))
            client.request({"cmd": "shutdown"})
            client.close()
            eng.wait(15)
            return out
        finally:
            if eng.poll() is None:
                eng.kill()


def _engine_alone(client: EngineClient, pid: int, seconds: float, tmp: Path, out: dict) -> np.ndarray:
    """1. The engine recording alone: its CPU into ``out``; the IMU stamps' lateness returned."""
    rec = client.request({"cmd": "start_recording", "labels": {"name": "bench-alone"}})
    c0, w0 = _cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    out["engine_alone_core_pct"] = 100 * (_cpu_s(pid) - c0) / (time.monotonic() - w0)
    client.request({"cmd": "stop_recording"})
    return _stamp_delays(tmp / rec["path"], rec["started"])


def _engine_with_app(client: EngineClient, pid: int, seconds: float, tmp: Path, env: dict,
                     out: dict) -> tuple[np.ndarray, list[float]]:
    """2. With the app attached, switching screens once a second: both CPUs into ``out``; the
    IMU stamps' lateness and each key's latency returned."""
    app = _Pty(env, tmp)
    try:
        time.sleep(4.0)  # start-up
        rec = client.request({"cmd": "start_recording", "labels": {"name": "bench-app"}})
        e0, a0, w0 = _cpu_s(pid), _cpu_s(app.proc.pid), time.monotonic()
        lat: list[float] = []
        keys = [(b"d", b"u-blox rate"), (b"l", b"ESKF")]
        while time.monotonic() - w0 < seconds:
            key, marker = keys[len(lat) % 2]
            lat.append(app.key_latency(key, marker))
            time.sleep(max(0.0, 1.0 - lat[-1]))
        wall = time.monotonic() - w0
        out["engine_core_pct"] = 100 * (_cpu_s(pid) - e0) / wall
        out["app_core_pct"] = 100 * (_cpu_s(app.proc.pid) - a0) / wall
        client.request({"cmd": "stop_recording"})
        return _stamp_delays(tmp / rec["path"], rec["started"]), lat
    finally:
        app.close()


LIVE_PAIRS = 3  # live phases, each between two phases without a client


def _with_live_client(client: EngineClient, pid: int, seconds: float, pairs: int = LIVE_PAIRS) -> dict:
    """3. The engine recording while serving live Foxglove to a WebSocket client (in this
    process) subscribed to every channel, in ``pairs`` phases, each between two phases of the
    engine alone: its cost drifts over a session (the demo walk goes on, as large as the effect
    measured), so each live phase is compared with the mean of the phases on either side of it."""
    try:
        import websockets.sync.client  # noqa: F401
    except ImportError:
        return {"live_note": "websockets is not installed (pip install websockets): phase 3 skipped"}
    client.request({"cmd": "start_recording", "labels": {"name": "bench-live"}})
    alone, live, rates, chans = [_engine_pct(pid, seconds)], [], [], 0
    for _ in range(pairs):
        pct, rate, chans = _live_phase(client, pid, seconds)
        live.append(pct)
        rates.append(rate)
        alone.append(_engine_pct(pid, seconds))
    client.request({"cmd": "stop_recording"})
    extra = [x - 0.5 * (a + b) for x, a, b in zip(live, alone, alone[1:])]
    return {"engine_live_core_pct": live, "engine_between_core_pct": alone, "live_extra_core_pct": extra,
            "live_messages_per_s": float(np.mean(rates)), "live_channels": chans}


def _engine_pct(pid: int, seconds: float) -> float:
    """The engine's CPU over ``seconds``, % of one core."""
    time.sleep(1.0)  # the previous phase's server stopping
    c0, w0 = _cpu_s(pid), time.monotonic()
    time.sleep(seconds)
    return 100 * (_cpu_s(pid) - c0) / (time.monotonic() - w0)


def _live_phase(client: EngineClient, pid: int, seconds: float) -> tuple[float, float, int]:
    """One phase serving a subscribed client: the engine's CPU (% of a core), the messages per
    second the client received, the channels it subscribed to."""
    import json
    import socket

    from websockets.sync.client import connect

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    client.request({"cmd": "foxglove", "on": True, "port": port})
    stop, got = threading.Event(), {"messages": 0, "channels": 0}

    def read() -> None:
        with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
            while not stop.is_set():
                try:
                    msg = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
                    chans = json.loads(msg)["channels"]
                    first = got["channels"] + 1
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": first + i, "channelId": ch["id"]} for i, ch in enumerate(chans)]}))
                    got["channels"] += len(chans)
                elif isinstance(msg, bytes):
                    got["messages"] += 1

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    time.sleep(2.0)  # connected and subscribed
    c0, w0, m0 = _cpu_s(pid), time.monotonic(), got["messages"]
    time.sleep(seconds)
    wall = time.monotonic() - w0
    pct, rate = 100 * (_cpu_s(pid) - c0) / wall, (got["messages"] - m0) / wall
    stop.set()
    reader.join(5)
    client.request({"cmd": "foxglove", "on": False})
    return pct, rate, got["channels"]


def format_app(r: dict) -> str:
    return "\n".join([
        f"App and engine on the demo at full rates ({r['seconds']:.0f} s each phase, this machine)",
        f"  engine alone      {r['engine_alone_core_pct']:5.1f} % of one core",
        f"  engine with app   {r['engine_core_pct']:5.1f} % of one core   (target ≤ 60 %)",
        f"  app               {r['app_core_pct']:5.1f} % of one core   (target ≤ 40 %)",
        f"  key → new screen  median {r['key_ms_median']:.0f} ms, max {r['key_ms_max']:.0f} ms over {r['keys']} keys "
        "(target ≤ 100 ms)",
        f"  IMU stamp lateness: alone p99 {r['stamp_ms_alone_p99']:.1f} ms, max {r['stamp_ms_alone_max']:.1f} ms; "
        f"with the app p99 {r['stamp_ms_app_p99']:.1f} ms, max {r['stamp_ms_app_max']:.1f} ms "
        f"({r['imu_samples']} samples; target: the app adds ≤ 20 ms)",
        _format_live(r)
        if "engine_live_core_pct" in r else "  " + r.get("live_note", ""),
    ])


def _format_live(r: dict) -> str:
    extra = np.array(r["live_extra_core_pct"])
    return (f"  engine serving live Foxglove to a client on {r['live_channels']} channels "
            f"({r['live_messages_per_s']:.0f} messages/s), {len(extra)} phases: "
            + ", ".join(f"{v:.1f}" for v in r["engine_live_core_pct"]) + " % of one core; alone between them "
            + ", ".join(f"{v:.1f}" for v in r["engine_between_core_pct"])
            + f" %: each against its neighbours {', '.join(f'{v:+.1f}' for v in extra)}, mean {extra.mean():+.1f} "
            f"± {extra.std(ddof=1) / math.sqrt(len(extra)) if len(extra) > 1 else math.nan:.1f} (target within 3 %)")


CLI_COMMANDS = (["--help"], ["sessions"], ["engine", "--status"])


def cli_latency(repeats: int = 5) -> dict:
    """Wall time from starting ``fieldnav`` to its exit for the commands an operator types most
    (median and worst of ``repeats`` runs, each a fresh interpreter, as from the shell). A Pi 5 is
    several times slower than a desktop: what is instant here must stay well under a second."""
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "FIELDNAV_RUNTIME_DIR": tmp}  # no engine here: --status answers at once
        for cmd in CLI_COMMANDS:
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                subprocess.run([sys.executable, "-m", "fieldnav", *cmd], cwd=tmp, env=env, capture_output=True)
                times.append(time.perf_counter() - t0)
            out[" ".join(cmd)] = {"median_s": float(np.median(times)), "max_s": float(max(times))}
    return out


def format_cli(res: dict) -> str:
    lines = [f"{'command':<24}{'median s':>10}{'max s':>8}"]
    lines += [f"fieldnav {cmd:<15}{r['median_s']:10.2f}{r['max_s']:8.2f}" for cmd, r in res.items()]
    return "\n".join(lines)

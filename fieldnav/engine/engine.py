"""The engine: one headless owner of the devices, the pipeline, the estimators and the recorder.

Like gpsd and cgps (DESIGN.md §2), the app is only a client: closing it, or losing the SSH link,
never stops a recording. The engine's state lives here; :mod:`fieldnav.engine.server` puts it on
a Unix socket. Everything runs on one thread (the server's event loop calls :meth:`Engine.pump`
and :meth:`Engine.command`), so the pipeline and the recorder are never touched concurrently
(the costliest back-ends may run in worker processes of their own: :mod:`fieldnav.engine.parallel`),
while the device reader threads stamp host time on their own — a slow client cannot distort a
sample's time.

Sources are injected (the CLI wires drivers in): anything with ``kind``, ``drain()`` and
``health()``; :class:`CannedSource` replays a message list on a given clock for tests.
"""

from __future__ import annotations

import bisect
import math
import shutil
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

import numpy as np

from fieldnav.core.messages import (
    Decision,
    Estimate,
    Gating,
    GnssFix,
    GroundTruth,
    RawBytes,
    Step,
    UwbPosition,
    UwbRanges,
)
from fieldnav.core.site import Site, SiteError, load_site
from fieldnav.engine.flows import CalibrationFlow, SurveyFlow, import_anchor_file
from fieldnav.engine.health import back_text, lost_text
from fieldnav.engine.settings import ONLINE, PipelineSettings, SettingsError, start_point
from fieldnav.io.recorder import Labels, Recorder, RecorderError
from fieldnav.sensing.uwb import Trilateration

TRACK_MAX = 6000  # points kept per track (about 20 min at 5 Hz)
TRACK_DT = 0.2  # s between kept track points
PREROLL_S = 30.0  # inputs kept so a recording can start with warm estimators


class Source(Protocol):
    kind: str

    def drain(self) -> list: ...

    def health(self) -> dict: ...


class DeviceManager(Protocol):
    """What the engine asks of the device side (the CLI provides one built on the drivers)."""

    def sources(self) -> list[Source]: ...

    def scan(self) -> list[dict]: ...

    def assign(self, port: str, kind: str) -> str: ...

    def configure(self, kind: str, settings: dict) -> str: ...

    def close(self) -> None: ...


class CannedSource:
    """A fixed list of messages released as ``clock()`` passes their time stamps (tests, demos)."""

    def __init__(self, kind: str, messages: list, clock: Callable[[], float]) -> None:
        self.kind = kind
        self._msgs = deque(messages)
        self._clock = clock
        self._n = 0

    def drain(self) -> list:
        now, out = self._clock(), []
        while self._msgs and self._msgs[0].t <= now:
            out.append(self._msgs.popleft())
        self._n += len(out)
        return out

    def health(self) -> dict:
        return {"kind": self.kind, "port": "canned", "state": "ok" if self._msgs else "lost", "rate_hz": 0.0,
                "last_age": 0.0, "messages": self._n, "checksum_errors": 0, "parse_errors": 0, "reconnects": 0,
                "gaps": [], "setup": ["canned data"], "status": {}}


@dataclass
class Track:
    points: list[tuple[float, float, float]] = field(default_factory=list)  # t, e, n
    base: int = 0  # index of points[0] in the whole history (points drop off the front)

    def add(self, t: float, e: float, n: float, min_dt: float = TRACK_DT) -> None:
        if self.points and t - self.points[-1][0] < min_dt:
            return
        self.points.append((t, e, n))
        if len(self.points) > TRACK_MAX:
            drop = len(self.points) - TRACK_MAX
            del self.points[:drop]
            self.base += drop

    def since(self, index: int) -> tuple[int, list]:
        start = max(index - self.base, 0)
        return self.base + len(self.points), [[round(e, 3), round(n, 3)] for _, e, n in self.points[start:]]


# Engine events a recording keeps (on /events, beside the operator's markers), with their
# foxglove.Log level (2 info, 3 warning, 4 error).
RECORDED_EVENTS = {"device_lost": 3, "device_back": 2, "fix_lost": 3, "error": 4}


class Engine:
    """Devices in, estimates out, optionally into a recording; commands from clients."""

    def __init__(self, site: Site, settings: PipelineSettings | None = None, sources: list[Source] | None = None,
                 devices: DeviceManager | None = None, sessions_dir: Path = Path("sessions"),
                 clock: Callable[[], float] = time.monotonic, mode: str = "devices", parallel: bool = False) -> None:
        self.site = site
        self.parallel = parallel  # the costliest back-ends in worker processes (fieldnav.engine.parallel)
        self.pipe = None
        self.settings = settings or PipelineSettings()
        self.devices = devices
        self.sources: list[Source] = list(sources or (devices.sources() if devices else []))
        self.raw = devices.raw_source() if devices is not None and hasattr(devices, "raw_source") else None
        self.sessions_dir = Path(sessions_dir)
        self.clock = clock
        self.mode = mode
        self.events: deque[dict] = deque(maxlen=500)
        self.event_seq = 0
        self.recorder: Recorder | None = None
        self.live = None  # a fieldnav.engine.live.LiveServer when `engine --foxglove` serves Foxglove
        self.rec_info: dict = {}
        self.running = True
        self._device_states: dict[str, str] = {}
        self._lost_at: dict[str, tuple[float, int]] = {}  # when each lost device went, and its reconnects then
        self.history: deque = deque()  # the last PREROLL_S of inputs
        self.profile: str | None = None  # operator profile in use
        self.calibration = CalibrationFlow(clock, self._fix_near)
        self.survey = SurveyFlow()
        self.backlog: deque = deque()  # inputs waiting behind a pre-roll, taken a slice per pump
        self._reject_times: dict[str, float] = {}
        self._rebuild()
        self.commands = self._commands()

    # -- state ------------------------------------------------------------------------------
    def _rebuild(self) -> None:
        self.pipe = self.settings.build(self.site, parallel=self.parallel, replacing=self.pipe)
        self.tri = Trilateration([a.id for a in self.site.anchors], self.site.anchor_array(), self.settings.shared.uwb)
        self.latest: dict[str, dict] = {}
        self.waiting: dict[str, str] = {}  # a back-end not started yet: what it last said it waits for
        self.tracks: dict[str, Track] = {name: Track() for name in (*self.settings.estimators, "gnss", "uwb", "truth")}
        self.gating: deque[dict] = deque(maxlen=12)
        self.nis: dict[str, deque] = {name: deque(maxlen=60) for name in self.settings.estimators}
        self.steps = 0
        self.distance = 0.0
        self.inputs = 0
        self._truth: deque[tuple[float, float, float]] = deque(maxlen=400)
        self.last_gnss_t = -math.inf
        self.last_ranges: dict[str, float] = {}

    def _event(self, kind: str, text: str, **extra) -> None:
        self.event_seq += 1
        t = self.clock()
        self.events.append({"seq": self.event_seq, "t": t, "kind": kind, "text": text, **extra})
        if kind in RECORDED_EVENTS and self.recorder is not None:
            # In the file too: reviewing a walk, "the IMU was gone from 12 s to 20 s" explains
            # a drift that the inputs alone only show as a gap.
            self.recorder.event(t, text, kind, RECORDED_EVENTS[kind])
        if kind in RECORDED_EVENTS and self.live is not None:
            self.live.event(t, text, kind, RECORDED_EVENTS[kind])

    def report_error(self, what: str) -> None:
        """A pump that raised (the server logs the traceback): the operator hears of it."""
        self._event("error", f"engine error: {what}")

    # -- the loop -----------------------------------------------------------------------------
    def pump(self, slice_n: int = 400) -> int:
        """Take everything the sources have, in host-time order, through recorder and pipeline.

        A pre-roll (30 s of inputs replayed when a recording starts) goes through a slice per
        call, so no single call holds the interpreter long enough to delay the device threads."""
        batch = []
        for src in self.sources:
            batch += src.drain()
        if self.raw is not None:
            batch += self.raw.drain()
        batch.sort(key=lambda m: m.t)
        if self.backlog:
            self.backlog.extend(batch)
            batch = [self.backlog.popleft() for _ in range(min(slice_n, len(self.backlog)))]
        for msg in batch:
            self._input(msg)
        self._outputs(self.pipe.poll())  # the workers' outputs that came back meanwhile
        self._watch_devices()
        return len(batch)

    def _input(self, msg) -> None:
        rec = self.recorder
        if rec is not None:
            rec.write(msg)
        if self.live is not None and not isinstance(msg, RawBytes):
            self.live.offer(msg)
        elif not isinstance(msg, RawBytes):
            self.history.append(msg)
            while self.history and self.history[0].t < msg.t - PREROLL_S:
                self.history.popleft()
        self.inputs += 1
        if isinstance(msg, RawBytes):
            return
        if isinstance(msg, GroundTruth):
            self._truth.append((msg.t, msg.e, msg.n))
            self.tracks["truth"].add(msg.t, msg.e, msg.n)
            return
        if isinstance(msg, GnssFix) and msg.fix_type >= 2:
            e, n, _ = self.site.frame.to_enu(msg.lat, msg.lon, msg.height)
            self.tracks["gnss"].add(msg.t, float(e), float(n), 0.0)
            self.last_gnss_t = msg.t
        elif isinstance(msg, UwbRanges):
            self.last_ranges = {r.anchor_id: r.range for r in msg.ranges}
            self.survey.ranges(msg)
            fix = self.tri.solve(msg)
            if fix is not None:
                self.tracks["uwb"].add(msg.t, fix.e, fix.n, 0.0)
        elif isinstance(msg, UwbPosition):
            self.tracks["uwb"].add(msg.t, msg.e, msg.n, 0.0)
        self._outputs(self.pipe.push(msg))

    def _outputs(self, outs: list) -> None:
        rec = self.recorder
        for out in outs:
            if rec is not None:
                rec.write(out)
            if self.live is not None:
                self.live.offer(out)
            self._output(out)
        if rec is not None and not rec.active and rec.stop_reason:
            self._stop_recording(rec.stop_reason)

    def _output(self, out) -> None:
        if isinstance(out, Estimate):
            err = self._error(out)
            self.latest[out.estimator] = {"t": out.t, "e": out.e, "n": out.n, "cov": list(out.cov),
                                          "psi": out.psi if math.isfinite(out.psi) else None, "status": out.status,
                                          "error": err}
            self.tracks[out.estimator].add(out.t, out.e, out.n)
        elif isinstance(out, Step):
            self.steps += 1
            self.distance += out.length
            self.calibration.step(out.amplitude)
        elif isinstance(out, Gating):
            g = {"t": out.t, "estimator": out.estimator, "source": out.source, "decision": out.decision.value,
                 "reason": out.reason, "nis": out.nis if math.isfinite(out.nis) else None}
            self.gating.append(g)
            if out.estimator not in self.latest and out.decision is Decision.REJECTED and out.reason:
                self.waiting[out.estimator] = out.reason
            if math.isfinite(out.nis) and out.estimator in self.nis:
                self.nis[out.estimator].append(round(out.nis, 3))
            if out.decision is Decision.REJECTED and out.t - self._reject_times.get(out.estimator, -math.inf) > 1.0:
                self._reject_times[out.estimator] = out.t
                self._event("rejected", f"{out.estimator} rejected {out.source}: {out.reason}", estimator=out.estimator)

    def _error(self, est: Estimate) -> float | None:
        """Live error against the reference (simulator truth), interpolated at the estimate's time."""
        tr = self._truth
        if len(tr) < 2 or not tr[0][0] <= est.t <= tr[-1][0] + 0.05:  # truth arrives at 100 Hz
            return None
        i = bisect.bisect_left([p[0] for p in tr], est.t)
        (t0, e0, n0), (t1, e1, n1) = tr[max(i - 1, 0)], tr[min(i, len(tr) - 1)]
        w = (est.t - t0) / (t1 - t0) if t1 > t0 else 0.0
        return round(math.hypot(est.e - e0 - w * (e1 - e0), est.n - n0 - w * (n1 - n0)), 3)

    def _watch_devices(self) -> None:
        for src in self.sources:
            h = src.health()
            state = h.get("state", "?")
            before = self._device_states.get(src.kind)
            if state == "lost" and h.get("last_age") is None and src.kind not in self._lost_at:
                continue  # never talked yet (a cold start): waiting for it, not lost
            if before is not None and before != state:
                if state == "lost":
                    self._lost_at[src.kind] = (self.clock(), h.get("reconnects", 0))
                    self._event("device_lost", lost_text(src.kind, h), device=src.kind)
                elif before == "lost":
                    since, reconnects = self._lost_at.pop(src.kind, (self.clock(), 0))
                    self._event("device_back", back_text(src.kind, h, self.clock() - since, reconnects), device=src.kind)
            self._device_states[src.kind] = state
        gnss = [s for s in self.sources if s.kind == "ublox"]
        if gnss and math.isfinite(self.last_gnss_t) and self.clock() - self.last_gnss_t > 3.0:
            self._event("fix_lost", "GNSS: no fix for 3 s")
            self.last_gnss_t = math.inf  # once per outage; the next fix re-arms it

    # -- snapshot -----------------------------------------------------------------------------
    def snapshot(self, cursors: dict[str, int] | None = None) -> tuple[dict, dict[str, int]]:
        """The state a client shows; tracks as the points after ``cursors`` (a client's own)."""
        cursors = dict(cursors or {})
        tracks = {}
        for name, tr in self.tracks.items():
            cursors[name], tracks[name] = tr.since(cursors.get(name, 0))
        snap = {
            "t": self.clock(), "mode": self.mode, "inputs": self.inputs,
            "site": {"name": self.site.name, "path": str(self.site.path or ""), "allowed": self.site.allowed_id},
            "estimators": {"selected": list(self.settings.estimators), "primary": self.settings.primary,
                           "state": self.latest, "waiting": {k: v for k, v in self.waiting.items() if k not in self.latest}},
            "tracks": tracks, "gating": list(self.gating), "nis": {k: list(v) for k, v in self.nis.items()},
            "steps": self.steps, "distance": round(self.distance, 2),
            "devices": [src.health() for src in self.sources],
            "recording": self.recording_status(), "events_seq": self.event_seq,
            "sessions_dir": str(self.sessions_dir.resolve()),
            "k": {"k": self.settings.pdr.k, "unit": self.settings.pdr.k_unit, "profile": self.profile},
            "calibration": self.calibration.status(),
            "survey": self.survey.status(),
            "uwb_ranges": self.last_ranges,
        }
        return snap, cursors

    def recording_status(self) -> dict:
        rec = self.recorder
        info = dict(self.rec_info)
        free = shutil.disk_usage(self.sessions_dir if self.sessions_dir.exists() else Path(".")).free
        info["free_mib"] = round(free / 2**20)
        if rec is not None:
            info.update(active=True, duration=round(self.clock() - info["started"], 1),
                        size_mib=round(rec.size() / 2**20, 2))
        else:
            info["active"] = False
        return info

    # -- commands -----------------------------------------------------------------------------
    def _commands(self) -> dict[str, Callable[[dict], dict]]:
        """Every command a client may send, by name (the engine server's protocol)."""
        cal, sur = self.calibration, self.survey
        return {
            "status": self._cmd_status, "foxglove": self._cmd_foxglove, "shutdown": self._cmd_shutdown,
            "select_estimators": self._cmd_select_estimators, "set_primary": self._cmd_set_primary,
            "load_site": self._cmd_load_site, "set_k": self._cmd_set_k, "use_profile": self._cmd_use_profile,
            "start_recording": self._cmd_start_recording, "stop_recording": self._cmd_stop_recording,
            "marker": self._cmd_marker, "scan": self._cmd_scan, "assign": self._cmd_assign,
            "configure": self._cmd_configure,
            "calib_start": cal.start, "calib_stop": lambda c: cal.stop(c, self.settings.pdr.k_unit),
            "calib_discard": cal.discard, "calib_save": self._cmd_calib_save,
            "survey_start": self._cmd_survey_start, "survey_stop": sur.stop,
            "survey_solve": lambda c: sur.solve(c, self.site), "survey_save": self._cmd_survey_save,
            "survey_clear": sur.clear, "anchors_import": self._cmd_anchors_import,
        }

    def command(self, cmd: dict) -> dict:
        """One client command → a reply ``{"ok": bool, "message": str, ...}``; never raises."""
        name = cmd.get("cmd")
        handler = self.commands.get(name) if isinstance(name, str) else None
        if handler is None:
            return {"ok": False, "message": f"unknown command {name!r}"}
        try:
            return handler(cmd)
        except (SettingsError, RecorderError, SiteError, ValueError, KeyError, TypeError, OSError) as exc:
            # CalibrationError and SurveyError are ValueErrors: bad input changes nothing
            return {"ok": False, "message": str(exc) or type(exc).__name__}

    def _cmd_status(self, cmd: dict) -> dict:
        return {"ok": True, "message": "running", "mode": self.mode, "recording": self.recording_status()}

    def _cmd_foxglove(self, cmd: dict) -> dict:
        """Live Foxglove on or off (``on``: true, false, or absent to toggle), on 127.0.0.1."""
        on = cmd.get("on", self.live is None)
        if not on:
            if self.live is not None:
                self.live.close()
                self.live = None
            return {"ok": True, "message": "live Foxglove off", "foxglove": None}
        if self.live is None:
            from fieldnav.engine.live import LiveError, LiveServer

            try:
                self.live = LiveServer(self.site, int(cmd.get("port", 8765)))
            except LiveError as exc:
                return {"ok": False, "message": str(exc)}
        port = self.live.port
        return {"ok": True, "foxglove": port, "message": f"live Foxglove on ws://127.0.0.1:{port} "
                f"(over SSH: ssh -L {port}:localhost:{port} THIS-HOST, then open ws://localhost:{port})"}

    def _cmd_select_estimators(self, cmd: dict) -> dict:
        names = [n for n in cmd["estimators"] if n]
        if self.recorder is not None:
            return {"ok": False, "message": "stop the recording before changing estimators (a session keeps one set)"}
        bad = [n for n in names if n not in ONLINE]
        if bad or not names:
            return {"ok": False, "message": f"choose from {', '.join(ONLINE)}"}
        primary = cmd.get("primary") or (self.settings.primary if self.settings.primary in names else names[0])
        self.settings = self.settings.with_overrides([f"estimators={','.join(names)}"])
        self.settings.primary = primary if primary in names else names[0]
        self._rebuild()
        return {"ok": True, "message": f"estimators {', '.join(names)}; primary {self.settings.primary}"}

    def _cmd_set_primary(self, cmd: dict) -> dict:
        if cmd["estimator"] not in self.settings.estimators:
            return {"ok": False, "message": f"{cmd['estimator']} is not running"}
        self.settings.primary = cmd["estimator"]
        return {"ok": True, "message": f"primary {self.settings.primary}"}

    def _cmd_load_site(self, cmd: dict) -> dict:
        if self.recorder is not None:
            return {"ok": False, "message": "stop the recording before changing the site"}
        self.site = load_site(cmd["path"])
        self._rebuild()
        return {"ok": True, "message": f"site {self.site.name}: {len(self.site.buildings)} buildings, "
                                       f"{len(self.site.anchors)} anchors"}

    def _cmd_set_k(self, cmd: dict) -> dict:
        if self.recorder is not None:
            return {"ok": False, "message": "stop the recording before changing K"}
        self.settings = self.settings.with_overrides([f"pdr.k={float(cmd['k'])}", f"pdr.k_unit={cmd.get('unit', 'm/s2')}"])
        self._rebuild()
        return {"ok": True, "message": f"K = {self.settings.pdr.k:g} ({self.settings.pdr.k_unit})"}

    def _cmd_use_profile(self, cmd: dict) -> dict:
        """Take an operator profile's K, unit and misalignment (and make it the active one)."""
        from fieldnav.sensing.calibration import load_profiles, save_profiles

        if self.recorder is not None:
            return {"ok": False, "message": "stop the recording before changing the operator"}
        profiles, _ = load_profiles()
        prof = profiles.get(cmd.get("name"))
        if prof is None:
            return {"ok": False, "message": f"no profile {cmd.get('name')!r} (have: {', '.join(profiles) or 'none'})"}
        save_profiles(profiles, prof.name)
        self.settings = self.settings.with_overrides([
            f"pdr.k={prof.k}", f"pdr.k_unit={prof.k_unit}", f"pdr.heading_offset={math.radians(prof.misalignment_deg)}"])
        self.profile = prof.name
        self._rebuild()
        return {"ok": True, "message": f"operator {prof.name}: K = {prof.k:.4f} ({prof.k_unit})"}

    def _cmd_start_recording(self, cmd: dict) -> dict:
        if self.recorder is not None:
            return {"ok": False, "message": f"already recording {self.rec_info['path']}"}
        if not self.sources:
            # As `record --headless` says: a recording now would be an empty file however long
            # the walk (the engine takes the devices that answer when it starts).
            return {"ok": False, "message": "no devices answered when the engine started: plug them in and "
                                            "restart fieldnav (`fieldnav devices` lists what answers), or run --demo"}
        if cmd.get("start"):
            try:  # the walker stands there now: the back-ends start there once the pre-roll is in
                self.settings.start = replace(start_point(self.site, str(cmd["start"]), float(cmd.get("start_sd", 0.5))),
                                              t=self.clock())
            except (SettingsError, ValueError) as exc:
                return {"ok": False, "message": str(exc)}
        lab = cmd.get("labels", {})
        devices = {s.kind: {k: s.health().get(k) for k in ("port", "setup", "settings")} for s in self.sources}
        labels = Labels(lab.get("name", "session"), lab.get("scenario", "other"), lab.get("operator", ""),
                        lab.get("notes", ""), self.settings.pdr.k, self.settings.pdr.k_unit, devices)
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in labels.name)
        path = Path(cmd["path"]) if cmd.get("path") else self.sessions_dir / f"{time.strftime('%Y%m%d-%H%M%S')}-{safe}.mcap"
        # A session holds every input its estimators saw, so a replay reproduces it: fresh
        # estimators are warmed up on the last PREROLL_S of inputs, which open the recording.
        preroll = list(self.history)
        start = preroll[0].t if preroll else self.clock()
        try:
            self.recorder = Recorder(path, self.site, self.settings, labels, start_t=start,
                                     overwrite=bool(cmd.get("force")), **cmd.get("options", {}))
        except RecorderError as exc:
            self.settings.start = None
            return {"ok": False, "message": str(exc)}
        self.history.clear()
        self._rebuild()
        self.settings.start = None  # in this pipeline and the recording's settings; not in the next
        self.rec_info = {"path": str(path), "name": labels.name, "scenario": labels.scenario, "operator": labels.operator,
                         "notes": labels.notes, "start": labels.start, "started": self.clock(),
                         "stop_reason": None, "preroll_s": round(self.clock() - start, 1), "raw": bool(cmd.get("raw"))}
        if cmd.get("raw") and self.devices is not None and hasattr(self.devices, "keep_raw"):
            self.devices.keep_raw(True)
        self.backlog.extend(preroll)  # replayed a slice per pump, ahead of anything newer
        self._event("recording_started", f"recording {path.name}")
        return {"ok": True, "message": f"recording {path}", "path": str(path), "started": self.clock()}

    def _cmd_stop_recording(self, cmd: dict) -> dict:
        if self.recorder is None:
            return {"ok": False, "message": "not recording"}
        path = self.rec_info["path"]
        self._stop_recording(None)
        return {"ok": True, "message": f"stopped; {path} is complete", "path": path}

    def _stop_recording(self, reason: str | None) -> None:
        if self.devices is not None and hasattr(self.devices, "keep_raw"):
            self.devices.keep_raw(False)
        while self.backlog:  # a recording holds its whole pre-roll
            self._input(self.backlog.popleft())
        rec, self.recorder = self.recorder, None
        if rec is None:
            return
        for out in self.pipe.flush():
            rec.write(out)
        rec.close()
        self.rec_info.update(active=False, stop_reason=reason or rec.stop_reason, last_path=self.rec_info.get("path"))
        self._event("recording_stopped", f"recording stopped{': ' + reason if reason else ''}", path=self.rec_info["path"])

    def _cmd_marker(self, cmd: dict) -> dict:
        if self.recorder is None:
            return {"ok": False, "message": "not recording"}
        text = str(cmd.get("text") or "marker")
        self.recorder.marker(self.clock(), text)
        self._event("marker", text)
        return {"ok": True, "message": f"marker: {text}"}

    def _cmd_scan(self, cmd: dict) -> dict:
        if self.devices is None:
            return {"ok": False, "message": "no device manager (canned data)"}
        return {"ok": True, "message": "scanned", "ports": self.devices.scan()}

    def _cmd_assign(self, cmd: dict) -> dict:
        if self.devices is None:
            return {"ok": False, "message": "no device manager (canned data)"}
        msg = self.devices.assign(cmd["port"], cmd["kind"])
        self.sources = self.devices.sources()
        return {"ok": True, "message": msg}

    def _cmd_configure(self, cmd: dict) -> dict:
        if self.devices is None:
            return {"ok": False, "message": "no device manager (canned data)"}
        return {"ok": True, "message": self.devices.configure(cmd["kind"], cmd.get("settings", {}))}

    # -- calibration walks and the anchor survey (fieldnav.engine.flows) ------------------------
    def _fix_near(self, source: str, t: float, window: float = 3.0) -> tuple[float, float] | None:
        """Mean GNSS or UWB position over the ``window`` s before ``t`` (the walker stands still)."""
        pts = [(e, n) for ts, e, n in self.tracks[source].points if t - window <= ts <= t]
        return tuple(np.mean(pts, axis=0)) if len(pts) >= 3 else None

    def _cmd_calib_save(self, cmd: dict) -> dict:
        reply, name = self.calibration.save(cmd)
        if name is not None and self.recorder is None:
            self._cmd_use_profile({"name": name})
            reply["message"] += "; now in use"
        return reply

    def _cmd_survey_start(self, cmd: dict) -> dict:
        reply = self.survey.start(cmd)
        if reply["ok"] and self.recorder is not None:
            self.recorder.marker(self.clock(), f"survey {self.survey.point}")
        return reply

    def _cmd_survey_save(self, cmd: dict) -> dict:
        return self._changing_site(lambda: self.survey.save(self.site))

    def _cmd_anchors_import(self, cmd: dict) -> dict:
        return self._changing_site(lambda: import_anchor_file(self.site, cmd))

    def _changing_site(self, change: Callable[[], tuple[dict, Site]]) -> dict:
        """A change to the site's anchors: refused while recording (a session keeps one site),
        else the pipeline is rebuilt on the changed site."""
        if self.recorder is not None:
            return {"ok": False, "message": "stop the recording before changing the site"}
        reply, site = change()
        if site is not self.site:
            self.site = site
            self._rebuild()
        return reply

    def _cmd_shutdown(self, cmd: dict) -> dict:
        self.close()
        return {"ok": True, "message": "engine shutting down"}

    def close(self) -> None:
        if self.recorder is not None:
            self._stop_recording("engine shut down")
        self.running = False
        self.pipe.close()
        if self.live is not None:
            self.live.close()
            self.live = None
        if self.devices is not None:
            self.devices.close()

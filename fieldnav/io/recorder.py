"""The session recorder: one MCAP file per session, crash-safe, readable by Foxglove.

What a session holds: the decoded sensor messages exactly as the pipeline received them (and,
optionally, the raw device bytes), PDR steps, every estimator's estimates, every gating
decision, ground truth when the simulator provides it, per-estimator errors against it, the
site (attached whole, so a replay rebuilds the same map), the pipeline settings, and the labels
as MCAP metadata. Map / 3D / Plot views get Foxglove well-known schemas (see
:mod:`fieldnav.io.schemas`); ``maps/foxglove_layout.json`` opens them.

Crash safety (DESIGN.md §7): 64 KiB chunks, and once a second the open chunk is closed,
written and fsync'd, so a killed recorder loses at most about a second; the durable part of the
file always ends on a record boundary, which ``fieldnav sessions recover`` relies on. Free space
is checked before recording and at every flush: when it falls below the reserve the recording
stops cleanly with a complete file; if the disk fills anyway, the file is cut back to its last
complete flush and closed with a valid footer.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from mcap.data_stream import RecordBuilder
from mcap.records import DataEnd, Footer
from mcap.writer import CompressionType, Writer

from fieldnav import __version__
from fieldnav.io.topics import SENSOR_TOPICS, TopicMap, ns, payload, schema_bytes, stamp  # noqa: F401 (SENSOR_TOPICS: sessions reads it here)

if TYPE_CHECKING:  # the settings import every estimator; a recorder only stores them
    from fieldnav.core.site import Site
    from fieldnav.engine.settings import PipelineSettings

MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
SCENARIOS = ("indoor", "outdoor", "seamless", "other")
PROFILE = "fieldnav"


class RecorderError(Exception):
    """Recording cannot start or go on; the message is one line for the operator."""


@dataclass
class Labels:
    """What the operator says about a session (MCAP metadata ``fieldnav.labels``)."""

    name: str
    scenario: str = "other"
    operator: str = ""
    notes: str = ""
    k: float = 0.45
    k_unit: str = "m/s2"
    devices: dict = field(default_factory=dict)  # device configuration as set up
    start: str = ""  # where the walk started, as the operator said (settings.StartPoint), or "" (from the fixes)
    software_version: str = __version__

    def __post_init__(self) -> None:
        if self.scenario not in SCENARIOS:
            raise RecorderError(f"scenario must be one of {', '.join(SCENARIOS)}, not {self.scenario!r}")
        if not self.name.strip():
            raise RecorderError("a session needs a name")

    def as_metadata(self) -> dict[str, str]:
        return {k: v if isinstance(v, str) else json.dumps(v) for k, v in asdict(self).items()}


class DurableFile:
    """What the MCAP writer writes into: bytes stay in memory until ``flush``, which writes them
    and fsyncs, so the file on disk always ends where a flush ended (a record boundary)."""

    def __init__(self, path: Path, fsync: bool = True) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self.buf = bytearray()
        self.durable = 0  # bytes on disk, ending on a record boundary
        self.fsync = fsync

    def write(self, data: bytes) -> int:
        self.buf += data
        return len(data)

    def tell(self) -> int:
        return self.durable + len(self.buf)

    def pending(self) -> int:
        return len(self.buf)

    def flush(self) -> None:
        data, done = bytes(self.buf), 0
        while done < len(data):
            done += os.write(self.fd, data[done:])
        if self.fsync:
            os.fsync(self.fd)
        self.durable += len(self.buf)
        self.buf.clear()

    def salvage(self) -> None:
        """After a failed flush: cut back to the last complete flush and close with a footer."""
        self.buf.clear()
        tail = RecordBuilder()
        DataEnd(0).write(tail)
        Footer(0, 0, 0).write(tail)
        os.ftruncate(self.fd, self.durable)
        os.pwrite(self.fd, tail.end() + MAGIC, self.durable)
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)


class Recorder(TopicMap):
    """Writes one session. ``write()`` takes any sensor message, Step, Estimate, Gating,
    GroundTruth or RawBytes; after a stop (disk full) it ignores them and ``stop_reason`` says why."""

    def __init__(self, path: str | Path, site: Site, settings: PipelineSettings, labels: Labels,
                 epoch_offset: float | None = None, reserve_mib: float = 32.0, flush_every: float = 1.0,
                 fsync: bool = True, truth_map_hz: float = 5.0, start_t: float | None = None,
                 overwrite: bool = False) -> None:
        self.path = Path(path)
        # An existing file is refused unless ``overwrite``; then the session is written beside it
        # and replaces it only when complete (close()): a failed run must not cost the old one.
        self._replaces: Path | None = None
        if self.path.is_dir():
            raise RecorderError(f"{self.path} is a folder: give a file name")
        if self.path.exists():
            if not overwrite:
                raise RecorderError(f"{self.path} exists: choose another output, or --force to replace it")
            self._replaces, self.path = self.path, self.path.with_name(f".{self.path.name}.partial")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.reserve = int(reserve_mib * 2**20)
        free = shutil.disk_usage(self.path.parent).free
        if free < 2 * self.reserve:
            raise RecorderError(f"only {free / 2**20:.0f} MiB free on {self.path.parent}: "
                                f"need at least {2 * self.reserve / 2**20:.0f} MiB to start a recording")
        self.site = site
        self._init_topics(site.frame, time.time() - time.monotonic() if epoch_offset is None else epoch_offset,
                          truth_map_hz)
        self.flush_every = flush_every
        self.stop_reason: str | None = None
        self.counts: dict[str, int] = {}
        self._file = DurableFile(self.path, fsync)
        self._writer = Writer(self._file, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=f"fieldnav {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq = 0
        self._last_flush = time.monotonic()
        self._closed = False
        self.start_t = time.monotonic() if start_t is None else start_t
        if settings.start is not None and not labels.start:
            labels.start = settings.start.describe()
        self._guard(lambda: self._start(settings, labels))

    # -- public ---------------------------------------------------------------------------
    @property
    def active(self) -> bool:
        return self.stop_reason is None and not self._closed

    def write(self, item) -> None:
        if self.active:
            self._guard(lambda: self._write(item))

    def marker(self, t: float, text: str) -> None:
        """An event marker ("doorway", "start of loop", free text) at host time ``t``."""
        if self.active:
            self._guard(lambda: self._log(t, text, "marker"))

    def event(self, t: float, text: str, kind: str, level: int = 2) -> None:
        """Something that happened to the devices or the engine at host time ``t`` (``kind``:
        device_lost, …; ``level`` as foxglove.Log's: 2 info, 3 warning, 4 error)."""
        if self.active:
            self._guard(lambda: self._log(t, text, kind, level))

    def flush(self) -> None:
        """Close the open chunk and make everything so far durable (normally once a second)."""
        if self.active:
            try:
                self._flush()
            except OSError as exc:
                self._disk_failed(exc)

    def size(self) -> int:
        return self._file.tell()

    def close(self) -> None:
        """Finish the file (summary and footer). Safe to call twice, and after a stop."""
        if self._closed:
            return
        self._closed = True
        if self._file is None:
            return
        try:
            if self.stop_reason != "the disk filled up":
                self._writer.finish()
                self._file.flush()
        except OSError as exc:
            self._disk_failed(exc)
        finally:
            self._file.close()
        if self._replaces is not None:
            if self.stop_reason is None:
                os.replace(self.path, self._replaces)
                self.path = self._replaces
            else:  # incomplete: the file it was to replace stays, this one is kept beside it
                self.stop_reason += f"; {self._replaces.name} is unchanged, what was written is in {self.path.name}"

    def abandon(self) -> None:
        """The run that fed this recording failed: close it and delete what it wrote (a file it
        was to replace stays as it was). For derived sessions (replay, import, simulation), which
        a rerun makes again; a live recording is closed, never abandoned."""
        self._replaces = None
        self.stop_reason = self.stop_reason or "abandoned"
        self.close()
        self.path.unlink(missing_ok=True)

    # -- writing ----------------------------------------------------------------------------
    def _guard(self, fn) -> None:
        try:
            fn()
            if time.monotonic() - self._last_flush >= self.flush_every:
                self._flush()
        except OSError as exc:
            self._disk_failed(exc)

    def _disk_failed(self, exc: OSError) -> None:
        self.stop_reason = "the disk filled up" if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG) else \
            f"cannot write {self.path.name}: {exc.strerror or exc}"
        try:
            self._file.salvage()
        except OSError:
            pass

    def _flush(self) -> None:
        self._last_flush = time.monotonic()
        free = shutil.disk_usage(self.path.parent).free
        if free - self._file.pending() < self.reserve:
            self.stop_reason = (f"free disk space fell below {self.reserve / 2**20:.0f} MiB "
                                f"({free / 2**20:.0f} MiB left): recording stopped")
            self._writer.finish()
            self._file.flush()
            self._closed = True
            self._file.close()
            return
        self._writer.flush()

    def _channel(self, topic: str, schema: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema)
            if sid is None:
                sid = self._writer.register_schema(schema, "jsonschema", schema_bytes(schema))
                self._schemas[schema] = sid
            cid = self._writer.register_channel(topic, "json", sid)
            self._channels[topic] = cid
        return cid

    def _msg(self, topic: str, schema: str, t: float, data: dict) -> None:
        cid = self._channel(topic, schema)
        when = ns(self.epoch_offset + t)
        self._writer.add_message(cid, when, payload(data), when, self._seq)
        self._seq += 1
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def _start(self, settings: PipelineSettings, labels: Labels) -> None:
        self._writer.add_metadata("fieldnav.labels", labels.as_metadata())
        self._writer.add_metadata("fieldnav.settings", {"json": json.dumps(settings.to_dict())})
        f = self.frame
        self._writer.add_metadata("fieldnav.session", {
            "epoch_offset": repr(self.epoch_offset), "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "site": self.site.name, "origin": json.dumps([f.lat0, f.lon0, f.h0]), "allowed": self.site.allowed_id,
            "software_version": __version__})
        for name, data in site_files(self.site).items():
            self._writer.add_attachment(ns(self.epoch_offset), ns(self.epoch_offset), name, "text/plain", data)
        t0 = self.start_t
        self._msg("/site/footprints", "foxglove.GeoJSON", t0, {"geojson": json.dumps(footprints_geojson(self.site))})
        self._msg("/3d/site", "foxglove.SceneUpdate", t0, site_scene(self.site, stamp(self.epoch_offset + t0)))

# -- the site, as files and as pictures --------------------------------------------------------
def site_files(site: Site) -> dict[str, bytes]:
    """The site TOML and its footprint file, attached so a replay loads the very same site."""
    if site.path is None:
        return {}
    doc = tomllib.loads(site.path.read_text(encoding="utf-8"))
    fp = site.path.parent / str(doc["footprints"]["file"])
    return {f"site/{site.path.name}": site.path.read_bytes(), f"site/{fp.name}": fp.read_bytes()}


def footprints_geojson(site: Site) -> dict:
    feats = []
    for b in site.buildings:
        polys = getattr(b.polygon, "geoms", [b.polygon])
        for poly in polys:
            rings = [poly.exterior, *poly.interiors]
            coords = []
            for ring in rings:
                xs, ys = ring.coords.xy
                lat, lon, _ = site.frame.to_geodetic(list(xs), list(ys), [0.0] * len(xs))
                coords.append([[float(a), float(b_)] for a, b_ in zip(lon, lat)])
            feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": coords},
                          "properties": {"id": b.osm_id, "allowed": b.osm_id == site.allowed_id}})
    for a in site.anchors:
        lat, lon, _ = site.frame.to_geodetic(a.e, a.n, a.u)
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]},
                      "properties": {"anchor": a.id}})
    return {"type": "FeatureCollection", "features": feats}


def site_scene(site: Site, ts: dict) -> dict:
    """Footprints as line loops, walls as lines, anchors as labelled cubes, in the ``enu`` frame."""
    ident = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}

    def entity(eid: str, **prims) -> dict:
        base = {"timestamp": ts, "frame_id": "enu", "id": eid, "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False,
                "metadata": [], "arrows": [], "cubes": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [],
                "texts": [], "models": []}
        base.update(prims)
        return base

    def line(points, color, kind=0) -> dict:
        return {"type": kind, "pose": ident, "thickness": 0.15, "scale_invariant": False,
                "points": [{"x": float(x), "y": float(y), "z": 0.0} for x, y in points], "color": color, "colors": [],
                "indices": []}

    grey, green, dark = ({"r": 0.5, "g": 0.5, "b": 0.5, "a": 1.0}, {"r": 0.1, "g": 0.6, "b": 0.2, "a": 1.0},
                         {"r": 0.2, "g": 0.2, "b": 0.2, "a": 1.0})
    lines = []
    for b in site.buildings:
        for poly in getattr(b.polygon, "geoms", [b.polygon]):
            lines.append(line(list(poly.exterior.coords), green if b.osm_id == site.allowed_id else grey, 1))
    lines += [line(list(w.coords), dark) for w in site.walls]
    cubes, texts = [], []
    for a in site.anchors:
        pose = {"position": {"x": a.e, "y": a.n, "z": a.u}, "orientation": ident["orientation"]}
        cubes.append({"pose": pose, "size": {"x": 0.3, "y": 0.3, "z": 0.3}, "color": {"r": 0.58, "g": 0.4, "b": 0.74, "a": 1.0}})
        texts.append({"pose": pose, "billboard": True, "font_size": 14.0, "scale_invariant": True, "color": dark,
                      "text": a.id})
    return {"deletions": [], "entities": [entity("site", lines=lines, cubes=cubes, texts=texts)]}

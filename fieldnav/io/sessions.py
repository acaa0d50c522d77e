"""Reading sessions back: labels, settings, the site, the recorded messages; listing a folder of
sessions; repairing one whose recorder was killed.

A killed recorder leaves a file without summary or footer whose durable part ends on a record
boundary (see :mod:`fieldnav.io.recorder`); :func:`recover` stream-reads every complete record up to
where the data stops and writes them into a new, complete file.
"""

from __future__ import annotations

import json
import struct
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from fieldnav.core.codec import decode
from fieldnav.core.site import Site, load_site
from fieldnav.io.recorder import PROFILE, SENSOR_TOPICS

# What reading a damaged or cut-off MCAP file raises (the mcap library's own errors, and
# struct.error where a record's length field is cut off mid-way).
READ_ERRORS = (McapError, EOFError, ValueError, OSError, AssertionError, struct.error)

INPUT_TOPICS = (*SENSOR_TOPICS.values(), "/truth")


class SessionError(Exception):
    """A session file that cannot be read; the message is one line for the operator."""


@dataclass
class Session:
    path: Path
    labels: dict[str, str]
    meta: dict[str, str]
    settings: dict  # as recorded (fieldnav.engine.settings.recorded makes PipelineSettings of them)
    attachments: dict[str, bytes]
    complete: bool  # has a summary and footer (False: killed recorder, needs `recover`)
    _site: Site | None = field(default=None, repr=False)

    @property
    def epoch_offset(self) -> float:
        return float(self.meta.get("epoch_offset", "0"))

    def site(self) -> Site:
        """The site as recorded (attached TOML + footprints), loaded through the usual loader."""
        if self._site is None:
            files = {k.removeprefix("site/"): v for k, v in self.attachments.items() if k.startswith("site/")}
            toml = next((k for k in files if k.endswith(".toml")), None)
            if toml is None:
                raise SessionError(f"{self.path.name}: no site attached")
            tmp = Path(tempfile.mkdtemp(prefix="fieldnav-site-"))
            for name, data in files.items():
                (tmp / name).write_bytes(data)
            self._site = load_site(tmp / toml)
        return self._site

    def messages(self, topics=None) -> Iterator[tuple[str, dict, int]]:
        """(topic, decoded JSON, log time ns) in file order: the order the recorder saw them."""
        with open(self.path, "rb") as f:
            reader = make_reader(f) if self.complete else NonSeekingReader(f)
            try:
                for _schema, channel, msg in reader.iter_messages(topics=topics, log_time_order=False):
                    yield channel.topic, json.loads(msg.data), msg.log_time
            except READ_ERRORS as exc:
                if self.complete:
                    raise SessionError(f"{self.path.name}: damaged ({exc}); try `fieldnav sessions recover`") from None

    def inputs(self) -> Iterator:
        """The pipeline's inputs as recorded (sensor messages and ground truth), as records."""
        names = {v: k.__name__ for k, v in SENSOR_TOPICS.items()} | {"/truth": "GroundTruth"}
        for topic, data, _ in self.messages(topics=list(INPUT_TOPICS)):
            yield decode(names[topic], data)

    def estimates(self) -> dict[str, list]:
        out: dict[str, list] = {}
        for topic, data, _ in self.messages():
            if topic.startswith("/estimates/"):
                out.setdefault(data["estimator"], []).append(decode("Estimate", data))
        return out


def open_session(path: str | Path) -> Session:
    path = Path(path)
    if path.is_dir():
        raise SessionError(f"{path} is a folder: give one session file (`fieldnav sessions {path}` lists them)")
    if not path.is_file():
        raise SessionError(f"{path}: no such session file")
    if path.stat().st_size == 0:
        raise SessionError(f"{path.name}: an empty file")
    labels: dict[str, str] = {}
    meta: dict[str, str] = {}
    settings: dict | None = None
    attachments: dict[str, bytes] = {}
    complete = _has_footer(path)
    try:
        with open(path, "rb") as f:
            for rec in StreamReader(f, skip_magic=False).records:
                if isinstance(rec, Metadata):
                    if rec.name == "fieldnav.labels":
                        labels = dict(rec.metadata)
                    elif rec.name == "fieldnav.session":
                        meta = dict(rec.metadata)
                    elif rec.name == "fieldnav.settings":
                        settings = json.loads(rec.metadata["json"])
                elif isinstance(rec, Attachment):
                    attachments[rec.name] = rec.data
                elif isinstance(rec, (Chunk, Message)):
                    break  # metadata and attachments come first in fieldnav files
    except (*READ_ERRORS, KeyError) as exc:
        raise SessionError(f"{path.name}: not a readable MCAP session ({str(exc) or type(exc).__name__})") from None
    if not labels:
        raise SessionError(f"{path.name}: no fieldnav labels (not a fieldnav session; `fieldnav import` converts ROS 2 bags)")
    return Session(path, labels, meta, settings or {}, attachments, complete)


def _has_footer(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            make_reader(f).get_summary()
            f.seek(-8, 2)
            return f.read(8) == bytes((137, 77, 67, 65, 80, 48, 13, 10))
    except READ_ERRORS:
        return False


# -- listing ---------------------------------------------------------------------------------
@dataclass
class SessionInfo:
    path: Path
    name: str
    scenario: str
    operator: str
    started: str
    duration: float
    sensors: dict[str, int]
    size: int
    health: str


def describe(path: Path) -> SessionInfo:
    size = path.stat().st_size
    try:
        s = open_session(path)
    except SessionError as exc:
        return SessionInfo(path, path.stem, "?", "", "", 0.0, {}, size, f"unreadable: {exc}")
    sensors: dict[str, int] = {}
    t0 = t1 = None
    if s.complete:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        stats = summary.statistics if summary else None
        if stats is not None:
            t0, t1 = stats.message_start_time, stats.message_end_time
            topics = {cid: ch.topic for cid, ch in summary.channels.items()}
            for cid, n in stats.channel_message_counts.items():
                if topics.get(cid) in SENSOR_TOPICS.values():
                    sensors[topics[cid].strip("/").replace("/", " ")] = n
        health = "ok"
    else:
        health = "DAMAGED: run `fieldnav sessions recover`"
    dur = (t1 - t0) / 1e9 if t0 is not None and t1 is not None else 0.0
    lab = s.labels
    return SessionInfo(path, lab.get("name", path.stem), lab.get("scenario", "?"), lab.get("operator", ""),
                       s.meta.get("started_utc", ""), dur, sensors, size, health)


def list_sessions(folder: Path) -> list[SessionInfo]:
    return [describe(p) for p in sorted(folder.glob("*.mcap"))]


# -- recovery --------------------------------------------------------------------------------
@dataclass
class Recovered:
    messages: int
    seconds: float
    backup: Path


class _Copy:
    """What :func:`recover` carries over into a new file, record by record: schemas and
    channels (registered anew when a message first uses them), metadata, attachments, messages
    (inside chunks too); counts the messages and their time span."""

    def __init__(self, writer: Writer) -> None:
        self.w = writer
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.sid: dict[int, int] = {}
        self.cid: dict[int, int] = {}
        self.n, self.first, self.last = 0, None, None
        self.ours = False  # a fieldnav session's metadata was seen

    def record(self, rec) -> None:
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
        elif isinstance(rec, Metadata):
            self.w.add_metadata(rec.name, rec.metadata)
            self.ours = self.ours or rec.name.startswith("fieldnav.")
        elif isinstance(rec, Attachment):
            self.w.add_attachment(rec.log_time, rec.create_time, rec.name, rec.media_type, rec.data)
        elif isinstance(rec, Chunk):
            for sub in breakup_chunk(rec):
                if isinstance(sub, (Schema, Channel, Message)):
                    self.record(sub)
        elif isinstance(rec, Message):
            self.message(rec)

    def message(self, m: Message) -> None:
        ch = self.channels.get(m.channel_id)
        if ch is None:
            return
        if m.channel_id not in self.cid:
            sc = self.schemas.get(ch.schema_id)
            if sc is not None and ch.schema_id not in self.sid:
                self.sid[ch.schema_id] = self.w.register_schema(sc.name, sc.encoding, sc.data)
            self.cid[m.channel_id] = self.w.register_channel(ch.topic, ch.message_encoding,
                                                             self.sid.get(ch.schema_id, 0), ch.metadata)
        self.w.add_message(self.cid[m.channel_id], m.log_time, m.data, m.publish_time, m.sequence)
        self.n += 1
        self.first = m.log_time if self.first is None else self.first
        self.last = m.log_time


def recover(path: str | Path) -> Recovered:
    """Rewrite a killed recording into a complete file; the original is kept as ``*.damaged``."""
    path = Path(path)
    if path.is_dir():
        raise SessionError(f"{path} is a folder: give one session file (`fieldnav sessions {path}` lists them)")
    if not path.is_file():
        raise SessionError(f"{path}: no such session file")
    if _has_footer(path):
        raise SessionError(f"{path.name} is complete; nothing to recover")
    tmp = path.with_suffix(".recovering")
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        w = Writer(dst, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library="fieldnav recover")
        copy = _Copy(w)
        try:
            for rec in StreamReader(src, skip_magic=False).records:
                copy.record(rec)
        except READ_ERRORS:
            pass  # the data ends here: everything before it is kept
        w.finish()
    n, ours, t_first, t_last = copy.n, copy.ours, copy.first, copy.last
    if n == 0 or not ours:
        tmp.unlink(missing_ok=True)
        what = "is empty" if path.stat().st_size == 0 else "holds no fieldnav session data"
        raise SessionError(f"{path.name} {what}: nothing to recover (the file is left as it is)")
    backup = path.with_suffix(".mcap.damaged")
    path.replace(backup)
    tmp.replace(path)
    secs = (t_last - t_first) / 1e9 if t_first is not None and t_last is not None else 0.0
    return Recovered(n, secs, backup)

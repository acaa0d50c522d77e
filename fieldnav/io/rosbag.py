"""ROS interop: a ROS 1 bag or a ROS 2 bag (MCAP, SQLite or a bag folder) becomes fieldnav
inputs, and a session's GNSS, IMU and tracks go back out as a ROS 2 MCAP.

Both ways go through rosbags (no ROS install needed): it reads every bag format and the
message definitions the bag carries, so UWB ranges are found in *any* message type by their
definition (:func:`uwb_layout`) — the UWB drivers of the ROS world each publish their own.
ROS follows REP-103: orientation relative to ENU, SI units, acceleration including gravity —
the conventions fieldnav's messages already use, so the IMU and GNSS map field for field. Bag
time (log time) becomes session time, starting at 0 with the first message used.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.writer import Writer as McapWriter
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Nodetype
from rosbags.rosbag1 import ReaderError as Ros1Error
from rosbags.rosbag2 import ReaderError as Ros2Error
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from fieldnav.core.messages import GnssFix, ImuSample, UwbRange, UwbRanges
from fieldnav.io.sessions import Session, SessionError

IMU_TYPE, MAG_TYPE, FIX_TYPE = "sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField", "sensor_msgs/msg/NavSatFix"
BAG_ERRORS = (AnyReaderError, Ros1Error, Ros2Error, SerdeError, OSError, ValueError, KeyError, AssertionError)
EPOCH_GAP = 0.02  # s: one-range-per-message UWB messages this close (and to distinct anchors) form one epoch
_INTS = {"int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "byte", "char"}
_FLOATS = {"float32", "float64"}


# -- anchor ids --------------------------------------------------------------------------------
def _key(text: str) -> str:
    """An anchor id without its spelling: 'A3', 'anchor_3', '0x0003', '0003' and 3 are all '3'."""
    s = re.sub(r"^(anchor|anc|a)[\s_\-:#]*(?=[0-9])", "", str(text).strip().lower())
    if re.fullmatch(r"0x[0-9a-f]+", s):
        return str(int(s, 16))
    return str(int(s)) if s.isdigit() else s


class AnchorIds:
    """Matches the ids a bag spells its anchors with to the site's anchor ids: by value first
    ('A3' = '3' = '0003' = 0x3), then as hexadecimal (DWM1001 addresses like '1A2B' = 6699)."""

    def __init__(self, site_ids: Iterable[str]) -> None:
        self._by_key: dict[str, str] = {}
        self._by_hex: dict[str, str] = {}
        for sid in site_ids:
            self._by_key.setdefault(_key(sid), sid)
            bare = str(sid).strip().lower().removeprefix("0x")
            if re.fullmatch(r"[0-9a-f]+", bare):
                self._by_hex.setdefault(str(int(bare, 16)), sid)

    def match(self, raw: object) -> str | None:
        k = _key(str(raw))
        return self._by_key.get(k) or self._by_hex.get(k)


# -- finding UWB in a message definition ---------------------------------------------------------
@dataclass(frozen=True)
class UwbLayout:
    """Where a message type keeps its ranges.

    ``arrays``: an array of anchor ids beside an array of ranges; ``each``: one range per
    message (grouped into epochs by time); ``nested``: a sequence of per-range records.
    ``pos``: the anchor's x, y, z fields (or one Point-like field) when the message has them.
    ``mm``: integer ranges, read as millimetres.
    """

    kind: str
    ids: str
    ranges: str
    seq: str | None = None
    pos: tuple[str, ...] | None = None
    mm: bool = False

    def describe(self) -> str:
        where = f"{self.seq}[]." if self.seq else ""
        pos = f", anchor position {where}{'/'.join(self.pos)}" if self.pos else ""
        unit = " (integers: read as mm)" if self.mm else ""
        return f"{where}{self.ids} + {where}{self.ranges}{unit}{pos}"


def _tokens(name: str) -> set[str]:
    return set(re.split(r"[_\W]+", name.lower()))


def _id_like(name: str) -> bool:
    t = _tokens(name)
    return bool(t & {"id", "ids", "anchor", "anchors", "addr", "address", "responder", "node"})


def _range_like(name: str) -> bool:
    return any(x.startswith(("range", "dist")) for x in _tokens(name))


def _base(desc) -> str | None:
    return desc[1][0] if desc[0] == Nodetype.BASE else None


def _element(desc) -> tuple[int, object] | None:
    """(node type, detail) of a sequence's or array's element."""
    return desc[1][0] if desc[0] in (Nodetype.ARRAY, Nodetype.SEQUENCE) else None


def _has_xyz(fields: dict) -> bool:
    return all(c in fields and _base(fields[c]) in _FLOATS for c in "xyz")


def _position(fielddefs: dict, fields: dict) -> tuple[str, ...] | None:
    """The anchor position fields: x, y, z, or one Point-like field named for a position."""
    if _has_xyz(fields):
        return ("x", "y", "z")
    for name, desc in fields.items():
        if desc[0] == Nodetype.NAME and _tokens(name) & {"pos", "position", "anchor", "point", "location"} \
                and _has_xyz(dict(fielddefs.get(desc[1], ((), ()))[1])):
            return (name,)
    return None


def uwb_layout(fielddefs: dict, msgtype: str, id_field: str | None = None,
               range_field: str | None = None) -> UwbLayout | None:
    """The message type's UWB layout, found by its field names and types — or the one the
    user named (``id_field``, ``range_field``) — or None when it holds no ranges."""
    if msgtype not in fielddefs:
        return None
    fields = dict(fielddefs[msgtype][1])
    scalars = {n: b for n, d in fields.items() if (b := _base(d))}
    arrays = {n: e[1][0] for n, d in fields.items() if (e := _element(d)) and e[0] == Nodetype.BASE}
    def choose(pool: dict, like, kinds, named: str | None) -> str | None:
        if named:
            return named if named in pool and pool[named] in kinds else None
        return next((n for n, b in pool.items() if like(n) and b in kinds), None)

    ids = choose(arrays, _id_like, _INTS | {"string"}, id_field)
    rng = choose(arrays, _range_like, _FLOATS | _INTS, range_field)
    if ids and rng:
        return UwbLayout("arrays", ids, rng, mm=arrays[rng] in _INTS)
    ids = choose(scalars, _id_like, _INTS | {"string"}, id_field)
    rng = choose(scalars, _range_like, _FLOATS | _INTS, range_field)
    if ids and rng:
        return UwbLayout("each", ids, rng, pos=_position(fielddefs, fields), mm=scalars[rng] in _INTS)
    for name, desc in fields.items():
        e = _element(desc)
        if e and e[0] == Nodetype.NAME:
            sub = uwb_layout(fielddefs, e[1], id_field, range_field)
            if sub is not None and sub.kind == "each":
                return UwbLayout("nested", sub.ids, sub.ranges, seq=name, pos=sub.pos, mm=sub.mm)
    return None


def _records(layout: UwbLayout, msg) -> list[tuple[str, float, tuple[float, float, float] | None]]:
    """(raw anchor id, range in m, anchor position or None) of each range in a message."""
    def one(rec, i=None):
        rid, r = getattr(rec, layout.ids), getattr(rec, layout.ranges)
        if i is not None:
            rid, r = rid[i], r[i]
        pos = None
        if layout.pos and i is None:
            src = getattr(rec, layout.pos[0]) if len(layout.pos) == 1 else rec
            pos = (float(src.x), float(src.y), float(src.z)) if len(layout.pos) == 1 else \
                tuple(float(getattr(rec, c)) for c in layout.pos)
        return str(rid), float(r) / (1000.0 if layout.mm else 1.0), pos

    if layout.kind == "arrays":
        n = min(len(getattr(msg, layout.ids)), len(getattr(msg, layout.ranges)))
        return [one(msg, i) for i in range(n)]
    if layout.kind == "each":
        return [one(msg)]
    return [one(rec) for rec in getattr(msg, layout.seq)]


# -- reading ------------------------------------------------------------------------------------
@dataclass
class TopicReport:
    topic: str
    msgtype: str
    count: int = 0
    start: float = math.nan  # session seconds
    end: float = math.nan
    use: str | None = None  # imu, mag, gnss or uwb
    why: str = ""  # how it is read, or why it is ignored

    def line(self) -> str:
        span = f"{self.start:7.1f}–{self.end:7.1f} s" if math.isfinite(self.start) else " " * 17
        what = f"used as {self.use}" if self.use else "ignored"
        return f"  {self.topic:<28} {self.msgtype:<34} {self.count:7d} msgs {span}  {what}{': ' + self.why if self.why else ''}"


@dataclass
class BagContents:
    """What a bag holds for fieldnav: inputs in session time (UWB with the bag's own anchor
    ids until :meth:`assign_anchors`), the bag's start (UNIX s), and one report per topic."""

    messages: list
    start: float
    topics: list[TopicReport]
    anchor_positions: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # raw id: median position
    anchor_counts: dict[str, int] = field(default_factory=dict)  # raw id: ranges

    @property
    def mapping(self) -> dict[str, str]:
        return {r.use: r.topic for r in self.topics if r.use}

    def assign_anchors(self, site_ids: Iterable[str]) -> dict[str, str | None]:
        """Rename the UWB ranges' anchors to the site's ids (whatever their spelling in the bag)
        and drop ranges to anchors the site lacks (and epochs left empty). Returns raw id →
        site id (None: not in the site)."""
        ids = AnchorIds(site_ids)
        table = {raw: ids.match(raw) for raw in self.anchor_counts}
        out = []
        for m in self.messages:
            if isinstance(m, UwbRanges):
                kept = tuple(UwbRange(table[r.anchor_id], r.range, r.quality, r.anchor)
                             for r in m.ranges if table.get(r.anchor_id))
                if not kept:
                    continue
                m = UwbRanges(m.t, kept, m.t_device)
            out.append(m)
        self.messages = out
        return table


def _open(path: Path) -> AnyReader:
    return AnyReader([path], default_typestore=get_typestore(Stores.LATEST))


def read_bag(path: Path, imu: str | None = None, mag: str | None = None, gnss: str | None = None,
             uwb: str | None = None) -> BagContents:
    """The bag's IMU, magnetometer, GNSS and UWB as fieldnav inputs (see :class:`BagContents`).

    Topics are found by type (the first of each), UWB by its message definition; ``uwb`` names
    the UWB topic, optionally with its fields: ``TOPIC:ID_FIELD,RANGE_FIELD``.
    """
    uwb_topic, uwb_fields = (uwb.split(":", 1) + [""])[:2] if uwb else (None, "")
    id_field, range_field = (uwb_fields.split(",", 1) + [""])[:2] if uwb_fields else (None, None)
    try:
        with _open(path) as reader:
            return _read(reader, path, {"imu": imu, "mag": mag, "gnss": gnss, "uwb": uwb_topic},
                         id_field or None, range_field or None)
    except SessionError:
        raise
    except BAG_ERRORS as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SessionError(f"{path.name}: not a readable ROS bag ({why})") from None


def _choose(reader: AnyReader, chosen: dict[str, str | None], id_field, range_field):
    """One report per topic, and the UWB layout of the UWB topic."""
    topics = {c.topic: c.msgtype for c in reader.connections}
    for name in chosen.values():
        if name and name not in topics:
            raise SessionError(f"no topic {name} in the bag (it has {', '.join(sorted(topics))})")
    fielddefs = reader.typestore.fielddefs
    reports = {t: TopicReport(t, k) for t, k in topics.items()}
    for c in reader.connections:  # the index's count; a used topic's is the messages decoded
        reports[c.topic].count += c.msgcount
    layout = None
    if chosen["uwb"]:
        r = reports[chosen["uwb"]]
        layout = uwb_layout(fielddefs, r.msgtype, id_field, range_field)
        if layout is None:
            fields = ", ".join(n for n, _ in fielddefs.get(r.msgtype, ((), ()))[1])
            raise SessionError(f"--uwb {r.topic}: no anchor id and range fields found in {r.msgtype} ({fields}); "
                               f"name them: --uwb {r.topic}:ID_FIELD,RANGE_FIELD")
        r.use, r.why = "uwb", layout.describe()
    by_type = {"imu": IMU_TYPE, "mag": MAG_TYPE, "gnss": FIX_TYPE}
    for kind, typ in by_type.items():
        name = chosen[kind] or next((t for t, k in topics.items() if k == typ and not reports[t].use), None)
        if name is None:
            continue
        if topics[name] != typ:
            raise SessionError(f"--{kind} {name} is a {topics[name]}, not a {typ}")
        reports[name].use = kind
    for r in reports.values():
        lay = None if r.use else uwb_layout(fielddefs, r.msgtype, id_field, range_field)
        if lay is not None and layout is None:
            r.use, r.why, layout = "uwb", lay.describe(), lay
        elif lay is not None:
            r.why = "another UWB topic is used (name one with --uwb)"
    for kind, typ in by_type.items():
        for r in reports.values():
            if r.msgtype == typ and not r.use:
                r.why = f"another {typ.rsplit('/', 1)[-1]} topic is used (name one with --{kind})"
    for r in reports.values():
        if not r.use and not r.why:
            r.why = "not a type fieldnav reads (Imu, MagneticField, NavSatFix, UWB ranges)"
    return reports, layout


def _read(reader: AnyReader, path: Path, chosen: dict, id_field, range_field) -> BagContents:
    reports, layout = _choose(reader, chosen, id_field, range_field)
    used = {r.topic: r.use for r in reports.values() if r.use}
    if not used:
        raise SessionError(f"{path.name}: no IMU, GNSS or UWB topic (it has "
                           f"{', '.join(f'{r.topic} ({r.msgtype})' for r in reports.values())})")
    out: list = []
    t0 = None
    last_mag = None
    epoch = _Epochs(out)
    positions: dict[str, list] = {}
    counts: dict[str, int] = {}
    conns = [c for c in reader.connections if c.topic in used]
    for topic in used:
        reports[topic].count = 0
    for conn, stamp, raw in reader.messages(connections=conns):
        t0 = stamp if t0 is None else t0
        t = (stamp - t0) / 1e9
        rep = reports[conn.topic]
        try:
            ros = reader.deserialize(raw, conn.msgtype)
        except BAG_ERRORS:
            rep.why = "some messages undecodable (skipped)"
            continue
        rep.count += 1
        rep.start = t if not math.isfinite(rep.start) else rep.start
        rep.end = t
        kind = used[conn.topic]
        if kind == "mag":
            m = ros.magnetic_field
            last_mag = (m.x, m.y, m.z)
        elif kind == "imu":
            out.append(_imu(ros, t, last_mag))
        elif kind == "gnss":
            fix = _fix(ros, t)
            if fix is not None:
                out.append(fix)
        else:
            recs = _records(layout, ros)
            for rid, _r, pos in recs:
                counts[rid] = counts.get(rid, 0) + 1
                if pos is not None:
                    positions.setdefault(rid, []).append(pos)
            header = getattr(ros, "header", None)
            epoch.add(t, _stamp(header) if header is not None else None, recs, layout.kind == "each")
    epoch.flush()
    out.sort(key=lambda m: m.t)
    return BagContents(out, (t0 or 0) / 1e9, list(reports.values()),
                       {k: tuple(np.median(np.array(v), axis=0).tolist()) for k, v in positions.items()}, counts)


class _Epochs:
    """UWB ranges into epochs: a message of arrays is one; one-range messages close together
    in time (``EPOCH_GAP``) and to distinct anchors are one."""

    def __init__(self, out: list) -> None:
        self.out = out
        self.cur: tuple[float, float | None, dict[str, UwbRange]] | None = None

    def add(self, t: float, t_dev: float | None, recs: list, grouped: bool) -> None:
        ranges = {rid: UwbRange(rid, r, 100, pos) for rid, r, pos in recs if math.isfinite(r) and r > 0}
        if not grouped:
            if ranges:
                self.out.append(UwbRanges(t, tuple(ranges.values()), t_dev))
            return
        if self.cur is not None and (t - self.cur[0] > EPOCH_GAP or ranges.keys() & self.cur[2].keys()):
            self.flush()
        if self.cur is None:
            self.cur = (t, t_dev, {})
        self.cur[2].update(ranges)

    def flush(self) -> None:
        if self.cur is not None and self.cur[2]:
            self.out.append(UwbRanges(self.cur[0], tuple(self.cur[2].values()), self.cur[1]))
        self.cur = None


def _stamp(header) -> float:
    return header.stamp.sec + header.stamp.nanosec * 1e-9


def _imu(ros, t: float, mag) -> ImuSample:
    q = ros.orientation
    # covariance[0] = -1 says "no orientation"; an exact identity is a driver's placeholder (the
    # SparkFun Razor bags publish one), never a real attitude
    has_q = ros.orientation_covariance[0] != -1 and (q.x, q.y, q.z, abs(q.w)) not in ((0, 0, 0, 0), (0, 0, 0, 1))
    a, g = ros.linear_acceleration, ros.angular_velocity
    return ImuSample(t=t, acc=(a.x, a.y, a.z), gyr=(g.x, g.y, g.z), mag=mag,
                     quat=(q.w, q.x, q.y, q.z) if has_q else None, t_device=_stamp(ros.header))


def _fix(ros, t: float) -> GnssFix | None:
    """NavSatFix has no satellite count: 0 (unknown), as from an NMEA receiver without GSA."""
    if not (math.isfinite(ros.latitude) and math.isfinite(ros.longitude)):
        return None
    cov = list(ros.position_covariance)
    h_acc = math.sqrt(cov[0] + cov[4]) if ros.position_covariance_type > 0 and cov[0] + cov[4] > 0 else math.nan
    return GnssFix(t=t, lat=ros.latitude, lon=ros.longitude, height=ros.altitude, h_acc=h_acc,
                   fix_type=0 if ros.status.status < 0 else 3, num_sv=0, t_device=_stamp(ros.header))


# -- export ----------------------------------------------------------------------------------
class Ros2Mcap:
    """A ROS 2 MCAP file (CDR messages, ros2msg schemas) written with rosbags' serialiser."""

    def __init__(self, f, store=None) -> None:
        self.store = store or get_typestore(Stores.ROS2_HUMBLE)
        self.w = McapWriter(f)
        self.w.start(profile="ros2", library="fieldnav")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}

    def write(self, topic: str, msgtype: str, msg, log_time: int) -> None:
        if topic not in self._channels:
            if msgtype not in self._schemas:
                text, _ = self.store.generate_msgdef(msgtype, ros_version=2)
                self._schemas[msgtype] = self.w.register_schema(msgtype, "ros2msg", text.encode())
            self._channels[topic] = self.w.register_channel(topic, "cdr", self._schemas[msgtype])
        data = bytes(self.store.serialize_cdr(msg, msgtype))
        self.w.add_message(self._channels[topic], log_time=log_time, data=data, publish_time=log_time)

    def finish(self) -> None:
        self.w.finish()


def _header(store, t_unix: float, frame: str):
    types = store.types
    sec = int(math.floor(t_unix))
    nsec = int(round((t_unix - sec) * 1e9))
    sec, nsec = sec + nsec // 1_000_000_000, nsec % 1_000_000_000
    extra = {"seq": 0} if "seq" in dict(store.fielddefs["std_msgs/msg/Header"][1]) else {}  # ROS 1's header
    return types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                        frame_id=frame, **extra)


def imu_msg(store, when: float, msg: ImuSample):
    t = store.types
    q = msg.quat or (1.0, 0.0, 0.0, 0.0)
    v3 = t["geometry_msgs/msg/Vector3"]
    zeros = np.zeros(9)
    return t[IMU_TYPE](header=_header(store, when, "imu"),
                       orientation=t["geometry_msgs/msg/Quaternion"](x=q[1], y=q[2], z=q[3], w=q[0]),
                       orientation_covariance=zeros if msg.quat else np.array([-1.0] + [0.0] * 8),
                       angular_velocity=v3(*map(float, msg.gyr)), angular_velocity_covariance=zeros,
                       linear_acceleration=v3(*map(float, msg.acc)), linear_acceleration_covariance=zeros)


def navsat_msg(store, when: float, frame_id: str, lat: float, lon: float, alt: float, cov, ok: bool):
    t = store.types
    ve, cen, vn = (c if math.isfinite(c) else 0.0 for c in cov)
    status = t["sensor_msgs/msg/NavSatStatus"](status=0 if ok else -1, service=1)
    return t[FIX_TYPE](header=_header(store, when, frame_id), status=status, latitude=float(lat),
                       longitude=float(lon), altitude=float(alt),
                       position_covariance=np.array([ve, cen, 0.0, cen, vn, 0.0, 0.0, 0.0, 0.0]),
                       position_covariance_type=3)


def export_ros2(session: Session, out: Path) -> Path:
    """GNSS and IMU as recorded, and each estimator's track as ``/fieldnav/<name>/fix`` NavSatFix."""
    out.parent.mkdir(parents=True, exist_ok=True)
    epoch = session.epoch_offset
    frame = session.site().frame
    with open(out, "wb") as f:
        w = Ros2Mcap(f)
        for msg in session.inputs():
            when = epoch + msg.t
            if isinstance(msg, ImuSample):
                w.write("/imu", IMU_TYPE, imu_msg(w.store, when, msg), int(when * 1e9))
            elif isinstance(msg, GnssFix):
                var = msg.h_acc ** 2 / 2 if math.isfinite(msg.h_acc) else 0.0
                w.write("/gnss/fix", FIX_TYPE, navsat_msg(w.store, when, "gnss", msg.lat, msg.lon, msg.height,
                                                          (var, 0.0, var), msg.fix_type >= 2), int(when * 1e9))
        for name, lst in session.estimates().items():
            for est in lst:
                lat, lon, h = frame.to_geodetic(est.e, est.n)
                when = epoch + est.t
                w.write(f"/fieldnav/{name}/fix", FIX_TYPE, navsat_msg(w.store, when, name, lat, lon, h, est.cov, True),
                        int(when * 1e9))
        w.finish()
    return out


# -- a reference from a bag ----------------------------------------------------------------------
def navsat_track(path: Path, topic: str | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, int]]:
    """A NavSatFix topic (an RTK receiver's, say; the first one when not named) as UNIX times
    (the header's stamp, else the log time), latitudes and longitudes of the fixes with a
    solution, and how many fixes had each status (no fix, fix, SBAS, GBAS/RTK)."""
    names = {-1: "no fix", 0: "fix", 1: "SBAS", 2: "GBAS/RTK"}
    rows, status = [], {}
    try:
        with _open(path) as reader:
            conns = [c for c in reader.connections if c.msgtype == FIX_TYPE and (topic is None or c.topic == topic)]
            if not conns:
                have = ", ".join(f"{c.topic} ({c.msgtype})" for c in reader.connections)
                raise SessionError(f"{path.name}: no NavSatFix topic {topic or ''} (it has {have})".replace("  ", " "))
            conns = conns[:1]
            for conn, stamp, raw in reader.messages(connections=conns):
                ros = reader.deserialize(raw, conn.msgtype)
                kind = names.get(int(ros.status.status), str(ros.status.status))
                status[kind] = status.get(kind, 0) + 1
                t = _stamp(ros.header)
                if ros.status.status >= 0 and math.isfinite(ros.latitude) and math.isfinite(ros.longitude):
                    rows.append((t if t > 0 else stamp / 1e9, ros.latitude, ros.longitude))
    except SessionError:
        raise
    except BAG_ERRORS as exc:
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SessionError(f"{path.name}: not a readable ROS bag ({why})") from None
    arr = np.array(rows, dtype=float).reshape(-1, 3)
    return arr[:, 0], arr[:, 1], arr[:, 2], status

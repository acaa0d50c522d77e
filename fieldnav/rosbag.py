"""ROS 2 interop: a ROS 2 MCAP bag (``sensor_msgs/msg/Imu``, ``MagneticField``, ``NavSatFix``)
becomes a fieldnav session, and a session's GNSS, IMU and tracks go back out as ROS 2 topics.

ROS follows REP-103: orientation relative to ENU, SI units, acceleration including gravity —
the conventions fieldnav's messages already use, so the mapping is field for field. Bag time
(log time) becomes session time, starting at 0 with the first message.
"""

from __future__ import annotations

import math
from pathlib import Path

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

from fieldnav.messages import GnssFix, ImuSample
from fieldnav.sessions import READ_ERRORS, Session, SessionError

IMU_TYPE, MAG_TYPE, FIX_TYPE = "sensor_msgs/msg/Imu", "sensor_msgs/msg/MagneticField", "sensor_msgs/msg/NavSatFix"

_HEADER = """================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
NAVSATFIX_DEF = """std_msgs/Header header
sensor_msgs/NavSatStatus status
float64 latitude
float64 longitude
float64 altitude
float64[9] position_covariance
uint8 position_covariance_type
""" + _HEADER + """================================================================================
MSG: sensor_msgs/NavSatStatus
int8 status
uint16 service
"""
IMU_DEF = """std_msgs/Header header
geometry_msgs/Quaternion orientation
float64[9] orientation_covariance
geometry_msgs/Vector3 angular_velocity
float64[9] angular_velocity_covariance
geometry_msgs/Vector3 linear_acceleration
float64[9] linear_acceleration_covariance
""" + _HEADER + """================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
"""


def bag_topics(path: Path) -> dict[str, str]:
    """topic → message type of every channel in the bag."""
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except READ_ERRORS as exc:
        raise SessionError(f"{path.name}: not a readable MCAP file ({exc})") from None
    if summary is None:
        raise SessionError(f"{path.name}: no summary (an unfinished bag?)")
    return {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values() if ch.schema_id in summary.schemas}


def _pick(topics: dict[str, str], kind: str, chosen: str | None) -> str | None:
    if chosen:
        if chosen not in topics:
            raise SessionError(f"no topic {chosen} in the bag (it has {', '.join(sorted(topics))})")
        return chosen
    return next((t for t, k in topics.items() if k == kind), None)


def read_bag(path: Path, imu: str | None = None, mag: str | None = None,
             gnss: str | None = None) -> tuple[list, float, dict[str, str]]:
    """The bag's IMU and GNSS as fieldnav messages (session time from 0), the bag's start as
    UNIX seconds, and the topic mapping used."""
    topics = bag_topics(path)
    mapping = {"imu": _pick(topics, IMU_TYPE, imu), "mag": _pick(topics, MAG_TYPE, mag),
               "gnss": _pick(topics, FIX_TYPE, gnss)}
    wanted = [t for t in mapping.values() if t]
    if not mapping["imu"] and not mapping["gnss"]:
        raise SessionError(f"{path.name}: no {IMU_TYPE} or {FIX_TYPE} topic (it has {', '.join(sorted(topics))})")
    out: list = []
    t0 = None
    last_mag = None
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, msg, ros in reader.iter_decoded_messages(topics=wanted):
            t0 = msg.log_time if t0 is None else t0
            t = (msg.log_time - t0) / 1e9
            if channel.topic == mapping["mag"]:
                m = ros.magnetic_field
                last_mag = (m.x, m.y, m.z)
            elif channel.topic == mapping["imu"]:
                out.append(_imu(ros, t, last_mag))
            elif channel.topic == mapping["gnss"]:
                fix = _fix(ros, t)
                if fix is not None:
                    out.append(fix)
    return out, (t0 or 0) / 1e9, {k: v for k, v in mapping.items() if v}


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
    if not (math.isfinite(ros.latitude) and math.isfinite(ros.longitude)):
        return None
    cov = list(ros.position_covariance)
    h_acc = math.sqrt(cov[0] + cov[4]) if ros.position_covariance_type > 0 and cov[0] + cov[4] > 0 else math.nan
    return GnssFix(t=t, lat=ros.latitude, lon=ros.longitude, height=ros.altitude, h_acc=h_acc,
                   fix_type=0 if ros.status.status < 0 else 3, num_sv=0, t_device=_stamp(ros.header))


# -- export ----------------------------------------------------------------------------------
def _header(t_unix: float, frame: str) -> dict:
    sec = int(math.floor(t_unix))
    return {"stamp": {"sec": sec, "nanosec": int(round((t_unix - sec) * 1e9)) % 1_000_000_000}, "frame_id": frame}


def export_ros2(session: Session, out: Path) -> Path:
    """GNSS and IMU as recorded, and each estimator's track as ``/fieldnav/<name>/fix`` NavSatFix."""
    out.parent.mkdir(parents=True, exist_ok=True)
    epoch = session.epoch_offset
    frame = session.site().frame
    with open(out, "wb") as f:
        w = Ros2Writer(f)
        fix_s, imu_s = w.register_msgdef(FIX_TYPE, NAVSATFIX_DEF), w.register_msgdef(IMU_TYPE, IMU_DEF)
        for msg in session.inputs():
            when = epoch + msg.t
            if isinstance(msg, ImuSample):
                q = msg.quat or (1.0, 0.0, 0.0, 0.0)
                w.write_message("/imu", imu_s, {
                    "header": _header(when, "imu"), "orientation": {"w": q[0], "x": q[1], "y": q[2], "z": q[3]},
                    "orientation_covariance": [0.0] * 9 if msg.quat else [-1.0] + [0.0] * 8,
                    "angular_velocity": dict(zip("xyz", msg.gyr)), "angular_velocity_covariance": [0.0] * 9,
                    "linear_acceleration": dict(zip("xyz", msg.acc)), "linear_acceleration_covariance": [0.0] * 9,
                }, log_time=int(when * 1e9))
            elif isinstance(msg, GnssFix):
                var = msg.h_acc ** 2 / 2 if math.isfinite(msg.h_acc) else 0.0
                w.write_message("/gnss/fix", fix_s, _navsat(when, "gnss", msg.lat, msg.lon, msg.height,
                                                            (var, 0.0, var), msg.fix_type >= 2),
                                log_time=int(when * 1e9))
        for name, lst in session.estimates().items():
            for est in lst:
                lat, lon, h = frame.to_geodetic(est.e, est.n)
                when = epoch + est.t
                w.write_message(f"/fieldnav/{name}/fix", fix_s,
                                _navsat(when, name, float(lat), float(lon), float(h), est.cov, True),
                                log_time=int(when * 1e9))
        w.finish()
    return out


def _navsat(when, frame_id, lat, lon, alt, cov, ok) -> dict:
    ve, cen, vn = (c if math.isfinite(c) else 0.0 for c in cov)
    return {"header": _header(when, frame_id), "status": {"status": 0 if ok else -1, "service": 1},
            "latitude": lat, "longitude": lon, "altitude": alt,
            "position_covariance": [ve, cen, 0.0, cen, vn, 0.0, 0.0, 0.0, 0.0], "position_covariance_type": 3}


"""Pipeline items as Foxglove topics: the one mapping a recording (:class:`fieldnav.io.recorder.Recorder`)
and the live server (:mod:`fieldnav.engine.live`) share, so a live view and a file show the same
topics with the same schemas (:mod:`fieldnav.io.schemas`).

A subclass provides ``_msg(topic, schema, t, data)`` — where one message goes — and the state
set by :meth:`TopicMap._init_topics`: the site frame (for LocationFix), the epoch offset (host
monotonic → UTC) and the truth kept for the live error.
"""

from __future__ import annotations

import base64
import json
import math
from abc import ABC, abstractmethod
from collections import deque

from fieldnav.core.codec import encode
from fieldnav.core.messages import (
    Estimate,
    Gating,
    GnssFix,
    GroundTruth,
    ImuSample,
    RawBytes,
    Step,
    UwbPosition,
    UwbRanges,
)
from fieldnav.io.schemas import SCHEMAS

SENSOR_TOPICS = {ImuSample: "/imu", GnssFix: "/gnss", UwbRanges: "/uwb/ranges", UwbPosition: "/uwb/position"}
COLORS = {"eskf": (0.12, 0.47, 0.71), "fgo": (1.0, 0.5, 0.05), "pf": (0.17, 0.63, 0.17), "truth": (0.1, 0.1, 0.1),
          "gnss": (0.84, 0.15, 0.16), "uwb": (0.58, 0.4, 0.74)}


def ns(seconds: float) -> int:
    return max(0, int(round(seconds * 1e9)))


def stamp(seconds: float) -> dict:
    n = ns(seconds)
    return {"sec": n // 1_000_000_000, "nsec": n % 1_000_000_000}


def schema_bytes(schema: str) -> bytes:
    """A schema's JSON Schema document, as a channel registers it."""
    return json.dumps(SCHEMAS[schema]).encode()


def payload(data: dict) -> bytes:
    """One message's JSON, compact."""
    return json.dumps(data, separators=(",", ":")).encode()


class TopicMap(ABC):
    """Items → (topic, schema, time, JSON data) through ``_msg``."""

    def _init_topics(self, frame, epoch_offset: float, truth_map_hz: float = 5.0) -> None:
        self.frame = frame
        self.epoch_offset = epoch_offset
        self._truth: deque[tuple[float, float, float]] = deque(maxlen=6000)
        self._truth_map_dt = 1.0 / truth_map_hz
        self._last_truth_map = -math.inf

    @abstractmethod
    def _msg(self, topic: str, schema: str, t: float, data: dict) -> None:
        """Send one message of ``topic`` (``schema``, host time ``t``) where this map writes."""

    def _write(self, item) -> None:
        topic = SENSOR_TOPICS.get(type(item))
        if topic is not None:
            self._msg(topic, f"fieldnav.{type(item).__name__}", item.t, encode(item))
            if isinstance(item, GnssFix):
                self._fix("/map/gnss", item.t, item.lat, item.lon, item.height, item.h_acc ** 2, 0.0, item.h_acc ** 2,
                          "gnss")
            elif isinstance(item, UwbPosition):
                self._enu_fix("/map/uwb", item.t, item.e, item.n, (0.09, 0.0, 0.09), "uwb")
        elif isinstance(item, Estimate):
            self._estimate(item)
        elif isinstance(item, Gating):
            self._msg("/gating", "fieldnav.Gating", item.t, encode(item))
        elif isinstance(item, Step):
            self._msg("/pdr/steps", "fieldnav.Step", item.t, encode(item))
        elif isinstance(item, RawBytes):
            self._msg(f"/raw/{item.device}", "fieldnav.RawBytes", item.t, {
                "t": item.t, "device": item.device, "data_base64": base64.b64encode(item.data).decode("ascii")})
        elif isinstance(item, GroundTruth):
            self._msg("/truth", "fieldnav.GroundTruth", item.t, encode(item))
            self._truth.append((item.t, item.e, item.n))
            if item.t - self._last_truth_map >= self._truth_map_dt:
                self._last_truth_map = item.t
                self._enu_fix("/map/truth", item.t, item.e, item.n, (0.0, 0.0, 0.0), "truth")

    def _estimate(self, est: Estimate) -> None:
        self._msg(f"/estimates/{est.estimator}", "fieldnav.Estimate", est.t, encode(est))
        self._enu_fix(f"/map/{est.estimator}", est.t, est.e, est.n, est.cov, est.estimator)
        psi = est.psi if math.isfinite(est.psi) else 0.0
        yaw = math.pi / 2 - psi  # ENU yaw, counter-clockwise from east
        self._msg(f"/3d/{est.estimator}", "foxglove.PoseInFrame", est.t, {
            "timestamp": stamp(self.epoch_offset + est.t), "frame_id": "enu",
            "pose": {"position": {"x": est.e, "y": est.n, "z": 0.0},
                     "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(yaw / 2), "w": math.cos(yaw / 2)}}})
        err = self._error(est)
        if err is not None:
            self._msg("/errors", "fieldnav.Error", est.t, {"timestamp": stamp(self.epoch_offset + est.t), "t": est.t,
                                                           "estimator": est.estimator, "error": err})

    def _error(self, est: Estimate) -> float | None:
        tr = self._truth
        if len(tr) < 2 or not tr[0][0] <= est.t <= tr[-1][0]:
            return None
        lo, hi = 0, len(tr) - 1
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if tr[mid][0] <= est.t else (lo, mid)
        (t0, e0, n0), (t1, e1, n1) = tr[lo], tr[hi]
        w = (est.t - t0) / (t1 - t0) if t1 > t0 else 0.0
        return math.hypot(est.e - (e0 + w * (e1 - e0)), est.n - (n0 + w * (n1 - n0)))

    def _enu_fix(self, topic: str, t: float, e: float, n: float, cov, source: str) -> None:
        lat, lon, h = self.frame.to_geodetic(e, n, 0.0)
        self._fix(topic, t, float(lat), float(lon), float(h), cov[0], cov[1], cov[2], source)

    def _fix(self, topic, t, lat, lon, h, var_e, cov_en, var_n, source) -> None:
        finite = all(math.isfinite(v) for v in (var_e, cov_en, var_n))
        cov = [var_e, cov_en, 0.0, cov_en, var_n, 0.0, 0.0, 0.0, 0.0] if finite else [0.0] * 9
        r, g, b = COLORS.get(source, (0.5, 0.5, 0.5))
        self._msg(topic, "foxglove.LocationFix", t, {
            "timestamp": stamp(self.epoch_offset + t), "frame_id": source, "latitude": lat, "longitude": lon,
            "altitude": h, "position_covariance": cov, "position_covariance_type": 3 if finite else 0,
            "color": {"r": r, "g": g, "b": b, "a": 1.0}})

    def _log(self, t: float, text: str, name: str, level: int = 2) -> None:
        self._msg("/events", "foxglove.Log", t, {"timestamp": stamp(self.epoch_offset + t), "level": level,
                                                 "message": text, "name": name, "file": "", "line": 0})



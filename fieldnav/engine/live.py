"""Live Foxglove: the engine's inputs and outputs served over the Foxglove WebSocket protocol
(the Foxglove SDK's server), with the same topics and schemas as a recording.

Bound to 127.0.0.1 only unless the operator asks for another address: over SSH it is reached
with ``ssh -L 8765:localhost:8765 pi`` and Foxglove's "Open connection" to ws://localhost:8765.
Serving must not slow the pipeline: the engine hands each item to :meth:`LiveServer.offer` (a
bounded queue: the oldest are dropped, and counted, if publishing falls behind) and the engine
server publishes them between pumps; the SDK keeps a bounded backlog per client and drops the
oldest messages for one that is slow, so a slow client never holds the engine up.
"""

from __future__ import annotations

import ipaddress
import json
import math
import time
from collections import deque

from fieldnav.core.messages import Decision, Estimate, Gating, ImuSample
from fieldnav.core.site import Site
from fieldnav.io.recorder import footprints_geojson, site_scene
from fieldnav.io.topics import TopicMap, ns, payload, schema_bytes, stamp

SITE_EVERY_S = 5.0  # the site's footprints and scene again, for a client that joined since
LIVE_HZ = 5.0  # IMU samples, each back-end's estimates and accepted gatings served at most this often


class LiveError(ValueError):
    """The server cannot start as asked; one line for the operator."""


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class LiveServer(TopicMap):
    def __init__(self, site: Site, port: int = 8765, host: str = "127.0.0.1", remote: bool = False,
                 epoch_offset: float | None = None, queue: int = 20000, backlog: int = 1024) -> None:
        if not is_loopback(host) and not remote:
            raise LiveError(f"--foxglove-host {host} is not this machine's loopback: the live server would be open "
                            "to the network (add --foxglove-remote to mean it; over SSH use ssh -L instead)")
        import foxglove

        self._init_topics(site.frame, time.time() - time.monotonic() if epoch_offset is None else epoch_offset)
        self.site = site
        self._fg = foxglove
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name="fieldnav", host=host, port=port, context=self._ctx,
                                                message_backlog_size=backlog)
        except Exception as exc:  # noqa: BLE001 (the SDK raises its own error types for a busy port)
            raise LiveError(f"cannot serve Foxglove on {host}:{port}: {exc}") from None
        self.port = self.server.port
        self._channels: dict[str, object] = {}
        self._pending: deque = deque(maxlen=queue)
        self.dropped = 0  # offered but pushed out of a full queue
        self.thinned = 0  # above LIVE_HZ, not published
        self.published = 0
        self._last: dict[str, float] = {}
        self._site_at = -float("inf")

    def offer(self, item) -> None:
        """An input or output of the pipeline (any thread; cheap): published at the next
        :meth:`publish`. The IMU's samples, each back-end's estimates and its accepted gating
        decisions per source are thinned to ``LIVE_HZ`` (rejections all go; a recording keeps
        everything): a screen needs no more (a walker moves 0.3 m between two), and at full rate serving cost
        the engine 8 % of a core, at 10 Hz 3.1 %."""
        key = "imu" if isinstance(item, ImuSample) else item.estimator if isinstance(item, Estimate) else \
            f"{item.estimator}/{item.source}" if isinstance(item, Gating) and item.decision is Decision.ACCEPTED else None
        if key is not None:
            if item.t - self._last.get(key, -math.inf) < 1.0 / LIVE_HZ:
                self.thinned += 1
                return
            self._last[key] = item.t
        if len(self._pending) == self._pending.maxlen:
            self.dropped += 1
        self._pending.append(item)

    def publish(self, now: float | None = None) -> int:
        """Everything offered since the last call, and the site every few seconds."""
        now = time.monotonic() if now is None else now
        if now - self._site_at >= SITE_EVERY_S:
            self._site_at = now
            self._msg("/site/footprints", "foxglove.GeoJSON", now, {"geojson": json.dumps(footprints_geojson(self.site))})
            self._msg("/3d/site", "foxglove.SceneUpdate", now, site_scene(self.site, stamp(self.epoch_offset + now)))
        n = 0
        while self._pending:
            self._write(self._pending.popleft())
            n += 1
        self.published += n
        return n

    def event(self, t: float, text: str, kind: str, level: int = 2) -> None:
        self._log(t, text, kind, level)

    def close(self) -> None:
        self.server.stop()

    def _msg(self, topic: str, schema: str, t: float, data: dict) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            sch = self._fg.Schema(name=schema, encoding="jsonschema", data=schema_bytes(schema))
            ch = self._fg.Channel(topic, schema=sch, message_encoding="json", context=self._ctx)
            self._channels[topic] = ch
        ch.log(payload(data), log_time=ns(self.epoch_offset + t))

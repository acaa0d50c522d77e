"""Live Foxglove: a WebSocket client subscribes during a walk and gets the recording's topics."""

import json
import struct

import pytest

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import GroundTruth
from fieldnav.engine.live import LiveError, LiveServer
from fieldnav.engine.settings import PipelineSettings
from fieldnav.sensing.pdr import PdrConfig
from fieldnav.simulator import simulate

websockets = pytest.importorskip("websockets.sync.client")


def _walk(seconds):
    run = simulate("seamless", 0)
    st = PipelineSettings(estimators=["eskf", "pf"], pdr=PdrConfig(k=0.45))
    pipe = st.build(run.site, MapConstraint(run.site))
    items = []
    for m in run.messages():
        if m.t > seconds:
            break
        items.append(m)
        if not isinstance(m, GroundTruth):
            items += pipe.push(m)
    return run, items


def _recorded_schemas(tmp_path, run, items):
    from fieldnav.io.recorder import Labels, Recorder
    from fieldnav.io.sessions import open_session

    rec = Recorder(tmp_path / "s.mcap", run.site, PipelineSettings(), Labels("s"), epoch_offset=1.8e9, start_t=0.0)
    for it in items:
        rec.write(it)
    rec.close()
    from mcap.reader import make_reader

    with open(tmp_path / "s.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    open_session(tmp_path / "s.mcap")  # a valid session
    return {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}


def test_a_client_subscribes_during_a_walk_and_gets_each_topic_with_the_recordings_schema(tmp_path):
    run, items = _walk(40.0)
    live = LiveServer(run.site, port=0)
    try:
        half = len(items) // 2
        for it in items[:half]:
            live.offer(it)
        live.publish()  # the channels exist (advertised to a client that connects now)
        with websockets.connect(f"ws://127.0.0.1:{live.port}",
                                subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"]) as ws:
            channels, deadline = {}, 0
            while deadline < 200:
                deadline += 1
                msg = ws.recv(timeout=5)
                if isinstance(msg, str) and json.loads(msg).get("op") == "advertise":
                    for ch in json.loads(msg)["channels"]:
                        channels[ch["id"]] = ch
                    if any(c["topic"] == "/map/eskf" for c in channels.values()):
                        break
            subs = {i: ch for i, ch in enumerate(channels.values(), 1)}
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": i, "channelId": ch["id"]}
                                                                     for i, ch in subs.items()]}))
            import time

            time.sleep(0.3)
            for it in items[half:]:
                live.offer(it)
            live.publish(now=time.monotonic() + 10.0)  # the site again, as every few seconds
            got: dict[str, dict] = {}
            try:
                while True:
                    msg = ws.recv(timeout=2)
                    if isinstance(msg, bytes) and msg[0] == 1:
                        sub, _t = struct.unpack_from("<IQ", msg, 1)
                        got.setdefault(subs[sub]["topic"], json.loads(msg[13:]))
            except TimeoutError:
                pass
    finally:
        live.close()
    recorded = _recorded_schemas(tmp_path, run, items)
    for topic in ("/imu", "/gnss", "/uwb/ranges", "/estimates/eskf", "/map/eskf", "/map/pf", "/3d/eskf", "/gating",
                  "/pdr/steps", "/map/gnss", "/site/footprints", "/3d/site"):
        assert topic in got, (topic, sorted(got))
        ch = next(c for c in channels.values() if c["topic"] == topic)
        assert ch["schemaName"] == recorded[topic] and ch["encoding"] == "json", topic
    assert {"latitude", "longitude", "position_covariance"} <= set(got["/map/eskf"])
    assert live.dropped == 0 and live.published + live.thinned == len(items) and live.thinned > len(items) // 2


def test_the_live_server_refuses_a_network_address_unless_asked(demo_site):
    with pytest.raises(LiveError, match="not this machine's loopback"):
        LiveServer(demo_site, port=0, host="0.0.0.0")
    live = LiveServer(demo_site, port=0, host="localhost")
    live.close()


def test_a_full_queue_drops_the_oldest_and_counts_them(demo_site):
    live = LiveServer(demo_site, port=0, queue=10)
    try:
        run, items = _walk(10.0)
        kept = [it for it in items if type(it).__name__ not in ("ImuSample", "Estimate")][:25]
        for it in kept:
            live.offer(it)
        assert len(kept) == 25 and live.dropped == 15 and live.publish() == 10
    finally:
        live.close()

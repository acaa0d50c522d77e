"""Recording, reading, replaying and repairing sessions."""

import errno
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from fieldnav.engine.runner import replay, run_into, simulated_inputs
from fieldnav.engine.settings import PipelineSettings
from fieldnav.io.recorder import Labels, Recorder, RecorderError
from fieldnav.io.sessions import SessionError, list_sessions, open_session, recover

FOXGLOVE_NAMES = {"foxglove.LocationFix", "foxglove.PoseInFrame", "foxglove.GeoJSON", "foxglove.Log",
                  "foxglove.SceneUpdate"}


def record_sim(path: Path, scenario="indoor", seed=0, duration=60.0, **kw):
    run, msgs = simulated_inputs(scenario, seed, duration)
    settings = PipelineSettings()
    settings.pdr.k = 0.43  # an operator profile's K
    rec = Recorder(path, run.site, settings, Labels("t", scenario, "tester", k=0.43), epoch_offset=1.8e9,
                   start_t=0.0, **kw)
    rec.marker(1.0, "start of loop")
    return run, run_into(msgs, settings.build(run.site), rec)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    path = tmp_path_factory.mktemp("s") / "walk.mcap"
    run, res = record_sim(path, "seamless", 1, 90.0)
    return path, run, res


def test_every_channel_has_a_known_schema_and_every_message_validates(session):
    path, _, res = session
    assert res.stop_reason is None and res.seconds > 89
    validators = {}
    topics = set()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema"
            assert schema.name in FOXGLOVE_NAMES or schema.name.startswith("fieldnav.")
            validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
        for ch in summary.channels.values():
            assert ch.message_encoding == "json" and ch.schema_id in validators
        for schema, channel, msg in reader.iter_messages():
            validators[schema.id].validate(json.loads(msg.data))
            topics.add(channel.topic)
    for t in ("/imu", "/gnss", "/uwb/ranges", "/truth", "/pdr/steps", "/gating", "/errors", "/events", "/map/gnss",
              "/map/eskf", "/map/fgo", "/map/pf", "/3d/eskf", "/3d/site", "/site/footprints", "/estimates/pf"):
        assert t in topics, t


def test_labels_settings_and_site_travel_with_the_session(session):
    path, run, _ = session
    s = open_session(path)
    assert s.labels["name"] == "t" and s.labels["scenario"] == "seamless" and s.labels["operator"] == "tester"
    assert float(s.labels["k"]) == 0.43 and s.labels["k_unit"] == "m/s2"
    assert s.settings["pdr"]["k"] == 0.43 and s.settings["estimators"] == ["eskf", "fgo", "pf"]
    site = s.site()
    assert site.allowed_id == run.site.allowed_id and [a.id for a in site.anchors] == [a.id for a in run.site.anchors]
    assert s.complete
    info = list_sessions(path.parent)[0]
    assert info.health == "ok" and info.duration > 89 and info.sensors["imu"] == 9000


def test_replay_reproduces_the_estimates_bit_for_bit(session, tmp_path):
    path, _, _ = session
    out = tmp_path / "replay.mcap"
    replay(open_session(path), out)
    a, b = open_session(path).estimates(), open_session(out).estimates()
    assert a.keys() == b.keys() == {"eskf", "fgo", "pf"}
    for name in a:
        assert len(a[name]) == len(b[name]) > 100
        for x, y in zip(a[name], b[name]):
            assert (x.t, x.e, x.n, x.cov, x.status) == (y.t, y.e, y.n, y.cov, y.status)
    changed = tmp_path / "changed.mcap"
    replay(open_session(path), changed, ["eskf"], ["pdr.k=0.40"])
    c = open_session(changed)
    assert set(c.estimates()) == {"eskf"} and c.settings["pdr"]["k"] == 0.40
    assert c.estimates()["eskf"][-1].e != a["eskf"][-1].e


def _durable_seconds(path, scratch) -> float:
    """Seconds of messages a reader can already get from a file still being written."""
    shutil.copyfile(path, scratch)
    try:
        times = [t for _, _, t in open_session(scratch).messages()]
    except SessionError:  # nothing written yet
        return 0.0
    return (times[-1] - times[0]) / 1e9 if len(times) > 1 else 0.0


def test_killed_recording_is_recovered(tmp_path):
    """kill -9 mid-walk: everything the recorder had flushed survives `recover`. The test waits for
    data on disk instead of a wall-clock sleep, so a loaded machine only makes it slower."""
    out = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "fieldnav", "record", "--headless", "--simulate", "indoor",
                             "--duration", "600", "--name", "kill", "-o", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("recording"), line + proc.stderr.read()
        deadline, seen = time.monotonic() + 120, 0.0
        while seen < 3.0:
            assert time.monotonic() < deadline, f"only {seen:.1f} s on disk after 120 s"
            time.sleep(0.5)
            seen = _durable_seconds(out, tmp_path / "peek.bin")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert out.stat().st_size > 0
    assert list_sessions(tmp_path)[0].health.startswith("DAMAGED")
    with pytest.raises(SessionError):
        recover(tmp_path / "nothing.mcap")
    r = recover(out)
    assert r.seconds >= seen, (r.seconds, seen)
    assert r.backup.exists()
    s = open_session(out)
    assert s.complete and len(list(s.inputs())) > 200
    assert list_sessions(tmp_path)[0].health == "ok"


def test_free_space_below_reserve_stops_cleanly(tmp_path, monkeypatch):
    free = {"bytes": 10 * 2**20}
    real = shutil.disk_usage

    def fake(path):
        u = real(path)
        free["bytes"] -= 2000
        return u._replace(free=max(0, free["bytes"]))

    monkeypatch.setattr(shutil, "disk_usage", fake)
    path = tmp_path / "full.mcap"
    _, res = record_sim(path, duration=120.0, reserve_mib=2.0, flush_every=0.0)
    assert res.stop_reason and "free disk space" in res.stop_reason
    s = open_session(path)
    assert s.complete and len(list(s.inputs())) > 100


def test_disk_full_error_leaves_a_valid_file(tmp_path, monkeypatch):
    path = tmp_path / "enospc.mcap"
    real_write = os.write
    written = {"n": 0}

    def write(fd, data):
        if fd == target["fd"]:
            if written["n"] + len(data) > 400_000:
                raise OSError(errno.ENOSPC, "No space left on device")
            written["n"] += len(data)
        return real_write(fd, data)

    target = {"fd": -1}
    real_open = os.open

    def opener(p, flags, mode=0o777):
        fd = real_open(p, flags, mode)
        if str(p) == str(path):
            target["fd"] = fd
        return fd

    monkeypatch.setattr(os, "open", opener)
    monkeypatch.setattr(os, "write", write)
    _, res = record_sim(path, duration=120.0, flush_every=0.0)
    monkeypatch.undo()
    assert res.stop_reason == "the disk filled up"
    s = open_session(path)  # readable without summary: a valid MCAP ending in a footer
    assert path.read_bytes()[-8:] == b"\x89MCAP0\r\n"
    assert len(list(s.inputs())) > 100


def test_real_tmpfs_that_fills(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mnt)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        for reserve in (0.5, 0.0):  # clean stop at the reserve; and the disk really filling
            path = mnt / f"r{reserve}.mcap"
            _, res = record_sim(path, duration=200.0, reserve_mib=reserve)
            assert res.stop_reason, reserve
            s = open_session(path)
            assert len(list(s.inputs())) > 100, reserve
            path.unlink()
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_recording_refuses_to_start_without_space(tmp_path, monkeypatch):
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=10 * 2**20))
    run, _ = simulated_inputs("indoor", 0, 1.0)
    with pytest.raises(RecorderError, match="MiB free"):
        Recorder(tmp_path / "x.mcap", run.site, PipelineSettings(), Labels("x"))
    assert not (tmp_path / "x.mcap").exists()


def test_bad_labels_and_files_get_one_line_errors(tmp_path):
    with pytest.raises(RecorderError):
        Labels("x", scenario="mall")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap at all")
    with pytest.raises(SessionError):
        open_session(bad)
    res = subprocess.run([sys.executable, "-m", "fieldnav", "replay", str(bad), "-o", str(tmp_path / "o.mcap")],
                         capture_output=True, text=True)
    assert res.returncode == 2 and "Traceback" not in res.stderr and "bad.mcap" in res.stderr


def test_a_cut_off_copy_is_read_up_to_the_cut(session, tmp_path):
    """A session cut off anywhere (a copy interrupted, a card pulled): reading it yields what is
    there or one SessionError, never a library error — cut inside a record's length field the
    mcap reader raised struct.error, and replay, export and eval died with a traceback."""
    path, _, _ = session
    data = path.read_bytes()
    read = []
    for frac in (0.02, 0.1, 0.25, 0.5, 0.75, 0.9, 0.999):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        for n in range(0, 9):  # and every byte offset within a record header near there
            cut.write_bytes(data[: int(len(data) * frac) + n])
            try:
                s = open_session(cut)
            except SessionError:
                continue
            assert not s.complete
            if n == 0:
                read.append(len(list(s.inputs())))
            else:  # to the cut, decoding only a small topic: the cut, not the decoding, is the test
                list(s.messages(topics=["/events"]))
    assert read and max(read) > 1000
    cut.write_bytes(data[: len(data) // 2 + 3])
    res = subprocess.run([sys.executable, "-m", "fieldnav", "replay", str(cut), "-o", str(tmp_path / "o.mcap")],
                         capture_output=True, text=True)
    assert res.returncode == 0 and "Traceback" not in res.stderr and "incomplete" in res.stderr, res.stderr
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(SessionError, match="empty"):
        open_session(empty)
    # A folder that cannot be made is one line too (here: below a file).
    res = subprocess.run([sys.executable, "-m", "fieldnav", "export", str(path), "--format", "tum", "-o",
                          str(empty / "out")], capture_output=True, text=True)
    assert res.returncode == 1 and "Traceback" not in res.stderr and "empty.mcap/out" in res.stderr, res.stderr


def test_nan_survives_the_round_trip():
    from fieldnav.core.codec import decode, encode
    from fieldnav.core.messages import GnssFix

    fix = GnssFix(1.0, 60.0, 24.0, 10.0, math.nan)
    back = decode("GnssFix", json.loads(json.dumps(encode(fix))))
    assert math.isnan(back.h_acc) and back.lat == fix.lat


def test_foxglove_layout_shows_recorded_topics(session):
    """The shipped layout's panels (Map, 3D, Plot, Log) all point at topics sessions contain."""
    import re

    path, _, _ = session
    layout = json.loads((Path(__file__).parent.parent / "maps" / "foxglove_layout.json").read_text())
    panels = layout["configById"]
    assert {k.split("!")[0] for k in panels} == {"map", "3D", "Plot", "RosOut"}
    wanted = set()
    for cfg in panels.values():
        wanted |= set(cfg.get("topicColors", {})) | set(cfg.get("topics", {}))
        wanted |= {re.match(r"(/[\w/]+)", p["value"]).group(1) for p in cfg.get("paths", [])}
        wanted |= {cfg[k] for k in ("followTopic", "topicToRender") if k in cfg}
    with open(path, "rb") as f:
        recorded = {ch.topic for ch in make_reader(f).get_summary().channels.values()}
    assert wanted <= recorded, wanted - recorded


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "fieldnav", *map(str, args)], capture_output=True, text=True)


def test_replay_never_overwrites_its_session_or_an_existing_file(session, tmp_path):
    """`replay X -o X` used to overwrite the recording; an existing -o was replaced silently."""
    path, _, _ = session
    before = path.read_bytes()
    res = _cli("replay", path, "-o", path)
    assert res.returncode == 2 and "is the session being replayed" in res.stderr and "Traceback" not in res.stderr
    assert path.read_bytes() == before
    out = tmp_path / "other.mcap"
    out.write_bytes(b"keep me")
    res = _cli("replay", path, "-o", out, "--estimators", "eskf")
    assert res.returncode == 2 and "exists" in res.stderr and "--force" in res.stderr
    assert out.read_bytes() == b"keep me"
    res = _cli("replay", path, "-o", out, "--estimators", "eskf", "--force")
    assert res.returncode == 0, res.stderr
    s = open_session(out)
    assert s.complete and s.settings["estimators"] == ["eskf"]
    assert not list(tmp_path.glob(".*.partial"))


def test_a_failed_run_keeps_the_file_it_was_to_replace(tmp_path):
    """A run that fails part way (here: its input breaks) used to leave a truncated file where the
    old output had been; now the old one stays and nothing half-made is left."""
    out = tmp_path / "old.mcap"
    record_sim(out, duration=5.0)
    before = out.read_bytes()
    run, msgs = simulated_inputs("indoor", 0, 30.0)

    def breaking():
        for i, m in enumerate(msgs):
            if i == 2000:
                raise OSError("the USB stick went away")
            yield m

    rec = Recorder(out, run.site, PipelineSettings(), Labels("t", "indoor"), start_t=0.0, overwrite=True)
    with pytest.raises(OSError):
        run_into(breaking(), PipelineSettings().build(run.site), rec)
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.mcap"]
    with pytest.raises(RecorderError, match="exists"):
        Recorder(out, run.site, PipelineSettings(), Labels("t", "indoor"), start_t=0.0)


def test_record_refuses_an_existing_output(tmp_path):
    out = tmp_path / "taken.mcap"
    out.write_bytes(b"someone's walk")
    res = _cli("record", "--headless", "--simulate", "indoor", "--fast", "--duration", "5", "-o", out)
    assert res.returncode != 0 and "exists" in res.stderr and "Traceback" not in res.stderr
    assert out.read_bytes() == b"someone's walk"


def test_recover_refuses_a_file_without_a_session(tmp_path):
    """`sessions recover empty.mcap` used to say "recovered 0 messages", exit 0 and write a
    non-session over the file."""
    for name, data in (("empty.mcap", b""), ("junk.mcap", b"\x89MCAP0\r\n" + bytes(64))):
        f = tmp_path / name
        f.write_bytes(data)
        res = _cli("sessions", "recover", f)
        assert res.returncode == 2 and "nothing to recover" in res.stderr and "Traceback" not in res.stderr
        assert f.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.mcap", "junk.mcap"]


def test_settings_out_of_range_are_refused_in_one_line(session, tmp_path):
    """`--set pf.n=0` used to end in `math domain error` and a 0-byte file."""
    from fieldnav.engine.settings import SettingsError

    for bad, words in (("pf.n=0", "pf.n must be at least 10"), ("pf.n=-5", "at least 10"),
                       ("eskf.gnss.white_sigma=-1", "more than 0"), ("pf.gnss_outlier=2", "between 0.0 and 1.0"),
                       ("fgo.lag=nan", "finite"), ("pdr.band=3,1", "the first smaller")):
        with pytest.raises(SettingsError, match=words):
            PipelineSettings().with_overrides([bad])
    path, _, _ = session
    out = tmp_path / "o.mcap"
    res = _cli("replay", path, "-o", out, "--set", "pf.n=0")
    assert res.returncode == 2 and "pf.n must be at least 10, not 0" in res.stderr and "Traceback" not in res.stderr
    assert not out.exists()


def test_simulated_recording_takes_the_site_it_is_given_or_refuses(tmp_path):
    """`record --headless --simulate` used to ignore --site: a bad TOML, a missing file and a
    folder all recorded the demo site with rc 0."""
    (tmp_path / "bad.toml").write_text("junk = [")
    for site, words in ((tmp_path / "bad.toml", "not valid TOML"), (tmp_path / "none.toml", "cannot read"),
                        (tmp_path, "cannot read")):
        out = tmp_path / "o.mcap"
        res = _cli("record", "--headless", "--simulate", "indoor", "--fast", "--duration", "3", "--site", site, "-o", out)
        assert res.returncode == 2 and words in res.stderr and "Traceback" not in res.stderr, res.stderr
        assert not out.exists()


def test_a_folder_for_a_file_and_a_file_for_a_folder_are_named(session, tmp_path):
    path, _, _ = session
    res = _cli("eval", tmp_path)
    assert res.returncode == 2 and "is a folder" in res.stderr
    res = _cli("sessions", path)
    assert res.returncode == 2 and "is a file" in res.stderr
    res = _cli("export", path, "--format", "tum", "-o", path)
    assert res.returncode == 2 and "is a file" in res.stderr
    res = _cli("eval", path, "--json", tmp_path)
    assert res.returncode == 2 and "is a folder" in res.stderr and res.stdout == ""


def test_set_help_lists_every_setting_with_its_range():
    res = _cli("replay", "any.mcap", "-o", "out.mcap", "--set", "help")
    assert res.returncode == 0, res.stderr
    assert "pf.n = 2000   (10 … None)" not in res.stdout and "pf.n = 2000   (≥ 10)" in res.stdout
    assert "eskf.gnss.white_sigma = 0.6   (> 0)" in res.stdout and "pf.gnss_outlier = 0.05   (0.0 … 1.0)" in res.stdout


def test_long_commands_show_progress_on_a_terminal_and_nothing_in_a_pipe(session, tmp_path):
    """`replay` draws a bar on a terminal's stderr; piped, stderr stays empty for scripts."""
    import os
    import pty

    path, _, _ = session
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "fieldnav", "replay", str(path), "--estimators", "eskf", "-o",
                             str(tmp_path / "a.mcap")], stdout=subprocess.PIPE, stderr=slave,
                            env={**os.environ, "COLUMNS": "100"})
    os.close(slave)
    seen = b""
    while True:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed its end
            break
        if not chunk:
            break
        seen += chunk
    proc.wait(timeout=120)
    os.close(master)
    assert proc.returncode == 0 and b"replay" in seen and b"s of walk" in seen, seen[-300:]
    piped = _cli("replay", path, "--estimators", "eskf", "-o", tmp_path / "b.mcap")
    assert piped.returncode == 0 and piped.stderr == ""

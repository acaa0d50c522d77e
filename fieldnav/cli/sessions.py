"""Session commands: ``record --headless``, ``replay``, ``sessions``, ``eval``, ``export``, ``import``.

Part of the composition root (see :mod:`fieldnav.cli`): device recording wires the drivers in
here, lazily, so the headless core itself never imports them.
"""

from __future__ import annotations

import argparse
import select
import signal
import sys
import threading
import time
from pathlib import Path

from fieldnav.cli import SITE_HELP

SESSIONS_DIR = Path("sessions")


def _default_name(args: argparse.Namespace) -> None:
    """A session without --name is named for what it is and when it began: `sessions` listed
    every headless recording as "session"."""
    if not args.name:
        what = f"{args.simulate} simulated (seed {args.seed})" if args.simulate else (args.scenario or "walk")
        args.name = f"{what} {time.strftime('%Y-%m-%d %H:%M')}"


def _session_path(args: argparse.Namespace) -> Path:
    if args.output:
        return Path(args.output)
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in args.name)
    return SESSIONS_DIR / f"{time.strftime('%Y%m%d-%H%M%S')}-{safe}.mcap"


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(signum, frame):  # noqa: ARG001
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def _cmd_record(args: argparse.Namespace) -> int:
    if not args.headless:
        print("fieldnav record: the app records interactively; use --headless here", file=sys.stderr)
        return 2
    _default_name(args)
    return _record_simulated(args) if args.simulate else _record_with_engine(args)


def _record_simulated(args: argparse.Namespace) -> int:
    """A simulated walk, in this process: paced like devices, or --fast."""
    from fieldnav.engine.runner import calibrated_k, paced, run_into, simulated_inputs
    from fieldnav.io.recorder import Labels, Recorder, RecorderError

    settings = _simulated_settings(args)
    if settings is None:
        return 2
    stop = threading.Event()
    _stop_on_signals(stop)
    run, msgs = simulated_inputs(args.simulate, args.seed, args.duration)
    settings.pdr.k = calibrated_k(args.seed)  # as the operator would: a taped 30 m walk first
    if not args.fast:
        msgs = paced(msgs)
    labels = Labels(args.name, args.scenario or args.simulate, args.operator, args.notes, settings.pdr.k,
                    settings.pdr.k_unit, {"simulator": {"scenario": args.simulate, "seed": args.seed}})
    path = _session_path(args)
    try:
        rec = Recorder(path, run.site, settings, labels, epoch_offset=time.time(), start_t=0.0, overwrite=args.force)
    except RecorderError as exc:
        print(f"fieldnav record: {exc}", file=sys.stderr)
        return 1
    print(f"recording {path} (simulated {args.simulate}); Ctrl-C stops", flush=True)
    from fieldnav.core.progress import walk_progress

    end = float(run.truth.t[-1]) if args.duration is None else min(float(args.duration), float(run.truth.t[-1]))
    with walk_progress("record", 0.0, end, quiet=not args.fast) as on_input:
        res = run_into(msgs, settings.build(run.site), rec, stop, on_input=on_input)
    print(f"{path}: {res.seconds:.1f} s, {res.inputs} inputs, {res.outputs} outputs, "
          f"{path.stat().st_size / 2**20:.1f} MiB")
    if res.stop_reason:
        print(f"fieldnav record: {res.stop_reason}; the file is complete up to there", file=sys.stderr)
        return 1
    return 0


def _simulated_settings(args: argparse.Namespace):
    """The settings of a simulated recording (None, said why in one line, when they cannot be)."""
    from fieldnav.core.site import DEMO_SITE, load_site
    from fieldnav.engine.settings import PipelineSettings, SettingsError, start_point

    try:
        settings = PipelineSettings(estimators=args.estimators.split(",")).with_overrides(args.set or [])
        site = load_site(args.site)  # a missing or broken file is one line (SiteError), not the demo site
        if Path(site.path).resolve() != DEMO_SITE.resolve():
            raise SettingsError(f"--simulate walks the demo world's routes and cannot walk {args.site}; "
                                "record it with its devices, or drop --site")
        if args.start:
            settings.start = start_point(site, args.start, args.start_sd)
    except SettingsError as exc:
        print(f"fieldnav record: {exc}", file=sys.stderr)
        return None
    return settings


def _record_with_engine(args: argparse.Namespace) -> int:
    """Devices (or --emulate): a thin client of the engine, started if none runs (and then
    stopped with the recording). Ctrl-C, SIGTERM or --duration stop the recording; lines typed
    meanwhile become event markers."""
    from fieldnav.engine.server import EngineClient, engine_alive, spawn_engine

    spawned = not engine_alive()
    if spawned:
        spawn_engine((["--demo"] if args.emulate else []) + ["--site", args.site, "--sessions", str(SESSIONS_DIR)])
    client = EngineClient()  # subscribed: the devices' events are printed as they come
    try:
        return _record_through(client, args, spawned)
    finally:
        if spawned and client.connected:  # an engine this command started ends with it, unless the app uses it
            client.request({"cmd": "shutdown", "alone": True})
        client.close()


def _record_through(client, args: argparse.Namespace, spawned: bool) -> int:
    """Check the devices, select the estimators, record until stopped, stop the recording: the
    exit status."""
    snap = _first_snapshot(client)
    if snap is not None and not snap.get("devices"):
        # The engine takes the devices that answer when it starts: recording now would keep an
        # empty file, however long the walk.
        again = "run this again" if spawned else "`fieldnav engine --stop`, then run this again"
        print(f"fieldnav record: no devices answered when the engine started; plug them in, {again} "
              "(`fieldnav devices` lists what answers), or add --emulate", file=sys.stderr)
        return 2
    if args.estimators != "eskf,fgo,pf":
        reply = client.request({"cmd": "select_estimators", "estimators": args.estimators.split(",")})
        if not reply["ok"]:
            print(f"fieldnav record: {reply['message']}", file=sys.stderr)
            return 2
    stop = threading.Event()
    _stop_on_signals(stop)
    labels = {"name": args.name, "scenario": args.scenario or "other", "operator": args.operator, "notes": args.notes}
    cmd = {"cmd": "start_recording", "labels": labels, "raw": args.raw, "force": args.force}
    if args.start:
        cmd.update(start=args.start, start_sd=args.start_sd)
    if args.output:
        cmd["path"] = str(Path(args.output).resolve())
    reply = client.request(cmd)
    if not reply["ok"]:
        print(f"fieldnav record: {reply['message']}", file=sys.stderr)
        return 1
    print(f"{reply['message']} (in the engine); Ctrl-C stops; type a line + Enter for an event marker", flush=True)
    if not _while_recording(client, stop, args.duration):
        print("fieldnav record: the engine went away", file=sys.stderr)
        return 1
    reply = client.request({"cmd": "stop_recording"})
    print(reply["message"])
    return 0 if reply["ok"] else 1


def _while_recording(client, stop: threading.Event, duration: float | None) -> bool:
    """Until stopped (or ``duration`` s): typed lines become markers, the devices' events are
    printed. False when the engine went away."""
    from fieldnav.engine.engine import RECORDED_EVENTS

    end = time.monotonic() + duration if duration else None
    while not stop.is_set() and (end is None or time.monotonic() < end):
        if sys.stdin and sys.stdin.isatty():
            ready, _, _ = select.select([sys.stdin], [], [], 0.5)
            if ready:
                line = sys.stdin.readline().strip()
                if line:
                    print("  " + client.request({"cmd": "marker", "text": line})["message"], flush=True)
        else:
            stop.wait(0.5)
        for ev in client.events():
            if ev.get("kind") in RECORDED_EVENTS:
                print(f"  {ev['text']}", flush=True)
        if not client.connected:
            return False
    return True


def open_recorded(path):
    """The session at ``path``, telling the operator when its recorder never closed it (power
    lost, killed): what is there is read, and ``sessions recover`` makes the file whole."""
    from fieldnav.io.sessions import open_session

    s = open_session(path)
    if not s.complete:
        print(f"fieldnav: {s.path.name} is incomplete (its recorder did not close it); reading what is there. "
              f"`fieldnav sessions recover {path}` repairs the file", file=sys.stderr)
    return s


def _first_snapshot(client, wait: float = 2.0) -> dict | None:
    """The engine's first snapshot to a new subscriber (it sends one about ten times a second)."""
    end = time.monotonic() + wait
    while time.monotonic() < end and client.connected:
        snap, _ = client.snapshot()
        if snap is not None:
            return snap
        time.sleep(0.05)
    return None


def _cmd_replay(args: argparse.Namespace) -> int:
    from fieldnav.engine.runner import replay

    s = open_recorded(args.session)
    est = args.estimators.split(",") if args.estimators else None
    inputs = None
    if args.from_raw:
        from drivers.capture import inputs_from_raw

        inputs, counts = inputs_from_raw(s)
        print(f"{s.path.name}: decoded again from its raw bytes: " + ", ".join(f"{k} {n} messages" for k, n in counts.items()))
    res = replay(s, Path(args.output), est, args.set or [], overwrite=args.force, quiet=False, inputs=inputs)
    print(f"{args.output}: replayed {res.inputs} inputs, {res.outputs} outputs over {res.seconds:.1f} s")
    if res.stop_reason:
        print(f"fieldnav replay: {res.stop_reason}", file=sys.stderr)
        return 1
    return 0


def _cmd_sessions(args: argparse.Namespace) -> int:
    from fieldnav.io.sessions import list_sessions, recover

    words = list(args.words)
    if words[:1] == ["recover"]:
        if len(words) != 2:
            print("usage: fieldnav sessions recover FILE", file=sys.stderr)
            return 2
        r = recover(words[1])
        print(f"{words[1]}: recovered {r.messages} messages, {r.seconds:.1f} s; the damaged original is {r.backup}")
        return 0
    if words[:1] == ["list"]:
        words = words[1:]
    folder = Path(words[0] if words else SESSIONS_DIR)
    if folder.is_file():
        print(f"fieldnav sessions: {folder} is a file: `fieldnav sessions` lists a folder; "
              f"`fieldnav eval {folder}` scores that session, `fieldnav sessions recover {folder}` repairs it", file=sys.stderr)
        return 2
    if not folder.is_dir():
        print(f"fieldnav sessions: {folder}: no such folder", file=sys.stderr)
        return 2
    infos = list_sessions(folder)
    if not infos:
        print(f"no sessions in {folder}/")
        return 0
    print(f"{'file':<40} {'name':<20} {'scenario':<9} {'operator':<10} {'duration':>8} {'MiB':>6}  sensors / health")
    for i in infos:
        sensors = ", ".join(f"{k} {v}" for k, v in i.sensors.items())
        print(f"{i.path.name:<40} {i.name[:20]:<20} {i.scenario:<9} {i.operator[:10]:<10} {i.duration:>7.0f}s "
              f"{i.size / 2**20:>6.1f}  {sensors}  [{i.health}]")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    import json

    from fieldnav.bench.evaluation import ascii_cdf, plot_cdf_png, plot_errors_png, plot_tracks_png, plots_available
    from fieldnav.bench.review import evaluate, format_eval

    s = open_recorded(args.session)
    origin = _ref_origin(args.ref_origin) if args.ref_origin else None
    res = evaluate(s, args.reference, quiet=False, origin=origin, rotation=args.ref_rotation, align=args.align_time)
    if "time_offset" in res:
        print(f"clock offset found: the reference's times {res['time_offset']:+.3f} s (searched ±{args.align_time:g} s)")
    errors, tracks, ref = res.pop("_errors"), res.pop("_tracks"), res.pop("_reference")
    print(format_eval(res))
    print()
    print(ascii_cdf(errors))
    if plots_available():
        folder = Path(args.plots or s.path.parent)
        folder.mkdir(parents=True, exist_ok=True)
        name, against = s.labels.get("name", s.path.stem), res["reference"]
        pngs = [folder / f"{s.path.stem}.{kind}.png" for kind in ("cdf", "tracks", "errors")]
        plot_cdf_png(errors, pngs[0], f"{name}: error CDF against {against}")
        plot_tracks_png(s.site(), tracks, ref, pngs[1], f"{name}: tracks and {against}")
        plot_errors_png(tracks, ref, pngs[2], f"{name}: error against {against}")
        print("\nplots: " + ", ".join(str(p) for p in pngs))
    else:
        print("\nplots: none — matplotlib is not installed (pip install 'fieldnav[plots]')")
    if args.json:
        from fieldnav.core.codec import encode

        Path(args.json).write_text(json.dumps(encode(res), indent=2, allow_nan=False) + "\n")
        print(f"wrote {args.json}")
    return 0


def _cmd_sweep(args: argparse.Namespace) -> int:
    from fieldnav.bench.sweep import combinations, format_sweep, sweep
    from fieldnav.engine.settings import SettingsError

    try:
        combinations(args.set)
    except SettingsError as exc:
        print(f"fieldnav sweep: {exc}", file=sys.stderr)
        return 2
    for p in args.sessions:
        open_recorded(p)  # a missing or unreadable file is one line now, not a failed task later
    res = sweep(args.sessions, args.set, args.reference, args.scheduler, args.serial)
    print(format_sweep(res))
    if args.json:
        from fieldnav.bench.walks import write_json

        write_json(res, Path(args.json))
        print(f"wrote {args.json}")
    return 1 if res["failed"] else 0


def _cmd_export(args: argparse.Namespace) -> int:
    from fieldnav.bench.review import export

    out = Path(args.output_dir) if args.output_dir else None
    if out is not None and out.exists() and not out.is_dir():
        print(f"fieldnav export: -o {out} is a file; -o takes the folder the tracks go in", file=sys.stderr)
        return 2
    s = open_recorded(args.session)
    for p in export(s, args.format, out or s.path.parent):
        print(p)
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from fieldnav.core.progress import walk_progress
    from fieldnav.core.site import load_site
    from fieldnav.engine.runner import run_into
    from fieldnav.engine.settings import PipelineSettings
    from fieldnav.io.recorder import Labels, Recorder
    from fieldnav.io.rosbag import read_bag

    captures = {k: getattr(args, k) for k in CAPTURE_KINDS if getattr(args, k)}
    if bool(args.bag) == bool(captures):
        what = "not both" if args.bag else "nothing given"
        print(f"fieldnav import: give a bag, or raw captures (--ublox F --xsens F --dwm1001 F) — {what}", file=sys.stderr)
        return 2
    paths = [Path(p) for p in ([args.bag] if args.bag else captures.values())]
    missing = next((p for p in paths if not p.exists()), None)
    if missing is not None:
        print(f"fieldnav import: {missing}: no such file or folder", file=sys.stderr)
        return 2
    stem = paths[0].stem
    out = Path(args.output) if args.output else SESSIONS_DIR / f"{stem}.mcap"
    if out.exists() and not args.force:
        print(f"fieldnav import: {out} exists: choose another output, or --force to replace it", file=sys.stderr)
        return 2
    offsets = _offsets(args.offset or [], captures)
    settings = PipelineSettings(estimators=args.estimators.split(",")).with_overrides(args.set or [])
    site = load_site(args.site)
    print(f"site: {site.name} ({site.path})")
    if args.bag:
        contents = read_bag(paths[0], args.imu, args.mag, args.gnss, args.uwb)
        print(f"{paths[0].name}: topics")
        for rep in contents.topics:
            print(rep.line())
        site = _bag_anchors(contents, site, args.anchors_from_bag)
        msgs, start = contents.messages, contents.start
        source = f"{paths[0].name} ({', '.join(f'{k} {v}' for k, v in contents.mapping.items())})"
    else:
        msgs, start = _captures(captures, offsets)
        source = "raw captures (" + ", ".join(f"{k} {Path(v).name}" for k, v in captures.items()) + ")"
    _near_site(msgs, site)
    labels = Labels(args.name or stem, args.scenario, args.operator, f"imported from {source}",
                    settings.pdr.k, settings.pdr.k_unit)
    rec = Recorder(out, site, settings, labels, epoch_offset=start, start_t=0.0, overwrite=args.force)
    with walk_progress("import", msgs[0].t if msgs else 0.0, msgs[-1].t if msgs else 0.0) as on_input:
        res = run_into(msgs, settings.build(site), rec, on_input=on_input)
    print(f"{out}: {res.inputs} messages from {source}, {res.seconds:.1f} s; {res.estimates_text()}")
    return 0


def _bag_anchors(contents, site, write: bool):
    """Match the bag's anchor ids to the site's; list those it lacks (with the positions the
    bag gives) and, with ``--anchors-from-bag``, write those into the site file first."""
    from fieldnav.core.site import edit_anchors
    from fieldnav.io.rosbag import AnchorIds

    if not contents.anchor_counts:
        return site
    ids = AnchorIds(a.id for a in site.anchors)
    lacking = {raw: pos for raw, pos in contents.anchor_positions.items() if ids.match(raw) is None}
    if write and lacking:
        site, changes = edit_anchors(site.path, lacking)
        print(f"  wrote {len(changes)} anchors from the bag into {site.path} (the old file: {site.path.name}.bak)")
        for line in changes:
            print(f"    {line}")
    elif write:
        print("  --anchors-from-bag: the bag gives no position for an anchor the site lacks")
    table = contents.assign_anchors(a.id for a in site.anchors)
    matched = sorted(raw if raw == sid else f"{raw}→{sid}" for raw, sid in table.items() if sid)
    missing = sorted(raw for raw, sid in table.items() if sid is None)
    print(f"  UWB anchors: {len(matched)} of {len(table)} in the site" + (f" ({', '.join(matched)})" if matched else ""))
    for raw in missing:
        pos = contents.anchor_positions.get(raw)
        where = f" at e {pos[0]:.2f} n {pos[1]:.2f} u {pos[2]:.2f}" if pos else " (the bag gives no position)"
        print(f"    {raw}: not in the site{where}, {contents.anchor_counts[raw]} ranges dropped")
    if any(r in contents.anchor_positions for r in missing):
        print("  (--anchors-from-bag writes the positions the bag gives into the site)")
    return site


FAR_FROM_SITE = 10_000.0  # m: fixes further from the site's origin belong to another site


def _near_site(msgs: list, site) -> None:
    """Refuse a walk whose GNSS fixes lie far from the site: its estimates would be made in
    another place's frame (and every map and anchor would be wrong)."""
    import numpy as np

    from fieldnav.core.messages import GnssFix
    from fieldnav.io.sessions import SessionError

    fixes = [(m.lat, m.lon) for m in msgs if isinstance(m, GnssFix)]
    if not fixes:
        return
    lat, lon = np.median(np.array(fixes), axis=0)
    e, n, _ = site.frame.to_enu(float(lat), float(lon))
    d = float(np.hypot(e, n))
    if d > FAR_FROM_SITE:
        raise SessionError(f"the walk's GNSS fixes are {d / 1000:.0f} km from the site's origin ({site.name}): "
                           f"give this walk's site with --site (fieldnav site new makes one)")


CAPTURE_KINDS = ("ublox", "xsens", "dwm1001")


def _ref_origin(text: str) -> tuple[float, ...]:
    from fieldnav.io.sessions import SessionError

    try:
        vals = tuple(float(v) for v in text.split(","))
        if len(vals) not in (2, 3) or not (-90 <= vals[0] <= 90 and -180 <= vals[1] <= 180):
            raise ValueError
    except ValueError:
        raise SessionError(f"--ref-origin {text}: give LAT,LON or LAT,LON,H in degrees (and metres)") from None
    return vals


def _offsets(items: list[str], captures: dict) -> dict[str, float]:
    import math

    from fieldnav.io.sessions import SessionError

    out = {}
    for item in items:
        kind, _, value = item.partition("=")
        try:
            if kind not in CAPTURE_KINDS:
                raise ValueError
            out[kind] = float(value)
            if not (math.isfinite(out[kind]) and abs(out[kind]) <= 3600.0):
                raise ValueError
        except ValueError:
            raise SessionError(f"--offset {item}: give DEVICE=SECONDS (DEVICE one of {', '.join(CAPTURE_KINDS)}, "
                               "at most an hour either way)") from None
        if kind not in captures:
            raise SessionError(f"--offset {item}: no --{kind} capture given")
    return out


def _captures(files: dict[str, str], offsets: dict[str, float]) -> tuple[list, float]:
    """Raw device captures through fieldnav's drivers, each timed from its device's clock and
    aligned with the others at their first records (``--offset`` moves one); and the UNIX time
    of session time 0, from the receiver's UTC when there is a u-blox capture (else 0)."""
    from drivers.capture import decode_capture
    from fieldnav.io.sessions import SessionError

    msgs: list = []
    epoch = 0.0
    for kind, name in files.items():
        path = Path(name)
        try:
            cap = decode_capture(kind, path.read_bytes(), offset=offsets.get(kind, 0.0))
        except OSError as exc:
            raise SessionError(f"{path}: {exc.strerror or exc}") from None
        got, stats = cap.messages, cap.stats
        span = f"{got[0].t:.1f}–{got[-1].t:.1f} s" if got else "no messages"
        print(f"  {kind:<8} {path.name}: {stats.frames} frames, {len(got)} messages, {span}; {stats.checksum_errors} "
              f"checksum errors, {stats.parse_errors} parse errors, {stats.dropped_bytes} bytes skipped")
        if not got:
            why = cap.why_empty or ("the file is empty" if path.stat().st_size == 0 else f"is it a {kind} capture?")
            raise SessionError(f"{path}: no {kind} messages in it ({why})")
        if cap.utc0 is not None:
            epoch = cap.utc0 - offsets.get(kind, 0.0)
        msgs += got
    msgs.sort(key=lambda m: m.t)
    return msgs, epoch


def add_parsers(sub) -> None:
    _add_record(sub)
    _add_replay_and_sweep(sub)
    _add_review(sub)
    _add_import(sub)


def _add_record(sub) -> None:
    r = sub.add_parser("record", help="record a labelled session (headless: devices, emulated or simulated)")
    r.add_argument("--headless", action="store_true", help="without the app (SSH shell, systemd)")
    src = r.add_mutually_exclusive_group()
    src.add_argument("--simulate", choices=("indoor", "outdoor", "seamless"), help="record a simulated walk")
    src.add_argument("--emulate", action="store_true", help="record from emulated devices on ptys")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--fast", action="store_true", help="--simulate as fast as the machine can (default: real time)")
    r.add_argument("--duration", type=float, help="stop after this many seconds")
    r.add_argument("--name", help="the session's name (default: its scenario and start time)")
    r.add_argument("--scenario", choices=("indoor", "outdoor", "seamless", "other"))
    r.add_argument("--operator", default="")
    r.add_argument("--notes", default="")
    r.add_argument("--site", default=argparse.SUPPRESS, help=SITE_HELP)
    r.add_argument("--raw", action="store_true", help="also keep the devices' raw bytes (/raw/<device>)")
    r.add_argument("--start", metavar="NAME|E,N", help="the walk starts here: a survey point of the site "
                   "([[points]]) or E,N in metres (a negative E as --start=-45,-2.5); every back-end starts "
                   "there instead of waiting for fixes")
    r.add_argument("--start-sd", type=float, default=0.5, help="its 1-sigma per axis, m (default 0.5)")
    r.add_argument("--estimators", default="eskf,fgo,pf")
    r.add_argument("--set", action="append", metavar="NAME=VALUE", help="a pipeline setting, e.g. pdr.k=0.47")
    r.add_argument("-o", "--output", help="file (default sessions/DATE-TIME-NAME.mcap)")
    r.add_argument("--force", action="store_true", help="replace an existing output file (once the new one is complete)")
    r.set_defaults(func=_cmd_record)


def _add_replay_and_sweep(sub) -> None:
    p = sub.add_parser("replay", help="re-run the estimators on a recorded session into a new one")
    p.add_argument("session")
    p.add_argument("--estimators", help="comma-separated subset of eskf,fgo,pf (default: as recorded)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="change a setting, e.g. pf.n=500")
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--from-raw", action="store_true",
                   help="decode the sensor messages again from the session's raw device bytes (recorded with --raw)")
    p.add_argument("--force", action="store_true", help="replace an existing output file (once the new one is complete)")
    p.set_defaults(func=_cmd_replay)

    w = sub.add_parser("sweep", help="re-run the estimators over sessions for each value of a setting: one table per value")
    w.add_argument("sessions", nargs="+", help="recorded sessions (.mcap)")
    w.add_argument("--set", action="append", required=True, metavar="NAME=V1,V2,…",
                   help="a setting and its values (several --set: every combination), e.g. pf.n=500,2000")
    w.add_argument("--reference", help="as for eval: truth (default), batch, a file or BAG[:TOPIC]")
    where = w.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="an existing Dask cluster (default: a local "
                       "one over every core; its workers need the sessions at the same paths)")
    where.add_argument("--serial", action="store_true", help="one after another in this process")
    w.add_argument("--json", help="also write the tables as JSON")
    w.set_defaults(func=_cmd_sweep)


def _add_review(sub) -> None:
    s = sub.add_parser("sessions", help="list sessions (labels, duration, sensors, size, health), or recover one",
                       usage="fieldnav sessions [list] [DIR] | fieldnav sessions recover FILE")
    s.add_argument("words", nargs="*", help="[list] [DIR] (default sessions/), or: recover FILE")
    s.set_defaults(func=_cmd_sessions)

    e = sub.add_parser("eval", help="the paper's table per estimator against a reference, with CDF plots")
    e.add_argument("session")
    e.add_argument("--reference", metavar="truth|batch|FILE|BAG[:TOPIC]|TOPIC",
                   help="truth (the session's /truth, the default), batch (the batch smoother over the session's "
                        "inputs), a t,lat,lon / t,e,n / t,x,y CSV, a TUM file, a NavSatFix topic of a ROS bag "
                        "(an RTK receiver's), or another topic of the session")
    e.add_argument("--ref-origin", metavar="LAT,LON[,H]", help="a t,x,y reference's own origin")
    e.add_argument("--ref-rotation", type=float, default=0.0, metavar="DEG",
                   help="a t,x,y reference's x axis, degrees counter-clockwise from east (default 0)")
    e.add_argument("--align-time", type=float, nargs="?", const=10.0, metavar="SECONDS",
                   help="search the reference's clock offset within ±SECONDS (default 10) first")
    e.add_argument("--json", metavar="PATH", help="also write the numbers (same per-estimator keys as bench)")
    e.add_argument("--plots", metavar="DIR", help="where the PNGs go — error CDF, tracks on the site map, error over "
                                                  "time (default: beside the session)")
    e.set_defaults(func=_cmd_eval)

    x = sub.add_parser("export", help="each estimator's track as TUM (evo), CSV, GeoJSON or GPX; or ROS 2 topics")
    x.add_argument("session")
    x.add_argument("--format", required=True, choices=("tum", "csv", "geojson", "gpx", "ros2"))
    x.add_argument("-o", "--output-dir", help="default: beside the session")
    x.set_defaults(func=_cmd_export)


def _add_import(sub) -> None:
    i = sub.add_parser("import", help="a ROS 1 or ROS 2 bag (Imu, MagneticField, NavSatFix, UWB ranges) as a session")
    i.add_argument("bag", nargs="?", help="a ROS 1 .bag, a ROS 2 .mcap or .db3, or a ROS 2 bag folder")
    for kind in CAPTURE_KINDS:
        i.add_argument(f"--{kind}", metavar="FILE", help=f"instead of a bag: a raw {kind} capture")
    i.add_argument("--offset", action="append", metavar="DEVICE=SECONDS",
                   help="raw captures are aligned at their first records: move one by this much")
    i.add_argument("--imu", metavar="TOPIC", help="default: the first sensor_msgs/msg/Imu topic")
    i.add_argument("--mag", metavar="TOPIC", help="default: the first sensor_msgs/msg/MagneticField topic")
    i.add_argument("--gnss", metavar="TOPIC", help="default: the first sensor_msgs/msg/NavSatFix topic")
    i.add_argument("--uwb", metavar="TOPIC[:ID_FIELD,RANGE_FIELD]",
                   help="default: the first topic whose message holds anchor ids and ranges")
    i.add_argument("--anchors-from-bag", action="store_true",
                   help="write the anchors the bag gives positions for, and the site lacks, into the site file")
    i.add_argument("--site", default=argparse.SUPPRESS, help=SITE_HELP)
    i.add_argument("--name")
    i.add_argument("--scenario", default="other", choices=("indoor", "outdoor", "seamless", "other"))
    i.add_argument("--operator", default="")
    i.add_argument("--estimators", default="eskf,fgo,pf")
    i.add_argument("--set", action="append", metavar="NAME=VALUE")
    i.add_argument("-o", "--output", help="default sessions/BAG.mcap")
    i.add_argument("--force", action="store_true", help="replace an existing output file (once the new one is complete)")
    i.set_defaults(func=_cmd_import)


def errors() -> tuple[type[Exception], ...]:
    """Exceptions these commands turn into a one-line message."""
    from fieldnav.bench.evaluation import ReferenceFileError
    from fieldnav.engine.settings import SettingsError
    from fieldnav.io.recorder import RecorderError
    from fieldnav.io.sessions import SessionError

    return (SessionError, SettingsError, RecorderError, ReferenceFileError)

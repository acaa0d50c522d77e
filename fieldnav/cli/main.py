"""The ``fieldnav`` command line: the composition root.

Sub-commands import what they need lazily, so ``fieldnav --help`` is instant and the headless
core never pulls in the app or the serial drivers.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from fieldnav import __version__
from fieldnav.cli import SITE_HELP


def _report(res: dict, text: str, args: argparse.Namespace) -> int:
    """A benchmark's table on stdout, its numbers in ``--json`` too."""
    from fieldnav.bench.walks import write_json

    print(text)
    if args.json:
        write_json(res, Path(args.json))
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from fieldnav.bench.walks import bench, format_table, write_json
    from fieldnav.simulator import SCENARIOS

    scenarios = tuple(args.scenarios.split(",")) if args.scenarios else SCENARIOS
    problem = _bench_problem(args, scenarios, SCENARIOS)
    if problem:
        print(f"fieldnav bench: {problem}", file=sys.stderr)
        return 2
    for flag, run in _BENCH_KINDS.items():
        if getattr(args, flag):
            return run(args)
    wres = None
    if args.worlds:
        wres = _bench_worlds(args, scenarios)
        if args.seeds == 0:
            if args.json:
                write_json({"worlds": wres}, Path(args.json))
            return 1 if wres["failed"] else 0
        print(f"\ndemo world, seeds {args.first_seed}–{args.first_seed + args.seeds - 1}:")
    t0 = time.perf_counter()
    res = bench(seeds=args.seeds, scenarios=scenarios, site_path=Path(args.site), progress=not args.quiet,
                rt_seconds=args.realtime_seconds, first_seed=args.first_seed)
    res["wall_s"] = time.perf_counter() - t0
    if wres is not None:
        res["worlds"] = wres
    print(format_table(res))
    print(f"\nbench wall time {res['wall_s']:.0f} s")
    if args.json:
        write_json(res, Path(args.json))
        print(f"\nwrote {args.json}")
    return 0


def _bench_problem(args: argparse.Namespace, scenarios: tuple[str, ...], known: tuple[str, ...]) -> str:
    """What is wrong with the bench's arguments, in one line ("" when nothing)."""
    bad = [s for s in scenarios if s not in known]
    if bad:
        return f"unknown scenario {bad[0]!r} (choose from {', '.join(known)})"
    if args.seeds < (0 if args.worlds else 1):
        return "--seeds must be at least 1 (0 only with --worlds)"
    if args.worlds < 0 or args.first_world < 0:
        return "--worlds and --first-world must not be negative"
    if args.first_seed < 0:
        return "--first-seed must not be negative"
    return ""


def _bench_worlds(args: argparse.Namespace, scenarios: tuple[str, ...]) -> dict:
    """The random worlds' bench (Dask), its table printed; failed walks named on stderr."""
    from fieldnav.bench.walks import bench_worlds, format_worlds

    t0 = time.perf_counter()
    wres = bench_worlds(args.worlds, args.first_world, scenarios, progress=not args.quiet,
                        scheduler=args.scheduler, serial=args.serial)
    wres["wall_s"] = time.perf_counter() - t0
    print(format_worlds(wres))
    where = "in this process" if args.serial else f"on {args.scheduler}" if args.scheduler else "on a local Dask cluster"
    print(f"\n{args.worlds} worlds in {wres['wall_s']:.0f} s ({where})")
    for line in wres["failed"]:
        print(f"fieldnav bench: failed: {line}", file=sys.stderr)
    return wres


def _bench_app(args: argparse.Namespace) -> int:
    from fieldnav.bench.app import bench_app, format_app

    r = bench_app(args.app_seconds)
    return _report(r, format_app(r), args)


def _bench_recording(args: argparse.Namespace) -> int:
    from fieldnav.bench.walks import recording_cost

    r = recording_cost()
    return _report(r, f"Recording a {r['seconds']:.0f} s seamless walk at full rates ({r['messages']} messages, "
                      f"fsync once a recorded second):\n  CPU {r['cpu_s']:.2f} s = {r['core_percent']:.1f} % of "
                      f"one core (target ≤ 10 %); file growth {r['mib_per_hour']:.0f} MiB per hour", args)


def _bench_cli(args: argparse.Namespace) -> int:
    from fieldnav.bench.app import cli_latency, format_cli

    r = cli_latency()
    return _report(r, format_cli(r), args)


def _bench_drivers(args: argparse.Namespace) -> int:
    from drivers.benchmark import bench_drivers, format_drivers

    r = bench_drivers()
    return _report(r, format_drivers(r), args)


def _bench_known_start(args: argparse.Namespace) -> int:
    from fieldnav.bench.start import bench_known_start, format_known_start

    r = bench_known_start(args.worlds, args.first_world, args.seeds, args.first_seed)
    return _report(r, format_known_start(r), args)


def _bench_soak(args: argparse.Namespace) -> int:
    from fieldnav.bench.walks import soak

    res = soak(args.soak_hours, progress=not args.quiet)
    return _report(res, "\n".join([
        f"FGO soak, {res['hours']:g} h simulated walk, {res['nodes']} step nodes",
        f"  smoother update, median: first hour {res['first_hour_us_median']:.0f} µs, "
        f"last hour {res['last_hour_us_median']:.0f} µs",
        f"  smoother update, p99:    first hour {res['first_hour_us_p99']:.0f} µs, "
        f"last hour {res['last_hour_us_p99']:.0f} µs",
        "  resident memory after each hour (MiB): " + ", ".join(f"{v:.0f}" for v in res["rss_mib_per_hour"]),
        f"  smoother rebuilds after a failure: {res['rebuilds']}, planned restarts: {res['refreshes']}"]), args)


# The bench's other measurements, by the flag that asks for one (the first given wins).
_BENCH_KINDS = {"app": _bench_app, "recording": _bench_recording, "cli": _bench_cli, "drivers": _bench_drivers,
                "known_start": _bench_known_start, "soak_hours": _bench_soak}


def _cmd_decode(args: argparse.Namespace) -> int:
    import json
    from collections import Counter

    from drivers.capture import decode_file
    from drivers.framing import ParseStats

    path = Path(args.file)
    if not path.is_file():
        print(f"fieldnav decode: {path}: no such file", file=sys.stderr)
        return 2
    stats, kinds = ParseStats(), Counter()
    try:
        for rec in decode_file(args.device, path, stats):
            kinds[rec["type"]] += 1
            sys.stdout.write(json.dumps(rec) + "\n")
    except BrokenPipeError:  # `fieldnav decode … | head`
        sys.stderr.close()
        return 0
    except OSError as exc:
        print(f"fieldnav decode: {path}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    what = ", ".join(f"{n} {k}" for k, n in kinds.items()) or "no records"
    print(f"{path.name}: {stats.frames} messages framed, {what}; {stats.bytes} bytes, "
          f"{stats.checksum_errors} checksum errors, {stats.parse_errors} parse errors, "
          f"{stats.dropped_bytes} bytes skipped", file=sys.stderr)
    return 0


def _cmd_devices(args: argparse.Namespace) -> int:
    if args.emulate:
        return _emulate(args)
    from drivers.serialio import detect_all, discover

    ports = discover()
    if not ports:
        print("no serial ports with a device found (USB, on-board UART, or `fieldnav devices --emulate`)")
        return 1
    found = {d.port.device: d for d in detect_all(ports, listen=args.listen)}
    print(f"{'port':<22} {'VID:PID':<10} {'serial':<16} {'found':<9} {'baud':>7}  detail / description")
    for p in ports:
        vidpid = f"{p.vid:04x}:{p.pid:04x}" if p.vid is not None and p.pid is not None else "-"
        d = found.get(p.device)
        what, baud, detail = (d.kind, str(d.baud), d.detail) if d else ("nothing", "-", "no recognisable answer")
        link = f" (as {p.link})" if p.link else ""
        print(f"{p.device:<22} {vidpid:<10} {(p.serial_number or '-'):<16} {what:<9} {baud:>7}  {detail}; {p.description}{link}")
    if args.watch and found:
        return _watch(list(found.values()))
    return 0


def _watch(detections) -> int:
    """Connect and configure every detected device, then print its health once a second."""
    import time

    from drivers.serialio import DeviceLink
    from fieldnav.engine.health import status_text

    links = [DeviceLink(d).start() for d in detections]
    try:
        while True:
            time.sleep(1.0)
            for lk in links:
                lk.drain()
                h = lk.health()
                age = f"{h.last_age:.1f}s" if h.last_age < 1e6 else "never"
                print(f"{h.kind:<8} {h.state:<11} {h.rate_hz:6.1f} Hz  last {age:>6}  {h.messages} msgs  "
                      f"{h.checksum_errors} cksum  {h.parse_errors} parse  {h.reconnects} reconnects  "
                      f"{status_text(h.kind, h.status)}", flush=True)
            print(flush=True)
    finally:
        for lk in links:
            lk.stop()


def _emulate(args: argparse.Namespace) -> int:
    import select

    from drivers.emulator import Emulators, endless_walk

    with Emulators(endless_walk(args.scenario, args.seed), speed=args.speed, nmea_only=args.nmea_only) as emu:
        emu.start_streaming()
        for kind, path in emu.paths.items():
            print(f"{kind:<8} {path}  (serial {emu.devices[kind].identity.serial_number})")
        print("emulating a", args.scenario, "walk; type `unplug KIND`, `replug KIND` or `quit` (Ctrl-C stops)", flush=True)
        while True:
            ready, _, _ = select.select([sys.stdin], [], [], 1.0)
            if not ready:
                continue
            line = sys.stdin.readline()
            if not line:  # stdin closed (run in the background): keep emulating until killed
                while True:
                    select.select([], [], [], 3600)
            words = line.split()
            if words[:1] == ["quit"]:
                return 0
            if len(words) == 2 and words[0] in ("unplug", "replug") and words[1] in emu.devices:
                getattr(emu, words[0])(words[1])
                print(f"{words[1]}: {words[0]}ged" + (f" at {emu.paths[words[1]]}" if words[0] == "replug" else ""),
                      flush=True)
            elif words:
                print(f"unknown command {line.strip()!r}: unplug KIND | replug KIND | quit (KIND: "
                      f"{', '.join(emu.devices)})", flush=True)


def _engine_status(reply: dict) -> str:
    """The engine's status reply as an operator reads it."""
    rec = reply.get("recording") or {}
    line = f"engine {reply.get('message', '?')} on {reply.get('mode', '?')}"
    if rec.get("active"):
        line += (f"; recording {rec.get('name', '?')} for {rec.get('duration', 0):.0f} s, "
                 f"{rec.get('size_mib', 0):.1f} MiB, into {rec.get('path', '?')}")
    else:
        line += "; not recording" + (f" (last: {rec['path']})" if rec.get("path") else "")
    if "free_mib" in rec:
        line += f"; {rec['free_mib'] / 1024:.1f} GiB free for sessions"
    return line


def _cmd_engine(args: argparse.Namespace) -> int:
    import signal

    from fieldnav.engine.server import Server, engine_alive, socket_path

    if args.stop or args.status:
        return _engine_ask(args)
    if not args.foreground:
        print("fieldnav engine: use --foreground (under systemd), or just run `fieldnav`, which starts one",
              file=sys.stderr)
        return 2
    if engine_alive():
        print(f"fieldnav engine: one is already running on {socket_path()}", file=sys.stderr)
        return 1
    engine, manager = _engine_on_devices(args)
    if args.foxglove is not None and not _serve_live(engine, args):
        engine.close()
        return 2
    server = Server(engine)
    # Device threads wait for the interpreter lock while the loop runs the estimators; a 1 ms
    # switch interval (default 5 ms) bounds how late a sample's host stamp can get.
    sys.setswitchinterval(0.001)
    signal.signal(signal.SIGTERM, lambda *_: server.stop())
    signal.signal(signal.SIGINT, lambda *_: server.stop())
    found = ", ".join(f"{s.kind} on {s.link.port.device}" for s in manager.sources()) or "no devices"
    print(f"fieldnav engine ({engine.mode}) on {server.path}: {found}", flush=True)
    server.run()
    print("fieldnav engine: stopped", flush=True)
    return 0


def _engine_ask(args: argparse.Namespace) -> int:
    """``engine --status`` or ``--stop``: ask the running engine."""
    from fieldnav.engine.server import EngineClient, engine_alive

    if not engine_alive():
        print("no engine is running")
        return 1 if args.status else 0
    client = EngineClient(subscribe=False)
    reply = client.request({"cmd": "shutdown" if args.stop else "status"})
    client.close()
    print(_engine_status(reply) if args.status else reply.get("message"))
    return 0


def _engine_on_devices(args: argparse.Namespace):
    """The engine on the site, its devices (emulated with --demo) and the active profile's K;
    each stage printed (a waiting `fieldnav` shows the last line of this log)."""
    from drivers.manager import DriverManager
    from fieldnav.core.site import load_site
    from fieldnav.engine.engine import Engine
    from fieldnav.sensing.calibration import CalibrationError, load_profiles

    site = load_site(args.site)
    print(f"fieldnav: {'emulating the devices' if args.demo else 'looking for the devices'}", flush=True)
    manager = DriverManager(emulate=args.demo, scenario=args.scenario)
    print("fieldnav: starting the estimators", flush=True)
    engine = Engine(site, devices=manager, sessions_dir=Path(args.sessions), mode="demo" if args.demo else "devices",
                    parallel=True)
    try:
        _, active = load_profiles()
    except CalibrationError as exc:
        print(f"fieldnav engine: {exc}; using the default K", file=sys.stderr)
        active = None
    if active:
        print("  " + engine.command({"cmd": "use_profile", "name": active})["message"], flush=True)
    return engine, manager


def _serve_live(engine, args: argparse.Namespace) -> bool:
    """``--foxglove``: the live server beside the engine (False, said why, when it cannot start)."""
    from fieldnav.engine.live import LiveError, LiveServer

    try:
        engine.live = LiveServer(engine.site, args.foxglove, args.foxglove_host, args.foxglove_remote)
    except LiveError as exc:
        print(f"fieldnav engine: {exc}", file=sys.stderr)
        return False
    print(f"fieldnav: live Foxglove on ws://{args.foxglove_host}:{engine.live.port}", flush=True)
    return True


def _cmd_app(args: argparse.Namespace) -> int:
    """`fieldnav` with no sub-command: attach to the engine (starting one if none runs) and open the app."""
    from fieldnav.engine.server import EngineClient, engine_alive, spawn_engine
    from screens.app import FieldnavApp

    if engine_alive():
        app = FieldnavApp(EngineClient())
    else:
        demo = args.demo
        if not demo:
            from drivers.serialio import discover

            if not discover() and sys.stdin.isatty():
                answer = input("No devices found. Run the demo on emulated devices? [Y/n] ").strip().lower()
                demo = answer in ("", "y", "yes")
        engine_args = (["--demo"] if demo else []) + ["--site", args.site]

        def connect(say):
            spawn_engine(engine_args, say=say)
            return EngineClient()

        app = FieldnavApp(connect=connect)  # up at once, saying what the engine is doing
    try:
        app.run()
    finally:
        if app.client is not None:
            app.client.close()
    return app.return_code or 0


# A command's own --site (or --demo) leaves the one given before the command alone: with a
# default of its own, argparse let `fieldnav --site campus.toml record` record on the demo site.
def build_parser() -> argparse.ArgumentParser:
    from fieldnav.core.site import DEMO_SITE

    p = argparse.ArgumentParser(prog="fieldnav", description="Seamless outdoor–indoor pedestrian positioning kit.")
    p.add_argument("--version", action="version", version=f"fieldnav {__version__}")
    p.add_argument("--demo", action="store_true", help="run on emulated devices (no hardware needed)")
    p.add_argument("--site", default=str(DEMO_SITE),
                   help="site file (default: the demo site); the app's is the site of an engine it starts")
    sub = p.add_subparsers(dest="command")
    _add_bench(sub)
    _add_devices(sub)
    _add_engine(sub)
    from fieldnav.cli import field as cli_field
    from fieldnav.cli import service as cli_service
    from fieldnav.cli import sessions as cli_sessions
    from fieldnav.cli import site as cli_site

    cli_sessions.add_parsers(sub)
    cli_field.add_parsers(sub)
    cli_site.add_parser(sub)
    cli_service.add_parsers(sub, SITE_HELP)
    return p


def _add_bench(sub) -> None:
    b = sub.add_parser("bench", help="benchmark every estimator on the simulator (the paper's table)")
    b.add_argument("--seeds", type=int, default=3, help="walks per scenario (seeds 0..N-1; default 3)")
    b.add_argument("--first-seed", type=int, default=0, metavar="S",
                   help="start at seed S (S..S+N-1): a held-out check on walks nothing was tuned on")
    b.add_argument("--worlds", type=int, default=0, metavar="N",
                   help="also walk N random worlds (indoor, outdoor, seamless, outdoor GNSS+PDR only); "
                        "--seeds 0 skips the demo world")
    b.add_argument("--first-world", type=int, default=0, metavar="S",
                   help="start at world S; worlds from 1000 on are held out for the must-shows")
    b.add_argument("--json", metavar="PATH", help="also write the results as JSON")
    b.add_argument("--scenarios", metavar="LIST", help="comma-separated subset of indoor,outdoor,seamless")
    b.add_argument("--site", default=argparse.SUPPRESS, help=SITE_HELP)
    b.add_argument("--realtime-seconds", type=float, default=3600.0,
                   help="length of the walk that measures the realtime factor (0 skips it)")
    b.add_argument("--soak-hours", type=float, default=0.0, metavar="H",
                   help="instead: run the FGO alone through an H-hour walk and report first- vs last-hour cost")
    b.add_argument("--app", action="store_true", help="instead: CPU, key latency and sample timing of app + engine")
    b.add_argument("--app-seconds", type=float, default=30.0, help="length of each --app phase")
    b.add_argument("--recording", action="store_true", help="instead: CPU cost of recording a session at full rates")
    b.add_argument("--drivers", action="store_true", help="instead: parse throughput of each device protocol, one core")
    b.add_argument("--cli", action="store_true", help="instead: how long --help, sessions and engine --status take")
    where = b.add_mutually_exclusive_group()
    where.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="run --worlds' walks on this Dask cluster "
                       "(default: a local one over every core)")
    where.add_argument("--serial", action="store_true", help="run --worlds' walks one after another in this process")
    b.add_argument("--known-start", action="store_true",
                   help="instead: seamless walks from the site's first survey point against from the fixes "
                        "(demo world --seeds, random --worlds)")
    b.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=_cmd_bench)


def _add_devices(sub) -> None:
    d = sub.add_parser("decode", help="decode a device capture to JSON lines (summary on stderr)")
    d.add_argument("--device", required=True, choices=("ublox", "xsens", "dwm1001"))
    d.add_argument("file", help="raw bytes as the device sent them (gpsd `#` headers are skipped)")
    d.set_defaults(func=_cmd_decode)

    v = sub.add_parser("devices", help="list serial ports and identify the device on each")
    v.add_argument("--listen", type=float, default=1.2, metavar="S", help="seconds to listen per baud rate")
    v.add_argument("--watch", action="store_true", help="then connect, configure, and print each device's health every second")
    v.add_argument("--emulate", action="store_true",
                   help="instead: run emulated u-blox, Xsens and DWM1001 devices on ptys until interrupted")
    v.add_argument("--scenario", default="seamless", choices=("indoor", "outdoor", "seamless"))
    v.add_argument("--seed", type=int, default=0)
    v.add_argument("--speed", type=float, default=1.0, help="emulated time per real second")
    v.add_argument("--nmea-only", action="store_true", help="the GNSS receiver ignores UBX configuration")
    v.set_defaults(func=_cmd_devices)


def _add_engine(sub) -> None:
    n = sub.add_parser("engine", help="the headless engine that owns devices, estimators and recordings")
    n.add_argument("--foreground", action="store_true", help="run in this process (systemd); `fieldnav` starts one detached")
    n.add_argument("--stop", action="store_true", help="stop the running engine (a recording is closed cleanly)")
    n.add_argument("--status", action="store_true", help="is an engine running, and is it recording?")
    n.add_argument("--demo", action="store_true", default=argparse.SUPPRESS, help="on emulated devices")
    n.add_argument("--scenario", default="seamless", choices=("indoor", "outdoor", "seamless"), help="the demo's walk")
    n.add_argument("--site", default=argparse.SUPPRESS, help=SITE_HELP)
    n.add_argument("--sessions", default="sessions", help="where recordings go")
    n.add_argument("--foxglove", nargs="?", type=int, const=8765, metavar="PORT",
                   help="serve live Foxglove on ws://127.0.0.1:PORT (default 8765; over SSH: ssh -L 8765:localhost:8765)")
    n.add_argument("--foxglove-host", default="127.0.0.1", help="address to serve on (loopback unless --foxglove-remote)")
    n.add_argument("--foxglove-remote", action="store_true", help="allow a non-loopback --foxglove-host (open to the network)")
    n.set_defaults(func=_cmd_engine)


def _one_line_errors() -> tuple[type[Exception], ...]:
    """The exceptions that are the operator's to fix, told in one line. Imported only when
    something went wrong: importing them up front cost every command seconds."""
    from fieldnav.cli import field as cli_field
    from fieldnav.cli import sessions as cli_sessions
    from fieldnav.core.footprints import MapFileError
    from fieldnav.core.site import SiteError
    from fieldnav.engine.server import EngineStartError

    return (SiteError, MapFileError, EngineStartError, *cli_sessions.errors(), *cli_field.errors())


def _json_problem(path: str | None) -> str | None:
    """Why ``--json PATH`` cannot be written, checked before any work: a folder, a missing
    folder, or an existing file that is not JSON (a session given by mistake must not be lost)."""
    if not path:
        return None
    p = Path(path)
    if p.is_dir():
        return "is a folder: give a file name"
    if not p.resolve().parent.is_dir():
        return f"no folder {p.resolve().parent}"
    if p.exists() and p.suffix.lower() != ".json":
        return "exists and is not a .json file: give another name (nothing written over)"
    return None


POINT_OPTIONS = ("--start",)  # an E,N value may begin with a minus sign


def _join_points(argv: list[str]) -> list[str]:
    """``--start -3,10`` as ``--start=-3,10``: argparse takes a value that begins with ``-``
    and is not a plain number for an option, and a west or south start is as common as any."""
    out: list[str] = []
    for a in argv:
        if out and out[-1] in POINT_OPTIONS and a[:1] == "-" and a[1:2].isdigit():
            out[-1] = f"{out[-1]}={a}"
        else:
            out.append(a)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_points(sys.argv[1:] if argv is None else list(argv)))
    if not getattr(args, "func", None):
        args.func = _cmd_app
    if "help" in (getattr(args, "set", None) or []):
        from fieldnav.engine.settings import describe

        try:
            print("every --set NAME=VALUE, with its default and range:")
            print("\n".join("  " + line for line in describe()), flush=True)
        except BrokenPipeError:  # `… --set help | head`
            sys.stdout = open(os.devnull, "w")
        return 0
    problem = _json_problem(getattr(args, "json", None))
    if problem:
        print(f"fieldnav {args.command}: --json {args.json}: {problem}", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("fieldnav: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if isinstance(exc, _one_line_errors()):
            print(f"fieldnav: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, OSError):  # a folder that cannot be made, a full disk, a file not allowed
            where = f"{exc.filename}: " if exc.filename else ""
            print(f"fieldnav: {where}{exc.strerror or exc}", file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())

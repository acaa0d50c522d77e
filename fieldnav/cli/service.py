"""The Pi as a service: ``fieldnav install --service`` and ``fieldnav doctor`` (part of the CLI
composition root: it may import the drivers).

``install --service`` writes a systemd *user* unit that runs the engine (restarted on failure,
its output in the journal) and a udev rules file giving the three devices stable names; it
changes nothing outside the user's config folder and prints the commands that do the rest
(enabling the unit, lingering, installing the rules as root) and how to undo it.
``doctor`` checks the set-up a field team gets wrong, one line each, and exits 1 when one fails.
"""

from __future__ import annotations

import argparse
import grp
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from fieldnav.core.paths import config_dir, config_home

UNIT_NAME = "fieldnav-engine.service"
# Measured: a simulated seamless session at full sensor rates records 129 MiB per hour
# (docs/RESULTS.md, "Cost"); a raw-bytes recording (`record --raw`) adds the devices' own bytes.
RECORDING_MIB_PER_HOUR = 130.0
KIND_LABEL = {"ublox": "GNSS (u-blox)", "xsens": "IMU (Xsens)", "dwm1001": "UWB (DWM1001)"}


def _arg(value) -> str:
    """One ExecStart argument: ``%`` is a unit specifier (doubled), and a path with a space or
    a quote is quoted (systemd splits on spaces)."""
    text = str(value).replace("%", "%%")
    if any(c in text for c in " \t\"'\\"):
        text = '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return text


def unit_text(site: Path, sessions: Path, python: str = sys.executable) -> str:
    """The engine's systemd user unit. Under the user's manager the engine gets the same
    ``XDG_RUNTIME_DIR`` as the operator's SSH session, so `fieldnav` finds its socket."""
    return f"""[Unit]
Description=fieldnav engine: devices, estimators and recordings
After=default.target

[Service]
Type=simple
ExecStart={_arg(python)} -m fieldnav engine --foreground --site {_arg(site)} --sessions {_arg(sessions)}
WorkingDirectory={str(sessions.parent).replace("%", "%%")}
Restart=on-failure
RestartSec=3
Environment=PYTHONUNBUFFERED=1
StandardOutput=journal
StandardError=journal
SyslogIdentifier=fieldnav

[Install]
WantedBy=default.target
"""


def _found_devices(listen: float) -> dict[str, tuple[int | None, int | None, str | None]]:
    """The kit's devices plugged in now (kind → vid, pid, serial), for rules by serial number."""
    from drivers.serialio import detect_all, discover

    ports = [p for p in discover() if not p.emulated]
    return {d.kind: (d.port.vid, d.port.pid, d.port.serial_number)
            for d in detect_all(ports, listen=listen) if d.port.vid is not None}


def _cmd_install(args: argparse.Namespace) -> int:
    from drivers.udev import RULES_NAME, STABLE, rules_text

    if not args.service:
        print("fieldnav install: say what to install: --service (the engine as a systemd user unit, "
              "udev rules for the devices)", file=sys.stderr)
        return 2
    unit = config_home() / "systemd" / "user" / UNIT_NAME
    rules = config_dir() / RULES_NAME
    if args.remove:
        return _remove(unit, rules)
    from fieldnav.core.site import SiteError, load_site

    site = Path(args.site).resolve()
    try:
        load_site(site)  # a service on a broken site file would fail every 3 s
    except SiteError as exc:
        print(f"fieldnav install: {exc}", file=sys.stderr)
        return 1
    sessions = Path(args.sessions).resolve()
    found = _found_devices(args.listen)
    unit.parent.mkdir(parents=True, exist_ok=True)
    rules.parent.mkdir(parents=True, exist_ok=True)
    unit.write_text(unit_text(site, sessions), encoding="utf-8")
    rules.write_text(rules_text(found), encoding="utf-8")
    print(f"wrote {unit}\n  runs: fieldnav engine --foreground --site {site} --sessions {sessions}")
    print(f"wrote {rules}")
    for kind, label in KIND_LABEL.items():
        if kind in found:
            vid, pid, serial = found[kind]
            print(f"  {label}: {vid:04x}:{pid or 0:04x} serial {serial or '-'} → /dev/{STABLE[kind]}")
        else:
            print(f"  {label}: not plugged in — matched by its vendor only (run this again with it plugged in)")
    print(f"""next:
  systemctl --user daemon-reload && systemctl --user enable --now {UNIT_NAME}
  sudo loginctl enable-linger {os.environ.get('USER', '$USER')}   # start at boot without a login, keep running after logout
  sudo install -m 644 {rules} /etc/udev/rules.d/ && sudo udevadm control --reload && sudo udevadm trigger
  journalctl --user -u {UNIT_NAME} -f   # the engine's log; `fieldnav` attaches to it as before
undo: fieldnav install --service --remove, then sudo rm /etc/udev/rules.d/{RULES_NAME}""")
    return 0


def _remove(unit: Path, rules: Path) -> int:
    if shutil.which("systemctl") and unit.exists():
        subprocess.run(["systemctl", "--user", "disable", "--now", UNIT_NAME], capture_output=True)
    for path in (unit, rules):
        if path.exists():
            path.unlink()
            print(f"removed {path}")
        else:
            print(f"{path}: not there")
    print("if installed: sudo rm /etc/udev/rules.d/" + rules.name + " && sudo udevadm control --reload")
    return 0


# ---------------------------------------------------------------------------------- doctor
@dataclass
class Check:
    name: str
    ok: bool | None  # None: could not tell
    text: str

    def line(self) -> str:
        mark = {True: "ok  ", False: "FAIL", None: "note"}[self.ok]
        return f"{mark} {self.name:<12} {self.text}"


def check_serial_access(ports) -> Check:
    """Opening a serial port needs the dialout group (or a udev rule that grants it)."""
    user = os.environ.get("USER", "$USER")
    if os.geteuid() == 0:
        return Check("serial", True, f"root: every port opens; {len(ports)} port(s) with a device")
    denied = [p.device for p in ports if not os.access(p.device, os.R_OK | os.W_OK)]
    try:
        member = grp.getgrnam("dialout").gr_gid in os.getgroups()
    except KeyError:
        member = None
    if denied:
        return Check("serial", False, f"cannot open {', '.join(denied)}: sudo usermod -aG dialout {user}, "
                                      "then log in again")
    if member is False and not ports:
        return Check("serial", False, f"not in the dialout group (the devices' ports will be refused): "
                                      f"sudo usermod -aG dialout {user}, then log in again")
    how = "in the dialout group" if member else "ports readable and writable"
    return Check("serial", True, f"{how}; {len(ports)} port(s) with a device")


def check_devices(ports, listen: float) -> list[Check]:
    """Each of the three devices: found on a port, and answering with its own frames."""
    from drivers.serialio import detect_all

    found = {d.kind: d for d in detect_all(ports, listen=listen)}
    out = []
    for kind, label in KIND_LABEL.items():
        d = found.get(kind)
        if d is None:
            out.append(Check(kind, False, f"{label}: not found (plugged in? `fieldnav devices` lists every port)"))
            continue
        where = d.port.link or d.port.device
        extra = " (emulated)" if d.port.emulated else ""
        out.append(Check(kind, True, f"{label} on {where}{extra}, answering: {d.detail}"))
    return out


def check_disk(sessions: Path) -> Check:
    base = sessions if sessions.exists() else sessions.parent if sessions.parent.exists() else Path(".")
    free = shutil.disk_usage(base).free / 2**20
    hours = free / RECORDING_MIB_PER_HOUR
    text = f"{free / 1024:.1f} GiB free under {base.resolve()}: about {hours:.0f} h of recording"
    return Check("disk", hours >= 1.0, text if hours >= 1.0 else text + " — less than an hour: free some space")


def check_clock() -> Check:
    """Session times are host times: a Pi without a battery-backed clock starts in the past
    until NTP (or a GNSS time source through chrony/gpsd) has set it."""
    if not shutil.which("timedatectl"):
        return Check("clock", None, f"no timedatectl here; the clock says {time.strftime('%Y-%m-%d %H:%M:%S %Z')}")
    r = subprocess.run(["timedatectl", "show", "-p", "NTPSynchronized", "--value"], capture_output=True, text=True)
    state = r.stdout.strip()
    if r.returncode != 0 or state not in ("yes", "no"):
        why = ((r.stderr or r.stdout).strip().splitlines() or ["no answer"])[0].split(" (")[0].rstrip(".")
        return Check("clock", None, f"timedatectl could not tell ({why}); "
                                    f"the clock says {time.strftime('%Y-%m-%d %H:%M:%S %Z')}")
    if state == "yes":
        return Check("clock", True, "synchronised (NTP or a GNSS time source)")
    return Check("clock", False, "not synchronised: session times may be off (no network? a GNSS time "
                                 "source through chrony or gpsd sets it in the field)")


def check_gtsam() -> Check:
    from importlib.metadata import PackageNotFoundError, version

    try:
        import gtsam  # noqa: F401
    except ImportError as exc:
        return Check("gtsam", False, f"not importable ({exc}): the FGO and the batch smoother cannot run")
    try:
        v = version("gtsam")
    except PackageNotFoundError:
        v = "(version unknown)"
    return Check("gtsam", True, f"gtsam {v} importable (the FGO and the batch smoother)")


def check_cpu(site_path: Path, seconds: float) -> Check:
    """How much faster than real time this machine runs the three back-ends over a simulated
    seamless walk, in one process (the engine spreads them over the cores: this is its floor)."""
    from fieldnav.bench.walks import realtime_factor
    from fieldnav.core.mapconstraint import MapConstraint
    from fieldnav.core.site import load_site

    site = load_site(site_path)
    rtf = realtime_factor(site, MapConstraint(site), seconds=seconds, parallel=False)
    load = os.getloadavg()[0]
    cores = os.cpu_count() or 1
    text = (f"the three back-ends run {rtf:.0f}× faster than real time here (one process, {seconds:.0f} s "
            f"walk); load {load:.1f} on {cores} cores")
    if rtf < 3.0:
        return Check("cpu", False, text + " — too little headroom: select fewer back-ends")
    return Check("cpu", True, text)


def check_profile_and_site(site_path: Path) -> list[Check]:
    from fieldnav.core.site import DEMO_SITE, SiteError, load_site
    from fieldnav.sensing.calibration import CalibrationError, load_profiles
    from fieldnav.sensing.pdr import PdrConfig

    out = []
    try:
        profiles, active = load_profiles()
        if active:
            p = profiles[active]
            out.append(Check("profile", True, f"{active}: K = {p.k:.4f} ({p.k_unit}) from {len(p.walks)} walk(s)"))
        else:
            out.append(Check("profile", None, f"no active profile: the default K = {PdrConfig().k:.4f}; "
                                              "`fieldnav calibrate` a 30 m walk sets yours"))
    except CalibrationError as exc:
        out.append(Check("profile", False, str(exc)))
    try:
        site = load_site(site_path)
    except (SiteError, OSError) as exc:
        out.append(Check("site", False, str(exc)))
        return out
    demo = " — the demo site: `fieldnav site new` makes yours" if Path(site_path).resolve() == DEMO_SITE.resolve() else ""
    out.append(Check("site", True if not demo else None,
                     f"{site.name} ({site_path}): {len(site.buildings)} buildings, {len(site.anchors)} UWB anchors{demo}"))
    return out


def check_service() -> Check:
    from fieldnav.engine.server import engine_alive, socket_path

    running = f"an engine is running on {socket_path()}" if engine_alive() else "no engine running"
    if not shutil.which("systemctl"):
        return Check("service", None, f"{running}; no systemctl here")
    r = subprocess.run(["systemctl", "--user", "is-enabled", UNIT_NAME], capture_output=True, text=True)
    state = r.stdout.strip() or "not installed"
    if state in ("", "not-found") or "No such file" in r.stderr or r.returncode not in (0, 1):
        state = "not installed (`fieldnav install --service`)"
    return Check("service", None if state != "enabled" else True, f"{UNIT_NAME}: {state}; {running}")


def _cmd_doctor(args: argparse.Namespace) -> int:
    from drivers.serialio import discover

    ports = discover()
    checks = [check_serial_access(ports), *check_devices(ports, args.listen), check_disk(Path(args.sessions)),
              check_clock(), check_gtsam()]
    checks += check_profile_and_site(Path(args.site))
    if not args.quick:
        checks.append(check_cpu(Path(args.site), args.cpu_seconds))
    checks.append(check_service())
    for c in checks:
        print(c.line(), flush=True)
    failed = [c.name for c in checks if c.ok is False]
    print(f"{len(failed)} problem(s): {', '.join(failed)}" if failed else "all checks passed")
    return 1 if failed else 0


def add_parsers(sub, site_help: str) -> None:
    i = sub.add_parser("install", help="install the engine as a systemd user service, with udev rules for the devices")
    i.add_argument("--service", action="store_true", help="the engine's unit and the devices' udev rules")
    i.add_argument("--remove", action="store_true", help="disable the unit and remove what --service wrote")
    i.add_argument("--site", default=argparse.SUPPRESS, help=site_help)
    i.add_argument("--sessions", default="sessions", help="where the service's recordings go (default: ./sessions)")
    i.add_argument("--listen", type=float, default=1.2, help="seconds to listen on each port to identify it")
    i.set_defaults(func=_cmd_install)
    d = sub.add_parser("doctor", help="check the set-up: serial access, devices, disk, clock, gtsam, CPU, profile, site")
    d.add_argument("--site", default=argparse.SUPPRESS, help=site_help)
    d.add_argument("--sessions", default="sessions", help="where recordings go (for the disk check)")
    d.add_argument("--listen", type=float, default=1.2, help="seconds to listen on each port to identify it")
    d.add_argument("--quick", action="store_true", help="skip the CPU measurement (about 10 s)")
    d.add_argument("--cpu-seconds", type=float, default=120.0, help="simulated seconds for the CPU check")
    d.set_defaults(func=_cmd_doctor)

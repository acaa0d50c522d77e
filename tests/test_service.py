"""The Pi as a service: the unit and rules `install --service` writes, and `doctor`."""

import configparser
import os
import shutil
import subprocess
import sys

import pytest

from drivers.emulator import Emulators
from drivers.udev import parse_rules, rules_text, stable_kinds
from fieldnav.simulator import simulate


@pytest.fixture()
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    monkeypatch.setenv("FIELDNAV_RUNTIME_DIR", str(tmp_path / "rt"))
    monkeypatch.delenv("FIELDNAV_CONFIG_DIR", raising=False)
    return tmp_path


def _fieldnav(*args, cwd):
    return subprocess.run([sys.executable, "-m", "fieldnav", *args], capture_output=True, text=True, cwd=cwd,
                          env=os.environ.copy(), timeout=120)


def test_install_writes_a_valid_unit_and_rules_and_removes_them(home):
    r = _fieldnav("install", "--service", "--listen", "0.2", cwd=home)
    assert r.returncode == 0, r.stderr
    unit = home / "config" / "systemd" / "user" / "fieldnav-engine.service"
    rules = home / "config" / "fieldnav" / "99-fieldnav.rules"
    assert f"wrote {unit}" in r.stdout and "loginctl enable-linger" in r.stdout and "--remove" in r.stdout
    if shutil.which("systemd-analyze"):
        v = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
        assert v.returncode == 0, v.stdout + v.stderr
    cfg = configparser.ConfigParser(interpolation=None, strict=True)
    cfg.read_string(unit.read_text())
    cmd = cfg["Service"]["ExecStart"].split()
    assert cmd[0] == sys.executable and cmd[1:5] == ["-m", "fieldnav", "engine", "--foreground"]
    assert cfg["Service"]["Restart"] == "on-failure" and cfg["Install"]["WantedBy"] == "default.target"
    site = cmd[cmd.index("--site") + 1]
    assert os.path.isabs(site) and os.path.exists(site)
    parsed = parse_rules(rules.read_text())
    assert sorted(p['SYMLINK'] for p in parsed) == ["fieldnav-gnss", "fieldnav-imu", "fieldnav-uwb"]
    assert all(p['SUBSYSTEM'] == "tty" and p["GROUP"] == "dialout" for p in parsed)
    r = _fieldnav("install", "--service", "--remove", cwd=home)
    assert r.returncode == 0 and not unit.exists() and not rules.exists()


def test_the_unit_quotes_paths_with_spaces_and_percent_signs(tmp_path):
    from fieldnav.cli.service import unit_text

    unit = tmp_path / "fieldnav-engine.service"
    unit.write_text(unit_text(tmp_path / "my site" / "s%1.toml", tmp_path / "x y%" / "sessions"))
    cfg = configparser.ConfigParser(interpolation=None)
    cfg.read_string(unit.read_text())
    assert f'--site "{tmp_path}/my site/s%%1.toml"' in cfg["Service"]["ExecStart"]
    if shutil.which("systemd-analyze"):
        v = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
        assert v.returncode == 0, v.stdout + v.stderr


def test_install_refuses_a_broken_site_file(home):
    (home / "broken.toml").write_text("[site\n")
    r = _fieldnav("install", "--service", "--listen", "0.2", "--site", str(home / "broken.toml"), cwd=home)
    assert r.returncode == 1 and "not valid TOML" in r.stderr
    assert not (home / "config" / "systemd" / "user" / "fieldnav-engine.service").exists()


def test_rules_match_a_found_device_by_its_serial_and_reject_garbage():
    text = rules_text({"ublox": (0x1546, 0x01A9, "F9P-42")})
    parsed = {p["SYMLINK"]: p for p in parse_rules(text)}
    assert parsed["fieldnav-gnss"]["ATTRS{serial}"] == "F9P-42"
    assert parsed["fieldnav-gnss"]["ATTRS{idProduct}"] == "01a9"
    assert "ATTRS{serial}" not in parsed["fieldnav-imu"] and parsed["fieldnav-imu"]["ATTRS{idVendor}"] == "2639"
    with pytest.raises(ValueError, match="line 1"):
        parse_rules('SUBSYSTEM=="tty" SYMLINK+="x"')  # no comma between the pairs


def test_stable_links_name_the_kind(tmp_path):
    (tmp_path / "ttyACM3").write_text("")
    (tmp_path / "fieldnav-uwb").symlink_to(tmp_path / "ttyACM3")
    assert stable_kinds(tmp_path) == {str(tmp_path / "ttyACM3"): "dwm1001"}


def test_doctor_finds_the_emulated_devices_and_says_what_is_missing(home):
    run = simulate("indoor", 0)
    msgs = [m for m in run.messages() if m.t < 20.0]
    with Emulators(msgs, speed=1.0, kinds=("ublox", "xsens")) as emu:
        emu.start_streaming()
        r = _fieldnav("doctor", "--quick", "--listen", "0.8", cwd=home)
    lines = {ln[5:17].strip(): ln for ln in r.stdout.splitlines() if len(ln) > 17}
    assert r.returncode == 1, r.stdout + r.stderr  # the UWB tag is missing
    assert lines["ublox"].startswith("ok") and "emulated" in lines["ublox"]
    assert lines["xsens"].startswith("ok") and "MTData2" in lines["xsens"]
    assert lines["dwm1001"].startswith("FAIL") and "not found" in lines["dwm1001"]
    for name in ("serial", "disk", "clock", "gtsam", "profile", "site", "service"):
        assert name in lines, r.stdout
    assert "1 problem(s): dwm1001" in r.stdout

"""Where fieldnav keeps per-user runtime files (engine socket, the emulated-device registry), and
where its bundled files are (light: the command line imports it before parsing)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

DEMO_SITE = Path(__file__).resolve().parents[2] / "maps" / "demo_site.toml"  # the repository's maps/


def runtime_dir() -> Path:
    """``$FIELDNAV_RUNTIME_DIR``, else ``$XDG_RUNTIME_DIR/fieldnav``, else a per-user dir in /tmp;
    created with mode 0700 so only its user can reach what is inside."""
    base = os.environ.get("FIELDNAV_RUNTIME_DIR")
    if base:
        path = Path(base)
    elif os.environ.get("XDG_RUNTIME_DIR"):
        path = Path(os.environ["XDG_RUNTIME_DIR"]) / "fieldnav"
    else:
        path = Path(tempfile.gettempdir()) / f"fieldnav-{os.getuid()}"
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    return path


def config_home() -> Path:
    """``$XDG_CONFIG_HOME``, else ``~/.config``: where the user's systemd units live too."""
    return Path(os.environ.get("XDG_CONFIG_HOME") or Path.home() / ".config")


def config_dir() -> Path:
    """fieldnav's own settings (profiles, the udev rules it wrote): ``$FIELDNAV_CONFIG_DIR``, else
    ``fieldnav`` under :func:`config_home`."""
    return Path(os.environ.get("FIELDNAV_CONFIG_DIR") or config_home() / "fieldnav")

"""Pieces every screen uses: the engine snapshot poll, the status line, formatting helpers."""

from __future__ import annotations

import os
from functools import lru_cache

from textual.screen import Screen
from textual.widgets import Static

from fieldnav.core.site import Site, load_site


def site_file(path: str) -> Site:
    """The site at ``path``, read once per version of the file (screens that poll the engine's
    site ask for it several times a second; a megabyte of OSM footprints must not be read that
    often). Raises SiteError as :func:`load_site` does."""
    try:
        stamp = os.stat(path).st_mtime_ns
    except OSError:
        return load_site(path)  # says why in one line
    return _site_version(str(path), stamp)


@lru_cache(maxsize=4)
def _site_version(path: str, mtime_ns: int) -> Site:
    return load_site(path)


class KeyHints(Static):
    """The footer of key hints: built once from the screen's bindings. (Textual's Footer rebuilds
    its key widgets on every screen switch, a third of the switch time here.)"""

    DEFAULT_CSS = "KeyHints { dock: bottom; height: 1; background: $panel; }"

    def on_mount(self) -> None:
        keys = []
        for b in [*getattr(self.screen, "BINDINGS", []), *getattr(self.app, "BINDINGS", [])]:
            if getattr(b, "show", True) and getattr(b, "description", ""):
                shown = b.key_display or b.key.split(",")[0]
                shown = shown.replace("ctrl+", "^")
                keys.append(f"{shown} {b.description}")
        self.update("  ".join(keys), layout=False)

NAMES = {"eskf": "ESKF", "fgo": "FGO", "pf": "PF"}
LETTERS = {"eskf": "E", "fgo": "G", "pf": "P"}
STATE_MARK = {"ok": "OK", "degraded": "DEGRADED", "lost": "LOST", "connecting": "connecting", "configuring": "configuring"}


def fmt_num(v, spec: str = ".1f", none: str = "–") -> str:
    return none if v is None else format(v, spec)


def sigma(cov) -> float | None:
    """1-σ horizontal (m) from (var_e, cov_en, var_n)."""
    if not cov or any(c is None for c in cov):
        return None
    return (max(cov[0], 0.0) + max(cov[2], 0.0)) ** 0.5


def status_line(snap: dict | None) -> str:
    if snap is None:
        return "fieldnav · waiting for the engine…"
    rec = snap.get("recording", {})
    # the screen keys first: on an 80-column terminal the end of this line is cut off
    parts = [f"fieldnav · {snap.get('mode', '?')} · keys l d s r b k v ?", snap.get("site", {}).get("name", "")]
    devices = snap.get("devices", [])
    if snap.get("mode") == "devices" and all(d.get("state") == "lost" for d in devices):
        parts.insert(1, "NO DEVICES answering: plug them in; d, then ctrl+f rescans")
    if rec.get("active"):
        parts.append(f"● REC {rec.get('name')} {rec.get('duration', 0):.0f} s {rec.get('size_mib', 0):.1f} MiB")
    else:
        parts.append("not recording")
    parts.append(f"free {rec.get('free_mib', 0):,} MiB")
    return "  ·  ".join(parts)


class EngineScreen(Screen):
    """A screen that shows engine state: ``refresh_state()`` pulls the latest snapshot (a timer
    owned by the screen calls it ~10×/s; tests call it directly, so they need no clock)."""

    POLL_S = 0.1
    _status_text = ""

    def on_mount(self) -> None:
        self.set_interval(self.POLL_S, self.refresh_state)

    def on_screen_resume(self) -> None:
        # Arrive on the screen, not in a field: the footer's letter keys (q quit, r record …)
        # must reach the app, not type into the first input. Tab or a click enters a field.
        self.set_focus(None)

    def refresh_state(self) -> None:
        if not self.is_current:  # switched away (or the app is closing): nothing to draw
            return
        snap, tracks = self.app.client.snapshot()
        self.app.note_events()
        bar = self.query("#status")
        line = status_line(snap)
        if bar and line != self._status_text:
            self._status_text = line
            bar.first(Static).update(line)
        if snap is not None:
            self.show(snap, tracks)

    def show(self, snap: dict, tracks: dict) -> None:
        """Render one snapshot (each screen its own part)."""

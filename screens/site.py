"""Site: load a site, import footprints, pick the allowed building on the map, set the origin,
validate and save."""

from __future__ import annotations

import tomllib
from functools import partial
from pathlib import Path

import numpy as np
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.widgets import Input, Label, OptionList, Static

from fieldnav.core.footprints import MapFileError, load_footprints
from fieldnav.core.frame import LocalFrame
from fieldnav.core.site import SiteError, save_site, site_toml
from screens.braille import BrailleMap
from screens.common import EngineScreen, KeyHints, site_file


class SiteScreen(EngineScreen):
    POLL_S = 0.5  # slow-changing: twice a second is plenty
    BINDINGS = [
        Binding("ctrl+o", "load", "load site", priority=True),
        Binding("ctrl+i", "import_fp", "import footprints", show=False, priority=True),
        Binding("ctrl+s", "save", "validate & save", priority=True),
    ]

    def __init__(self) -> None:
        super().__init__(name="site")
        self._read: str | None = None  # the site file last read (or tried) for the screen
        self.footprints = []
        self.fp_path: Path | None = None
        self.current = None

    def compose(self) -> ComposeResult:
        yield Static(id="status", classes="status", markup=False)
        with Horizontal():
            with Vertical(id="site_form"):
                yield Label("site file")
                yield Input(id="site_path")
                yield Label("footprints (GeoJSON, Overpass, OSM XML)")
                yield Input(id="fp_path")
                yield Label("origin lat, lon, height")
                yield Input(id="origin")
                yield Label("allowed building (enter picks)")
                yield OptionList(id="buildings")
                yield Static(id="site_msg", markup=False)
            yield BrailleMap(id="site_map")
        yield KeyHints(markup=False)

    def show(self, snap: dict, tracks: dict) -> None:
        path = snap["site"]["path"]
        if path and self.current is None and path != self._read:
            self._show_site(path)

    def _show_site(self, path: str) -> None:
        """Read the site and its footprints in a worker thread (a city's OSM file is megabytes),
        then show them; a file that cannot be read is said once, not at every poll."""
        self._read = path
        self.run_worker(partial(self._read_site, path), thread=True, group="site_read", exclusive=True)

    def _read_site(self, path: str) -> None:
        try:
            site = site_file(path)
            fp = Path(path).parent / tomllib.loads(Path(path).read_text())["footprints"]["file"]  # load_site checked it
            fps = site.footprints or load_footprints(fp)
        except (SiteError, MapFileError, OSError, KeyError, tomllib.TOMLDecodeError) as exc:
            self.app.call_from_thread(self._say, str(exc))
            return
        self.app.call_from_thread(self._site_read, path, site, fp, fps)

    def _site_read(self, path: str, site, fp: Path, fps) -> None:
        self.current = site
        self.query_one("#site_path", Input).value = path
        f = site.frame
        self.query_one("#origin", Input).value = f"{f.lat0}, {f.lon0}, {f.h0}"
        self.query_one("#fp_path", Input).value = str(fp)
        self._set_footprints(fps, fp, site.allowed_id)
        self._say(f"{site.name}: {len(site.buildings)} buildings, {len(site.anchors)} anchors; allowed {site.allowed_id}")

    def _set_footprints(self, fps, path: Path, allowed: str | None) -> None:
        self.footprints, self.fp_path = fps, path
        ol = self.query_one("#buildings", OptionList)
        ol.clear_options()
        for fp in fps:
            ol.add_option(f"{'● ' if fp.osm_id == allowed else '  '}{fp.osm_id} {fp.name or ''}"[:40])
        self._draw(allowed)

    def _frame(self) -> LocalFrame:
        lat, lon, h = (float(v) for v in self.query_one("#origin", Input).value.split(","))
        return LocalFrame(lat, lon, h)

    def _draw(self, allowed: str | None) -> None:
        try:
            frame = self._frame()
        except ValueError:
            return
        from fieldnav.core.site import to_enu_geometry

        rings, chosen = [], []
        for fp in self.footprints:
            geom = to_enu_geometry(frame, fp.geometry)
            for poly in getattr(geom, "geoms", [geom]):
                (chosen if fp.osm_id == allowed else rings).append(np.asarray(poly.exterior.coords)[:, :2])
        m = self.query_one("#site_map", BrailleMap)
        m.follow = None
        m.set_site(rings, chosen, [], [(a.e, a.n, a.id) for a in (self.current.anchors if self.current else [])])
        pts = np.concatenate(chosen or rings) if (chosen or rings) else np.zeros((1, 2))
        m.center = tuple(pts.mean(axis=0))
        span = float(np.ptp(pts[:, 0])) if len(pts) > 1 else 50.0
        m.mpc = max(0.2, span / max(m.size.width, 20) * (1.2 if chosen else 1.0))
        m.redraw()

    def _say(self, text: str) -> None:
        self.query_one("#site_msg", Static).update(text)

    def action_load(self) -> None:
        path = self.query_one("#site_path", Input).value.strip()
        def loaded(reply: dict) -> None:
            if reply.get("ok"):
                self.current = None
                self._show_site(path)
            self._say(reply.get("message", ""))

        self.app.command({"cmd": "load_site", "path": path}, then=loaded)

    def action_import_fp(self) -> None:
        path = Path(self.query_one("#fp_path", Input).value.strip())
        self._say(f"reading {path.name} …")
        self.run_worker(partial(self._import_fp, path), thread=True, group="site_read", exclusive=True)

    def _import_fp(self, path: Path) -> None:
        """Worker thread: footprints from an OSM or GeoJSON file (megabytes for a city)."""
        try:
            fps = load_footprints(path)
        except MapFileError as exc:
            self.app.call_from_thread(self._say, str(exc))
            return
        self.app.call_from_thread(self._set_footprints, fps, path, None)
        self.app.call_from_thread(self._say, f"{len(fps)} footprints from {path.name}: pick the allowed building")

    def on_input_submitted(self, event: Input.Submitted) -> None:
        if event.input.id == "fp_path":
            self.action_import_fp()
        elif event.input.id == "site_path":
            self.action_load()
        elif event.input.id == "origin":
            self._draw(self._allowed())

    def _allowed(self) -> str | None:
        ol = self.query_one("#buildings", OptionList)
        text = ol.get_option_at_index(ol.highlighted).prompt if ol.highlighted is not None else ""
        parts = str(text).replace("●", "").split()
        return parts[0] if parts else None

    def on_option_list_option_selected(self, event: OptionList.OptionSelected) -> None:
        allowed = str(event.option.prompt).replace("●", "").split()[0]
        self._set_footprints(self.footprints, self.fp_path, allowed)
        self._say(f"allowed building: {allowed} (ctrl+s validates and saves)")

    def action_save(self) -> None:
        """Write the site file (validated by loading it first) and load it into the engine."""
        path = Path(self.query_one("#site_path", Input).value.strip() or "maps/site.toml")
        ol = self.query_one("#buildings", OptionList)
        allowed = next((str(ol.get_option_at_index(i).prompt).split()[1] for i in range(ol.option_count)
                        if str(ol.get_option_at_index(i).prompt).startswith("●")), None)
        if allowed is None or self.fp_path is None:
            self._say("import footprints and pick the allowed building first")
            return
        try:
            lat, lon, h = (float(v) for v in self.query_one("#origin", Input).value.split(","))
            rel = Path(self.fp_path).resolve()
            try:
                rel = rel.relative_to(path.resolve().parent)
            except ValueError:
                pass
            cur = self.current
            text = site_toml(cur.name if cur else path.stem, lat, lon, h, str(rel), allowed,
                             cur.anchors if cur else [], cur.walls if cur else [], cur.doorways if cur else [])
            site = save_site(path, text)
        except (ValueError, SiteError) as exc:
            self._say(f"not saved: {exc}")
            return
        self.current = site
        self.app.command({"cmd": "load_site", "path": str(path)},
                         then=lambda reply: self._say(f"saved {path}; {reply.get('message', '')}"))

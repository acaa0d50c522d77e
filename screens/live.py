"""Live: the Braille map following the walker, one panel per estimator, gating and NIS."""

from __future__ import annotations

import math
import time

import numpy as np
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.widgets import Sparkline, Static

from fieldnav.core.site import SiteError
from fieldnav.engine.settings import ONLINE
from screens.braille import BrailleMap
from screens.common import LETTERS, NAMES, EngineScreen, KeyHints, fmt_num, sigma, site_file


class LiveScreen(EngineScreen):
    BINDINGS = [
        Binding("plus,equals_sign", "zoom(0.7)", "zoom in", key_display="+"),
        Binding("minus", "zoom(1.4)", "zoom out", key_display="-"),
        Binding("left", "pan(-8, 0)", "pan", show=False), Binding("right", "pan(8, 0)", "pan", show=False),
        Binding("up", "pan(0, 4)", "pan", show=False), Binding("down", "pan(0, -4)", "pan", show=False),
        Binding("f", "follow", "follow"),
        Binding("1", "toggle('eskf')", "ESKF", show=False), Binding("2", "toggle('fgo')", "FGO", show=False),
        Binding("3", "toggle('pf')", "PF", show=False),
        Binding("p", "primary", "primary"),
        Binding("m", "app.marker", "marker"),
        Binding("w", "foxglove", "live Foxglove"),
        Binding("x", "start_here", "start here"),
    ]

    def __init__(self) -> None:
        super().__init__(name="live")
        self._site_path: str | None = None
        self._texts: dict[str, str] = {}
        self._asked: tuple[list[str], str] | None = None  # (estimators, primary) the last key asked for ...
        self._asked_at = -math.inf  # ... and when (monotonic s)

    def compose(self) -> ComposeResult:
        yield Static(id="status", classes="status", markup=False)
        with Horizontal():
            yield BrailleMap(id="map")
            with Vertical(id="side"):
                yield Static(id="estimators", markup=False)
                yield Static(id="walk", markup=False)
                yield Static("NIS (primary)", classes="label")
                yield Sparkline([], id="nis")
                yield Static(id="gating", markup=False)
        yield KeyHints(markup=False)

    def _load_site(self, path: str) -> None:
        """Footprints, walls and anchors for the map, from the engine's site file."""
        self._site_path = path
        try:
            site = site_file(path)
        except SiteError:
            return
        self.query_one(BrailleMap).show_site(site)

    def show(self, snap: dict, tracks: dict) -> None:
        site_path = snap["site"]["path"]
        if site_path and site_path != self._site_path:
            self._load_site(site_path)
        est = snap["estimators"]
        m = self.query_one(BrailleMap)
        m.follow = est["primary"] if m.follow is not None else None
        layers = {k: np.asarray(v, float).reshape(-1, 2) for k, v in tracks.items() if len(v)}
        heads = {k: (s["e"], s["n"]) for k, s in est["state"].items() if k in est["selected"]}
        if len(tracks.get("truth", ())):
            heads["truth"] = tuple(float(v) for v in tracks["truth"][-1])
        m.set_layers({k: v[-1500:] if k in ("gnss", "uwb") else v for k, v in layers.items()}, heads)
        self._put("#estimators", self._estimator_text(est))
        self._put("#walk", f"steps {snap['steps']}   distance {snap['distance']:.1f} m")
        nis = snap["nis"].get(est["primary"]) or []
        # 0 anchors the scale; with no NIS yet, no data (Textual draws a lone value as full bars,
        # which read as "NIS at its worst" while the back-end was still initialising).
        self.query_one("#nis", Sparkline).data = [0.0, *(min(v, 30.0) for v in nis)] if nis else []
        self._put("#gating", self._gating_text(snap["gating"]))

    def _put(self, selector: str, text: str) -> None:
        """Update a text panel only when its text changed (an update costs a layout pass)."""
        if self._texts.get(selector) != text:
            self._texts[selector] = text
            self.query_one(selector, Static).update(text)

    @staticmethod
    def _estimator_text(est: dict) -> str:
        lines = []
        for i, name in enumerate(ONLINE, start=1):
            on = name in est["selected"]
            prim = " ◀ primary" if name == est["primary"] else ""
            lines.append(f"[{'x' if on else ' '}] {i} {LETTERS[name]} {NAMES[name]}{prim}")
            s = est["state"].get(name)
            if on and s:
                sd = sigma(s["cov"])
                lines.append(f"   e {s['e']:7.1f} n {s['n']:7.1f}")
                err = f"  err {fmt_num(s.get('error'), '.2f')} m" if s.get("error") is not None else ""
                lines.append(f"   σ {fmt_num(sd, '.2f')} m  {s['status']}{err}")
            elif on:  # what it waits for: "initialising: 12/20 s of fixes", "waiting for UWB" …
                why = (est.get("waiting") or {}).get(name, "waiting for fixes or ranges")
                why = why.replace("initialising: ", "start: ").replace("indoors: waiting for UWB to initialise",
                                                                     "start: waiting for UWB")
                lines.append(f"   {why}"[:30])  # the panel's width
        return "\n".join(lines)

    @staticmethod
    def _gating_text(gating: list[dict]) -> str:
        out = ["gating (latest)"]
        for g in gating[-5:][::-1]:
            nis = f" NIS {g['nis']:.1f}" if g.get("nis") is not None else ""
            reason = f": {g['reason']}" if g.get("reason") else ""
            out.append(f"{LETTERS.get(g['estimator'], '?')} {g['source']} {g['decision']}{nis}{reason}"[:32])
        return "\n".join(out)

    # -- actions ---------------------------------------------------------------------------------
    def action_zoom(self, factor: float) -> None:
        self.query_one(BrailleMap).zoom(factor)

    def action_pan(self, dx: float, dy: float) -> None:
        self.query_one(BrailleMap).pan(dx, dy)

    def action_follow(self) -> None:
        m = self.query_one(BrailleMap)
        m.follow = "eskf" if m.follow is None else None
        self.notify("following the primary estimator" if m.follow else "free map (arrows pan)")

    SETTLE_S = 1.0  # s after a key the snapshots may still show the engine as it was

    def _choice(self) -> tuple[list[str], str] | None:
        """The estimators and the primary as the engine will have them once the commands already
        sent are answered and the snapshots show it: two quick presses of "2" turn the FGO off and
        on again, not off twice."""
        if self._asked is not None and (self.app.pending or time.monotonic() - self._asked_at < self.SETTLE_S):
            return self._asked
        snap, _ = self.app.client.snapshot()
        return (list(snap["estimators"]["selected"]), snap["estimators"]["primary"]) if snap else None

    def action_toggle(self, name: str) -> None:
        choice = self._choice()
        if choice is None:
            return
        sel, primary = choice
        sel = [n for n in sel if n != name] if name in sel else [n for n in ONLINE if n in sel or n == name]
        if sel:
            self._asked, self._asked_at = (sel, primary if primary in sel else sel[0]), time.monotonic()
        self.app.command({"cmd": "select_estimators", "estimators": sel})

    def action_start_here(self) -> None:
        """The walk starts at the centre of the map (the ``+`` of a free map: pan it onto the
        spot with the arrows): the Record screen's "start at" field gets its E,N."""
        m = self.query_one(BrailleMap)
        if m.follow is not None:
            self.notify("pan the map first (arrows): the start goes where its + is", severity="warning")
            return
        e, n = m.center
        self.app.get_screen("record").query_one("#start").value = f"{e:.1f},{n:.1f}"
        self.notify(f"the walk starts at {e:.1f}, {n:.1f} (the map's +): ctrl+r on Record records from there")

    def action_foxglove(self) -> None:
        """Live Foxglove on or off in the engine; the toast says where to connect."""
        self.app.command({"cmd": "foxglove"})

    def action_primary(self) -> None:
        choice = self._choice()
        if choice is None or not choice[0]:
            return
        sel, primary = choice
        nxt = sel[(sel.index(primary) + 1) % len(sel)] if primary in sel else sel[0]
        self._asked, self._asked_at = (sel, nxt), time.monotonic()
        self.app.command({"cmd": "set_primary", "estimator": nxt})

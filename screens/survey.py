"""Survey: anchors from tag ranges at marked points, the geometry (HDOP) over the building, and a
live check of measured against predicted ranges."""

from __future__ import annotations

from functools import partial

import numpy as np
from textual.app import ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.widgets import Input, Label, Static, TextArea

from fieldnav.core.site import SiteError
from fieldnav.sensing.survey import SurveyError, hdop_map, live_check
from screens.common import EngineScreen, KeyHints, site_file

GUIDE = ("ctrl+t imports anchors from a file. Marked points (name,e,n[,u] a line, site metres; put some near "
         "the corner anchors). Stand the tag on a point, type its name, ctrl+b; after ~10 s ctrl+e. "
         "Then ctrl+o solves, ctrl+s saves the anchors into the site.")


def hdop_text(site, width: int = 40) -> str:
    """The expected HDOP over the allowed building as characters: . < 1.5, : < 2.5, ! worse, X no fix."""
    step = max((site.allowed.polygon.bounds[2] - site.allowed.polygon.bounds[0]) / width, 0.5)
    _, _, hd = hdop_map(site, step=step)
    rows = []
    for row in hd[::-2]:  # north up; a cell is twice as tall as wide
        rows.append("".join(" " if np.isnan(v) else "X" if np.isinf(v) else "." if v < 1.5 else ":" if v < 2.5
                            else "!" for v in row))
    poor = int(np.sum(np.isinf(hd) | (hd >= 2.5)))
    total = int(np.sum(~np.isnan(hd)))
    warn = f"coverage poor in {poor} of {total} cells" if poor else "coverage good everywhere"
    return "\n".join(rows + [f". HDOP<1.5  : <2.5  ! worse  X <3 anchors in sight — {warn}"])


class SurveyScreen(EngineScreen):
    POLL_S = 0.25
    BINDINGS = [
        Binding("ctrl+b", "begin", "at point", priority=True),
        Binding("ctrl+e", "end", "done", priority=True),
        Binding("ctrl+o", "solve", "solve", priority=True),
        Binding("ctrl+s", "save", "save anchors", priority=True),
        Binding("ctrl+g", "geometry", "geometry", priority=True),
        Binding("ctrl+t", "import_anchors", "import anchors", priority=True),
    ]

    def __init__(self) -> None:
        super().__init__(name="survey")
        self._site_path = None

    def compose(self) -> ComposeResult:
        yield Static(id="status", classes="status", markup=False)
        yield Static(GUIDE, classes="hint", markup=False)
        with Horizontal():
            with Vertical(id="survey_left"):
                yield TextArea(id="points")
                with Horizontal(classes="row"):
                    yield Label("point ")
                    yield Input(placeholder="name", id="point")
                with Horizontal(classes="row"):
                    yield Label("tapes ")
                    yield Input(placeholder="A,B,m; … (optional)", id="tapes")
                yield Label("import anchors (id,e,n or id,lat,lon)")
                yield Input(placeholder="anchors.csv", id="anchor_file")
                yield Input(placeholder="ties: name,x,y,lat,lon (grid)", id="tie_file")
                yield Static(id="import_msg", markup=False)
            with Vertical():
                yield Static(id="survey_state", markup=False)
                yield Static("ctrl+g draws the expected HDOP over the building", id="geometry", markup=False)
        yield KeyHints(markup=False)

    def points(self) -> dict[str, tuple[float, float, float]]:
        out = {}
        for i, line in enumerate(self.query_one("#points", TextArea).text.splitlines(), 1):
            if not line.strip() or line.startswith("#"):
                continue
            f = [x.strip() for x in line.split(",")]
            try:
                out[f[0]] = (float(f[1]), float(f[2]), float(f[3]) if len(f) > 3 else 1.2)
            except (ValueError, IndexError):
                raise SurveyError(f"points line {i} is not name,e,n[,u]") from None
        return out

    def show(self, snap: dict, tracks: dict) -> None:
        sv = snap.get("survey", {})
        lines = [f"collecting at {sv['point']} …" if sv.get("point") else "not collecting"]
        for p, counts in sv.get("counts", {}).items():
            lines.append(f"  {p}: " + (" ".join(f"{a}×{n}" for a, n in counts.items()) or "no ranges yet"))
        if sv.get("results"):
            lines.append("anchor      e        n    bias    σ     flag")
            for r in sv["results"]:
                lines.append(f"{r['id']:<6} {r['e']:8.3f} {r['n']:8.3f} {r['bias']:6.3f} {r['sigma']:5.3f}  {r['flag']}")
        lines += self._live(snap)
        self.query_one("#survey_state", Static).update("\n".join(lines))

    def _live(self, snap: dict) -> list[str]:
        """Measured ranges against those the anchors predict at the primary estimate."""
        est = snap["estimators"]["state"].get(snap["estimators"]["primary"])
        if not est or not snap.get("uwb_ranges") or not snap["site"]["path"]:
            return []
        try:
            site = site_file(snap["site"]["path"])
        except SiteError:
            return []
        rows = live_check((est["e"], est["n"], 1.2), snap["uwb_ranges"], site)
        return ["live check at the estimate (measured / predicted / diff, m):"] + [
            f"  {a:<6} {m:6.2f} {p:6.2f} {d:+6.2f}" for a, m, p, d in rows]

    def action_begin(self) -> None:
        self.app.command({"cmd": "survey_start", "point": self.query_one("#point", Input).value})

    def action_end(self) -> None:
        self.app.command({"cmd": "survey_stop"})

    def tapes(self) -> list[list]:
        """Taped anchor-to-anchor distances: ``A,B,metres`` separated by semicolons."""
        out = []
        for item in self.query_one("#tapes", Input).value.split(";"):
            if not item.strip():
                continue
            try:
                a, b, d = (x.strip() for x in item.split(","))
                out.append([a, b, float(d)])
            except ValueError:
                raise SurveyError(f"a tape is A,B,metres, not {item.strip()!r}") from None
        return out

    def action_solve(self) -> None:
        try:
            pts, tapes = self.points(), self.tapes()
        except SurveyError as exc:
            self.notify(str(exc), severity="error")
            return
        self.app.command({"cmd": "survey_solve", "points": {k: list(v) for k, v in pts.items()}, "tapes": tapes})

    def action_save(self) -> None:
        self.app.command({"cmd": "survey_save"})

    def action_import_anchors(self) -> None:
        cmd = {"cmd": "anchors_import", "file": self.query_one("#anchor_file", Input).value.strip()}
        tie = self.query_one("#tie_file", Input).value.strip()
        if tie:
            cmd["tie"] = tie
        # the residuals stay in view, not only in the toast
        self.app.command(cmd, then=lambda reply: self.query_one("#import_msg", Static).update(reply.get("message", "")))

    def action_geometry(self) -> None:
        snap, _ = self.app.client.snapshot()
        if not snap or not snap["site"]["path"]:
            return
        self.query_one("#geometry", Static).update("working out the anchors' geometry …")
        self.run_worker(partial(self._geometry, snap["site"]["path"]), thread=True, group="geometry", exclusive=True)

    def _geometry(self, path: str) -> None:
        """Worker thread: the HDOP map takes a tenth of a second or more (a grid of solves)."""
        try:
            text = hdop_text(site_file(path))
        except SiteError as exc:
            text = str(exc)
        self.app.call_from_thread(self.query_one("#geometry", Static).update, text)

"""A map drawn in Braille dots with Textual's Line API (DESIGN.md §8).

World metres are rasterised with numpy into one dot grid per layer, two dots across and four
down per cell, one scale for both axes so that metres stay square. A cell takes the colour of
its highest layer, and letters mark what must read without colour: each track's head (E, G, P,
T) and the anchors (A). Rows are cached as Strips; ``render_line`` is a list lookup.
"""

from __future__ import annotations

import numpy as np
from rich.segment import Segment
from rich.style import Style
from textual.geometry import Size
from textual.strip import Strip
from textual.widget import Widget

# dot (row, col) inside a cell -> bit of U+2800
_BITS = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]], dtype=np.uint8)
HEAD_LETTERS = {"eskf": "E", "fgo": "G", "pf": "P", "truth": "T"}
STYLES = {
    "building": Style(color="grey50"), "allowed": Style(color="green"), "wall": Style(color="grey70"),
    "gnss": Style(color="red"), "uwb": Style(color="magenta"), "truth": Style(color="white"),
    "eskf": Style(color="cyan", bold=True), "fgo": Style(color="yellow", bold=True),
    "pf": Style(color="bright_green", bold=True), "anchor": Style(color="magenta", bold=True),
}
ORDER = ("building", "allowed", "wall", "gnss", "uwb", "truth", "pf", "fgo", "eskf")  # later = on top
_GLYPHS = np.array([" "] + [chr(0x2800 + i) for i in range(1, 256)], dtype=object)


def outline_points(lines: list[np.ndarray], step: float = 0.25) -> np.ndarray:
    """Dense points along polylines (each an (k, 2) array), for drawing outlines as dots."""
    pts = []
    for ln in lines:
        for a, b in zip(ln[:-1], ln[1:]):
            n = max(2, int(np.hypot(*(b - a)) / step) + 1)
            w = np.linspace(0.0, 1.0, n)[:, None]
            pts.append(a + w * (b - a))
    return np.concatenate(pts) if pts else np.zeros((0, 2))


class BrailleCanvas:
    """Layers of world points → rows of (text, style) runs for a ``width`` × ``height`` cell area."""

    def __init__(self, width: int, height: int, center: tuple[float, float], metres_per_cell: float) -> None:
        self.width, self.height = max(1, width), max(1, height)
        self.center = center
        self.mpc = metres_per_cell  # metres per cell across (a cell is two dots wide)

    def _dots(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World (e, n) → dot column and row (ints), only those inside the canvas."""
        if len(pts) == 0:
            return np.zeros(0, int), np.zeros(0, int)
        per_dot = self.mpc / 2.0
        cols = np.floor((pts[:, 0] - self.center[0]) / per_dot + self.width).astype(int)
        rows = np.floor((self.center[1] - pts[:, 1]) / per_dot + 2 * self.height).astype(int)
        ok = (cols >= 0) & (cols < 2 * self.width) & (rows >= 0) & (rows < 4 * self.height)
        return cols[ok], rows[ok]

    def cell_of(self, e: float, n: float) -> tuple[int, int] | None:
        c, r = self._dots(np.array([[e, n]]))
        return (int(c[0]) // 2, int(r[0]) // 4) if len(c) else None

    def render(self, layers: dict[str, np.ndarray], labels: list[tuple[float, float, str, str]]) -> list[list[tuple[str, Style]]]:
        bits = np.zeros((self.height, self.width), np.uint8)
        owner = np.full((self.height, self.width), -1, np.int16)
        for rank, name in enumerate(ORDER):
            pts = layers.get(name)
            if pts is None or len(pts) == 0:
                continue
            c, r = self._dots(np.asarray(pts, dtype=float).reshape(-1, 2))
            if len(c) == 0:
                continue
            np.bitwise_or.at(bits, (r // 4, c // 2), _BITS[r % 4, c % 2])
            owner[r // 4, c // 2] = rank
        chars = _GLYPHS[bits]
        styles = list(STYLES[name] for name in ORDER)  # owner code k -> styles[k]; -1 -> plain
        taken: set[tuple[int, int]] = set()
        for e, n, text, style in labels:
            cell = self.cell_of(e, n)
            if cell is None:
                continue
            col, row = cell
            while (col, row) in taken and col < self.width - 1:  # heads in one cell sit side by side
                col += 1
            taken.add((col, row))
            styles.append(STYLES.get(style, Style(bold=True)))
            code = len(styles) - 1
            for k, ch in enumerate(text[: self.width - col]):
                chars[row, col + k] = ch
                owner[row, col + k] = code
        plain = Style()
        rows = []
        for r in range(self.height):
            own = owner[r].astype(int)
            cuts = [0, *(np.flatnonzero(np.diff(own)) + 1).tolist(), self.width]
            line = chars[r]
            rows.append([("".join(line[a:b]), styles[own[a]] if own[a] >= 0 else plain)
                         for a, b in zip(cuts[:-1], cuts[1:])])
        return rows


class BrailleMap(Widget, can_focus=True):
    """The live map: footprints, walls, anchors, raw fixes and one track per estimator."""

    DEFAULT_CSS = "BrailleMap { height: 1fr; width: 1fr; }"

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.base_layers: dict[str, np.ndarray] = {}
        self.anchor_marks: list[tuple[float, float, str]] = []
        self.live_layers: dict[str, np.ndarray] = {}
        self.heads: dict[str, tuple[float, float]] = {}
        self.center = (15.0, 0.0)
        self.mpc = 1.0  # metres per cell
        self.follow: str | None = "eskf"
        self._strips: list[Strip] = []
        self._sig: tuple = ()
        self._size = Size(0, 0)

    # -- data in ---------------------------------------------------------------------------------
    def set_site(self, buildings: list[np.ndarray], allowed: list[np.ndarray], walls: list[np.ndarray],
                 anchors: list[tuple[float, float, str]]) -> None:
        self.base_layers = {"building": outline_points(buildings), "allowed": outline_points(allowed),
                       "wall": outline_points(walls)}
        self.anchor_marks = anchors
        self.redraw()

    def show_site(self, site) -> None:
        """A :class:`fieldnav.core.site.Site`'s footprints (the allowed building apart), walls and
        anchors as the map's base layers; centred on the allowed building."""
        buildings, allowed = [], []
        for b in site.buildings:
            for poly in getattr(b.polygon, "geoms", [b.polygon]):
                (allowed if b.osm_id == site.allowed_id else buildings).append(np.asarray(poly.exterior.coords)[:, :2])
        walls = [np.asarray(w.coords)[:, :2] for w in site.walls]
        self.set_site(buildings, allowed, walls, [(a.e, a.n, a.id) for a in site.anchors])
        if allowed:
            self.center = tuple(np.mean(np.concatenate(allowed), axis=0))

    def fit(self, points: np.ndarray) -> None:
        """Centre on ``points`` (k, 2) and zoom so they all show, for a fixed picture (no follow)."""
        pts = np.asarray(points, float).reshape(-1, 2)
        pts = pts[np.isfinite(pts).all(1)]
        if not len(pts):
            return
        lo, hi = pts.min(0), pts.max(0)
        self.follow = None
        self.center = (float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2)
        w, h = max(self.size.width, 20), max(self.size.height, 6)
        self.mpc = float(np.clip(max((hi[0] - lo[0]) / (0.9 * w), (hi[1] - lo[1]) / (2 * 0.9 * h), 0.1), 0.1, 50.0))
        self.redraw()

    def set_layers(self, layers: dict[str, np.ndarray], heads: dict[str, tuple[float, float]]) -> None:
        sig = (tuple((k, len(v)) for k, v in layers.items()), tuple(sorted(heads.items())))
        if sig == self._sig:
            return  # nothing new: keep the cached strips
        self._sig = sig
        self.live_layers, self.heads = layers, heads
        self._follow()
        self.redraw()

    # -- view ------------------------------------------------------------------------------------
    def zoom(self, factor: float) -> None:
        self.mpc = float(np.clip(self.mpc * factor, 0.1, 50.0))
        self.redraw()

    def pan(self, dx_cells: float, dy_cells: float) -> None:
        self.follow = None
        self.center = (self.center[0] + dx_cells * self.mpc, self.center[1] + dy_cells * self.mpc * 2)
        self.redraw()

    def _follow(self) -> None:
        """Re-centre in jumps when the followed head nears the edge (not every frame)."""
        head = self.heads.get(self.follow) if self.follow else None
        if head is None:
            return
        w, h = max(self.size.width, 1), max(self.size.height, 1)
        dx, dy = (head[0] - self.center[0]) / self.mpc, (head[1] - self.center[1]) / (2 * self.mpc)
        if abs(dx) > 0.35 * w or abs(dy) > 0.35 * h:
            self.center = head

    def redraw(self) -> None:
        w, h = self.size.width, self.size.height
        if w <= 0 or h <= 0:
            return
        canvas = BrailleCanvas(w, h, self.center, self.mpc)
        layers = {**self.base_layers, **self.live_layers}
        labels = [(e, n, "A", "anchor") for e, n, _ in self.anchor_marks]
        labels += [(e, n, HEAD_LETTERS.get(name, name[:1].upper()), name) for name, (e, n) in self.heads.items()]
        rows = canvas.render(layers, labels)
        if h >= 3 and w >= 16:
            rows[-1] = _overlay(rows[-1], 0, scale_bar(self.mpc))
            rows[0] = _overlay(rows[0], w - 2, "N↑")
            if self.follow is None:  # a free map: its centre is where `x` on Live puts the walk's start
                rows[h // 2] = _overlay(rows[h // 2], w // 2, "+")
        self._strips = [Strip([Segment(text, style) for text, style in runs]) for runs in rows]
        self._size = Size(w, h)
        self.refresh()

    def on_resize(self) -> None:
        self.redraw()

    def render_line(self, y: int) -> Strip:
        if y < len(self._strips) and self._size == self.size:
            return self._strips[y]
        return Strip.blank(self.size.width, Style())  # a style, never None: NO_COLOR filters need one

    def text_rows(self) -> list[str]:
        """The map as plain text (tests, screenshots)."""
        return ["".join(seg.text for seg in strip) for strip in self._strips]


def scale_bar(metres_per_cell: float) -> str:
    """A scale bar of a round length (1, 2 or 5 × 10ᵏ m) some 6–15 cells long, e.g. ``├────┤ 10 m``."""
    length = 1.0
    for k in range(-1, 5):
        for m in (1, 2, 5):
            length = m * 10.0**k
            if length / metres_per_cell >= 6:
                cells = max(int(round(length / metres_per_cell)), 2)
                return "├" + "─" * (cells - 2) + "┤ " + f"{length:g} m"
    return f"{length:g} m"


def _overlay(runs: list[tuple[str, Style]], col: int, text: str) -> list[tuple[str, Style]]:
    """A rendered row with ``text`` written over it from column ``col`` (plain style), cut at
    the row's end: the scale bar and the north mark sit on the map."""
    cells = [(ch, st) for chunk, st in runs for ch in chunk]
    for k, ch in enumerate(text):
        if 0 <= col + k < len(cells):
            cells[col + k] = (ch, Style(bold=True))
    out: list[tuple[str, Style]] = []
    for ch, st in cells:
        if out and out[-1][1] == st:
            out[-1] = (out[-1][0] + ch, st)
        else:
            out.append((ch, st))
    return out

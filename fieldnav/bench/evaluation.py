"""Horizontal error against a reference, the paper's metrics, and the empirical CDF.

The reference is interpolated at each estimate's own timestamp (estimates outside the
reference's time span are not scored). Metrics are in metres.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from fieldnav.core.messages import Estimate

METRICS = ("mean", "median", "rmse", "std", "max", "p95")


@dataclass(frozen=True)
class Reference:
    """A reference trajectory: times (s) and local ENU positions (m), sorted by time."""

    t: np.ndarray
    e: np.ndarray
    n: np.ndarray

    def at(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Interpolated (e, n) at t, and a mask of the times the reference covers."""
        t = np.asarray(t, dtype=float)
        ok = (t >= self.t[0]) & (t <= self.t[-1])
        return np.interp(t, self.t, self.e), np.interp(t, self.t, self.n), ok


def estimates_array(estimates: Iterable[Estimate]) -> np.ndarray:
    """(k, 3) array of t, e, n."""
    rows = [(x.t, x.e, x.n) for x in estimates]
    return np.array(rows, dtype=float).reshape(-1, 3)


def horizontal_errors(traj: np.ndarray, ref: Reference) -> np.ndarray:
    """Horizontal error (m) of each (t, e, n) row that the reference covers."""
    if len(traj) == 0:
        return np.zeros(0)
    re, rn, ok = ref.at(traj[:, 0])
    return np.hypot(traj[ok, 1] - re[ok], traj[ok, 2] - rn[ok])


def timed_errors(traj: np.ndarray, ref: Reference) -> tuple[np.ndarray, np.ndarray]:
    """(times, horizontal errors) of the (t, e, n) rows the reference covers."""
    if not len(traj):
        return np.zeros(0), np.zeros(0)
    _, _, ok = ref.at(traj[:, 0])
    return traj[ok, 0], horizontal_errors(traj, ref)


def metrics(errors: np.ndarray) -> dict[str, float]:
    """mean / median / RMSE / STD / max / p95 of horizontal errors (NaN when there are none)."""
    err = np.asarray(errors, dtype=float)
    err = err[np.isfinite(err)]
    if len(err) == 0:
        return {k: float("nan") for k in METRICS}
    return {
        "mean": float(err.mean()),
        "median": float(np.median(err)),
        "rmse": float(np.sqrt(np.mean(err**2))),
        "std": float(err.std()),
        "max": float(err.max()),
        "p95": float(np.percentile(err, 95)),
    }


def ecdf(errors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF: sorted errors and the share of errors at or below each."""
    x = np.sort(np.asarray(errors, dtype=float))
    return x, np.arange(1, len(x) + 1) / max(len(x), 1)


def nees_values(estimates: list[Estimate], ref: Reference) -> np.ndarray:
    """Normalised estimation error squared eᵀP⁻¹e per estimate (2 on average when P is honest)."""
    if not estimates:
        return np.zeros(0)
    arr = np.array([(x.t, x.e, x.n, *x.cov) for x in estimates], dtype=float)
    re, rn, ok = ref.at(arr[:, 0])
    ex, ey = arr[:, 1] - re, arr[:, 2] - rn
    a, b, c = arr[:, 3], arr[:, 4], arr[:, 5]
    det = a * c - b * b
    good = ok & (det > 1e-12) & np.isfinite(det)
    val = (c * ex * ex - 2 * b * ex * ey + a * ey * ey) / np.where(good, det, 1.0)
    return val[good]


# -- references from files, and the CDF as text and as a picture ---------------------------------
class ReferenceFileError(ValueError):
    """A reference file that cannot be used; the message is one line."""


def _clock(t: np.ndarray, epoch_offset: float) -> np.ndarray:
    """Reference times as session host time: UNIX seconds (> 1e8) are converted, others kept."""
    return t - epoch_offset if len(t) and np.median(t) > 1e8 else t


def load_reference(path, frame, epoch_offset: float, origin: tuple[float, ...] | None = None,
                   rotation: float = 0.0) -> Reference:
    """A CSV with a ``t,lat,lon``, ``t,e,n`` (the site's frame) or ``t,x,y`` header (a local
    frame of its own: ``origin`` LAT,LON[,H] and its x axis ``rotation`` degrees counter-clockwise
    from east), or a TUM file (``t x y z qx qy qz qw``, x = east, y = north). Times are session
    host seconds, or UNIX seconds."""
    from pathlib import Path

    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ReferenceFileError(f"{path}: {exc.strerror or exc}") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ReferenceFileError(f"{path.name}: empty reference")
    head = [h.strip().lower() for h in lines[0].split(",")]
    try:
        if {"t", "lat", "lon"} <= set(head) or {"t", "e", "n"} <= set(head) or {"t", "x", "y"} <= set(head):
            rows = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]], dtype=float).reshape(-1, len(head))
            col = {h: i for i, h in enumerate(head)}
            t = rows[:, col["t"]]
            if "e" in col:
                e, n = rows[:, col["e"]], rows[:, col["n"]]
            elif "lat" in col:
                e, n, _ = frame.to_enu(rows[:, col["lat"]], rows[:, col["lon"]])
            else:
                e, n = _local_to_site(rows[:, col["x"]], rows[:, col["y"]], origin, rotation, frame, path.name)
        else:
            rows = np.array([[float(v) for v in ln.split()] for ln in lines], dtype=float)
            if rows.ndim != 2 or rows.shape[1] != 8:
                raise ValueError("not 8 columns")
            t, e, n = rows[:, 0], rows[:, 1], rows[:, 2]
    except ValueError as exc:
        if isinstance(exc, ReferenceFileError):
            raise
        raise ReferenceFileError(f"{path.name}: not a t,lat,lon / t,e,n / t,x,y CSV or a TUM file ({exc})") from None
    return reference_from(t, e, n, epoch_offset, path.name)


def reference_from(t, e, n, epoch_offset: float, what: str) -> Reference:
    """A Reference from unsorted rows (times session or UNIX seconds)."""
    t, e, n = (np.asarray(v, dtype=float) for v in (t, e, n))
    if len(t) < 2:
        raise ReferenceFileError(f"{what}: a reference needs at least two rows")
    order = np.argsort(t)
    return Reference(_clock(t[order], epoch_offset), e[order], n[order])


def _local_to_site(x, y, origin, rotation: float, frame, name: str):
    """A reference frame's own x, y (its origin, its x axis ``rotation``° counter-clockwise from
    east) into the site's ENU."""
    from fieldnav.core.frame import LocalFrame

    if origin is None:
        raise ReferenceFileError(f"{name}: t,x,y is in a frame of its own: give --ref-origin LAT,LON "
                                 "(and --ref-rotation DEG)")
    th = np.radians(rotation)
    de, dn = x * np.cos(th) - y * np.sin(th), x * np.sin(th) + y * np.cos(th)
    own = LocalFrame(*origin) if len(origin) == 3 else LocalFrame(origin[0], origin[1], frame.h0)
    lat, lon, _ = own.to_geodetic(de, dn)
    e, n, _ = frame.to_enu(lat, lon)
    return e, n


def align_time(tracks: dict[str, np.ndarray], ref: Reference, span: float = 10.0) -> float:
    """The clock offset (s, added to the reference's times) that makes the estimates agree best
    with the reference — the median over estimators of their RMSE, searched over ±``span`` s
    (0.1 s grid, then 5 ms around the best). For a reference on another clock (a receiver's,
    a motion-capture system's)."""
    def cost(dt: float) -> float:
        shifted = Reference(ref.t + dt, ref.e, ref.n)
        out = []
        for traj in tracks.values():
            err = horizontal_errors(traj, shifted)
            if len(err) > 10:
                out.append(float(np.sqrt(np.mean(err * err))))
        return float(np.median(out)) if out else math.inf

    grid = np.arange(-span, span + 1e-9, 0.1)
    costs = [cost(d) for d in grid]
    if not np.isfinite(costs).any():
        raise ReferenceFileError(f"the reference ({ref.t[0]:.1f}–{ref.t[-1]:.1f} s) overlaps no estimates within "
                                 f"±{span:g} s: is it on the session's clock (session or UNIX seconds)?")
    best = float(grid[int(np.argmin(costs))])
    fine = np.clip(np.arange(best - 0.1, best + 0.1 + 1e-9, 0.005), -span, span)
    return float(fine[int(np.argmin([cost(d) for d in fine]))])


def ascii_cdf(errors: dict[str, np.ndarray], width: int = 60, height: int = 12) -> str:
    """The error CDFs as text: one letter per estimator (its initial), x from 0 to the largest p99."""
    curves = {k: np.sort(v[np.isfinite(v)]) for k, v in errors.items() if len(v)}
    if not curves:
        return "(no errors to plot)"
    top = max(float(np.percentile(v, 99)) for v in curves.values()) or 1.0
    grid = [[" "] * width for _ in range(height)]
    for name, x in curves.items():
        mark = name[0].upper() if name != "fgo" else "G"
        for col in range(width):
            share = np.searchsorted(x, top * (col + 1) / width, side="right") / len(x)
            row = height - 1 - min(height - 1, int(share * (height - 1) + 0.5))
            grid[row][col] = mark if grid[row][col] in (" ", mark) else "*"
    lines = [("1.0 |" if r == 0 else "0.0 |" if r == height - 1 else "    |") + "".join(g) for r, g in enumerate(grid)]
    lines.append("    +" + "-" * width)
    lines.append(f"     0 m{' ' * (width - 14)}{top:6.2f} m")
    legend = "  ".join(f"{(n[0].upper() if n != 'fgo' else 'G')} = {n}" for n in curves)
    return "\n".join(lines + ["     " + legend + "   (* = overlap)"])


def plots_available() -> bool:
    """Whether the PNG plots can be drawn: matplotlib is an optional extra (``fieldnav[plots]``);
    the text tables and the ASCII CDF need nothing."""
    import importlib.util

    try:
        return importlib.util.find_spec("matplotlib") is not None
    except ValueError:  # a module set to None in sys.modules (tests block it so)
        return False


def _figure(size: tuple[float, float]):
    """A matplotlib figure and axes for a PNG (the Agg backend: no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=size, dpi=120)


def _save(fig, ax, path, xlabel: str, ylabel: str, title: str, legend_size=None) -> None:
    """Label, grid and legend the axes, write the PNG and free the figure."""
    import matplotlib.pyplot as plt

    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=legend_size)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_cdf_png(errors: dict[str, np.ndarray], path, title: str) -> None:
    """The error CDFs as a PNG."""
    fig, ax = _figure((6.4, 4.0))
    for name, err in errors.items():
        x, y = ecdf(err[np.isfinite(err)])
        ax.plot(x, y, label=name)
    _save(fig, ax, path, "horizontal error (m)", "share of estimates", title)


def plot_tracks_png(site, tracks: dict[str, np.ndarray], ref: Reference, path, title: str) -> None:
    """Each estimator's track (rows t, e, n) and the reference on the site's footprints,
    anchors marked; metres east / north of the site origin, equal axes."""
    fig, ax = _figure((7.0, 6.0))
    for b in site.buildings:
        for poly in getattr(b.polygon, "geoms", [b.polygon]):
            x, y = poly.exterior.xy
            allowed = b.osm_id == site.allowed_id
            ax.fill(x, y, color="#c8d8f0" if allowed else "#dddddd", edgecolor="#777777", lw=0.6, zorder=0)
    anchors = site.anchor_array()
    if len(anchors):
        ax.plot(anchors[:, 0], anchors[:, 1], "k^", ms=5, label="anchors", zorder=3)
    ax.plot(ref.e, ref.n, color="black", lw=1.2, ls="--", label="reference", zorder=2)
    for name, traj in tracks.items():
        if len(traj):
            ax.plot(traj[:, 1], traj[:, 2], lw=0.9, label=name, zorder=1)
    pts = np.vstack([np.c_[ref.e, ref.n]] + [t[:, 1:3] for t in tracks.values() if len(t)])
    lo, hi = np.nanpercentile(pts, 0.5, axis=0), np.nanpercentile(pts, 99.5, axis=0)
    pad = 0.08 * float(max(hi - lo)) + 5.0
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    _save(fig, ax, path, "east (m)", "north (m)", title, 8)


def plot_errors_png(tracks: dict[str, np.ndarray], ref: Reference, path, title: str) -> None:
    """Each estimator's horizontal error over time against the reference."""
    fig, ax = _figure((8.0, 3.6))
    for name, traj in tracks.items():
        if len(traj):
            ax.plot(*timed_errors(traj, ref), lw=0.8, label=name)
    _save(fig, ax, path, "session time (s)", "horizontal error (m)", title, 8)

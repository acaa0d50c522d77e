"""After the walk: evaluate a session against a reference, and export its tracks.

Evaluation uses exactly the metrics and reference interpolation of ``fieldnav bench``
(:mod:`fieldnav.bench.evaluation`), so a simulated session evaluated against its recorded ground
truth gives the bench's numbers for that walk and seed. Exports are per estimator: TUM (for
evo), CSV, GeoJSON and GPX.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from fieldnav.bench.evaluation import (
    Reference,
    align_time,
    estimates_array,
    horizontal_errors,
    load_reference,
    metrics,
    nees_values,
    reference_from,
)
from fieldnav.core.progress import walk_progress
from fieldnav.engine.settings import PipelineSettings
from fieldnav.io.sessions import Session, SessionError

EXPORT_FORMATS = ("tum", "csv", "geojson", "gpx", "ros2")


REFERENCES = ("truth", "batch")  # the named references; anything else is a file or a topic


def session_reference(session: Session, reference: str | None, quiet: bool = True,
                      origin: tuple[float, ...] | None = None, rotation: float = 0.0) -> tuple[Reference, str]:
    """The reference: ``truth`` (the session's ``/truth`` topic, the default), ``batch`` (the
    batch smoother over the session's own inputs: the best these measurements allow, but not
    independent of them), a file (CSV or TUM; a CSV in a frame of its own with ``origin`` and
    ``rotation``), a NavSatFix topic of a ROS bag (``BAG[:TOPIC]``: an RTK receiver's), or
    another topic of the session."""
    if reference == "batch":
        return batch_reference(session, quiet), "batch"
    bag, _, topic = (reference or "").partition(":/")
    if reference and Path(bag).exists() and (Path(bag).suffix in (".bag", ".mcap", ".db3") or
                                             (Path(bag) / "metadata.yaml").exists()):
        from fieldnav.io.rosbag import navsat_track

        t, lat, lon, status = navsat_track(Path(bag), "/" + topic if topic else None)
        e, n, _ = session.site().frame.to_enu(lat, lon)
        counts = ", ".join(f"{k} {v}" for k, v in status.items())
        return reference_from(t, e, n, session.epoch_offset, Path(bag).name), f"{reference} ({counts})"
    if reference and reference != "truth" and (Path(reference).is_file() or not reference.startswith("/")):
        return load_reference(reference, session.site().frame, session.epoch_offset, origin, rotation), reference
    topic = "/truth" if reference in (None, "", "truth") else reference
    rows = [(d["t"], d["e"], d["n"]) for _, d, _ in session.messages(topics=[topic])]
    if len(rows) < 2:
        what = f"topic {topic} is empty" if topic == "/truth" else f"{topic} is neither a file nor a topic of the session"
        raise SessionError(f"{session.path.name}: no reference: {what} "
                           "(a reference is truth, batch, a t,lat,lon / t,e,n / t,x,y CSV, a TUM file or BAG[:TOPIC])")
    arr = np.array(rows, dtype=float)
    return Reference(arr[:, 0], arr[:, 1], arr[:, 2]), topic


def batch_reference(session: Session, quiet: bool = True) -> Reference:
    """Run the batch smoother (the FGO's whole-walk solve, with the session's own settings for
    K and the step detector) over the recorded inputs (a progress bar unless ``quiet``)."""
    from fieldnav.core.mapconstraint import MapConstraint
    from fieldnav.core.messages import Estimate, GroundTruth
    from fieldnav.engine.pipeline import Pipeline
    from fieldnav.estimators import BatchSmoother

    site, st = session.site(), PipelineSettings.recorded(session)
    batch = BatchSmoother([a.id for a in site.anchors], site.anchor_array(), MapConstraint(site), st.fgo,
                          name="batch", walls=site.wall_segments(), shared=st.shared)
    pipe = Pipeline(site.frame, [batch], st.pdr, lag=st.lag, standing_gap=st.standing_gap)
    inputs = [m for m in session.inputs() if not isinstance(m, GroundTruth)]
    est = []
    with walk_progress("batch", inputs[0].t if inputs else 0.0, inputs[-1].t if inputs else 0.0, quiet) as seen:
        for m in inputs:
            seen(m)
            est += [o for o in pipe.push(m) if isinstance(o, Estimate)]
        est += [o for o in pipe.flush() if isinstance(o, Estimate)]
    if len(est) < 2:
        raise SessionError(f"{session.path.name}: the batch smoother found no solution (no fixes or ranges to start from)")
    arr = estimates_array(est)
    return Reference(arr[:, 0], arr[:, 1], arr[:, 2])


def evaluate_apart(path: Path, reference: str | None = None) -> dict:
    """:func:`evaluate` of the session at ``path`` in a Python process of its own: the app's
    Sessions screen evaluates so, because the batch smoother holds the interpreter lock for
    seconds at a time and, in a thread of the app's process, held every key up as long. What
    the session or the reference says is wrong comes back as the same exception."""
    import pickle
    import subprocess
    import sys
    import tempfile

    code = ("import pickle, sys\nfrom pathlib import Path\nfrom fieldnav.bench.review import evaluate\n"
            "from fieldnav.io.sessions import open_session\n"
            "try:\n    out = evaluate(open_session(Path(sys.argv[1])), sys.argv[2] or None)\n"
            "except Exception as exc:\n    out = exc\n"
            "pickle.dump(out, open(sys.argv[3], 'wb'))\n")
    with tempfile.TemporaryDirectory() as tmp:
        result = Path(tmp) / "evaluation.pickle"
        run = subprocess.run([sys.executable, "-c", code, str(path), reference or "", str(result)],
                             stdin=subprocess.DEVNULL, capture_output=True, text=True)
        if not result.exists():
            raise RuntimeError(f"evaluating {path.name} failed: {run.stderr.strip().splitlines()[-1:] or run.returncode}")
        out = pickle.loads(result.read_bytes())
    if isinstance(out, Exception):
        raise out
    return out


def evaluate(session: Session, reference: str | None = None, quiet: bool = True,
             origin: tuple[float, ...] | None = None, rotation: float = 0.0, align: float | None = None) -> dict:
    """Per estimator the paper's metrics (same keys as ``fieldnav bench``) and the errors;
    with ``align`` (s), the reference's clock offset is searched within ±align first and
    stored as ``time_offset``."""
    estimates = session.estimates()
    if not any(estimates.values()):
        raise SessionError(f"{session.path.name}: no estimates to evaluate (no back-end started: they start from "
                           "GNSS fixes or UWB ranges to the site's anchors)")
    ref, name = session_reference(session, reference, quiet, origin, rotation)
    out: dict = {"session": str(session.path), "reference": name, "estimators": {}}
    errors: dict[str, np.ndarray] = {}
    tracks: dict[str, np.ndarray] = {est: estimates_array(lst) for est, lst in estimates.items()}
    if align:
        offset = align_time(tracks, ref, align)
        ref = Reference(ref.t + offset, ref.e, ref.n)
        out["time_offset"] = offset
    if not any(len(horizontal_errors(tr, ref)) for tr in tracks.values()):
        raise SessionError(f"{session.path.name}: the reference ({ref.t[0]:.1f}–{ref.t[-1]:.1f} s) covers none of "
                           f"the estimates ({min(tr[0, 0] for tr in tracks.values() if len(tr)):.1f}–"
                           f"{max(tr[-1, 0] for tr in tracks.values() if len(tr)):.1f} s): another clock? "
                           "(--align-time searches an offset)")
    out["estimators"], errors = score(estimates, ref, tracks)
    # Underscored: for the plots, not the JSON.
    return {**out, "_errors": errors, "_tracks": tracks, "_reference": ref}


def score(estimates: dict[str, list], ref: Reference, tracks: dict[str, np.ndarray] | None = None
          ) -> tuple[dict[str, dict], dict[str, np.ndarray]]:
    """Per estimator the paper's metrics, NEES and count against ``ref``; and the errors."""
    table, errors = {}, {}
    for est, lst in estimates.items():
        traj = tracks[est] if tracks is not None else estimates_array(lst)
        err = horizontal_errors(traj, ref)
        m = metrics(err)
        m["nees"] = float(np.mean(nees_values(lst, ref))) if lst else float("nan")
        m["count"] = int(len(err))
        table[est], errors[est] = m, err
    return table, errors


def format_eval(res: dict) -> str:
    cols = ("mean", "median", "rmse", "std", "max", "p95", "nees")
    # 75 columns: it fits an 80-column terminal and the app's Sessions pane.
    lines = [f"{Path(res['session']).name} against {res['reference']} (horizontal error, m)",
             f"{'estimator':<10}" + "".join(f"{c:>8}" for c in cols) + f"{'n':>8}"]
    for name, m in res["estimators"].items():
        lines.append(f"{name:<10}" + "".join(f" {m[c]:>7.3f}" if abs(m[c]) < 1000 else f" {m[c]:>7.0f}" for c in cols)
                     + f"{m['count']:>8d}")
    return "\n".join(lines)


# -- export ----------------------------------------------------------------------------------
def export(session: Session, fmt: str, out_dir: Path) -> list[Path]:
    """Write one file per estimator (``<session>.<estimator>.<ext>``); returns their paths."""
    if fmt == "ros2":
        from fieldnav.io.rosbag import export_ros2

        return [export_ros2(session, out_dir / f"{session.path.stem}.ros2.mcap")]
    if fmt not in EXPORT_FORMATS:
        raise SessionError(f"unknown export format {fmt!r} (choose from {', '.join(EXPORT_FORMATS)})")
    out_dir.mkdir(parents=True, exist_ok=True)
    frame, epoch = session.site().frame, session.epoch_offset
    paths = []
    estimates = session.estimates()
    if not any(estimates.values()):
        raise SessionError(f"{session.path.name}: no estimates to export (no back-end started)")
    tracks = {name: (np.array([(x.t, x.e, x.n, *x.cov, x.psi) for x in lst], dtype=float).reshape(-1, 7),
                     [x.status for x in lst]) for name, lst in estimates.items()}
    if fmt == "tum":  # the reference beside the tracks, so `evo_ape tum S.truth.tum S.eskf.tum` runs at once
        truth = [(d["t"], d["e"], d["n"], 0.0, 0.0, 0.0, d.get("psi", float("nan")))
                 for _, d, _ in session.messages(topics=["/truth"])]
        if truth:
            tracks["truth"] = (np.array(truth, dtype=float), ["truth"] * len(truth))
    writer = {"tum": _tum, "csv": _csv, "geojson": _geojson, "gpx": _gpx}[fmt]
    for name, (arr, status) in tracks.items():
        lat, lon, _ = frame.to_geodetic(arr[:, 1], arr[:, 2])
        path = out_dir / f"{session.path.stem}.{name}.{fmt}"
        path.write_text(writer(name, arr, np.atleast_1d(lat), np.atleast_1d(lon), epoch, status))
        paths.append(path)
    return paths


def _tum(name, arr, lat, lon, epoch, status) -> str:
    out = []
    for t, e, n, *_cov, psi in arr:
        yaw = math.pi / 2 - psi if math.isfinite(psi) else 0.0
        out.append(f"{epoch + t:.9f} {e:.6f} {n:.6f} 0.0 0.0 0.0 {math.sin(yaw / 2):.9f} {math.cos(yaw / 2):.9f}")
    return "\n".join(out) + "\n"


def _csv(name, arr, lat, lon, epoch, status) -> str:
    out = ["t,unix_time,e,n,lat,lon,var_e,cov_en,var_n,psi,status"]
    for row, la, lo, st in zip(arr.tolist(), lat, lon, status):
        t, e, n, ve, cen, vn, psi = row
        out.append(f"{t!r},{epoch + t:.6f},{e!r},{n!r},{la:.9f},{lo:.9f},{ve!r},{cen!r},{vn!r},{psi!r},{st}")
    return "\n".join(out) + "\n"


def _geojson(name, arr, lat, lon, epoch, status) -> str:
    feat = {"type": "Feature", "geometry": {"type": "LineString",
                                            "coordinates": [[float(a), float(b)] for a, b in zip(lon, lat)]},
            "properties": {"estimator": name, "start_unix": epoch + float(arr[0, 0]) if len(arr) else None,
                           "end_unix": epoch + float(arr[-1, 0]) if len(arr) else None}}
    return json.dumps({"type": "FeatureCollection", "features": [feat]})


def _gpx(name, arr, lat, lon, epoch, status) -> str:
    pts = []
    for (t, *_), la, lo in zip(arr, lat, lon):
        when = dt.datetime.fromtimestamp(epoch + t, dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
        pts.append(f'      <trkpt lat="{la:.9f}" lon="{lo:.9f}"><time>{when}</time></trkpt>')
    return ('<?xml version="1.0" encoding="UTF-8"?>\n'
            '<gpx version="1.1" creator="fieldnav" xmlns="http://www.topografix.com/GPX/1/1">\n'
            f"  <trk><name>{escape(name)}</name><trkseg>\n" + "\n".join(pts) + "\n  </trkseg></trk>\n</gpx>\n")

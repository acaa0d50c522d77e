"""Does a back-end calibrate the walker by itself? Step scale and heading bias after 2 minutes.

A field team that skips the calibration walk (or walks with someone else's K) leaves the
back-ends a K that is off and a chest plate whose misalignment nobody measured. Each back-end
carries step scale and heading bias as states; this measures how close they are, two minutes
after the back-end started, to what the walk really had:

* the true step scale over the last 30 s before that moment — the distance the walker really
  covered between the steps over the distance the PDR gave them (with the K the back-end got);
* the true heading bias there — the PDR heading minus the true direction of each step (body
  misalignment plus AHRS drift plus magnetic excursions), their circular mean.

Used by ``fieldnav bench --worlds``: the outdoor walk of every world with K 10 % too long.
"""

from __future__ import annotations

import math

import numpy as np

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Estimate, Gating, Motion, UwbPosition, UwbRanges
from fieldnav.engine.pipeline import Pipeline
from fieldnav.engine.runner import calibrated_k
from fieldnav.engine.settings import ONLINE, PipelineSettings
from fieldnav.estimators.base import Estimator
from fieldnav.sensing.pdr import PdrConfig
from fieldnav.simulator import simulate

AFTER = 120.0  # s after the back-end's start
WINDOW = 30.0  # s of walk before that moment the truth is taken over


class _Steps(Estimator):
    """Records the PDR increments the back-ends get (time, length, raw heading)."""

    name = "steps"

    def __init__(self) -> None:
        self.rows: list[tuple[float, float, float]] = []

    def motion(self, m: Motion) -> list[Gating]:
        if math.isfinite(m.psi) and math.isfinite(m.length):
            self.rows.append((m.t, m.length * m.fraction, m.psi))
        return []

    def estimate(self, t: float) -> Estimate | None:
        return None


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def true_calibration(steps: np.ndarray, truth, t0: float, t1: float) -> tuple[float, float]:
    """(step scale, heading bias rad) the walk really had between t0 and t1."""
    idx = np.flatnonzero((steps[:, 0] > t0) & (steps[:, 0] <= t1))
    idx = idx[idx > 0]  # each increment runs from the one before it
    sel = steps[idx]
    t = np.concatenate([steps[idx[:1] - 1, 0], sel[:, 0]])
    e, n = truth.at(t)
    de, dn = np.diff(e), np.diff(n)
    moved = np.hypot(de, dn)
    scale = float(moved.sum() / max(sel[:, 1].sum(), 1e-9)) if len(sel) else float("nan")
    keep = moved > 0.05
    err = sel[keep, 2] - np.arctan2(de[keep], dn[keep])  # PDR heading − true direction of the step
    bias = float(np.arctan2(np.sin(err).mean(), np.cos(err).mean())) if keep.any() else float("nan")
    return scale, bias


def run_selfcal(world: int, seed: int = 0, k_error: float = 0.10, scenario: str = "outdoor",
                gnss_only: bool = True) -> dict:
    """One walk with K ``k_error`` too long: each back-end's estimated and true step scale and
    heading bias ``AFTER`` s after its start."""
    run = simulate(scenario, seed, world)
    site = run.site
    ests = PipelineSettings(estimators=list(ONLINE)).build_estimators(site, MapConstraint(site))
    steps = _Steps()
    pipe = Pipeline(site.frame, ests + [steps], PdrConfig(k=calibrated_k(seed, world) * (1.0 + k_error)))
    msgs = run.messages()
    if gnss_only:
        msgs = (m for m in msgs if not isinstance(m, (UwbRanges, UwbPosition)))
    started: dict[str, float] = {}
    got: dict[str, tuple[float, float, float]] = {}  # name: (t, scale, bias)
    by_name = {e.name: e for e in ests}
    for out in pipe.run(msgs):
        if not isinstance(out, Estimate) or out.estimator not in by_name or out.estimator in got:
            continue
        t0 = started.setdefault(out.estimator, out.t)
        if out.t >= t0 + AFTER:
            got[out.estimator] = (out.t, *by_name[out.estimator].calibration())
            if len(got) == len(ests):
                break  # the rest of the walk changes nothing measured here
    rows = np.array(steps.rows) if steps.rows else np.zeros((0, 3))
    res = {}
    for name, (t, scale, bias) in got.items():
        s_true, b_true = true_calibration(rows, run.truth, t - WINDOW, t)
        res[name] = {"t": t, "scale": scale, "scale_true": s_true, "bias_deg": math.degrees(bias),
                     "bias_true_deg": math.degrees(b_true),
                     "scale_error_pct": 100.0 * (scale / s_true - 1.0),
                     "bias_error_deg": math.degrees(_wrap(bias - b_true))}
    return res


def summarise_selfcal(per_world: list[dict]) -> dict:
    """Per back-end: how many walks, the largest and the 90th-percentile errors, and how many
    walks are within 3 % and 1.5°."""
    out = {}
    for name in ONLINE:
        s = np.array([abs(r[name]["scale_error_pct"]) for r in per_world if name in r])
        b = np.array([abs(r[name]["bias_error_deg"]) for r in per_world if name in r])
        if not len(s):
            continue
        out[name] = {"walks": int(len(s)), "scale_err_p50": float(np.median(s)), "scale_err_p90": float(np.percentile(s, 90)),
                     "scale_err_max": float(s.max()), "within_3pct": int((s <= 3.0).sum()),
                     "bias_err_p50": float(np.median(b)), "bias_err_p90": float(np.percentile(b, 90)),
                     "bias_err_max": float(b.max()), "within_1_5deg": int((b <= 1.5).sum()),
                     "both": int(((s <= 3.0) & (b <= 1.5)).sum())}
    return out


def format_selfcal(summary: dict, k_error: float = 0.10) -> str:
    head = (f"{'estimator':<10}{'walks':>6}{'|ds| med':>10}{'p90':>7}{'max':>7}{'≤3 %':>6}"
            f"{'|db| med':>10}{'p90':>7}{'max':>7}{'≤1.5°':>7}{'both':>6}")
    lines = [f"self-calibration: outdoor GNSS+PDR, K {100 * k_error:.0f} % too long, the world's own misalignment;"
             f" step-scale error (%) and heading-bias error (°) {AFTER:.0f} s after the start", head, "-" * len(head)]
    for name, m in summary.items():
        lines.append(f"{name:<10}{m['walks']:6d}{m['scale_err_p50']:10.2f}{m['scale_err_p90']:7.2f}{m['scale_err_max']:7.2f}"
                     f"{m['within_3pct']:6d}{m['bias_err_p50']:10.2f}{m['bias_err_p90']:7.2f}{m['bias_err_max']:7.2f}"
                     f"{m['within_1_5deg']:7d}{m['both']:6d}")
    return "\n".join(lines)

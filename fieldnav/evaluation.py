"""Horizontal error against a reference, the paper's metrics, and the empirical CDF.

The reference is interpolated at each estimate's own timestamp (estimates outside the
reference's time span are not scored). Metrics are in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from fieldnav.messages import Estimate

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

"""Pedestrian dead reckoning front-end, shared by every back-end (DESIGN.md §1).

Streaming, one raw IMU sample at a time:

1. dynamic acceleration magnitude ``|f| − g`` (frame-free, so mounting tilt does not matter);
2. a Butterworth band-pass over the walking band finds step *candidates* (a local maximum after
   a deep enough swing), a low-pass copy of the same signal gives the Weinberg peak and valley;
3. ``s = K · (A_pk − A_val)^(1/4)`` (K in the stated acceleration unit);
4. heading: the circular mean over the step of ψ from the orientation quaternion, its magnetic
   excursions taken out by the rate gyro (``fieldnav.sensing.heading``), minus the body
   misalignment.

A step is stamped with the time of its acceleration peak (heel strike), not the later time at
which it was confirmed, so back-ends can place it correctly in time.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy import signal

from fieldnav.core.messages import ImuSample, Step
from fieldnav.core.orientation import heading_from_quat, wrap
from fieldnav.sensing.heading import GyroHeading, GyroHeadingConfig, yaw_rate

G = 9.80665
_ACC_UNITS = {"m/s2": 1.0, "g": 1.0 / G}


@dataclass
class PdrConfig:
    """PDR parameters; the defaults suit a chest-mounted MTi at 100 Hz and phones in hand or pocket."""

    k: float = 0.45  # Weinberg constant
    k_unit: str = "m/s2"  # acceleration unit K was calibrated in: "m/s2" or "g"
    fs: float = 100.0  # IMU rate the filters are designed for (Hz)
    band: tuple[float, float] = (0.7, 3.2)  # walking band of the step-candidate filter (Hz)
    lowpass: float = 5.0  # amplitude filter cut-off (Hz)
    min_interval: float = 0.28  # shortest step (s): ~3.5 steps/s
    max_interval: float = 2.0  # a longer gap means the walker stopped
    min_swing: float = 0.9  # band-passed peak-to-valley a step must reach (m/s^2)
    adapt: float = 0.35  # the swing must also reach this share of the recent typical swing
    heading_offset: float = 0.0  # body misalignment (rad), subtracted from the sensor heading
    quat_frame: str = "ENU"
    max_length: float = 1.4  # no human step is longer (m)
    gyro: GyroHeadingConfig = field(default_factory=GyroHeadingConfig)

    def __post_init__(self) -> None:
        if self.k_unit not in _ACC_UNITS:
            raise ValueError(f"K unit must be one of {sorted(_ACC_UNITS)}, not {self.k_unit!r}")
        if not (self.k > 0 and math.isfinite(self.k)):
            raise ValueError(f"Weinberg K must be a positive number, not {self.k}")


class _Biquads:
    """A cascade of second-order sections run sample by sample (scipy per sample is too slow)."""

    def __init__(self, sos: np.ndarray) -> None:
        self.sos = [tuple(float(v) for v in row) for row in sos]
        self.z = [[0.0, 0.0] for _ in self.sos]

    def reset(self, x0: float) -> None:
        """Start in steady state for a constant input x0 (avoids a start-up transient)."""
        zi = signal.sosfilt_zi(np.array(self.sos))
        self.z = [[float(a * x0), float(b * x0)] for a, b in zi]

    def __call__(self, x: float) -> float:
        for (b0, b1, b2, _a0, a1, a2), z in zip(self.sos, self.z):
            y = b0 * x + z[0]
            z[0] = b1 * x - a1 * y + z[1]
            z[1] = b2 * x - a2 * y
            x = y
        return x


class StepDetector:
    """Streaming step detection and Weinberg step length on the raw IMU stream."""

    def __init__(self, config: PdrConfig | None = None) -> None:
        self.cfg = config or PdrConfig()
        c = self.cfg
        self._bp = _Biquads(signal.butter(2, c.band, btype="bandpass", fs=c.fs, output="sos"))
        self._lp = _Biquads(signal.butter(2, c.lowpass, btype="lowpass", fs=c.fs, output="sos"))
        self._started = False
        self._t_last = -math.inf
        self._prev2 = self._prev1 = 0.0  # last two band-passed values
        self._t_prev1 = 0.0
        self._trough = math.inf  # lowest band-passed value since the last step
        self._typical = 2.0 * c.min_swing
        self._window: deque[tuple[float, float]] = deque(maxlen=int(c.fs * 2.5))  # (t, lowpass)
        self._sin = self._cos = 0.0
        self._last_step_t = -math.inf
        self._last_peak_t = -math.inf
        self.psi = float("nan")  # latest heading, for display
        self.steps = 0
        self.rejected = 0  # samples refused (non-finite, out of order)
        self._scale = _ACC_UNITS[c.k_unit]
        self.heading = GyroHeading(c.gyro)

    def push(self, s: ImuSample) -> Step | None:
        """Feed one sample; returns a Step when one is confirmed."""
        ax, ay, az = s.acc
        mag = math.sqrt(ax * ax + ay * ay + az * az)
        if not math.isfinite(mag) or not math.isfinite(s.t) or s.t <= self._t_last:
            self.rejected += 1
            return None
        self._t_last = s.t
        dyn = mag - G
        if not self._started:
            self._bp.reset(dyn)
            self._lp.reset(dyn)
            self._prev2 = self._prev1 = 0.0
            self._started = True
        b = self._bp(dyn)
        lp = self._lp(dyn)
        self._window.append((s.t, lp))
        if s.quat is not None and all(math.isfinite(v) for v in s.quat):
            psi = heading_from_quat(s.quat, self.cfg.quat_frame)
            psi = self.heading.push(s.t, psi, self._rate(s), s.t - self._last_step_t > self.cfg.max_interval)
            self.psi = psi
            self._sin += math.sin(psi)
            self._cos += math.cos(psi)
        step = None
        self._trough = min(self._trough, b)
        # A local maximum of the band-passed signal at the previous sample is a candidate.
        if self._prev1 > self._prev2 and self._prev1 >= b:
            step = self._candidate(self._prev1, self._t_prev1, s.t)
        self._prev2, self._prev1, self._t_prev1 = self._prev1, b, s.t
        return step

    def _rate(self, s: ImuSample) -> float:
        """dψ/dt from the rate of turn; NaN when there is none (a device or a file reporting exact
        zeros on every axis has no gyro: a real one is never that quiet)."""
        g = s.gyr
        if g is None or len(g) != 3 or not all(math.isfinite(v) for v in g) or not any(g):
            return float("nan")
        return yaw_rate(s.quat, g, self.cfg.quat_frame)

    def _candidate(self, peak: float, t_peak: float, t_now: float) -> Step | None:
        c = self.cfg
        swing = peak - self._trough
        if peak <= 0 or swing < max(c.min_swing, c.adapt * self._typical):
            return None
        if t_peak - self._last_step_t < c.min_interval:
            return None
        gap = t_peak - self._last_step_t
        self._typical = 0.8 * self._typical + 0.2 * swing if gap < c.max_interval else swing
        self._trough = math.inf
        self._last_step_t = t_peak
        # Weinberg amplitude from the low-passed magnitude: its peak near the band-passed one
        # (the band-pass lags by its group delay), and the valley before it since the last step.
        recent = [(t, v) for t, v in self._window if t >= t_peak - 0.25]
        if not recent:
            return None
        t_pk, a_pk = max(recent, key=lambda tv: tv[1])
        start = max(self._last_peak_t, t_pk - 1.0)
        before = [v for t, v in self._window if start < t <= t_pk]
        if len(before) < 3:
            return None
        a_val = min(before)
        self._last_peak_t = t_pk
        amplitude = max(a_pk - a_val, 0.0)
        length = min(c.k * (amplitude * self._scale) ** 0.25, c.max_length)
        psi = math.atan2(self._sin, self._cos) if (self._sin or self._cos) else float("nan")
        self._sin = self._cos = 0.0
        psi = float(wrap(psi - c.heading_offset)) if math.isfinite(psi) else psi
        self.steps += 1
        return Step(t=t_pk, length=length, psi=psi, amplitude=amplitude, index=self.steps, t_detected=t_now)


def count_steps(t: np.ndarray, acc: np.ndarray, config: PdrConfig | None = None) -> list[Step]:
    """Run the detector over arrays (t in s, acc (n, 3) in m/s²); no orientation needed."""
    det = StepDetector(config)
    out = []
    for ti, a in zip(t, acc):
        st = det.push(ImuSample(float(ti), (float(a[0]), float(a[1]), float(a[2])), (0.0, 0.0, 0.0)))
        if st is not None:
            out.append(st)
    return out

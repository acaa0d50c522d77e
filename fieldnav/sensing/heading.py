"""The step heading: the AHRS heading with its magnetic excursions taken out by the rate gyro.

An AHRS referenced to the magnetic field swings by 5-15° for tens of seconds wherever the field
is disturbed (steel, parked cars, building interiors: DESIGN.md §5). The rate gyro does not see
those swings; it drifts by its own bias instead. A small Kalman filter keeps the gyro's heading
over seconds and the AHRS's over minutes. Its states: the heading, the gyro's bias, and the AHRS's
disturbance as a Gauss-Markov error lasting tens of seconds. Without that third state a 20-s
excursion would read as a gyro bias and be carried on long after the field was clean again.
The AHRS heading enters once a second.

What the back-ends still see of the AHRS error (its slow drift, and what of an excursion gets
through) is what their heading-bias state is for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fieldnav.core.orientation import wrap


@dataclass
class GyroHeadingConfig:
    """The filter's settings; docs/RESULTS.md "Estimator constants" says where each comes from."""

    enabled: bool = True
    heading_rw: float = math.radians(1.5)  # rad per sqrt(minute) the AHRS's long-term heading wanders
    disturbance_sd: float = math.radians(8.0)  # the AHRS's magnetic disturbance (steady sigma) ...
    disturbance_tau: float = 20.0  # ... and how long it lasts (s)
    ahrs_sd: float = math.radians(1.0)  # AHRS heading noise per look
    bias_sd: float = math.radians(0.1)  # rad/s: a MEMS gyro's bias left after its own calibration
    bias_rw: float = math.radians(0.001)  # rad/s per sqrt(s): the bias's own wander
    look_interval: float = 1.0  # s between AHRS looks
    still_rate_sd: float = math.radians(0.5)  # rad/s: a look this steady while not stepping ...
    still_sd: float = math.radians(0.02)  # ... measures the bias to this
    reset: float = math.radians(30.0)  # an AHRS heading this far off is a turn the gyro missed
    max_gap: float = 0.5  # s without a rate of turn after which the gyro heading starts afresh


def yaw_rate(quat: tuple[float, float, float, float], gyr, frame: str = "ENU") -> float:
    """dψ/dt (rad/s, ψ clockwise from north: the heading of the sensor x axis) from the body rate
    of turn, by the Z-Y-X Euler kinematics ψ̇ = (ω_y sin φ + ω_z cos φ) / cos θ, φ and θ from the
    quaternion's third row. A rotation about the vertical leaves that row unchanged, so the AHRS's
    own heading error does not enter it. NaN beyond 60° of pitch, where 1/cos θ amplifies noise
    (a chest plate never leans that far)."""
    w, x, y, z = quat
    r21, r22 = 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)  # cos θ sin φ, cos θ cos φ
    c2 = r21 * r21 + r22 * r22
    if c2 < 0.25:
        return float("nan")
    rate = (gyr[1] * r21 + gyr[2] * r22) / c2
    if frame == "ENU" or frame == "NWU":
        return -rate  # yaw counter-clockwise about up; ψ clockwise
    if frame == "NED":
        return rate  # third axis down: yaw is ψ
    raise ValueError(f"unknown orientation frame {frame!r}")


class GyroHeading:
    """Heading (rad, clockwise from north) from the AHRS heading and the rate of turn, sample by
    sample: plain floats at the IMU rate, the 3-state update once a look."""

    def __init__(self, config: GyroHeadingConfig | None = None) -> None:
        self.cfg = config or GyroHeadingConfig()
        self.psi = float("nan")
        self.bias = 0.0  # rad/s
        self.disturbance = 0.0  # rad: the AHRS heading's current error beyond the slow one
        self._p = np.zeros((3, 3))
        self._t = -math.inf  # the last sample with a rate of turn
        self._t_look = -math.inf
        self._still = [0, 0, 0.0, 0.0]  # this look's samples, those standing, Σ rate, Σ rate²
        self.resets = 0  # times the AHRS was taken as it is (start, gaps, large disagreements)

    def push(self, t: float, psi_ahrs: float, rate: float, still: bool = False) -> float:
        """One sample: the AHRS heading, dψ/dt from the gyro (NaN if none) and whether the walker
        is standing (no step for a while); returns the fused heading."""
        c = self.cfg
        if not c.enabled:
            return psi_ahrs
        dt = t - self._t
        if not math.isfinite(rate):
            # A lone bad sample: hold; a gyro gone for longer: the AHRS, and afresh when it is back.
            return self.psi if math.isfinite(self.psi) and 0 <= dt <= c.max_gap else psi_ahrs
        self._t = t
        if not math.isfinite(self.psi) or dt > c.max_gap or dt <= 0:
            return self._restart(t, psi_ahrs)
        self.psi = float(wrap(self.psi + (rate - self.bias) * dt))
        st = self._still
        st[0] += 1
        if still:
            st[1] += 1
            st[2] += rate
            st[3] += rate * rate
        if t - self._t_look >= c.look_interval:
            self._look(t, psi_ahrs)
        return self.psi

    def _restart(self, t: float, psi_ahrs: float) -> float:
        """From the AHRS as it is; the bias as learnt so far, but as uncertain as before any (a
        disagreement this large may have been the bias's own doing)."""
        c = self.cfg
        self.psi = psi_ahrs
        self.disturbance = 0.0
        self._p = np.diag([c.ahrs_sd**2 + c.disturbance_sd**2, c.bias_sd**2, c.disturbance_sd**2])
        self._p[0, 2] = self._p[2, 0] = -c.disturbance_sd**2  # the AHRS heading is ψ + disturbance
        self._t_look = t
        self._still = [0, 0, 0.0, 0.0]
        self.resets += 1
        return psi_ahrs

    def _look(self, t: float, psi_ahrs: float) -> None:
        """Predict the covariance since the last look, then update with the AHRS heading."""
        c = self.cfg
        d = t - self._t_look
        self._t_look = t
        phi = math.exp(-d / c.disturbance_tau)
        f = np.array([[1.0, -d, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, phi]])
        q = np.diag([c.heading_rw**2 * d / 60.0, c.bias_rw**2 * d, c.disturbance_sd**2 * (1 - phi * phi)])
        self._p = f @ self._p @ f.T + q
        self.disturbance *= phi
        z = float(wrap(psi_ahrs - self.psi - self.disturbance))
        if abs(z) > c.reset:
            self._restart(t, psi_ahrs)
            return
        self._update(np.array([1.0, 0.0, 1.0]), z, c.ahrs_sd**2)
        self._standing()

    def _standing(self) -> None:
        """Zero angular rate update: a look during which the walker stood and the rate held
        steady measures the bias directly (the true rate is zero), unless the rate is further
        from the bias than the bias is uncertain (a turn on the spot is steady too). A stand
        that sways, or a bias far beyond ``bias_sd``, is left to the AHRS, which teaches the bias
        more slowly."""
        c = self.cfg
        total, n, s1, s2 = self._still
        self._still = [0, 0, 0.0, 0.0]
        if n < 10 or n < 0.8 * total:
            return
        mean = s1 / n
        var = max(s2 / n - mean * mean, 0.0)
        if var > c.still_rate_sd**2:
            return
        z = mean - self.bias
        noise = c.still_sd**2 + var / n
        if z * z > 9.0 * (self._p[1, 1] + noise):
            return
        self._update(np.array([0.0, 1.0, 0.0]), z, noise)

    def _update(self, h: np.ndarray, z: float, noise: float) -> None:
        ph = self._p @ h
        k = ph / (h @ ph + noise)
        self.psi = float(wrap(self.psi + k[0] * z))
        self.bias += float(k[1] * z)
        self.disturbance += float(k[2] * z)
        self._p = self._p - np.outer(k, ph)

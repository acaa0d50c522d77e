"""The gyro-aided step heading (fieldnav.sensing.heading)."""

import math

import numpy as np
import pytest

from fieldnav.core.orientation import heading_from_quat, psi_to_enu_yaw, quat_from_euler_enu, quat_to_enu, quat_to_matrix
from fieldnav.sensing.heading import GyroHeading, GyroHeadingConfig, yaw_rate

FS = 100.0


def _run(filt: GyroHeading, t, psi_ahrs, rate, stand=3.0) -> np.ndarray:
    """Fused headings; the walker stands still for the first ``stand`` seconds."""
    return np.array([filt.push(float(a), float(b), float(c), a < stand) for a, b, c in zip(t, psi_ahrs, rate)])


def _err_deg(a, b) -> np.ndarray:
    return np.degrees(np.angle(np.exp(1j * (np.asarray(a) - np.asarray(b)))))


def _walk(seconds=300.0, bias=0.001, seed=0):
    """A walker standing 3 s, then turning now and then; a gyro with a constant bias and noise;
    the true heading."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1 / FS)
    true_rate = np.where((t > 3.0) & ((t % 40.0) < 4.0), math.radians(22.5), 0.0)  # 90° every 40 s
    psi = np.cumsum(true_rate) / FS
    gyro = true_rate + bias + rng.normal(0, 0.002, len(t))
    return t, psi, gyro


def test_a_magnetic_excursion_mostly_does_not_reach_the_heading():
    t, psi, gyro = _walk()
    exc = np.zeros_like(t)
    m = (t >= 150.0) & (t < 180.0)
    exc[m] = math.radians(15.0) * np.sin(np.pi * (t[m] - 150.0) / 30.0) ** 2
    ahrs = psi + math.radians(0.2) * np.random.default_rng(1).normal(0, 1, len(t)) + exc
    fused = _run(GyroHeading(), t, ahrs, gyro)
    during = np.abs(_err_deg(fused, psi)[m]).max()
    assert during < 0.4 * 15.0, f"{during:.1f}° of a 15° excursion got through"
    after = np.abs(_err_deg(fused, psi)[(t > 240.0)]).max()
    assert after < 1.5, f"{after:.1f}° left a minute after the excursion"
    ahrs_only = np.abs(_err_deg(ahrs, psi)[m]).max()
    assert ahrs_only > 14.0  # the test's excursion is really there


def test_the_gyro_bias_is_learnt_and_the_heading_follows_the_ahrs_over_minutes():
    bias = math.radians(0.08)
    t, psi, gyro = _walk(bias=bias)
    ahrs = psi + math.radians(0.2) * np.random.default_rng(2).normal(0, 1, len(t))
    f = GyroHeading()
    fused = _run(f, t, ahrs, gyro)
    assert f.bias == pytest.approx(bias, abs=math.radians(0.02))
    assert np.abs(_err_deg(fused, psi)[t > 120.0]).max() < 1.0


def test_a_turn_on_the_spot_while_standing_does_not_teach_the_bias():
    """Not stepping is not standing still: a steady 30°/s turn on the spot must not read as bias."""
    bias = math.radians(0.05)
    t = np.arange(0.0, 20.0, 1 / FS)
    true_rate = np.where((t > 5.0) & (t < 8.0), math.radians(30.0), 0.0)
    psi = np.cumsum(true_rate) / FS
    f = GyroHeading()
    fused = _run(f, t, psi, true_rate + bias, stand=20.0)
    assert f.bias == pytest.approx(bias, abs=math.radians(0.02))
    assert np.abs(_err_deg(fused, psi)).max() < 0.5


def test_a_turn_the_gyro_missed_restarts_on_the_ahrs():
    """A device that reports no rate of turn (zeros) must not hold the heading through a turn."""
    t = np.arange(0.0, 60.0, 1 / FS)
    ahrs = np.where(t < 30.0, 0.0, math.radians(90.0))
    f = GyroHeading()
    fused = _run(f, t, ahrs, np.zeros_like(t))
    assert f.resets >= 2  # the start and the turn
    assert abs(_err_deg(fused[t > 32.0], math.radians(90.0))).max() < 1e-6


def test_a_lone_bad_gyro_sample_holds_the_heading_and_a_lost_gyro_gives_the_ahrs():
    """A NaN rate mid-excursion must not hand the excursion to the heading; a gyro gone for
    longer than max_gap gives the AHRS as it is, and the filter starts afresh when it is back."""
    t, psi, gyro = _walk(seconds=200.0)
    exc = np.zeros_like(t)
    m = (t >= 100.0) & (t < 130.0)
    exc[m] = math.radians(15.0) * np.sin(np.pi * (t[m] - 100.0) / 30.0) ** 2
    ahrs = psi + exc
    rate = gyro.copy()
    rate[np.searchsorted(t, 115.0)] = np.nan  # the excursion's peak
    clean = _run(GyroHeading(), t, ahrs, gyro)
    holed = _run(GyroHeading(), t, ahrs, rate)
    assert np.abs(_err_deg(holed, clean)).max() < 0.5  # (the NaN handed on 13° before)
    rate[(t > 150.0) & (t < 152.0)] = np.nan
    f = GyroHeading()
    out = _run(f, t, ahrs, rate)
    gone = (t > 150.6) & (t < 152.0)
    assert np.array_equal(out[gone], ahrs[gone])
    assert f.resets == 2  # the start, and the gyro's return


def test_without_a_rate_of_turn_the_ahrs_heading_passes_unchanged():
    f = GyroHeading()
    assert f.push(0.0, 0.3, float("nan")) == 0.3
    assert GyroHeading(GyroHeadingConfig(enabled=False)).push(0.0, -0.2, 0.1) == -0.2


@pytest.mark.parametrize("frame", ["ENU", "NED", "NWU"])
def test_yaw_rate_is_the_rate_of_the_quaternion_heading_in_every_frame(frame):
    """Turning with the plate tilted and swaying: dψ/dt from the body rate of turn equals the
    derivative of the quaternion's own heading, whatever frame the quaternion is in."""
    dt = 1e-4
    t = np.array([1.0 - dt, 1.0, 1.0 + dt])
    q_enu = quat_from_euler_enu(math.radians(3.0) * np.sin(t), math.radians(8.0) + 0.05 * np.cos(t),
                                psi_to_enu_yaw(0.2 + 0.4 * t))
    r = np.array([quat_to_matrix(q) for q in q_enu])
    w_skew = r[1].T @ (r[2] - r[0]) / (2 * dt)  # R^T dR/dt = [ω]x, ω in the body frame
    gyr = (w_skew[2, 1], w_skew[0, 2], w_skew[1, 0])
    qf = [_from_enu(tuple(float(v) for v in q), frame) for q in q_enu]
    psi = [heading_from_quat(q, frame) for q in qf]
    assert yaw_rate(qf[1], gyr, frame) == pytest.approx((psi[2] - psi[0]) / (2 * dt), rel=2e-3)


def _from_enu(q, frame):
    """The same attitude as a sensor→``frame`` quaternion: the inverse of quat_to_enu, which is
    a left product by a unit quaternion, so an orthogonal 4×4 map whose transpose undoes it."""
    a = np.array([quat_to_enu(tuple(float(v) for v in e), frame) for e in np.eye(4)]).T
    return tuple(float(v) for v in a.T @ np.asarray(q))


def test_a_device_reporting_zero_rates_gives_the_ahrs_heading_through_small_turns():
    """Exact zeros on every gyro axis are no gyro: a 20° turn (below the reset) must come through
    the step detector's heading as the AHRS has it, not held by a gyro that never turned."""
    from fieldnav.core.messages import ImuSample
    from fieldnav.sensing.pdr import StepDetector

    det = StepDetector()
    for i in range(6000):
        t = i / FS
        psi = math.radians(20.0) if t > 30.0 else 0.0
        q = tuple(float(v) for v in quat_from_euler_enu(0.0, 0.0, psi_to_enu_yaw(psi)))
        det.push(ImuSample(t, (0.0, 0.0, 9.81), (0.0, 0.0, 0.0), None, q))
    assert det.psi == pytest.approx(math.radians(20.0), abs=1e-9)


def test_a_session_recorded_before_the_gyro_heading_replays_without_it():
    from types import SimpleNamespace

    from fieldnav.engine.settings import PipelineSettings

    data = PipelineSettings().to_dict()
    assert PipelineSettings.recorded(SimpleNamespace(settings=data)).pdr.gyro.enabled
    del data["pdr"]["gyro"]
    assert not PipelineSettings.recorded(SimpleNamespace(settings=data)).pdr.gyro.enabled

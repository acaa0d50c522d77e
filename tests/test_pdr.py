import math

import numpy as np
import pytest

from fieldnav.core.messages import ImuSample
from fieldnav.core.orientation import psi_to_enu_yaw, quat_from_euler_enu
from fieldnav.sensing.pdr import G, PdrConfig, StepDetector, count_steps

PSI_60 = math.radians(60)


def _synthetic_walk(n_steps=60, f=1.9, amp=5.0, psi=PSI_60, fs=100.0, noise=0.1, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(0, 2 + n_steps / f + 2, 1 / fs)
    walking = (t > 2) & (t < 2 + n_steps / f)
    az = np.where(walking, amp / 2 * np.cos(2 * np.pi * f * (t - 2)), 0.0) + G + rng.normal(0, noise, len(t))
    q = quat_from_euler_enu(0.0, 0.0, psi_to_enu_yaw(psi))
    return [ImuSample(float(ti), (0.0, 0.0, float(a)), (0.0, 0.0, 0.0), None, tuple(q)) for ti, a in zip(t, az)]


def test_synthetic_walk_counts_lengths_and_heading():
    det = StepDetector(PdrConfig(k=0.45))
    steps = [s for m in _synthetic_walk() for s in [det.push(m)] if s]
    assert abs(len(steps) - 60) <= 1
    expected = 0.45 * 5.0**0.25
    assert np.median([s.length for s in steps]) == pytest.approx(expected, rel=0.05)
    assert all(abs(s.psi - math.radians(60)) < 1e-6 for s in steps)


def test_no_steps_when_standing():
    det = StepDetector()
    samples = _synthetic_walk(n_steps=0, noise=0.15)
    assert not [s for m in samples for s in [det.push(m)] if s]


def test_k_unit_g_differs_by_fourth_root_of_g():
    det_ms2, det_g = StepDetector(PdrConfig(k=0.45)), StepDetector(PdrConfig(k=0.45, k_unit="g"))
    a = [s.length for m in _synthetic_walk() for s in [det_ms2.push(m)] if s]
    b = [s.length for m in _synthetic_walk() for s in [det_g.push(m)] if s]
    assert np.median(a) / np.median(b) == pytest.approx(G**0.25, rel=1e-6)


def test_bad_samples_are_counted_not_fatal():
    det = StepDetector()
    det.push(ImuSample(1.0, (0.0, 0.0, G), (0, 0, 0)))
    assert det.push(ImuSample(1.0, (0.0, 0.0, G), (0, 0, 0))) is None  # duplicate time
    assert det.push(ImuSample(0.5, (0.0, 0.0, G), (0, 0, 0))) is None  # out of order
    assert det.push(ImuSample(2.0, (float("nan"), 0.0, G), (0, 0, 0))) is None
    assert det.rejected == 3
    with pytest.raises(ValueError):
        PdrConfig(k=-1)


def test_real_walks_count_within_5_percent(realdata):
    files = sorted((realdata / "pedestrian_imu" / "oxford_step_counter" / "validation").glob("*.csv"))
    assert files
    for f in files:
        d = np.loadtxt(f, delimiter=",")
        t = (d[:, 0] - d[0, 0]) * 1e-9
        truth = int(d[-1, 5])
        fs = 1.0 / np.median(np.diff(t))
        n = len(count_steps(t, d[:, 1:4], PdrConfig(fs=fs)))
        assert abs(n - truth) / truth <= 0.05, f"{f.name}: {n} steps, truth {truth}"

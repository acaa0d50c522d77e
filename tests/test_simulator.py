import numpy as np

from fieldnav.messages import GnssFix, ImuSample, UwbPosition, UwbRanges
from fieldnav.simulator import simulate


def test_deterministic_and_seed_dependent(demo_site):
    a = simulate("indoor", 3, demo_site)
    b = simulate("indoor", 3, demo_site)
    c = simulate("indoor", 4, demo_site)
    assert np.array_equal(a.imu.acc, b.imu.acc) and np.array_equal(a.gnss.e, b.gnss.e)
    assert np.array_equal(np.nan_to_num(a.uwb.ranges), np.nan_to_num(b.uwb.ranges))
    assert not np.array_equal(a.imu.acc[:1000], c.imu.acc[:1000])


def test_streams_are_raw_and_ordered(demo_site):
    run = simulate("seamless", 1, demo_site)
    msgs = list(run.messages())
    t = np.array([m.t for m in msgs])
    assert np.all(np.diff(t) >= 0)
    imu = [m for m in msgs if isinstance(m, ImuSample)]
    assert abs(len(imu) / run.duration - 100) < 1
    # Specific force includes gravity; quaternions are unit.
    acc = np.array([m.acc for m in imu[:300]])
    assert abs(np.linalg.norm(acc, axis=1).mean() - 9.81) < 0.3
    assert np.allclose(np.linalg.norm([m.quat for m in imu[:50]], axis=1), 1.0)
    kinds = {type(m) for m in msgs}
    assert {ImuSample, GnssFix, UwbRanges, UwbPosition} <= kinds
    ranges = [m for m in msgs if isinstance(m, UwbRanges)]
    assert max(len(m.ranges) for m in ranges) <= 4
    assert np.all(np.diff(run.truth.t) > 0) and abs(1 / np.median(np.diff(run.truth.t)) - 100) < 1


def test_error_models_have_their_published_character(demo_site):
    run = simulate("outdoor", 2, demo_site)
    err = np.hypot(*run.gnss.err.T)
    assert err.max() > 15.0  # façade jumps
    # Fix-to-fix jitter is tiny in the open while the error itself is metres (the χ² trap).
    run_in = simulate("indoor", 2, demo_site)
    ok = np.isfinite(run_in.uwb.ranges)
    assert run_in.uwb.nlos[ok].mean() > 0.05  # racks and body cut the line of sight
    # A missed or extra step happens on some walks; Weinberg error and misalignment always.
    assert run.imu.k_true != 0.45 and abs(np.degrees(run.imu.heading_error).mean()) > 1.0

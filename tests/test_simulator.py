import subprocess
import sys

import numpy as np
import shapely

from fieldnav.core.messages import GnssFix, ImuSample, UwbPosition, UwbRanges
from fieldnav.simulator import get_world, simulate


def test_the_simulator_imports_nothing_of_the_estimators():
    """The world must not share the estimators' code: a fresh interpreter that simulates a walk
    has none of their modules loaded."""
    code = ("import sys; from fieldnav.simulator import simulate; r = simulate('seamless', 0, 3); "
            "list(r.messages()); r.site; "
            "bad = [m for m in sys.modules if m.startswith(('fieldnav.estimators', 'fieldnav.sensing', "
            "'fieldnav.core.mapconstraint', 'fieldnav.bench'))]; print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", out.stdout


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


def test_gnss_from_satellites_blocked_by_buildings():
    """Open sky: many satellites and metre-level errors; a street canyon: fewer satellites and
    reflected signals; indoors: few satellites and wild fixes or none."""
    run = simulate("seamless", 0, 2)
    idx = np.clip(np.searchsorted(run.truth.t, run.gnss.t), 0, len(run.truth.t) - 1)
    inside = run.truth.indoor[idx]
    err = np.hypot(*run.gnss.err.T)
    assert np.percentile(run.gnss.num_sv[~inside], 90) >= 15
    assert np.median(run.gnss.num_sv[inside]) < np.median(run.gnss.num_sv[~inside])
    assert np.median(err[inside]) > 2 * np.median(err[~inside])
    assert run.gnss.nlos[~inside].max() > 0  # some fixes use reflected signals
    # hAcc is the receiver's own guess, not the error: optimistic where it matters
    assert np.mean(run.gnss.h_acc[inside] < err[inside]) > 0.5


def test_uwb_nlos_from_the_worlds_walls_and_obstacles(demo_site):
    run = simulate("indoor", 2, demo_site)
    ok = np.isfinite(run.uwb.ranges)
    assert run.uwb.nlos[ok].mean() > 0.05  # racks, pillars, the partition and the body
    assert abs(np.degrees(run.imu.misalignment)) <= 10.0


def test_the_map_is_not_the_world():
    """Footprints off by 0.3-2 m, walls and obstacles missing, anchors as surveyed."""
    w = get_world(5)
    site = w.site()
    shifts = [shapely.centroid(b.polygon).distance(shapely.centroid(m.polygon))
              for b, m in zip(w.buildings, site.buildings)]
    assert min(shifts) > 0.2 and max(shifts) < 2.5
    assert len(site.walls) < len(w.walls)  # obstacles are never in the map
    assert 4 <= len(site.anchors) <= 8
    err = np.abs(w.survey_error)
    assert 0 < err.max() < 0.2


def test_random_worlds_differ_and_walks_stay_outside_forbidden_buildings():
    sizes = set()
    for k in range(4):
        w = get_world(k)
        sizes.add(round(w.allowed_polygon.area))
        for sc in ("outdoor", "seamless", "indoor"):
            run = simulate(sc, 0, k)
            forbidden = shapely.union_all([b.polygon for b in w.buildings if b.id != w.allowed])
            inside = shapely.contains_xy(forbidden, run.truth.e[::50], run.truth.n[::50])
            assert not inside.any(), (k, sc)
    assert len(sizes) == 4

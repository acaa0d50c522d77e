import math

import numpy as np
import pytest
import shapely

from fieldnav.core.messages import Decision, GnssFix, Motion, UwbRange, UwbRanges
from fieldnav.estimators import EnuFix, Eskf, EskfConfig
from fieldnav.estimators.eskf import GE, GN
from fieldnav.estimators.gnss_policy import Start


def _fix(t, e, n):
    return EnuFix(t, e, n, GnssFix(t, 0.0, 0.0, 0.0, h_acc=0.5))  # an F9P in the open


def test_eskf_converges_on_gnss_with_biased_pdr():
    """Straight walk north-east; the PDR heading is 8° off and its scale 10 % short."""
    rng = np.random.default_rng(0)
    f = Eskf(config=EskfConfig())
    psi_true, bias, step = math.radians(45), math.radians(8), 0.7
    pos = np.zeros(2)
    t = 0.0
    for _k in range(8):  # standing still: a second of consistent fixes starts the filter
        f.gnss(_fix(t, *(pos + rng.normal(0, 0.3, 2))))
        t += 0.2
    assert f.initialised
    for k in range(400):
        t += 0.5
        pos += step * np.array([math.sin(psi_true), math.cos(psi_true)])
        f.motion(Motion(t, step * 0.9, psi_true + bias))
        if k % 2 == 0:
            f.gnss(_fix(t, *(pos + rng.normal(0, 0.3, 2))))
    est = f.estimate(t)
    assert math.hypot(est.e - pos[0], est.n - pos[1]) < 1.0
    assert abs(math.degrees(f.x[2] - bias)) < 2.0
    assert f.x[3] == pytest.approx(1 / 0.9, rel=0.03)
    assert np.all(np.isfinite(f.P)) and np.all(np.linalg.eigvalsh(f.P) > 0)


def test_eskf_tight_uwb_robust_to_nlos():
    anchors = np.array([[0, 0, 2.5], [20, 0, 2.5], [20, 15, 2.5], [0, 15, 2.5]], float)
    ids = ["A", "B", "C", "D"]
    f = Eskf(ids, anchors)
    rng = np.random.default_rng(1)
    truth = np.array([8.0, 6.0])
    errs = []
    for k in range(200):
        d = np.sqrt(((anchors[:, :2] - truth) ** 2).sum(1) + (1.3 - anchors[:, 2]) ** 2)
        d = d + rng.normal(0, 0.05, 4)
        d[2] += 1.5 if k % 3 else 0.0  # anchor C is mostly behind a wall
        f.uwb_ranges(UwbRanges(k * 0.1, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d))))
        est = f.estimate(k * 0.1)
        errs.append(math.hypot(est.e - truth[0], est.n - truth[1]))
    assert np.mean(errs[50:]) < 0.3


def test_eskf_rejects_bad_input_without_nan():
    f = Eskf()
    out = f.gnss(_fix(0.0, float("nan"), 1.0))
    assert out[0].decision is Decision.REJECTED
    out = f.motion(Motion(1.0, float("inf"), 0.0))
    assert out[0].decision is Decision.REJECTED
    assert f.estimate(1.0) is None
    for k in range(8):
        f.gnss(_fix(2.0 + k * 0.2, 1.0, 2.0))
    f.motion(Motion(4.0, float("nan"), 0.0))
    assert np.all(np.isfinite(f.x)) and f.estimate(4.0) is not None


def test_map_constraint_keeps_eskf_out_of_buildings(demo_site, demo_map):
    f = Eskf(map_constraint=demo_map)
    for k in range(120):  # on the sidewalk in front of the West hall: a façade wants a longer start
        f.gnss(_fix(k * 0.2, -30.0, -2.0))
    assert f.initialised
    t = 24.0
    for _k in range(10):  # PDR walks straight north, into the hall
        t += 0.5
        f.motion(Motion(t, 0.7, 0.0))
        est = f.estimate(t)
        assert not demo_map.is_forbidden(est.e, est.n)
    assert f.stats["state_projections"] > 0


def test_fit_track_recovers_rotation_scale_and_offset():
    from fieldnav.estimators.gnss_policy import fit_track

    rng = np.random.default_rng(3)
    track = np.column_stack([np.linspace(0, 40, 60), np.linspace(0, 10, 60)])
    th, sc, off = math.radians(6), 1.08, np.array([5.0, -3.0])
    rot = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    fixes = sc * track @ rot.T + off + rng.normal(0, 0.1, track.shape)
    fixes[::10] += 15.0  # multipath jumps
    t_th, t_sc, t_off, res = fit_track(track, fixes, scale_m=3.0)
    assert abs(t_th - th) < math.radians(0.5) and abs(t_sc - sc) < 0.01 and np.allclose(t_off, off, atol=0.3)
    # Scatter too large for the extent: no rotation is fitted.
    noisy = track + off + rng.normal(0, 6.0, track.shape)
    assert fit_track(track, noisy, scale_m=6.0)[0] == 0.0


def test_multipath_jump_is_rejected_then_released():
    f = Eskf()
    t = 0.0
    for _k in range(8):
        f.gnss(_fix(t, 0.0, 0.0))
        t += 0.2
    outs = []
    for _k in range(20):  # a 20 m jump for 4 s while standing
        outs += f.gnss(_fix(t, 20.0, 0.0))
        t += 0.2
    assert all(o.decision is Decision.REJECTED and "jump" in o.reason for o in outs if o.source == "gnss")
    back = f.gnss(_fix(t, 0.1, 0.0))
    assert back[-1].decision is Decision.ACCEPTED
    est = f.estimate(t)
    assert math.hypot(est.e, est.n) < 0.5


def _open_sky_walk(est_list, seed=5, steps=240):
    """An easy walk in the open: good GNSS (white 0.5 m), PDR 6° off and 8 % long."""
    rng = np.random.default_rng(seed)
    t, pos, psi = 0.0, np.zeros(2), math.radians(30)
    truth = []
    for _k in range(8):  # standing: a second of fixes starts every back-end
        for f in est_list:
            f.gnss(_fix(t, *(pos + rng.normal(0, 0.5, 2))))
        t += 0.2
    for k in range(steps):
        psi += math.radians(1.0) if 80 <= k < 140 else 0.0  # a gentle curve
        pos = pos + 0.7 * np.array([math.sin(psi), math.cos(psi)])
        t += 0.5
        half = Motion(t - 0.25, 0.7 * 1.08, psi + math.radians(6), 0.5, k, step_end=False)  # half of the step
        fix = _fix(t - 0.25, *(pos - 0.35 * np.array([math.sin(psi), math.cos(psi)]) + rng.normal(0, 0.5, 2)))
        rest = Motion(t, 0.7 * 1.08, psi + math.radians(6), 0.5, k, step_end=True)
        for f in est_list:
            f.motion(half)
            f.gnss(fix)
            f.motion(rest)
        truth.append((t, *pos))
    return np.array(truth)


def test_every_back_end_converges_and_they_agree_in_the_open():
    from fieldnav.estimators import Fgo, ParticleFilter

    ests = [Eskf(), Fgo(), ParticleFilter()]
    truth = _open_sky_walk(ests)
    t, e, n = truth[-1]
    finals = []
    for f in ests:
        est = f.estimate(t)
        assert est is not None, f.name
        assert math.hypot(est.e - e, est.n - n) < 1.0, f.name
        finals.append((est.e, est.n))
    finals = np.array(finals)
    assert np.max(np.hypot(*(finals - finals.mean(0)).T)) < 0.8


def test_fgo_survives_an_injected_smoother_exception():
    from fieldnav.estimators import Fgo

    class Flaky:
        """gtsam's smoother, failing once the way its marginalisation bugs do."""

        def __init__(self, inner):
            self.inner, self.calls = inner, 0

        def update(self, *args):
            self.calls += 1
            if self.calls == 60:
                raise RuntimeError("Requested variable 'x42' is not in this VectorValues.")
            return self.inner.update(*args)

        def __getattr__(self, name):
            return getattr(self.inner, name)

    fgo = Fgo()
    fgo.smoother = Flaky(fgo.smoother)
    truth = _open_sky_walk([fgo])
    assert fgo.stats["rebuilds"] == 1
    est = fgo.estimate(truth[-1, 0])
    assert math.hypot(est.e - truth[-1, 1], est.n - truth[-1, 2]) < 1.5


def test_pf_survives_total_weight_collapse():
    from fieldnav.estimators import ParticleFilter, PfConfig
    from fieldnav.estimators.gnss_policy import GnssModel

    # The walked track's consensus would refuse these fixes (rightly: a walker does not jump):
    # off, to reach the cloud's collapse.
    pf = ParticleFilter(config=PfConfig(gnss=GnssModel(consensus_window=0.0)))
    _open_sky_walk([pf], steps=40)
    t = 100.0
    for _k in range(40):  # the walker is suddenly 300 m away: no particle explains it
        pf.gnss(_fix(t, 300.0, 300.0))
        t += 0.2
    assert pf.stats["reseeds"] >= 1
    est = pf.estimate(t)
    assert np.all(np.isfinite([est.e, est.n])) and math.hypot(est.e - 300.0, est.n - 300.0) < 2.0


def test_pf_a_degenerate_cloud_is_resampled_over_its_own_spread():
    """Six particles 10 m apart carry all the weight: resampled, their copies are spread over
    the weighted cloud's covariance (the regularised PF) with its mean kept, instead of six
    clumps 0.1 m wide that the next measurements press into a claim of centimetres. A healthy
    cloud is not resampled at all."""
    from fieldnav.estimators import ParticleFilter

    for few in (True, False):
        pf = ParticleFilter()
        pf._seed(Start(0.0, 0.0, 0.0, 5.0))
        pf._ranges_at = 0.0  # ranges place the cloud too: no GNSS roughening
        if few:
            pf.p[:6] = [(-10, 0), (0, 0), (10, 0), (-10, 10), (0, 10), (10, 10)]
            pf.logw = np.full(pf.cfg.n, -1e3)
            pf.logw[:6] = 0.0
            pf._normalise()
        mean = pf.w @ pf.p
        cov = (pf.w[:, None] * (pf.p - mean)).T @ (pf.p - mean)
        before = np.unique(pf.p[:, 0]).size
        pf._maybe_resample()
        after = np.cov(pf.p.T, bias=True)
        if few:
            assert np.allclose(pf.p.mean(0), mean, atol=0.5)
            assert np.allclose(np.diag(after), np.diag(cov), rtol=0.3)
            assert np.sort(np.abs(pf.p[:, 0] - np.round(pf.p[:, 0] / 10) * 10))[pf.cfg.n // 2] > 0.5
        else:
            assert pf.stats["resamples"] == 0 and np.unique(pf.p[:, 0]).size == before
    pf = ParticleFilter()  # a quarter of the cloud effective: resampled, only roughened
    pf._seed(Start(0.0, 0.0, 0.0, 5.0))
    pf._ranges_at = 0.0
    pf.logw = np.where(np.arange(pf.cfg.n) < pf.cfg.n // 4, 0.0, -1e3)
    pf._normalise()
    kept = pf.p[: pf.cfg.n // 4].copy()
    pf._maybe_resample()
    near = np.min(np.hypot(*(pf.p[:200, None, :] - kept[None, :, :]).transpose(2, 0, 1)), axis=1)
    assert pf.stats["resamples"] == 1 and np.percentile(near, 90) < 0.3


def test_fgo_window_in_steps():
    from fieldnav.estimators import Fgo, FgoConfig

    fgo = Fgo(config=FgoConfig(window_steps=15))
    truth = _open_sky_walk([fgo], steps=80)
    est = fgo.estimate(truth[-1, 0])
    assert math.hypot(est.e - truth[-1, 1], est.n - truth[-1, 2]) < 1.0
    assert fgo.smoother.calculateEstimate().size() < 3 * 20 + 10  # the window, not the whole walk


def test_batch_smoother_solves_the_whole_walk_at_the_end():
    from fieldnav.estimators import BatchSmoother

    batch = BatchSmoother()
    truth = _open_sky_walk([batch], steps=120)
    assert batch.estimate(truth[-1, 0]) is None  # nothing online
    out = batch.finish()
    assert len(out) >= 120
    t = np.array([e.t for e in out])
    err = np.hypot(np.array([e.e for e in out]) - np.interp(t, truth[:, 0], truth[:, 1]),
                   np.array([e.n for e in out]) - np.interp(t, truth[:, 0], truth[:, 2]))
    assert np.sqrt(np.mean(err[5:] ** 2)) < 0.5


def test_fgo_planned_restarts_keep_it_on_track():
    from fieldnav.estimators import Fgo, FgoConfig

    fgo = Fgo(config=FgoConfig(refresh_nodes=40))
    truth = _open_sky_walk([fgo], steps=200)
    assert fgo.stats["refreshes"] >= 4 and fgo.stats["rebuilds"] == 0
    est = fgo.estimate(truth[-1, 0])
    assert math.hypot(est.e - truth[-1, 1], est.n - truth[-1, 2]) < 1.0


def test_fgo_bridge_corrects_the_output_between_step_nodes():
    """Between two step nodes the FGO's output follows each UWB range set (the bridge); without
    the bridge it dead-reckons along a heading that is 20° off until the next node."""
    from fieldnav.estimators import Fgo, FgoConfig

    anchors = np.array([[0, 0, 2.6], [30, 0, 2.6], [30, 20, 2.6], [0, 20, 2.6]], float)
    ids = ["A", "B", "C", "D"]

    def ranges(t, p, rng):
        d = np.sqrt(((anchors[:, :2] - p) ** 2).sum(1) + (1.3 - 2.6) ** 2) + rng.normal(0, 0.03, 4)
        return UwbRanges(t, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d)))

    mid_errors = {}
    for bridge in (True, False):
        rng = np.random.default_rng(4)
        fgo = Fgo(ids, anchors, config=FgoConfig(bridge=bridge))
        p, t, errs = np.array([5.0, 10.0]), 0.0, []
        for _ in range(10):
            fgo.uwb_ranges(ranges(t, p, rng))
            t += 0.1
        assert fgo.initialised
        for k in range(60):  # east at 0.7 m a step; after step 30 the PDR heading turns 20° off
            psi_pdr = math.radians(90 + (20 if k >= 30 else 0))
            for j in range(5):
                t += 0.1
                p = p + (0.14, 0.0)
                fgo.motion(Motion(t, 0.7, psi_pdr, fraction=0.2, step_index=k, step_end=j == 4))
                fgo.uwb_ranges(ranges(t, p, rng))
                if k >= 31 and j < 4:
                    est = fgo.estimate(t)
                    errs.append(math.hypot(est.e - p[0], est.n - p[1]))
        mid_errors[bridge] = float(np.mean(errs))
    assert mid_errors[True] < 0.15 and mid_errors[True] < 0.75 * mid_errors[False], mid_errors


def test_fgo_reports_the_node_covariance_grown_by_the_walk_not_the_bridges():
    """Between nodes a range set moves the FGO's output (the bridge) but not the covariance it
    reports: the node's marginal, grown by what was walked since (the bridge's ranges mostly
    repeat what the node's range factors said; counted again, its NEES was twice as high)."""
    from fieldnav.estimators import Fgo

    anchors = np.array([[0, 0, 2.6], [30, 0, 2.6], [30, 20, 2.6], [0, 20, 2.6]], float)
    ids = ["A", "B", "C", "D"]
    rng = np.random.default_rng(5)

    def ranges(t, p):
        d = np.sqrt(((anchors[:, :2] - p) ** 2).sum(1) + (1.3 - 2.6) ** 2) + rng.normal(0, 0.03, 4)
        return UwbRanges(t, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d)))

    fgo = Fgo(ids, anchors)
    p, t = np.array([5.0, 10.0]), 0.0
    for _ in range(10):
        fgo.uwb_ranges(ranges(t, p))
        t += 0.1
    for k in range(8):
        for j in range(5):
            t += 0.1
            p = p + (0.14, 0.0)
            fgo.motion(Motion(t, 0.7, math.pi / 2, fraction=0.2, step_index=k, step_end=j == 4))
            fgo.uwb_ranges(ranges(t, p))
    t += 0.1
    fgo.motion(Motion(t, 0.7, math.pi / 2, fraction=0.2, step_index=8, step_end=False))
    before, reported = fgo.estimate(t), fgo._rP.copy()
    fgo.uwb_ranges(ranges(t + 0.01, p + (1.0, 0.0)))  # a range set 1 m ahead of the output
    after = fgo.estimate(t + 0.01)
    assert after.e > before.e + 0.05  # the bridge moved the output ...
    assert np.array_equal(fgo._rP, reported)  # ... not the covariance it reports ...
    assert np.trace(fgo._bP) < np.trace(fgo._rP)  # (which the bridge's own would have shrunk)
    floor = fgo._floor[1]  # ... but for the floor of one range set (Fgo.floored)
    assert after.cov[0] >= max(floor[0, 0], reported[0, 0]) - 1e-12 and after.cov[2] >= max(floor[1, 1], reported[1, 1]) - 1e-12
    t += 0.1
    fgo.motion(Motion(t, 0.7, math.pi / 2, fraction=0.2, step_index=8, step_end=False))
    assert np.trace(fgo._rP) > np.trace(reported)  # walking grows it


def test_start_at_a_facade_is_moved_out_of_the_building_the_multipath_threw_it_into(demo_site, demo_map):
    """Walking east along the West hall's sidewalk (n = −2.5) while every fix sits 8 m inside
    the hall: the start is where the fitted walk first leaves the building, not inside it."""
    f = Eskf(map_constraint=demo_map)
    rng = np.random.default_rng(2)
    t, e, out = 0.0, -45.0, []
    for _k in range(60):
        t += 0.5
        e += 0.7
        f.motion(Motion(t, 0.7, math.pi / 2))
        for j in range(2):
            out += f.gnss(_fix(t + 0.25 * j, e + rng.normal(0, 0.3), 5.5 + rng.normal(0, 0.3)))
        if f.initialised:
            break
    assert f.initialised
    start = [o for o in out if o.decision is Decision.ACCEPTED][0]
    assert "moved" in start.reason
    est = f.estimate(t)
    assert not demo_map.is_forbidden(est.e, est.n) and -4.0 < est.n <= 0.5


def test_a_doubtful_fix_cannot_drag_a_vague_state():
    """Between the soft and the hard gate a fix's pull is bounded even when the state is vaguer
    than the fix (dead-reckoned at a façade): the whole innovation covariance is inflated."""
    f = Eskf()
    t = 0.0
    for _ in range(8):
        f.gnss(_fix(t, 0.0, 0.0))
        t += 0.2
    f.P[:2, :2] = np.eye(2) * 4.0**2  # 4 m of dead-reckoning uncertainty
    f.guard.reset_jump()
    f.guard._last_nu = None  # no continuity history: only the χ² gate judges this fix
    out = f.gnss(_fix(t, 17.0, 0.0))
    assert out[-1].decision is Decision.ACCEPTED
    assert f.cfg.gnss_gate < out[-1].nis < f.cfg.gnss_gate * f.cfg.gnss_soft  # a doubtful fix
    est = f.estimate(t)
    # It moves toward the fix, but not onto it (inflating only R moved it 16 of the 17 m).
    assert 2.0 < est.e < 0.6 * 17.0


def test_fgo_map_factor_pushes_across_the_facade_only(demo_map):
    """The FGO's feasibility penalty is one-sided and normal to the façade: its Jacobian
    matches finite differences, it is silent outside, and it says nothing along the façade."""
    import gtsam

    from fieldnav.estimators.factors import map_factor

    poly = demo_map.forbidden.geoms[0] if hasattr(demo_map.forbidden, "geoms") else demo_map.forbidden
    c = poly.representative_point()
    f = map_factor(demo_map, 0, c.x, c.y, np.eye(2), 0.3)
    assert f is not None
    v = gtsam.Values()
    v.insert(0, gtsam.Pose2(c.x, c.y, 0.7))
    lin = f.linearize(v)
    A, b = lin.jacobian()
    assert abs(A[0, 2]) < 1e-12 and np.hypot(A[0, 0], A[0, 1]) == pytest.approx(1 / 0.3)
    err0 = f.unwhitenedError(v)[0]
    for i, d in enumerate(np.eye(3) * 1e-6):
        w = gtsam.Values()
        w.insert(0, v.atPose2(0).retract(d))
        assert (f.unwhitenedError(w)[0] - err0) / 1e-6 == pytest.approx(A[0, i] * 0.3, abs=1e-4)
    # Along the façade (perpendicular to the push) the error does not change.
    along = np.array([-A[0, 1], A[0, 0], 0.0]) / np.hypot(A[0, 0], A[0, 1])
    w = gtsam.Values()
    w.insert(0, v.atPose2(0).retract(along * 0.5))
    assert f.unwhitenedError(w)[0] == pytest.approx(err0, abs=1e-9)
    # A metre past the façade it is silent.
    a, b = demo_map.constraint_for(c.x, c.y, np.eye(2))
    out = np.array([c.x, c.y]) + a * (b - a @ np.array([c.x, c.y]) + 1.0)
    w = gtsam.Values()
    w.insert(0, gtsam.Pose2(out[0], out[1], 0.7))
    assert f.unwhitenedError(w)[0] == 0.0 and not np.any(f.linearize(w).jacobian()[0])


def test_eskf_map_update_is_a_gaussian_truncation():
    """A state whose mean lies on the façade line, conditioned on the outside half-plane: the
    mean moves by σ·√(2/π) and the variance across shrinks to (1 − 2/π)σ², along unchanged."""
    f = Eskf()
    f._init(0.0, 0.0, 0.0, 2.0)
    f._truncate(np.array([1.0, 0.0]), 0.0)  # outside is e ≥ 0
    assert f.x[0] == pytest.approx(2.0 * math.sqrt(2 / math.pi))
    assert f.P[0, 0] == pytest.approx(4.0 * (1 - 2 / math.pi))
    assert f.P[1, 1] == pytest.approx(4.0) and f.x[1] == 0.0
    f._init(0.0, -6.0, 0.0, 2.0)  # 3σ inside: lands just outside, with what the tail leaves
    f._truncate(np.array([1.0, 0.0]), 0.0)
    assert 0.0 < f.x[0] < 0.8 and 0.0 < f.P[0, 0] < 0.5 and np.all(np.linalg.eigvalsh(f.P) > 0)


def test_pf_particles_do_not_walk_through_walls(demo_site, demo_map):
    """Walking south out of the Lab beside its doorway: the particles that step through the
    wall lose their weight, those that use the doorway keep it."""
    from fieldnav.estimators import ParticleFilter
    from fieldnav.estimators.gnss_policy import Start

    pf = ParticleFilter(map_constraint=demo_map)
    pf.cfg.ess_threshold = 0.0  # no resampling: the weights of this one step are what is looked at
    pf._seed(Start(0.0, 14.0, 1.0, 1.5))  # inside the Lab, just north of its south wall (door at x 14-16)
    pf.b[:] = 0.0
    pf.s[:] = 1.0
    start = pf.p.copy()
    pf.motion(Motion(0.5, 1.5, math.pi, 1.0, 0, step_end=True))  # 1.5 m due south
    through = demo_map.crossing_mask(start, pf.p)
    free = ~through & ~demo_map.forbidden_mask(pf.p[:, 0], pf.p[:, 1])
    assert through.any() and free.any()
    w = np.exp(pf.logw)
    assert w[through].max() < 0.01 * w[free].min()


def test_pf_particles_may_leave_the_lab_through_a_wall_while_the_sky_is_in_view(demo_map):
    """As the other back-ends' wall rule: with the sky in view the walker is outside, and the
    particles that step out of the Lab through a wall (its mapped doorway may be a metre off
    the real one) keep their weight."""
    from fieldnav.estimators import ParticleFilter
    from fieldnav.estimators.gnss_policy import Start

    pf = ParticleFilter(map_constraint=demo_map)
    pf.cfg.ess_threshold = 0.0
    pf._seed(Start(0.0, 10.0, 0.3, 0.2))  # inside the Lab, 4 m west of its doorway (x 14-16)
    pf.b[:] = 0.0
    pf.s[:] = 1.0
    pf.guard.saw(GnssFix(0.4, 0.0, 0.0, 0.0, num_sv=20), 0.4)
    start = pf.p.copy()
    pf.motion(Motion(0.5, 1.5, math.pi, 1.0, 0, step_end=True))  # 1.5 m due south, out
    through = demo_map.crossing_mask(start, pf.p)
    assert through.sum() > 0.5 * len(through)
    w = np.exp(pf.logw)
    assert w[through].min() > 0.5 * w.max()


def test_pf_weighs_particles_in_a_footprint_by_their_depth(demo_map):
    """A mapped footprint is a metre or two off the building: a particle just inside the West
    hall's south façade keeps most of its weight, one 3 m inside all but none."""
    from fieldnav.estimators import ParticleFilter
    from fieldnav.estimators.gnss_policy import Start

    pf = ParticleFilter(map_constraint=demo_map)
    pf._seed(Start(0.0, -30.0, -2.0, 0.01))
    pf.p[:] = [-30.0, -2.0]  # outside
    pf.p[1] = [-30.0, 0.4]  # 0.4 m inside
    pf.p[2] = [-30.0, 3.0]  # 3 m inside
    pf._uniform()
    pf._apply_map()
    w = pf.w / pf.w[0]
    assert 0.8 < w[1] < 1.0
    assert w[2] < 0.02


def test_eskf_state_at_a_corner_keeps_the_states_consistent(demo_map):
    """A state pushed into the SW block's corner comes out through the admissible moments, and
    its heading bias, which was correlated with the position, moves with it."""
    f = Eskf(map_constraint=demo_map)
    f._init(0.0, -14.6, -10.6, 2.0)
    f.P[0, 2] = f.P[2, 0] = 0.1  # east error correlated with heading bias
    b0 = f.x[2]
    f._apply_map(0.0)
    assert not demo_map.is_forbidden(f.x[0], f.x[1])
    assert f.x[2] > b0 and np.all(np.linalg.eigvalsh(f.P) > 0)


def test_eskf_mean_does_not_go_through_a_wall(demo_map):
    """A vague state pulled through the Lab's south wall beside its doorway comes back to the
    side it was on; a sharp one (evidence that leaves no doubt) stays where it was put."""
    f = Eskf(map_constraint=demo_map)
    f._init(0.0, 10.0, -1.5, 2.0)
    f._apply_map(0.0)
    f.x[1] = 0.8  # inside the Lab, 4 m west of its doorway (x 14-16)
    out = f._apply_map(0.1)
    assert f.x[1] < 0.0 and "wall" in out[0].reason
    f._init(0.0, 10.0, -1.5, 0.2)
    f._apply_map(0.0)
    f.x[1] = 3.0
    assert f._apply_map(0.1) == [] and f.x[1] == 3.0


def test_a_state_inside_the_lab_may_leave_it_through_a_wall_while_the_sky_is_in_view(demo_map):
    """The wall rule holds a state that has drifted into the Lab inside, unless the receiver
    sees the sky: then the walker is outside and the state may follow the fixes out."""
    f = Eskf(map_constraint=demo_map)
    f._init(0.0, 10.0, 0.8, 2.0)  # inside the Lab, 4 m west of its doorway
    f._apply_map(0.0)
    f.x[1] = -1.5  # a fix pulled it out through the south wall
    out = f._apply_map(0.1)
    assert f.x[1] > 0.0 and "wall" in out[0].reason  # held in: no sky
    f.guard.saw(GnssFix(0.2, 0.0, 0.0, 0.0, num_sv=14), 0.2)
    f.x[1] = -1.5
    assert f._apply_map(0.3) == [] and f.x[1] == -1.5
    # ... from a hair inside the outline too, where the raster's cell centre says outside
    assert not f.walled((10.0, 0.02), 10.0, -0.3, 0.3)
    # ... but walking *into* the Lab through a wall is held back, sky or not
    assert f.walled((10.0, -1.5), 10.0, 0.8, 0.3)


def test_fgo_step_heading_is_gaussian_outdoors_and_robust_indoors():
    """Outdoors a step is the robust translation rows plus a Gaussian heading factor; indoors
    one robust factor of all three rows. Split, the rows' errors and Jacobians are the whole
    step's, and a heading residual far past the Huber threshold keeps its full weight outdoors."""
    import gtsam

    from fieldnav.estimators import Fgo
    from fieldnav.estimators.factors import S, X, pdr_factor

    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(1.0, 2.0, 0.3))
    v.insert(X(1), gtsam.Pose2(1.5, 2.4, 0.45))  # 0.05 rad off the step's 0.1: 10 sigmas
    v.insert(S(0), 1.05)
    sig = np.array([0.04, 0.04, 0.005])

    def factors(indoors):
        f = Fgo()
        f._add_step(0, 1, 0.7, 0.1, sig, indoors)
        return [f.factors.at(i) for i in range(f.factors.size())]

    outdoor, indoor = factors(False), factors(True)
    assert len(outdoor) == 2 and len(indoor) == 1
    assert isinstance(outdoor[1], gtsam.BetweenFactorPose2)
    heading_loss = 0.5 * (0.05 / 0.005) ** 2
    assert outdoor[1].error(v) == pytest.approx(heading_loss, rel=1e-3)  # Gaussian: full weight
    assert indoor[0].error(v) < 0.5 * heading_loss  # Huber: down-weighted

    unit = gtsam.noiseModel.Unit.Create
    whole = pdr_factor(X(0), X(1), S(0), 0.7, 0.1, unit(3))
    parts = pdr_factor(X(0), X(1), S(0), 0.7, 0.1, unit(2), slice(0, 2))
    assert np.allclose(parts.unwhitenedError(v), whole.unwhitenedError(v)[:2])
    assert np.allclose(parts.linearize(v).jacobian()[0], whole.linearize(v).jacobian()[0][:2])


def test_eskf_lost_state_reacquires_from_a_window_of_fixes(demo_map):
    """Fixes that disagree with a confident state for longer than ``reacquire_after`` make it
    start again from a window of them, not from the wild fix that happens to come first."""
    f = Eskf(map_constraint=demo_map)
    f._init(0.0, 0.0, -22.0, 0.3)  # in the plaza, wrongly: the walker stands 15 m east of it
    rng = np.random.default_rng(3)
    for k in range(int(60 / 0.2)):
        t = 0.2 * (k + 1)
        e, n = 15.0 + rng.normal(0, 0.5), -22.0 + rng.normal(0, 0.5)
        if abs(t - (f.cfg.gnss.reacquire_after + 0.4)) < 0.01:
            e, n = 35.0, -15.0  # a 20-m multipath fix right when the state is given up
        f.gnss(_fix(t, e, n))
    assert f.stats["reacquired"] == 1
    assert math.hypot(f.x[0] - 15.0, f.x[1] + 22.0) < 1.5


def test_eskf_reacquired_state_doubts_the_calibration_it_learned_while_lost():
    """A re-acquired state keeps its heading bias and step scale, but at no better than their
    prior's sigma and uncorrelated from the rest (what it learned while off is suspect); the
    consensus's calibration replaces them; the operator's known start keeps them as they were."""
    from fieldnav.estimators.eskf import B, S

    f = Eskf()
    sh = f.shared
    for source, calibrated, bias_sd in (("gnss", False, sh.init_heading_sd), ("gnss", True, sh.init_heading_sd),
                                        ("start", False, math.radians(1.0))):
        f._init(0.0, 0.0, 0.0, 0.5)
        f.x[B], f.x[S] = 0.1, 0.93
        f.P[B, B], f.P[S, S] = math.radians(1.0) ** 2, 0.01**2
        f.P[B, S] = f.P[S, B] = 1e-5
        f._relocate(Start(1.0, 5.0, 5.0, 1.0, bias=0.02, scale=0.97, source=source, calibrated=calibrated))
        assert math.isclose(math.sqrt(f.P[B, B]), bias_sd)
        assert math.isclose(f.x[B], 0.02 if calibrated else 0.1) and math.isclose(f.x[S], 0.97 if calibrated else 0.93)
        assert (f.P[B, S] == 0.0) == (source == "gnss")


def test_fgo_walking_into_a_wall_lets_the_held_back_fixes_in(demo_map):
    """Steps that keep taking the nodes into the West hall (the map pushing them back each
    time) end a multipath "jump" that was holding the fixes back: the state is what is wrong."""
    from fieldnav.estimators import Fgo
    from fieldnav.estimators.gnss_policy import Start

    f = Fgo(map_constraint=demo_map)
    f._start(Start(0.0, -30.0, -1.0, 0.5))
    f.guard._jump_base = (0.0, np.zeros(2))
    pushed = []
    for k in range(12):  # north, into the hall's south façade at n = 0
        pushed += [g for g in f.motion(Motion(0.5 * (k + 1), 0.7, 0.0, step_index=k)) if g.source == "state"]
        if f.guard._jump_base is None:
            break
    assert f.guard._jump_base is None and sum(g.extra["distance"] for g in pushed) > f.cfg.trap_distance


def test_fgo_conditioning_factor_gives_the_node_the_moments():
    """With a node's marginal N(mu, P) as a prior, the conditioning factor leaves it at N(m, C):
    the map's truncation, as a factor the smoother can keep."""
    import gtsam

    from fieldnav.estimators.factors import conditioning_factor

    mu, P = np.array([1.0, 2.0]), np.array([[4.0, 1.0], [1.0, 3.0]])
    m, C = np.array([2.5, 1.2]), np.array([[1.5, 0.2], [0.2, 1.0]])
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    theta = 0.6  # the factor works in the world frame whatever the heading
    cov3 = np.zeros((3, 3))
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    cov3[:2, :2], cov3[2, 2] = rot.T @ P @ rot, 0.01  # Pose2 covariance is in the body frame
    g.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(mu[0], mu[1], theta), gtsam.noiseModel.Gaussian.Covariance(cov3)))
    g.add(conditioning_factor(0, mu, P, m, C))
    v.insert(0, gtsam.Pose2(mu[0], mu[1], theta))
    res = gtsam.GaussNewtonOptimizer(g, v).optimize()
    p = res.atPose2(0)
    assert np.allclose([p.x(), p.y()], m, atol=2e-3)  # Pose2 couples heading and translation a little
    marg = gtsam.Marginals(g, res).marginalCovariance(0)[:2, :2]
    r = np.array([[math.cos(p.theta()), -math.sin(p.theta())], [math.sin(p.theta()), math.cos(p.theta())]])
    assert np.allclose(r @ marg @ r.T, C, atol=2e-3)


def test_fgo_lost_state_reacquires_from_a_window_of_fixes(demo_map):
    """As the ESKF: fixes that keep disagreeing with a confident FGO for longer than
    ``reacquire_after`` restart it from a window of them."""
    from fieldnav.estimators import Fgo
    from fieldnav.estimators.gnss_policy import Start

    f = Fgo(map_constraint=demo_map)
    f._start(Start(0.0, 0.0, -22.0, 0.3))  # in the plaza; the walker stands 15 m east of it
    rng = np.random.default_rng(3)
    for k in range(int(60 / 0.2)):
        f.gnss(_fix(0.2 * (k + 1), 15.0 + rng.normal(0, 0.5), -22.0 + rng.normal(0, 0.5)))
    est = f.estimate(60.0)
    assert f.stats.get("reacquired") == 1 and math.hypot(est.e - 15.0, est.n + 22.0) < 1.5


def test_ranges_from_the_street_do_not_hold_a_lost_state(demo_map):
    """Ranges hold a state only from inside the allowed building: from the street they pass its
    envelope and are used one-sided, so a state lost in the plaza while the tag hears the
    anchors is re-acquired all the same (as test_fgo_lost_state_reacquires_from_a_window_of_fixes)."""
    from fieldnav.estimators import Fgo
    from fieldnav.estimators.gnss_policy import Start

    f = Fgo(map_constraint=demo_map)
    f._ranges_at = 5.0
    assert f.ranges_hold(5.5, 10.0, 0.8)  # inside the Lab
    assert not f.ranges_hold(5.5, 0.0, -22.0)  # in the plaza
    assert not f.ranges_hold(5.0 + 2 * f.guard.model.uwb_recent, 10.0, 0.8)  # not recently
    f._start(Start(0.0, 0.0, -22.0, 0.3))
    rng = np.random.default_rng(3)
    for k in range(int(60 / 0.2)):
        t = 0.2 * (k + 1)
        f._ranges_at = f._last_uwb = t  # the tag hears the Lab's anchors through its walls
        f.gnss(_fix(t, 15.0 + rng.normal(0, 0.5), -22.0 + rng.normal(0, 0.5)))
    est = f.estimate(60.0)
    assert f.stats.get("reacquired") == 1 and math.hypot(est.e - 15.0, est.n + 22.0) < 1.5


def test_eskf_ranges_from_the_street_do_not_call_off_a_re_acquisition(demo_site, demo_map):
    """A run of refused fixes, and the re-acquisition it started, are called off by ranges
    that hold the state — from inside the Lab. From the plaza the ranges pass the Lab's
    envelope and are used one-sided: they hold nothing, and taken for agreement they called off
    every re-acquisition of a vague state 30 m off at a seamless walk's start (development
    seamless world 36)."""
    from fieldnav.estimators.gnss_policy import Starter

    ids, anchors = [a.id for a in demo_site.anchors], demo_site.anchor_array()
    for pos, held in (((15.0, -22.0), False), ((10.0, 3.0), True)):
        f = Eskf(ids, anchors, demo_map, walls=demo_site.wall_segments())
        f._start(Start(0.0, *pos, 0.3))
        f.relocator.since = 0.5
        f.relocator.starter = Starter(f.guard.model, f.guard, True)
        d = np.sqrt(((anchors[:, :2] - pos) ** 2).sum(1) + (1.3 - anchors[:, 2]) ** 2) + 0.5
        g = f.uwb_ranges(UwbRanges(1.0, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d))))
        assert g[0].decision is Decision.ACCEPTED
        assert (f.relocator.since is None) == held and (f.relocator.starter is None) == held


def test_eskf_fix_projected_across_a_building_barely_pulls(demo_map):
    """A vague state in the street south of the West hall (façade n = 0, north side n = 25): a
    fix 6 m inside the hall's north side is projected onto the far façade, across the building
    from the state, and pulls it by a fraction of what a fix on its own side does."""
    far, near = Eskf(map_constraint=demo_map), Eskf(map_constraint=demo_map)
    for f in (far, near):
        f._init(0.0, -24.0, -5.0, 9.0)
        f._apply_map(0.0)
    far.gnss(_fix(0.2, -24.0, 19.0))  # projected to n ≈ 25.3: 30 m north, across the hall
    near.gnss(_fix(0.2, -24.0, 1.0))  # projected to n ≈ -0.3: the state's own side
    assert abs(far.x[1] + 5.0) < 3.0 and not demo_map.is_forbidden(far.x[0], far.x[1])
    assert near.x[1] > -3.5  # pulled most of the way to its sidewalk


def test_eskf_push_after_a_fix_does_not_send_a_vague_state_across_the_building(demo_map):
    """A vague state (σ 5 m) in the street south of the West hall; multipath fixes from the
    street beyond the hall's north side. Each pulls the state into the hall and the map pushes it
    back; the push must not make it so vague that the next fix's moments land beyond the hall
    (it did after one or two fixes when a push grew the sigma by all it moved: 11 m)."""
    f = Eskf(map_constraint=demo_map)
    f._init(0.0, -24.0, -2.0, 5.0)
    f._apply_map(0.0)
    for k in range(10):
        f.gnss(_fix(0.2 * (k + 1), -24.0, 26.0))
        assert f.x[1] < 0.0, k
    assert math.sqrt(f.P[1, 1]) < 5.0


def test_a_gnss_start_takes_in_the_ranges_heard_just_before_it():
    """Outside, with the sky in view, UWB does not start a back-end; GNSS does, from fixes
    4 m off. The range set heard just before the start is fused into the very first estimate
    (every back-end), instead of the first estimate being the fixes' 4 m error."""
    from fieldnav.estimators import Fgo, ParticleFilter

    anchors = np.array([[0, 0, 2.6], [30, 0, 2.6], [30, 20, 2.6], [0, 20, 2.6]], float)
    ids = ["A", "B", "C", "D"]
    truth = np.array([12.0, 8.0])
    d = np.sqrt(((anchors[:, :2] - truth) ** 2).sum(1) + (1.3 - 2.6) ** 2)
    ranges = UwbRanges(0.0, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d)))
    for f in (Eskf(ids, anchors), Fgo(ids, anchors), ParticleFilter(ids, anchors)):
        rng = np.random.default_rng(2)
        first = None
        for k in range(12):
            t = 0.2 * k
            z = truth + (4.0, 0.0) + rng.normal(0, 0.2, 2)
            f.gnss(EnuFix(t, *z, GnssFix(t, 0.0, 0.0, 0.0, num_sv=14)))  # open sky: not indoors
            if f.initialised:
                first = f.estimate(t)
                break
            f.uwb_ranges(UwbRanges(t + 0.1, ranges.ranges))
        assert first is not None, f.name
        assert math.hypot(first.e - truth[0], first.n - truth[1]) < 1.0, f.name


def test_fgo_output_between_nodes_stops_short_of_a_wall(demo_map):
    """Between step nodes the FGO's output is dead-reckoned from the newest node; walking
    north at the Lab's south wall (n = 0, off its doorway) it stops at the wall instead of
    going into the Lab through it."""
    from fieldnav.estimators import Fgo
    from fieldnav.estimators.gnss_policy import Start

    f = Fgo(map_constraint=demo_map)
    f._start(Start(0.0, 22.0, -0.4, 0.3))
    for j in range(4):  # part of a step, north
        f.motion(Motion(0.1 * (j + 1), 0.7, 0.0, fraction=0.25, step_index=0, step_end=False))
        est = f.estimate(0.1 * (j + 1))
        assert est.n < 0.0 and not demo_map.crosses_wall(22.0, -0.4, est.e, est.n)
    assert est.n > -0.1  # it did walk up to the wall


def test_fgo_restart_keeps_the_joint_distribution_of_position_error_and_scale():
    """With GNSS alone only position + GNSS error is observed: their marginals correlate at
    about -0.95. A planned restart carries the joint covariance over, not just the marginals."""
    import gtsam

    from fieldnav.estimators import Fgo
    from fieldnav.estimators.factors import G, S, X
    from fieldnav.estimators.gnss_policy import Start

    f = Fgo()
    f._start(Start(0.0, 0.0, 0.0, 2.0))
    rng = np.random.default_rng(0)
    for k in range(20):
        t = 0.5 * (k + 1)
        f.gnss(_fix(t - 0.2, 0.7 * k + rng.normal(0, 1), rng.normal(0, 1)))
        f.motion(Motion(t, 0.7, math.pi / 2, step_index=k))

    def joint():
        keys = gtsam.KeyVector([X(f.k), G(f.k), S(f.k)])
        return np.asarray(f.smoother.getISAM2().jointMarginalCovariance(keys).fullMatrix())

    before = joint()
    assert before[0, 3] / math.sqrt(before[0, 0] * before[3, 3]) < -0.8
    f._refresh(10.0)
    assert f.stats["refreshes"] == 1
    assert np.allclose(joint(), before, atol=1e-6)


def test_pf_cloud_beside_a_wall_is_not_led_through_it_by_multipath(demo_site, demo_map):
    """Walking east past the Lab's south-west corner, part of the cloud in the alley west of
    it: those particles walk into the Lab's west wall, and fixes thrown 3 m into the Lab
    (multipath) favour them. They went through a wall, so they keep no weight."""
    from fieldnav.estimators import ParticleFilter
    from fieldnav.estimators.gnss_policy import Start

    pf = ParticleFilter(map_constraint=demo_map)
    pf._seed(Start(0.0, -3.0, 0.5, 0.5))  # nothing inside the Lab (x 0-30, y 0-20) yet
    pf.s[:] = 1.0
    t = 0.0
    for k in range(12):
        t += 0.5
        pf.motion(Motion(t - 0.25, 0.7, math.pi / 2, 0.5, k, step_end=False))
        pf.gnss(_fix(t - 0.25, -3.0 + 0.7 * k, 3.0))
        pf.motion(Motion(t, 0.7, math.pi / 2, 0.5, k, step_end=True))
        pf.gnss(_fix(t, -2.65 + 0.7 * k, 3.0))
    share_in = float(pf.w[shapely.contains_xy(demo_site.allowed.polygon, pf.p[:, 0], pf.p[:, 1])].sum())
    assert share_in < 1e-4, share_in  # with the forbidden building's 1e-3 it was 0.8 %


def test_fgo_bound_range_factor_error_and_jacobians():
    """The one-sided range factor: zero (and flat) when the anchor is nearer than the range, the
    excess distance otherwise, with Jacobians that match finite differences on Pose2's chart."""
    import gtsam

    from fieldnav.estimators.factors import range_bound_error

    noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    f = gtsam.CustomFactor(noise, [gtsam.symbol("x", 0), gtsam.symbol("l", 0)], range_bound_error(5.0))
    pose, anchor = gtsam.Pose2(3.0, 4.0, 0.7), np.array([-2.0, 0.5])
    v = gtsam.Values()
    v.insert(gtsam.symbol("x", 0), pose)
    v.insert(gtsam.symbol("l", 0), anchor)
    d = math.hypot(5.0, 3.5)
    assert abs(f.unwhitenedError(v)[0] - (d - 5.0)) < 1e-9
    jac = f.linearize(v).jacobian()[0]
    eps = 1e-6
    for i in range(3):
        dv = np.zeros(3)
        dv[i] = eps
        w = gtsam.Values()
        w.insert(gtsam.symbol("x", 0), pose.retract(dv))
        w.insert(gtsam.symbol("l", 0), anchor)
        assert abs((f.unwhitenedError(w)[0] - f.unwhitenedError(v)[0]) / eps - jac[0, i]) < 1e-4
    near = gtsam.CustomFactor(noise, [gtsam.symbol("x", 0), gtsam.symbol("l", 0)], range_bound_error(9.0))
    assert near.unwhitenedError(v)[0] == 0.0


def test_fgo_range_factor_through_a_wall_is_a_split_normal():
    """Through a wall the FGO's range factor is zero where the range is long by less than the
    wall's expected excess, the rest beyond it, the shortfall times the sigma ratio short of the
    distance; its Jacobians match finite differences in each part."""
    import gtsam

    from fieldnav.estimators.factors import range_split_error

    noise = gtsam.noiseModel.Isotropic.Sigma(1, 1.0)
    pose, anchor = gtsam.Pose2(3.0, 4.0, 0.7), np.array([-2.0, 0.5])
    d = math.hypot(5.0, 3.5)
    for r, want in ((d + 0.2, 0.0), (d + 1.3, -1.0), (d - 0.5, 0.5 * 7.0)):
        f = gtsam.CustomFactor(noise, [gtsam.symbol("x", 0), gtsam.symbol("l", 0)], range_split_error(r, 0.3, 7.0))
        v = gtsam.Values()
        v.insert(gtsam.symbol("x", 0), pose)
        v.insert(gtsam.symbol("l", 0), anchor)
        assert abs(f.unwhitenedError(v)[0] - want) < 1e-9
        jac = f.linearize(v).jacobian()[0]
        for i in range(3):
            dv = np.zeros(3)
            dv[i] = 1e-6
            w = gtsam.Values()
            w.insert(gtsam.symbol("x", 0), pose.retract(dv))
            w.insert(gtsam.symbol("l", 0), anchor)
            assert abs((f.unwhitenedError(w)[0] - f.unwhitenedError(v)[0]) / 1e-6 - jac[0, i]) < 1e-4


def test_pf_range_likelihood_through_a_wall_is_flat_over_its_excess_and_sharp_short_of_it():
    """A particle the range puts inside the wall's expected excess is as likely as one it fits
    exactly; one the range is 0.5 m short of (a wall never shortens a range) is not, although
    the wall's long-side sigma is 0.84 m."""
    from fieldnav.estimators import ParticleFilter

    pf = ParticleFilter()
    pf._seed(Start(0.0, 0.0, 0.0, 1.0))
    a = np.array([[0.0, 0.0, pf.ucfg.tag_height]])
    pf.p = np.array([[10.0, 0.0], [9.8, 0.0], [10.5, 0.0]])
    lik = pf._range_mixture(np.array([10.0]), a, np.array([0.84]), np.array([0.12]), np.array([0.3]), False)[0]
    assert abs(lik[1] - lik[0]) < 1e-12 * lik[0] and lik[2] < 0.05 * lik[0]


def test_ranges_through_the_envelope_do_not_hold_a_walker_outside_off(demo_site, demo_map):
    """Outside the allowed building, ranges its envelope makes long must not pull a back-end off
    the fixes: walking past the lab 8 m south of it on clean fixes while hearing every anchor
    3 m long, every back-end stays with the fixes."""
    from fieldnav.estimators import Fgo, ParticleFilter

    ids, anchors = [a.id for a in demo_site.anchors], demo_site.anchor_array()
    walls = demo_site.wall_segments()
    for est in (Eskf(ids, anchors, demo_map, walls=walls), Fgo(ids, anchors, demo_map, walls=walls),
                ParticleFilter(ids, anchors, demo_map, walls=walls)):
        rng = np.random.default_rng(0)
        t, pos, errs = 0.0, np.array([-5.0, -8.0]), []
        for _k in range(8):  # standing: a second of fixes starts every back-end
            est.gnss(_fix(t, *(pos + rng.normal(0, 0.5, 2))))
            t += 0.2
        for k in range(80):  # eastwards, a step every 0.5 s, ranges at 10 Hz, a fix per step
            for _j in range(5):
                t += 0.1
                d = np.sqrt(((anchors[:, :2] - pos) ** 2).sum(1) + (1.3 - anchors[:, 2]) ** 2) + 3.0
                est.uwb_ranges(UwbRanges(t, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d))))
            pos = pos + (0.7, 0.0)
            est.motion(Motion(t, 0.7, math.pi / 2, 1.0, k))
            est.gnss(_fix(t, *(pos + rng.normal(0, 0.5, 2))))
            x = est.estimate(t)
            if k >= 20:
                errs.append(math.hypot(x.e - pos[0], x.n - pos[1]))
        assert math.sqrt(np.mean(np.square(errs))) < 1.0, est.name


def test_ranges_never_let_a_back_end_claim_more_than_one_set_knows():
    """Ten range sets a second share their errors (an anchor's bias at a distance lasts): after
    a minute of them every back-end still reports at least a one-epoch fix's covariance; the
    floor outlives the last set by a façade's multipath time constant (the walker takes the
    sets' error out with it), and then goes."""
    from fieldnav.estimators import Fgo, ParticleFilter
    from fieldnav.sensing.uwb import UwbConfig, predict_ranges

    anchors = np.array([[0, 0, 2.6], [30, 0, 2.6], [30, 20, 2.6], [0, 20, 2.6]], float)
    ids, p, cfg = ["A", "B", "C", "D"], np.array([12.0, 7.0]), UwbConfig()
    _, jac = predict_ranges(p[0], p[1], anchors, cfg.tag_height)
    floor = np.linalg.inv(jac.T @ jac / cfg.sigma**2)
    rng = np.random.default_rng(2)
    for est in (Eskf(ids, anchors), Fgo(ids, anchors), ParticleFilter(ids, anchors)):
        t = 0.0
        for k in range(600):
            t += 0.1
            if k % 5 == 4:
                est.motion(Motion(t, 0.0, 0.0, 1.0, k // 5))
            d = np.sqrt(((anchors[:, :2] - p) ** 2).sum(1) + (1.3 - 2.6) ** 2) + rng.normal(0, 0.05, 4)
            est.uwb_ranges(UwbRanges(t, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d))))
        c = est.estimate(t).cov
        cov = np.array([[c[0], c[1]], [c[1], c[2]]])
        assert np.linalg.eigvalsh(cov - floor).min() > -1e-4, est.name  # (the floor is at the state, not at p)
        keep = est.guard.model.facade_tau
        kept = est.floored(t + keep - 0.1, floor * 0.01)
        assert kept == pytest.approx((floor[0, 0], floor[0, 1], floor[1, 1]), rel=0.2), est.name
        later = est.floored(t + keep + 0.1, floor * 0.01)
        assert later == pytest.approx((floor[0, 0] * 0.01, floor[0, 1] * 0.01, floor[1, 1] * 0.01)), est.name


def test_a_jump_the_receiver_cannot_judge_widens_what_the_state_reports():
    """Fixes 18 m from their level at the same satellites and hAcc: the state kept to the
    walker or followed multipath, and while the jump refuses fixes it reports the even
    mixture's variance. Not once the jump is over; not at fewer satellites, from the jump's
    first fix or from a later one (the receiver says the fixes are the worse); not while ranges
    from inside hold the state."""
    from fieldnav.estimators.base import JUMP_MIX

    want, small = JUMP_MIX * 18.0**2, np.eye(2) * 0.01
    # satellites from which fix on, how many, held by ranges, the variance expected at 3.85 s
    cases = ((10, 15, False, want), (10, 11, False, 0.0), (11, 11, False, 0.0), (10, 15, True, 0.0))
    for k_sv, sv, held, expect in cases:
        f = Eskf()
        f.ranges_hold = lambda t, e, n, h=held: h
        refused = []
        for k in range(25):  # 5 Hz: 2 s at the level, 2 s 18 m off it, then back
            t = 0.2 * k
            off = 18.0 if 10 <= k < 20 else 0.0
            f.guard.saw(GnssFix(t, 0.0, 0.0, 0.0, h_acc=1.5, num_sv=sv if k_sv <= k < 20 else 15), t)
            refused.append(bool(f.guard.jump(t, np.array([off, 0.0]), 0.0, 0.0)))
            if k == 19:
                var_e, _, var_n = f.floored(3.85, small)
                assert (var_e, var_n) == pytest.approx((max(0.01, expect),) * 2)
        assert refused[10:20] == [True] * 10 and not any(refused[20:])
        assert f.floored(4.1, small)[0] == pytest.approx(0.01)  # the fixes are back: the jump is over


def test_the_receivers_satellite_count_says_which_side_of_a_jump_to_believe():
    """A jump to fewer satellites (blocked, reflected) is refused past jump_timeout; one to more
    satellites at no worse hAcc ends at once and flags the state as the one that is off."""
    from fieldnav.estimators.gnss_policy import GnssGuard, GnssModel

    def feed(guard, t, nu, sv, hacc):
        guard.saw(GnssFix(t, 0.0, 0.0, 0.0, h_acc=hacc, num_sv=sv), t)
        return guard.jump(t, np.array(nu, float), 0.0, 0.0)

    m = GnssModel(jump_sv_step=3)
    g = GnssGuard(m, None)
    t = 0.0
    for _ in range(100):  # 20 s of 26-satellite fixes on the state
        t += 0.2
        assert feed(g, t, (0.1, 0.0), 26, 0.6) == ""
    held = [feed(g, t + 0.2 * (k + 1), (15.0, 0.0), 18, 1.0) for k in range(150)]  # 30 s, 8 satellites fewer
    assert all(held) and "fewer satellites" in held[-1]  # beyond jump_timeout (15 s), up to jump_hold
    assert not g.take_recovered()
    g2 = GnssGuard(m, None)
    t = 0.0
    for _ in range(100):  # 20 s of an 18-satellite level the state followed
        t += 0.2
        feed(g2, t, (0.1, 0.0), 18, 1.0)
    assert feed(g2, t + 0.2, (15.0, 0.0), 18, 1.0)  # the jump opens ...
    assert feed(g2, t + 0.4, (15.0, 0.0), 25, 0.5) == "" and g2.take_recovered()  # ... better fixes end it
    off = GnssGuard(GnssModel(), None)  # the default model (ESKF, PF): the plain timeout
    t = 0.0
    for _ in range(100):
        t += 0.2
        feed(off, t, (0.1, 0.0), 26, 0.6)
    late = [feed(off, t + 0.2 * (k + 1), (15.0, 0.0), 18, 1.0) for k in range(100)]
    assert late[0] and late[-1] == ""


def test_the_covariance_floor_is_the_positive_part_of_floor_minus_cov():
    """The closed-form 2×2 floor equals cov + the positive part of (floor − cov) from eigh."""
    rng = np.random.default_rng(1)
    e = Eskf()
    for k in range(3000):
        L, M = rng.normal(size=(2, 2)), rng.normal(size=(2, 2))
        F, C = L @ L.T * rng.uniform(0, 3), M @ M.T * rng.uniform(0, 3)
        if k % 10 == 1:
            C = F.copy()
        elif k % 10 == 2:  # axis-aligned, one direction short (the eigenvector must not flip)
            F, C = np.diag([F[0, 0], 0.5]), np.diag([C[0, 0], 0.7])
        e._floor = (0.0, F)
        lam, vec = np.linalg.eigh(F - C)
        want = C + (vec * np.maximum(lam, 0.0)) @ vec.T
        assert e.floored(0.0, C) == pytest.approx((want[0, 0], want[0, 1], want[1, 1]), abs=1e-12)


def test_a_start_beside_a_facade_comes_once_the_longest_window_is_filled(demo_map):
    """Walking along the West hall's sidewalk (full façade exposure, so the longest window is
    asked for) with fixes a little slower than 1 Hz: every back-end starts within a couple of
    seconds of that window, not when the walker leaves the façade."""
    from fieldnav.estimators import Fgo, ParticleFilter

    for f in (Eskf(map_constraint=demo_map), Fgo(map_constraint=demo_map),
              ParticleFilter(map_constraint=demo_map)):
        need = f.cfg.gnss.init_window_facade
        t, e, fix_t = 0.0, -45.0, 0.0
        while not f.initialised and t < 3 * need:
            t += 0.5
            e += 0.35
            f.motion(Motion(t, 0.35, math.pi / 2))
            if t >= fix_t:
                f.gnss(_fix(t, e, -1.5))
                fix_t = t + 1.05
        assert f.initialised and t <= need + 3.0, (f.name, t)


def test_facade_multipath_strength_is_learned_from_the_fixes(demo_map):
    """Two slow walks along the West hall's sidewalk (full façade exposure by the map): fixes with
    only white noise teach that this façade hardly reflects; fixes carrying the model's own
    worst-case multipath (5 m, 20 s) leave the share near its ceiling."""
    from fieldnav.estimators.gnss_policy import GnssGuard, GnssModel

    model = GnssModel()
    shares = []
    for multipath in (0.0, model.facade_sigma):
        rng = np.random.default_rng(4)
        guard = GnssGuard(model, demo_map)
        g, t, e = np.zeros(2), 0.0, -45.0
        phi = math.exp(-1.0 / model.facade_tau)
        while t < 180.0:
            t += 1.0
            e += 0.2 if e < 40 else 0.0
            guard.walked(Motion(t, 0.2, math.pi / 2))
            g = phi * g + multipath * math.sqrt(1 - phi * phi) * rng.normal(size=2)
            fe, fn = e + g[0] + rng.normal(0, 0.5), -1.5 + g[1] + rng.normal(0, 0.5)
            guard.saw(GnssFix(t, 0.0, 0.0, 0.0, h_acc=0.5), t, fe, fn)
        shares.append(guard.facade.share)
    assert shares[0] < 0.2 and shares[1] > 0.5, shares


def test_a_state_held_outside_may_enter_the_lab_when_the_sensors_say_the_walker_is_in(demo_site, demo_map):
    """The wall rule holds a state outside the Lab whose step goes through its wall (the walker
    used the doorway a few metres on) — until the receiver has lost the sky and a range set's
    own fix agrees inside: then the state may follow. The particle filter's walls likewise."""
    from fieldnav.estimators import ParticleFilter

    ids, anchors = [a.id for a in demo_site.anchors], demo_site.anchor_array()
    walls = demo_site.wall_segments()
    inside = np.array([15.0, 3.0])
    d = np.sqrt(((anchors[:, :2] - inside) ** 2).sum(1) + (1.3 - anchors[:, 2]) ** 2)
    f = Eskf(ids, anchors, demo_map, walls=walls)
    f._init(0.0, 10.0, -1.5, 1.0)
    f.guard.saw(GnssFix(0.0, 0.0, 0.0, 0.0, num_sv=14), 0.0)  # the sky, just before the door
    f.uwb_ranges(UwbRanges(1.0, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d))))
    assert f.walled((10.0, -1.5), 10.0, 0.8, 1.0)  # the sky was seen a second ago
    f.uwb_ranges(UwbRanges(5.0, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d))))
    assert not f.walled((10.0, -1.5), 10.0, 0.8, 5.0)  # sky lost, the ranges agree inside
    assert f.walled((10.0, -1.5), 10.0, 0.8, 5.0 + 2 * f.cfg.gnss.uwb_recent)  # ranges gone quiet
    assert f.walled((10.0, 0.8), 10.0, -1.5, 5.0)  # leaving without the sky: held in

    pf = ParticleFilter(ids, anchors, demo_map, walls=walls)
    pf._seed(Start(0.0, 12.0, -0.5, 0.2))
    pf.guard.saw(GnssFix(0.0, 0.0, 0.0, 0.0, num_sv=14), 0.0)
    pf._uwb_inside = 5.0
    pf.motion(Motion(5.0, 1.5, 0.0, 1.0, 0))  # every particle's step north ends inside the Lab
    assert np.ptp(pf.logw) < math.log(1e3)  # no particle weighed down for the wall (w is normalised later)


def test_a_state_whose_gnss_error_absorbed_an_offset_is_re_acquired():
    """A state 10 m off whose GNSS error state holds the 10 m (its bound raised to allow it)
    accepts every clean fix and claims a small sigma; the integrity monitor's windows of fixes
    find it and move it, after the time a multipath jump is held off. The same walk without the
    offset is left alone."""
    for offset in (10.0, 0.0):
        f = Eskf(config=EskfConfig(gnss_bias_bound=10.0))
        f._init(0.0, -offset, 0.0, 0.3)
        f.x[GE] = offset  # the GNSS error state took the offset
        f.P[GE, GE] = f.P[GN, GN] = 0.3**2
        rng = np.random.default_rng(2)
        t, e, out = 0.0, 0.0, []
        for _k in range(120):
            t += 0.5
            e += 0.7
            f.motion(Motion(t, 0.7, math.pi / 2))
            out += f.gnss(_fix(t, e + rng.normal(0, 0.5), rng.normal(0, 0.5)))
        moved = [o for o in out if "integrity" in o.reason]
        assert len(moved) == (1 if offset else 0), [o.reason for o in moved]
        if offset:
            assert moved[0].t >= f.cfg.gnss.jump_timeout
        est = f.estimate(t)
        assert math.hypot(est.e - e, est.n) < 1.5


def test_a_particles_gnss_error_is_bounded(demo_map):
    """A particle's GNSS error cannot grow past gnss_bias_bound sigmas of its steady state."""
    from fieldnav.estimators import ParticleFilter

    pf = ParticleFilter()
    pf._seed(Start(0.0, 0.0, 0.0, 0.5))
    pf.g[:] = (40.0, 0.0)
    pf._bound_g(0.0, 0.0)
    sd, _ = pf.guard.correlated(0.0, 0.0)
    assert np.allclose(np.hypot(*pf.g.T), pf.cfg.gnss_bias_bound * sd)


def test_fgo_step_scale_is_held_within_its_bounds():
    """Fixes that say the walker stands still while the steps say it walks could shrink the
    FGO's step scale towards zero; it is held at the lower bound, as the ESKF clamps it."""
    from fieldnav.estimators import Fgo

    f = Fgo()
    f._start(Start(0.0, 0.0, 0.0, 0.3))
    t = 0.0
    for _k in range(150):
        t += 0.5
        f.motion(Motion(t, 0.7, math.pi / 2))
        f.gnss(_fix(t, 0.0, 0.0))
    lo, hi = f.cfg.scale_bounds
    assert f.stats.get("scale_held", 0) > 0
    assert lo - 0.02 <= f.scale <= hi


def test_a_restart_after_a_jump_is_not_called_off_by_agreeing_fixes():
    """A state that followed multipath agrees with the better fixes after the jump too (its
    GNSS error took the offset): the re-acquisition the jump asked for runs to its window's end —
    not indoors or while UWB holds the state. A re-acquisition begun because fixes kept
    disagreeing is called off when one agrees."""
    from fieldnav.estimators.gnss_policy import GnssGuard, GnssModel, Relocator

    model = GnssModel()
    for committed, how in ((True, "jump"), (False, "jump, held indoors"), (False, "rejections")):
        r = Relocator(model, GnssGuard(model, None), has_anchors=False)
        r.since = -100.0
        if how.startswith("jump"):
            r.restart(0.0, 0.0, 0.0, held=how.endswith("indoors"))
        else:
            r.rejected(0.0, 0.0, 0.0, held=False)
        assert r.starter is not None
        r.agreed()
        assert (r.starter is not None) == committed
        starts = [r.offer(0.2 * k, 0.0, 0.0) for k in range(1, 200)]
        assert any(s is not None for s in starts) == committed
        assert r.starter is None


def test_a_restart_the_state_has_since_been_held_away_from_is_dropped():
    """A re-acquisition committed at a jump outdoors that finds no consistent window before the
    walker goes in must not fire there minutes later on indoor multipath: held (indoors, or
    ranges from inside) for ``reacquire_after`` seconds, it is dropped. Not held, it runs on
    to its start."""
    from fieldnav.estimators.gnss_policy import GnssGuard, GnssModel, Relocator

    model = GnssModel()
    for held in (True, False):
        r = Relocator(model, GnssGuard(model, None), has_anchors=False)
        r.restart(0.0, 0.0, 0.0)
        def here(t, held=held):
            return None if held else (0.0, 0.0, 1.0)
        t, rng = 0.0, np.random.default_rng(0)
        for k in range(200):  # 40 s of fixes scattered over 60 m: no consistent window
            t = 0.2 * (k + 1)
            assert r.offer(t, *rng.uniform(-30.0, 30.0, 2), here) is None
        assert (r.starter is None) == held
        starts = [r.offer(t + 0.2 * k, 0.0, 0.0, here) for k in range(1, 60)]
        assert any(s is not None for s in starts) == (not held)


def test_eskf_indoors_a_jump_to_more_satellites_does_not_commit_a_restart(demo_map):
    """Inside the Lab a jump says little about the state: the satellite test's restart is held
    (the ranges' agreement calls it off), as in the FGO; outside it runs to its window's end."""
    for e, n, committed in ((15.0, 10.0, False), (15.0, -20.0, True)):
        f = Eskf(map_constraint=demo_map)
        f._init(0.0, e, n, 0.5)
        f.guard.take_recovered = lambda: True
        reason = f._gnss_gate(_fix(1.0, e, n), np.zeros(2), 0.0, 1.0, f.guard.indoors(e, n, 1.0))
        assert "re-acquiring" in reason
        assert f.relocator._committed == committed


def test_a_state_given_up_after_a_jump_reports_the_distance_until_its_new_start(demo_map):
    """Better fixes after a jump say the state followed multipath: while it re-acquires (up to a
    façade window) it has taken the offset into its GNSS error and agrees with every fix, so it
    reports at least the variance its distance from the fix that gave it up shows. Held inside
    the Lab nothing is given up; the new start ends the widening."""
    for e, n, far in ((15.0, -20.0, 9.0), (15.0, 10.0, 9.0), (15.0, -20.0, 0.0)):
        f = Eskf(map_constraint=demo_map)
        f._init(0.0, e, n, 0.3)
        f.guard.take_recovered = lambda: True
        fix = _fix(1.0, e + far, n)
        reason = f._gnss_gate(fix, np.zeros(2), 0.0, 1.0, f.guard.indoors(e, n, 1.0))
        assert "re-acquiring" in reason
        shown = f.relocator.widening(1.5)
        if far and f.relocator._committed:
            assert shown == pytest.approx(0.5 * far * far - f.fix_noise.sigma(fix.raw.h_acc) ** 2)
            est = f.estimate(1.5)
            assert 0.5 * (est.cov[0] + est.cov[2]) == pytest.approx(shown)
            starts = [f.relocator.offer(1.0 + 0.2 * k, e + far, n) for k in range(1, 200)]
            assert any(s is not None for s in starts)  # the re-acquisition's own window
        else:
            assert shown <= 0.0
        assert f.relocator.widening(41.0) == 0.0


def test_a_pf_re_seeded_on_its_own_drops_what_was_judged_against_the_old_cloud():
    """The PF re-seeds itself (a cloud that followed multipath, a lost cloud): the widenings
    judged against the cloud it gave up end with it, and so does a jump open against that
    cloud's innovation (the fixes after the re-seed would be refused as still in it)."""
    from fieldnav.estimators import ParticleFilter, PfConfig

    pf = ParticleFilter(config=PfConfig(n=200))
    pf._seed(Start(0.0, 0.0, 0.0, 1.0, source="gnss"))
    pf.relocator.lost(1.0, 9.0, 0.0, (0.0, 0.0), 0.25)  # 9 m off
    pf.relocator.widen = (1.0, 30.0)
    assert pf.relocator.widening(1.5) == pytest.approx(40.25)
    assert not pf.guard.jump(1.0, np.zeros(2), 0.0, 0.0)
    assert pf.guard.jump(1.2, np.array([9.0, 0.0]), 0.0, 0.0)  # opens a jump
    pf._seed(Start(2.0, 9.0, 0.0, 1.0, source="gnss"), again=True)
    assert pf.relocator.widening(2.5) == 0.0
    assert pf.guard.jump_seen is None and not pf.guard.jump(2.2, np.zeros(2), 9.0, 0.0)


def test_a_state_far_from_its_windows_of_fixes_reports_the_variance_they_show():
    """Before the monitor moves it, a state 10 m off that claims 0.3 m reports at least the
    variance the distance to a window of fixes shows (the monitor judges on its own claim); the
    same walk without the offset reports its own covariance."""
    for offset in (10.0, 0.0):
        f = Eskf(config=EskfConfig(gnss_bias_bound=10.0))
        f._init(0.0, -offset, 0.0, 0.3)
        f.x[GE] = offset
        f.P[GE, GE] = f.P[GN, GN] = 0.3**2
        rng = np.random.default_rng(2)
        t, e, seen = 0.0, 0.0, []
        while t < 10.0:  # before the re-acquisition (jump_timeout)
            t += 0.5
            e += 0.7
            f.motion(Motion(t, 0.7, math.pi / 2))
            f.gnss(_fix(t, e + rng.normal(0, 0.5), rng.normal(0, 0.5)))
            est = f.estimate(t)
            seen.append((0.5 * (est.cov[0] + est.cov[2]), f.claimed_var))
        reported, claimed = seen[-1]
        assert claimed < 1.0
        if offset:
            assert reported > 25.0  # about 10²/2 less the window's own variance
        else:
            assert reported == claimed


def test_the_pf_jitters_its_cloud_along_what_the_fixes_cannot_see():
    """Resampled with only GNSS placing it, each particle's position and GNSS error move by
    opposite amounts: the sum the fixes see is kept, the cloud keeps its spread."""
    from fieldnav.estimators import ParticleFilter
    from fieldnav.estimators.pf import PfConfig

    pf = ParticleFilter(config=PfConfig(roughen=0.0, roughen_gnss=0.5, regularise_ess=0.0))  # this jitter alone
    pf._seed(Start(0.0, 0.0, 0.0, 0.01))
    pf.g = pf.rng.normal(0, 1.0, pf.g.shape)
    before = {tuple(np.round(v, 9)) for v in pf.p + pf.g}
    pf.logw[:] = -50.0
    pf.logw[:10] = 0.0
    pf._normalise()
    pf._maybe_resample()
    assert pf.stats["resamples"] == 1
    assert all(tuple(np.round(v, 9)) in before for v in pf.p + pf.g)
    assert np.std(pf.p[:, 0]) > 0.3


def test_range_sets_far_from_the_state_widen_what_it_reports():
    """Three seconds of range sets whose own fixes lie 3 m from the state: it reports at least
    the variance they show; sets that agree with it change nothing."""
    from types import SimpleNamespace

    for off, want in ((3.0, 0.5 * 9.0 - 0.01), (0.05, 0.0)):
        f = Eskf()
        for k in range(30):
            fix = SimpleNamespace(e=off, n=0.0, cov=np.eye(2) * 0.01)
            f._judge_set(0.1 * k, fix, (0.0, 0.0))
        assert f.set_widening(0.1 * 29, 0.01) == pytest.approx(want)


def test_ranges_from_the_street_shorter_than_the_state_allows_widen_what_it_reports():
    """From outside the allowed building a range bounds the distance to its anchor: one anchor
    3 m closer than the state puts it, in every set of a second, shows the state at least that
    far off; one short range in one set (a gross outlier), or the state inside, shows nothing."""
    from fieldnav.estimators.base import BOUND_MARGIN
    from fieldnav.sensing.uwb import predict_ranges

    anchors = np.array([[10.0, 0.0, 2.0], [0.0, 10.0, 2.0], [-10.0, 0.0, 2.0], [0.0, -10.0, 2.0]])
    want = (3.0 - BOUND_MARGIN * Eskf().ucfg.sigma) ** 2
    cases = ((True, range(10), want), (True, (4,), 0.0), (True, (8, 9), 0.0), (False, range(10), 0.0))
    for outside, short_sets, expect in cases:  # every set; one outlier; too few to show it; inside
        f = Eskf()
        f.outside = lambda e, n, out=outside: out
        pred, _ = predict_ranges(0.0, 0.0, anchors, f.ucfg.tag_height)
        for k in range(10):
            r = pred + 0.5  # long, as through the envelope: no bound is broken ...
            if k in short_sets:
                r[0] = pred[0] - 3.0  # ... but this one
            f.note_bounds(0.1 * k, (0.0, 0.0), [0, 1, 2, 3], r, anchors)
        assert f.bound_widening(0.95) == pytest.approx(expect)
        assert f.bound_widening(2.5) == 0.0  # the ranges have stopped: it holds FLOOR_HOLD s
        if outside:  # a second on, sets no longer short: the short ones have left the window
            for k in range(10, 22):
                f.note_bounds(0.1 * k, (0.0, 0.0), [0, 1, 2, 3], pred + 0.5, anchors)
            assert f.bound_widening(2.15) == 0.0


def test_a_state_held_outside_may_enter_the_lab_when_ranges_from_the_street_fall_short_of_it(demo_site, demo_map):
    """With the sky in view the wall rule holds a state outside the Lab — unless an anchor has
    been closer, for a second of sets, than the state allows by more than ``ENTER_SHORT``
    beyond the ranges' noise: the walker went in by the door. A smaller shortfall holds it."""
    from fieldnav.estimators.base import BOUND_MARGIN, ENTER_SHORT
    from fieldnav.sensing.uwb import predict_ranges

    anchors = demo_site.anchor_array()
    for short, held in ((ENTER_SHORT + 1.0, False), (0.5 * ENTER_SHORT, True)):
        f = Eskf([a.id for a in demo_site.anchors], anchors, demo_map, walls=demo_site.wall_segments())
        f._init(0.0, 10.0, -1.5, 1.0)
        pred, _ = predict_ranges(10.0, -1.5, anchors, f.ucfg.tag_height)
        for k in range(10):
            t = 0.1 * k
            f.guard.saw(GnssFix(t, 0.0, 0.0, 0.0, num_sv=20), t)  # the sky in view: may_enter says no
            r = pred + 0.5
            r[0] = pred[0] - short - BOUND_MARGIN * f.ucfg.sigma
            f.note_bounds(t, (10.0, -1.5), list(range(len(anchors))), r, anchors)
        assert f.walled((10.0, -1.5), 10.0, 0.8, 0.95) is held


def _episode_walk(est_list, seed=3, clean=150.0, episode=60.0, after=60.0, offset=15.0):
    """A winding walk in the open at 2 steps/s with 5 Hz fixes (white 0.7 m), PDR 5° off and
    6 % long; from ``clean`` s on, ``episode`` s of façade multipath hold every fix ``offset`` m
    to the side, then the fixes are clean again. Returns each estimator's largest error during
    the episode and its error at the end (m)."""
    rng = np.random.default_rng(seed)
    t, pos, psi = 0.0, np.zeros(2), math.radians(70)
    for _k in range(8):
        for f in est_list:
            f.gnss(_fix(t, *(pos + rng.normal(0, 0.7, 2))))
        t += 0.2
    worst, last = [0.0] * len(est_list), [math.inf] * len(est_list)
    k = 0
    while t < clean + episode + after:
        psi += math.radians(0.6) * math.sin(k / 40.0)
        step = 0.65 * np.array([math.sin(psi), math.cos(psi)])
        for f in est_list:
            f.motion(Motion(t + 0.5, 0.65 * 1.06, psi + math.radians(5), 1.0, k))
        for j in range(2):  # fixes 0.1 and 0.3 s after the step
            tf = t + 0.5 + 0.2 * j + 0.1
            off = offset * np.array([math.cos(psi), -math.sin(psi)]) if clean <= tf < clean + episode else 0.0
            fix = _fix(tf, *(pos + step + off + rng.normal(0, 0.7, 2)))
            for f in est_list:
                f.gnss(fix)
        t += 0.5
        k += 1
        pos = pos + step
        for i, f in enumerate(est_list):
            est = f.estimate(t)
            if est is not None:
                last[i] = math.hypot(est.e - pos[0], est.n - pos[1])
                if clean <= t < clean + episode:
                    worst[i] = max(worst[i], last[i])
    return worst, last


def _consensus_walk(offer, **walk):
    """:func:`_episode_walk` through a bare TrackConsensus: ``offer(tc, fix)`` at each fix.
    Returns the model it judged by."""
    from fieldnav.estimators.gnss_policy import GnssModel, TrackConsensus

    model = GnssModel()
    tc = TrackConsensus(model)

    class Probe:
        def motion(self, m):
            tc.motion(m)

        def gnss(self, fix):
            offer(tc, fix)

        def estimate(self, t):
            return None

    _episode_walk([Probe()], **walk)
    return model


def test_the_walked_tracks_consensus_refuses_a_minute_of_multipath_and_takes_the_clean_fixes_after_it():
    """Fixes 15 m off for a minute along a façade, the minutes before them clean: the raw track
    fitted onto the fixes that agreed with it says where the walker is; the episode's fixes are
    refused, the clean ones before and after it taken."""
    verdicts = []
    model = _consensus_walk(lambda tc, fix: verdicts.append((fix.t, tc.fix(fix.t, fix.e, fix.n))))
    t = np.array([v[0] for v in verdicts])
    off = np.array([bool(v[1]) for v in verdicts])
    judged = t >= 0.8 * model.consensus_window
    episode = (t >= 150.0) & (t < 210.0)
    assert not off[~judged].any()  # no verdict before the window is full
    assert off[episode].mean() > 0.97
    assert off[judged & ~episode].mean() < 0.01
    assert next(v[1] for v in verdicts if v[1]).startswith("off track by 1")  # ~15 m


def test_every_back_end_dead_reckons_through_a_minute_of_multipath():
    """The same walk through each back-end: none follows the episode's fixes (15 m off), and
    each is back on the clean fixes after it."""
    from fieldnav.estimators import Fgo, ParticleFilter

    ests = [Eskf(), Fgo(), ParticleFilter()]
    worst, last = _episode_walk(ests)
    for f, w, e in zip(ests, worst, last):
        assert w < 4.0, (f.name, w)
        assert e < 1.5, (f.name, e)


def test_a_state_off_the_walked_tracks_consensus_is_widened_then_re_acquired_with_its_calibration():
    """A state 5 m from clean fixes while claiming 0.5 m: once the consensus has two minutes of
    fixes it reports the variance the distance shows, then re-acquires the state where the
    fitted track is, with the heading bias (5°) and step scale (1/1.06) the fit found."""
    from fieldnav.estimators.gnss_policy import GnssGuard, GnssModel, Relocator

    model = GnssModel()
    guard = GnssGuard(model, None)
    reloc = Relocator(model, guard, False)
    starts, widened = [], []

    class Probe:
        def motion(self, m):
            guard.walked(m)
            reloc.motion(m)

        def gnss(self, fix):
            guard.saw(fix.raw, fix.t, fix.e, fix.n)
            st = reloc.offer(fix.t, fix.e, fix.n, lambda t: (fix.e + 5.0, fix.n, 0.25))
            w = reloc.widen_consensus  # the windows' own widening (Relocator._judge) runs beside it
            widened.append((fix.t, w[1] if w is not None else 0.0))
            assert reloc.widening(fix.t) >= widened[-1][1]  # what the state reports
            if st is not None:
                starts.append(st)

        def estimate(self, t):
            return None

    _episode_walk([Probe()], episode=0.0)
    assert max(w for t, w in widened if t < 0.8 * model.consensus_window) == 0.0
    assert max(w for _t, w in widened) > 5.0  # d²/2 = 12.5 less the consensus's own
    st = starts[0]
    assert st.calibrated and "consensus" in st.note
    assert abs(math.degrees(st.bias) - 5.0) < 1.5
    assert abs(st.scale - 1 / 1.06) < 0.03


def test_the_walked_tracks_consensus_measures_heading_bias_and_step_scale():
    """Each fit on agreeing fixes reports the heading bias (5°) and step scale (1/1.06) the
    walk has, with a sigma of about the scatter over the track's extent; none before the window
    has filled, and one per fit."""
    got = []

    def offer(tc, fix):
        tc.fix(fix.t, fix.e, fix.n)
        cal = tc.calibration()
        if cal is not None:
            got.append((fix.t, *cal))

    model = _consensus_walk(offer, episode=0.0)
    t, theta, scale, sd = np.array(got).T
    assert t.min() >= 0.8 * model.consensus_window
    assert len(got) == pytest.approx(t.max() - t.min(), abs=3)  # one a second
    assert np.all(np.abs(np.degrees(theta) - 5.0) < 1.5) and np.all(np.abs(scale - 1 / 1.06) < 0.02)
    assert np.all((sd > 0.002) & (sd < 0.05))


def test_pf_cloud_with_a_collapsed_step_scale_takes_the_consensus_one(monkeypatch):
    """A cloud whose step scale collapsed onto 1.25 (a start in multipath) has no particle near
    the 1.0 the walked track's consensus finds: weights alone cannot move it, so each fit hands
    a share of the particles the consensus's bias and scale, and the weights choose."""
    from fieldnav.estimators import ParticleFilter
    from fieldnav.estimators.gnss_policy import Start

    pf = ParticleFilter()
    pf._seed(Start(0.0, 0.0, 0.0, 1.0))
    pf.s[:] = 1.25
    pf.b[:] = math.radians(-8.0)
    cons = pf.guard.consensus
    monkeypatch.setattr(cons, "calibration", lambda: (math.radians(2.0), 1.0, 0.01))
    for _ in range(int(cons.fits_per_window)):
        pf._consensus_calibration()
        pf._maybe_resample()
    assert abs(float(pf.w @ pf.s) - 1.0) < 0.03
    assert abs(math.degrees(float(pf.w @ pf.b)) - 2.0) < 1.0


def test_walls_for_a_range_set_are_counted_where_its_own_fix_is_when_that_agrees():
    """A state in the wrong room counts that room's walls, and the sigmas they give the very
    ranges that would bring it back keep it there: a set whose own fix agrees counts from
    there (fewer walls wins)."""
    anchors = np.array([[0, 0, 2.5], [20, 0, 2.5], [20, 15, 2.5], [0, 15, 2.5]], float)
    ids = ["A", "B", "C", "D"]
    f = Eskf(ids, anchors, walls=np.array([[10.0, -1.0, 10.0, 16.0]]))
    truth = np.array([5.0, 7.0])
    d = np.sqrt(((anchors[:, :2] - truth) ** 2).sum(1) + (1.3 - anchors[:, 2]) ** 2)
    msg = UwbRanges(0.0, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d)))
    assert f.walls_to(13.0, 7.0, anchors).tolist() == [1, 0, 0, 1]
    assert f.set_walls(msg, d, anchors, 13.0, 7.0).tolist() == [0, 0, 0, 0]
    d[0] += 3.0  # a set whose ranges disagree has no fix to count from
    msg = UwbRanges(0.1, tuple(UwbRange(i, float(r)) for i, r in zip(ids, d)))
    assert f.set_walls(msg, d, anchors, 13.0, 7.0).tolist() == [1, 0, 0, 1]


def test_a_start_from_fixes_shares_their_correlated_error_with_the_fixes_after_it():
    """The covariance between a Gauss–Markov error's mean over a window and its value at the
    window's end (what a start from those fixes and the next fix share) is what the model says
    (at a façade: its open-sky and façade parts; not the mean's own variance, 14 % more here),
    and an ESKF started from such a window holds it between its position and its GNSS error,
    opposite in sign, its covariance positive definite."""
    from fieldnav.estimators.gnss_policy import GnssModel

    m = GnssModel()
    rng = np.random.default_rng(4)
    dt, span, steps = 0.2, 20.0, 100
    g, window = np.zeros(20000), np.zeros(20000)
    for sd, tau in ((m.bias_sd, m.bias_tau), (m.facade_sigma, m.facade_tau)):
        phi = math.exp(-dt / tau)
        x, mean = rng.normal(0, sd, g.shape), np.zeros_like(g)
        for _ in range(steps):
            x = phi * x + rng.normal(0, sd * math.sqrt(1 - phi * phi), g.shape)
            mean += x / steps
        g, window = g + x, window + mean
    assert float(np.mean(window * g)) == pytest.approx(m.window_covariance(1.0, span), rel=0.04)
    assert m.averaged_sd(1.0, span) ** 2 > 1.1 * m.window_covariance(1.0, span)
    f = Eskf(config=EskfConfig())
    st = Start(0.0, 0.0, 0.0, 2.0, gnss_cov=m.window_covariance(0.0, span))
    f._start(st)
    assert f.P[0, GE] == f.P[1, GN] == pytest.approx(-st.gnss_cov)
    assert f.P[GE, GE] == pytest.approx(m.bias_sd**2)
    assert np.all(np.linalg.eigvalsh(f.P) > 0)


def test_pf_reseed_keeps_the_calibration_it_had_learned_and_its_starter_keeps_walking():
    """A cloud re-seeded after it was lost keeps the heading bias and step scale its particles
    had learned (a short window's start has none: bias 0, scale 1), unless the start found them
    over minutes of fixes; and while a re-seed is pending, its starter's track follows the walk
    (fitted onto a track that stood still, the coming fixes of a walker put the start behind)."""
    from fieldnav.estimators.pf import ParticleFilter, PfConfig

    pf = ParticleFilter(config=PfConfig(n=400))
    pf._start(Start(0.0, 0.0, 0.0, 1.0))
    pf.b[:], pf.s[:] = 0.1, 0.93
    pf._relocate(Start(1.0, 5.0, 5.0, 1.0))
    assert np.allclose(pf.b, 0.1) and np.allclose(pf.s, 0.93)
    assert abs(float(np.mean(pf.p[:, 0])) - 5.0) < 0.3
    pf._relocate(Start(2.0, 5.0, 5.0, 1.0, bias=0.02, scale=0.95, calibrated=True))
    assert abs(float(np.mean(pf.b)) - 0.02) < 0.05 and float(np.std(pf.b)) > 0.1
    before = pf.starter.pdr.copy()
    pf._pending_reseed = True
    pf.motion(Motion(3.0, 0.7, 0.0))
    assert pf.starter.pdr[1] - before[1] > 0.6

import numpy as np
import pytest

from fieldnav.messages import UwbRange, UwbRanges
from fieldnav.uwb import (
    Trilateration,
    UwbConfig,
    WallCrossings,
    count_crossings,
    predict_ranges,
    range_weight,
    robust_range_update,
    robust_weights,
)

ANCHORS = np.array([[0, 0, 2.6], [30, 0, 2.6], [30, 20, 2.6], [0, 20, 2.6]], float)
IDS = ["A1", "A2", "A3", "A4"]


def _ranges(p, rng, nlos=None, excess=0.0):
    r, _ = predict_ranges(p[0], p[1], ANCHORS, 1.3)
    r = r + rng.normal(0, 0.05, len(r))
    if nlos is not None:
        r[nlos] += excess
    return UwbRanges(0.0, tuple(UwbRange(i, float(x)) for i, x in zip(IDS, r)))


def test_range_model_jacobian_matches_finite_differences():
    r0, j = predict_ranges(7.0, 4.0, ANCHORS, 1.3)
    r1, _ = predict_ranges(7.001, 4.0, ANCHORS, 1.3)
    r2, _ = predict_ranges(7.0, 4.001, ANCHORS, 1.3)
    assert np.allclose((r1 - r0) / 1e-3, j[:, 0], atol=1e-3) and np.allclose((r2 - r0) / 1e-3, j[:, 1], atol=1e-3)


def test_asymmetric_weights_punish_long_ranges_more():
    cfg = UwbConfig()
    w = robust_weights(np.array([-0.6, 0.6, 0.0]), 0.12, cfg)
    assert w[2] == 1.0 and w[1] < w[0] < 1.0


def test_trilateration_is_robust_to_one_nlos_anchor():
    rng = np.random.default_rng(0)
    truth = np.array([12.0, 7.0])
    robust, plain = Trilateration(IDS, ANCHORS), Trilateration(IDS, ANCHORS)
    err_r, err_p = [], []
    for _ in range(50):
        msg = _ranges(truth, rng, nlos=2, excess=1.5)
        pr, pp = robust.solve(msg), plain.solve(msg, robust=False)
        err_r.append(np.hypot(pr.e - truth[0], pr.n - truth[1]))
        err_p.append(np.hypot(pp.e - truth[0], pp.n - truth[1]))
    assert np.mean(err_r) < 0.6 * np.mean(err_p)


def test_too_few_or_unknown_anchors_are_refused():
    tri = Trilateration(IDS, ANCHORS)
    assert tri.solve(UwbRanges(0.0, (UwbRange("A1", 5.0), UwbRange("ZZ", 4.0), UwbRange("A2", float("nan"))))) is None
    assert tri.rejected == 1


def _dense_update(x, P, r, a, sig, cfg, gate, iterations=2):
    """The textbook iterated EKF with explicit m×m innovation covariance and Joseph form."""
    xi = x.copy()
    for _ in range(iterations):
        pred, jac = predict_ranges(xi[0], xi[1], a, cfg.tag_height)
        H = np.zeros((len(r), len(x)))
        H[:, :2] = jac
        res = r - pred
        w = robust_weights(res, np.sqrt(np.einsum("ij,jk,ik->i", H, P, H) + sig**2), cfg)
        ok = np.abs(res) < gate
        Hk, R = H[ok], np.diag(sig[ok] ** 2 / np.maximum(w[ok], 1e-3))
        nu = res[ok] - Hk @ (x - xi)
        S = Hk @ P @ Hk.T + R
        K = np.linalg.solve(S, Hk @ P).T
        xi = x + K @ nu
    IKH = np.eye(len(x)) - K @ Hk
    return xi, IKH @ P @ IKH.T + K @ R @ K.T, float(nu @ np.linalg.solve(S, nu))


def test_range_update_matches_the_dense_iterated_ekf():
    """The 2×2 information-form update equals the textbook one, NLOS and gated ranges included."""
    rng = np.random.default_rng(3)
    cfg = UwbConfig()
    for _ in range(30):
        L = rng.normal(0, 0.3, (6, 6))
        P = L @ L.T + np.eye(6) * 0.01
        x = np.r_[rng.uniform(2, 28), rng.uniform(2, 18), rng.normal(0, 1, 4)]
        r, _ = predict_ranges(x[0] + rng.normal(0, 0.3), x[1] + rng.normal(0, 0.3), ANCHORS, 1.3)
        r = r + np.array([0.0, rng.exponential(1.0), 0.0, 9.0])  # one NLOS, one far outside the gate
        sig, gate = np.full(4, 0.12), np.full(4, 4.0)
        upd = robust_range_update(x, P, r, ANCHORS, sig, cfg, gate)
        xd, Pd, nis = _dense_update(x, P, r, ANCHORS, sig, cfg, gate)
        assert np.allclose(upd.x, xd, atol=1e-9) and np.allclose(upd.P, Pd, atol=1e-9)
        assert abs(upd.nis - nis) < 1e-6 * max(1.0, nis) and not upd.used[3]
    assert robust_range_update(x, P, r + 50.0, ANCHORS, sig, cfg, gate) is None


def test_scalar_and_array_weights_agree():
    cfg = UwbConfig()
    u = np.linspace(-6, 6, 97)
    assert np.allclose([range_weight(v, cfg) for v in u], robust_weights(u, 1.0, cfg))


def test_shared_wall_counts_do_not_depend_on_who_asked_first():
    """Back-ends share one cache: a cell's count is the count from its centre, whoever asks."""
    walls = np.array([[10.02, -5.0, 10.02, 25.0]])  # one wall at e = 10.02
    anchors = ANCHORS[:2]  # west and east of it
    near = [(9.95, 5.0), (10.05, 5.0)]  # the same 0.25 m cell, either side of the wall
    first, second = WallCrossings(walls), WallCrossings(walls)
    a = [first.count(e, n, anchors).tolist() for e, n in near]
    b = [second.count(e, n, anchors).tolist() for e, n in reversed(near)][::-1]
    centre = count_crossings(np.array([[10.0, 5.0]] * 2), anchors[:, :2], walls).tolist()
    assert a == b == [centre, centre] and centre == [0, 1]
    assert not first.count(9.95, 5.0, anchors).flags.writeable


def test_ranges_through_a_wall_count_by_the_time_they_span_not_their_number():
    """An NLOS excess lasts about a second: ten range sets through a wall in it are one
    measurement. Clear ranges still count per set (their noise is white)."""
    from fieldnav.estimators import EnuFix, Eskf
    from fieldnav.messages import GnssFix
    from fieldnav.uwb import UwbConfig, nlos_temper

    anchors = np.array([[16.0, 0.0, 2.5], [16.0, 12.0, 2.5], [22.0, 6.0, 2.5]])
    truth = np.array([6.0, 5.0])
    d = np.sqrt(((anchors[:, :2] - truth) ** 2).sum(1) + (1.3 - anchors[:, 2]) ** 2)

    def info_after(rate: float, wall_at: float) -> float:
        f = Eskf(["A", "B", "C"], anchors, walls=np.array([[wall_at, -50.0, wall_at, 50.0]]))
        for k in range(8):
            f.gnss(EnuFix(k * 0.2, *truth, GnssFix(k * 0.2, 0.0, 0.0, 0.0)))
        walls = int(wall_at < 16.0)
        for k in range(int(2.0 * rate)):
            t = 2.0 + k / rate
            f.uwb_ranges(UwbRanges(t, tuple(UwbRange(i, float(r) + 0.3 * walls) for i, r in zip("ABC", d))))
        return float(np.linalg.det(np.linalg.inv(f.P[:2, :2])))

    assert nlos_temper(0.1, UwbConfig(), 0.3) == pytest.approx(0.1) and nlos_temper(5.0, UwbConfig(), 0.3) == 0.3
    walled = info_after(10.0, 10.0) / info_after(5.0, 10.0)  # 2.9 when each set counted alike
    clear = info_after(10.0, 40.0) / info_after(5.0, 40.0)
    assert 0.8 < walled < 1.25  # two seconds through a wall: the same, at 10 or 5 Hz
    assert clear > 1.6  # in the open, twice the sets: more information


def test_anchors_behind_the_wearer_are_the_ones_the_torso_shadows():
    from fieldnav.uwb import behind_wearer

    anchors = np.array([[-5.0, 0.0, 2.5], [5.0, 4.0, 2.5], [0.5, -5.0, 2.5], [-3.0, 5.0, 2.5]])
    east = behind_wearer(0.0, 0.0, np.pi / 2, anchors)  # walking east (heading clockwise from north)
    assert east == [True, False, False, True]  # west and north-west are behind; south, a little ahead, is not
    assert behind_wearer(0.0, 0.0, 0.0, anchors) == [False, False, True, False]  # walking north
    assert not any(behind_wearer(0.0, 0.0, float("nan"), anchors))  # no step yet: no heading

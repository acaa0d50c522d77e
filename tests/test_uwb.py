import numpy as np
import pytest

from fieldnav.core.messages import UwbRange, UwbRanges
from fieldnav.sensing.uwb import (
    RangeNoise,
    Trilateration,
    UwbConfig,
    WallCrossings,
    count_crossings,
    leverages,
    predict_ranges,
    range_weight,
    robust_range_update,
    robust_weights,
    trilaterate,
    wall_range_update,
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
    from fieldnav.core.messages import GnssFix
    from fieldnav.estimators import EnuFix, Eskf
    from fieldnav.sensing.uwb import UwbConfig, nlos_temper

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
    from fieldnav.sensing.uwb import behind_wearer

    anchors = np.array([[-5.0, 0.0, 2.5], [5.0, 4.0, 2.5], [0.5, -5.0, 2.5], [-3.0, 5.0, 2.5]])
    east = behind_wearer(0.0, 0.0, np.pi / 2, anchors)  # walking east (heading clockwise from north)
    assert east == [True, False, False, True]  # west and north-west are behind; south, a little ahead, is not
    assert behind_wearer(0.0, 0.0, 0.0, anchors) == [False, False, True, False]  # walking north
    assert not any(behind_wearer(0.0, 0.0, float("nan"), anchors))  # no step yet: no heading


# --- single-epoch trilateration against a plain soft-L1 least squares (issue 20) --------------

def _soft_l1_reference(r: np.ndarray, a: np.ndarray, tag_height: float, f_scale: float = 0.2) -> np.ndarray:
    """The yardstick: scipy's soft-L1 least squares in 2-D with the tag height known, from the
    anchors' centroid (the 40-line robust LS that beat solve_position on real DWM1001 ranges)."""
    from scipy.optimize import least_squares

    dz2 = (tag_height - a[:, 2]) ** 2

    def fun(p):
        return r - np.sqrt(((p - a[:, :2]) ** 2).sum(1) + dz2)

    def jac(p):
        d = p - a[:, :2]
        return -d / np.sqrt((d**2).sum(1) + dz2)[:, None]

    return least_squares(fun, a[:, :2].mean(0), jac=jac, loss="soft_l1", f_scale=f_scale).x


def _room(rng: np.random.Generator, tag_height: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Four anchors around a room 8-30 m a side (2-3 m up) and a tag inside: (truth, anchors, true ranges)."""
    w, h = rng.uniform(8.0, 30.0, 2)
    a = np.c_[np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]]) + rng.normal(0, 0.5, (4, 2)), rng.uniform(2.0, 3.0, 4)]
    p = rng.uniform([0.05 * w, 0.05 * h], [0.95 * w, 0.95 * h])
    d, _ = predict_ranges(p[0], p[1], a, tag_height)
    return p, a, d


def _nlos(rng: np.random.Generator, m: np.ndarray) -> np.ndarray:
    """NLOS excess +0.5..3 m on one of the four anchors in 30 % of epochs."""
    if rng.random() < 0.3:
        m[rng.integers(len(m))] += rng.uniform(0.5, 3.0)
    return m


def _compare(epochs: list[tuple[np.ndarray, np.ndarray, np.ndarray]], cfg: UwbConfig) -> dict[str, float]:
    """RMSE of ours — solve_position chained on its previous fix as the node runs it, and the raw
    trilaterate on every epoch — against the soft-L1 reference."""
    from fieldnav.sensing.uwb import solve_position, trilaterate

    ref, raw, ours, last = [], [], [], None
    for p, r, a in epochs:
        ref.append(np.hypot(*(_soft_l1_reference(r, a, cfg.tag_height) - p)))
        fix = trilaterate(r, a, cfg, last)
        raw.append(np.hypot(fix.e - p[0], fix.n - p[1]))
        sol = solve_position(r, a, cfg, last if last is not None else tuple(a[:, :2].mean(0)))
        ours.append(np.nan if sol is None else np.hypot(sol[0] - p[0], sol[1] - p[1]))
        if sol is not None:
            last = (sol[0], sol[1])
    ref, raw, ours = np.array(ref), np.array(raw), np.array(ours)
    ok = np.isfinite(ours)

    def rms(x):
        return float(np.sqrt(np.mean(x**2)))

    return {"ref": rms(ref), "raw": rms(raw), "ours": rms(ours[ok]), "ref_same": rms(ref[ok]), "avail": float(ok.mean())}


def _assert_at_least_as_good(s: dict[str, float]) -> None:
    assert s["raw"] <= 1.05 * s["ref"], s
    assert s["avail"] >= 0.98 and s["ours"] <= 1.05 * s["ref_same"], s


def test_trilateration_is_at_least_as_good_as_a_soft_l1_least_squares():
    """Synthetic epochs with DWM1001-like errors: LOS noise 5 cm, per-anchor bias N(0, 5 cm),
    the real range-dependent bias, NLOS on one anchor in 30 % of epochs, 0.5 % gross ranges
    (mostly long; some short). Measured: ours 0.54 m on the 99.4 % of epochs it fixes, against
    the reference's 0.84 m on those (0.89 m on all; trilaterate unrefused 0.62 m; before: 1.04 m)."""
    rng = np.random.default_rng(20)
    cfg = UwbConfig(tag_height=1.3)
    epochs = []
    for _ in range(500):
        p, a, d = _room(rng, cfg.tag_height)
        m = d + np.interp(d, [2.0, 10.0, 20.0, 30.0], [-0.07, 0.08, 0.21, 0.23]) + rng.normal(0, 0.05, 4) + rng.normal(0, 0.05, 4)
        m = _nlos(rng, m)
        for k in np.flatnonzero(rng.random(4) < 0.005):
            m[k] = m[k] + rng.uniform(1.0, 15.0) if rng.random() < 0.7 else m[k] * rng.uniform(0.3, 0.9)
        epochs.append((p, m, a))
    _assert_at_least_as_good(_compare(epochs, cfg))


def _real_range_errors(folder) -> dict[float, np.ndarray]:
    """Measured minus known distance per file of hanyang_static (2, 10, 20, 30 m); the six summary
    rows at the end of each file have two fields and are left out."""
    import csv

    errors = {}
    for path in sorted(folder.glob("*m.csv")):
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
        col = rows[0].index("Distance")
        known = float(path.stem.rstrip("m"))
        errors[known] = np.array([float(row[col]) for row in rows[1:] if len(row) == len(rows[0])]) - known
    return errors


@pytest.mark.parametrize("nlos", [False, True], ids=["los", "los+nlos"])
def test_trilateration_with_real_dwm1001_range_errors(realdata, nlos):
    """Each anchor's range error drawn from real DWM1001 ranges at the nearest known distance
    (bias -0.07..+0.23 m, 2-3 cm noise), alone and with NLOS added. Measured: LOS ours 0.167 m vs
    the reference's 0.170 m (before: 0.176 m); with NLOS 0.41 vs 0.57 m (before: 0.77 m)."""
    folder = realdata / "uwb_dwm1001" / "hanyang_static"
    if not folder.is_dir():
        pytest.skip("hanyang_static is not present")
    errors = _real_range_errors(folder)
    assert sorted(errors) == [2.0, 10.0, 20.0, 30.0] and all(len(v) > 80 for v in errors.values())
    known = np.array(sorted(errors))
    rng = np.random.default_rng(21)
    cfg = UwbConfig(tag_height=1.3)
    epochs = []
    for _ in range(400):
        p, a, d = _room(rng, cfg.tag_height)
        m = d + np.array([rng.choice(errors[known[np.argmin(np.abs(known - x))]]) for x in d])
        epochs.append((p, _nlos(rng, m) if nlos else m, a))
    _assert_at_least_as_good(_compare(epochs, cfg))


def test_a_bad_previous_fix_does_not_trap_the_trilateration():
    """Tags inside and outside the anchors' hull, the previous fix 30 m off: the same fix as
    without one (the undamped Gauss-Newton from such starts ended metres away)."""
    from fieldnav.sensing.uwb import solve_position, trilaterate

    rng = np.random.default_rng(22)
    cfg = UwbConfig()
    for _ in range(100):
        p = rng.uniform([-8.0, -6.0], [38.0, 26.0])
        r, _ = predict_ranges(p[0], p[1], ANCHORS, cfg.tag_height)
        r = r + rng.normal(0, 0.05, 4)
        k = rng.uniform(0.0, 2 * np.pi)
        far = (p[0] + 30.0 * np.cos(k), p[1] + 30.0 * np.sin(k))
        sol = solve_position(r, ANCHORS, cfg, far)
        free = trilaterate(r, ANCHORS, cfg)
        assert sol is not None and np.hypot(sol[0] - p[0], sol[1] - p[1]) < 0.3
        assert np.hypot(sol[0] - free.e, sol[1] - free.n) < 1e-3


def test_unconfirmed_or_poorly_conditioned_fixes_are_refused():
    """Three ranges, one of them 3 m long: only two agree with any fix, and two always do, so
    nothing confirms it. A tag 200 m from a 30 m square sees the anchors along one direction
    (HDOP far above max_hdop)."""
    from fieldnav.sensing.uwb import solve_position, trilaterate

    cfg = UwbConfig()
    p = (12.0, 7.0)
    r, _ = predict_ranges(*p, ANCHORS, cfg.tag_height)
    fix = solve_position(r + np.array([0.02, -0.03, 0.01, 0.04]), ANCHORS, cfg, p)
    assert fix is not None and np.hypot(fix[0] - 12.0, fix[1] - 7.0) < 0.1 and fix[3] > 80
    three = [0, 1, 3]
    assert solve_position(r[three] + np.array([0.0, 3.0, 0.0]), ANCHORS[three], cfg, p) is None
    assert trilaterate(r[three] + np.array([0.0, 3.0, 0.0]), ANCHORS[three], cfg, p).agree == 2
    far = (230.0, 10.0)
    r, _ = predict_ranges(*far, ANCHORS, cfg.tag_height)
    assert trilaterate(r, ANCHORS, cfg, far).hdop > cfg.max_hdop
    assert solve_position(r, ANCHORS, cfg, far) is None


def test_anchors_near_a_line_keep_the_previous_fix_side():
    """Anchors along a corridor: the mirror image across their line fits the ranges as well, and
    the previous fix decides, not whichever start came first."""
    from fieldnav.sensing.uwb import solve_position

    corridor = np.array([[0.0, 0.1, 2.5], [10.0, -0.1, 2.5], [20.0, 0.15, 2.5], [30.0, 0.0, 2.5]])
    cfg = UwbConfig()
    for side in (1.0, -1.0):
        p = (13.0, 3.0 * side)
        r, _ = predict_ranges(*p, corridor, cfg.tag_height)
        sol = solve_position(r, corridor, cfg, (13.5, 2.5 * side))
        assert sol is not None and np.hypot(sol[0] - p[0], sol[1] - p[1]) < 0.1


def test_bound_ranges_only_pull_the_state_nearer():
    """A range through the allowed building's envelope bounds the distance from above: ranges
    longer than the state predicts leave it alone, shorter ones pull it in as before."""
    cfg = UwbConfig()
    x, P = np.array([10.0, 8.0, 0, 1, 0, 0]), np.eye(6) * 4.0
    pred, _ = predict_ranges(10.0, 8.0, ANCHORS, cfg.tag_height)
    sig, gate, bound = np.full(4, 0.12), np.full(4, 10.0), np.ones(4, bool)
    long = robust_range_update(x, P, pred + 3.0, ANCHORS, sig, cfg, gate, 2, bound)
    assert np.allclose(long.x, x) and np.allclose(long.P, P)
    short = robust_range_update(x, P, pred - 1.0, ANCHORS, sig, cfg, gate, 2, bound)
    two_sided = robust_range_update(x, P, pred - 1.0, ANCHORS, sig, cfg, gate, 2)
    assert np.allclose(short.x, two_sided.x) and np.trace(short.P) < np.trace(P)


def test_range_noise_learned_at_the_sets_own_fix_is_corrected_for_the_fix_s_freedom():
    """With four anchors the fix takes up 0.4-0.7 of each range's error variance: the residuals'
    variance falls that much short of the ranges', and only the leverage-corrected variance (the
    reported floor's) recovers it. The uncorrected one stays for the weights."""
    rng = np.random.default_rng(3)
    cfg = UwbConfig(sigma=0.05, learn_tau=30.0)  # a long memory: about 300 sets at 10 Hz
    sd = 0.1
    noise = RangeNoise(len(ANCHORS), cfg)
    for i in range(3000):
        truth = np.array([8.0, 6.0]) + rng.normal(0, 0.5, 2)
        r, _ = predict_ranges(truth[0], truth[1], ANCHORS, cfg.tag_height)
        fix = trilaterate(r + rng.normal(0, sd, len(r)), ANCHORS, cfg, (8.0, 6.0))
        _, jac = predict_ranges(fix.e, fix.n, ANCHORS, cfg.tag_height)
        h = leverages(jac, fix.weights)
        assert h.sum() == pytest.approx(2.0)
        noise.learn(0.1 * i, np.arange(len(ANCHORS)), np.asarray(fix.residuals), np.full(len(r), 5.0), h)
    assert np.all(noise.var < 0.75 * sd * sd)
    assert np.all(np.abs(noise.var_floor / (sd * sd) - 1.0) < 0.2)
    idx, model = np.arange(4), np.full(4, cfg.sigma)
    assert np.all(noise.inflation(idx, model, floor=True) > noise.inflation(idx, model))


def test_leverages_follow_the_fix_s_weights_and_a_gross_residual_counts_as_its_gate():
    """A range the robust fit all but ignores (NLOS) keeps nearly its whole error in its
    residual: its leverage is near 0, not the bare geometry's; the plain hat matrix is the case
    of equal weights. However small 1 − h, a residual counts at most as its gate."""
    _, jac = predict_ranges(12.0, 7.0, ANCHORS, 1.3)
    plain = leverages(jac, np.ones(4))
    assert np.allclose(plain, np.diag(jac @ np.linalg.pinv(jac)))
    w = np.array([1.0, 1.0, 0.02, 1.0])
    h = leverages(jac, w)
    assert h.sum() == pytest.approx(2.0)
    assert h[2] < 0.05 < plain[2]
    noise = RangeNoise(4, UwbConfig())
    noise.learn(1e6, np.arange(4), np.array([9.0, 0.0, 0.0, 0.0]), np.full(4, 5.0), np.full(4, 0.99))
    assert noise.var_floor[0] == pytest.approx(25.0)


def test_a_wall_widens_only_the_long_side_of_a_range():
    """A wall makes a range long, never short. Through a wall (long-side sigma 0.84 m, 0.3 m
    expected excess), a range 1 m short pulls the state as a line-of-sight one does; one long
    by less than its excess is where it should be and moves nothing; one 2 m long pulls less."""
    cfg = UwbConfig()
    x, P = np.array([10.0, 8.0, 0, 1, 0, 0]), np.eye(6) * 4.0
    pred, _ = predict_ranges(10.0, 8.0, ANCHORS, cfg.tag_height)
    gate = np.full(4, 10.0)
    clear, wall = np.full(4, 0.12), np.array([0.84, 0.12, 0.12, 0.12])
    excess = np.array([0.3, 0.0, 0.0, 0.0])
    one = np.array([1.0, 0, 0, 0])
    short = robust_range_update(x, P, pred - one, ANCHORS, wall, cfg, gate, 2, None, clear, excess)
    los = robust_range_update(x, P, pred - one, ANCHORS, clear, cfg, gate, 2)
    assert np.allclose(short.x, los.x) and np.allclose(short.P, los.P)
    within = robust_range_update(x, P, pred + 0.2 * one, ANCHORS, wall, cfg, gate, 2, None, clear, excess)
    assert np.allclose(within.x, x)
    far = robust_range_update(x, P, pred + 2.0 * one, ANCHORS, wall, cfg, gate, 2, None, clear, excess)
    assert 0.0 < np.hypot(*(far.x - x)[:2]) < 0.5 * np.hypot(*(short.x - x)[:2])
    # From the street the same set is one-sided, the wall's sigma on its short side too.
    street = wall_range_update(x, P, pred - one, ANCHORS, wall, clear, excess, cfg, gate, 2, True)
    bound = robust_range_update(x, P, pred - one - excess, ANCHORS, wall, cfg, gate, 2, np.ones(4, bool))
    assert np.allclose(street.x, bound.x) and np.hypot(*(street.x - x)[:2]) < np.hypot(*(short.x - x)[:2])

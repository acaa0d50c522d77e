import numpy as np

from fieldnav.messages import UwbRange, UwbRanges
from fieldnav.uwb import Trilateration, UwbConfig, predict_ranges, robust_weights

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

import math

import numpy as np

from fieldnav.core.messages import (
    Decision,
    Estimate,
    Gating,
    GnssFix,
    ImuSample,
    Step,
    UwbRange,
    UwbRanges,
)
from fieldnav.engine.pipeline import Pipeline
from fieldnav.estimators import EnuFix, Eskf, GnssRaw
from fieldnav.sensing.pdr import G


def test_bad_messages_are_logged_rejections(demo_site):
    pipe = Pipeline(demo_site.frame, [Eskf(), GnssRaw()])
    lat, lon, h = demo_site.frame.to_geodetic(10.0, -20.0, 0.0)
    outs = []
    # A fix before any IMU data is fine; NaN, impossible and out-of-order messages are refused.
    for m in [
        GnssFix(1.0, float(lat), float(lon), float(h)),
        GnssFix(1.2, float("nan"), float(lon), 0.0),
        GnssFix(1.4, 123.0, float(lon), 0.0),
        GnssFix(0.5, float(lat), float(lon), 0.0),
        GnssFix(1.6, float(lat), float(lon), 0.0, fix_type=0),
        ImuSample(2.0, (0.0, float("inf"), G), (0, 0, 0)),
        UwbRanges(2.1, (UwbRange("A1", float("nan")),)),
        ImuSample(float("nan"), (0.0, 0.0, G), (0, 0, 0)),
        "garbage",
    ]:
        outs += pipe.push(m)
    outs += pipe.flush()
    rejections = [o for o in outs if isinstance(o, Gating) and o.estimator == "pipeline"]
    assert len(rejections) == 8
    assert all(o.decision is Decision.REJECTED and o.reason for o in rejections)
    assert sum(pipe.stats.rejected.values()) == 8


def test_fix_mid_step_gets_the_fraction_walked(demo_site):
    """A fix halfway through a step is applied after half the step, not before or after it."""

    class Recorder(Eskf):
        def __init__(self):
            super().__init__()
            self.log = []

        def motion(self, m):
            self.log.append(("m", m.t, m.fraction))
            return []

        def gnss(self, fix):
            self.log.append(("g", fix.t))
            return []

    rec = Recorder()
    pipe = Pipeline(demo_site.frame, [rec])
    lat, lon, h = demo_site.frame.to_geodetic(0.0, -20.0, 0.0)
    pipe._steps.extend([Step(9.5, 0.7, 0.0, 4.0, 0), Step(10.0, 0.7, 0.0, 4.0, 1)])
    pipe._queue(9.75, EnuFix(9.75, 0.0, -20.0, GnssFix(9.75, float(lat), float(lon), float(h))))
    out = []
    pipe._release(out, final=True)
    kinds = [x[0] for x in rec.log]
    assert kinds == ["m", "m", "g", "m"]
    assert math.isclose(rec.log[1][2], 0.5, rel_tol=1e-6) and math.isclose(rec.log[3][2], 0.5, rel_tol=1e-6)


def test_estimates_carry_their_own_time(demo_site):
    from fieldnav.simulator import simulate

    run = simulate("indoor", 0, demo_site)
    pipe = Pipeline(demo_site.frame, [Eskf([a.id for a in demo_site.anchors], demo_site.anchor_array())])
    outs = list(pipe.run(m for m in run.messages() if m.t < 40))
    est = [o for o in outs if isinstance(o, Estimate)]
    steps = [o for o in outs if isinstance(o, Step)]
    assert len(steps) > 40 and len(est) > 200
    assert all(np.isfinite([e.e, e.n]).all() for e in est)
    ts = np.array([e.t for e in est])
    assert np.all(np.diff(ts) >= -1e-9)  # released in event-time order


def test_push_and_pull_are_identical_and_deterministic(demo_site, demo_map):
    from fieldnav.bench.walks import online_estimators
    from fieldnav.simulator import simulate

    run = simulate("seamless", 2, demo_site)
    msgs = [m for m in run.messages() if m.t < 60]

    def pulled():
        pipe = Pipeline(demo_site.frame, online_estimators(demo_site, demo_map))
        return [o for o in pipe.run(msgs) if isinstance(o, Estimate)]

    def pushed():
        pipe = Pipeline(demo_site.frame, online_estimators(demo_site, demo_map))
        out = []
        for m in msgs:
            out += [o for o in pipe.push(m) if isinstance(o, Estimate)]
        return out + [o for o in pipe.flush() if isinstance(o, Estimate)]

    def arr(est):
        return np.array([(x.t, x.e, x.n, *x.cov, x.psi) for x in est])

    a, b, c = arr(pulled()), arr(pulled()), arr(pushed())
    assert len(a) > 100
    assert np.array_equal(a, b, equal_nan=True) and np.array_equal(a, c, equal_nan=True)


def test_settings_overrides_parse_types_and_refuse_unknown_names():
    import pytest

    from fieldnav.engine.settings import PipelineSettings, SettingsError

    s = PipelineSettings().with_overrides(["fgo.window_steps=20", "pdr.k=0.48", "fgo.bridge=false", "pf.n=500"])
    assert s.fgo.window_steps == 20 and s.pdr.k == 0.48 and s.fgo.bridge is False and s.pf.n == 500
    assert PipelineSettings().with_overrides(["fgo.window_steps=none"]).fgo.window_steps is None
    assert PipelineSettings().with_overrides(["fgo.pdr_huber=off"]).fgo.pdr_huber is None  # on by default
    with pytest.raises(SettingsError):
        PipelineSettings().with_overrides(["fgo.no_such_thing=1"])
    with pytest.raises(SettingsError, match="pdr.k wants a number, not 'fast'"):
        PipelineSettings().with_overrides(["pdr.k=fast"])
    with pytest.raises(SettingsError, match="pf.n wants an integer"):
        PipelineSettings().with_overrides(["pf.n=many"])
    # An unknown estimator is named as such (replay --estimators says it too), not as a --set.
    with pytest.raises(SettingsError, match="^unknown estimator 'xyz'"):
        PipelineSettings().with_overrides(["estimators=eskf,xyz"])
    with pytest.raises(SettingsError):
        PipelineSettings().with_overrides(["pdr.k=none"])  # not optional


def test_the_shared_block_reaches_every_back_end_and_old_sessions_keep_their_values(demo_site, demo_map):
    """``shared.*`` is one setting for the ESKF, the FGO and the PF; a session recorded when
    each back-end's block held its own copy replays with the primary back-end's values."""
    import dataclasses

    from fieldnav.engine.settings import PipelineSettings

    s = PipelineSettings().with_overrides(["shared.uwb_temper=0.5", "shared.uwb.sigma=0.2"])
    ests = s.build_estimators(demo_site, demo_map)
    assert [e.shared.uwb_temper for e in ests] == [0.5, 0.5, 0.5]
    assert [e.ucfg.sigma for e in ests] == [0.2, 0.2, 0.2]
    old = {k: v for k, v in PipelineSettings().to_dict().items() if k != "shared"}
    shared = {f.name for f in dataclasses.fields(type(s.shared))}
    for name in ("eskf", "fgo", "pf"):
        old[name] = {k: v for k, v in old[name].items() if k not in shared} | {"uwb_temper": 0.7, "uwb": None}
    old["primary"], old["fgo"]["uwb_temper"], old["eskf"]["bias_rw"] = "fgo", 0.9, 0.1  # the ESKF's old name
    back = PipelineSettings.from_dict(old)
    assert back.shared.uwb_temper == 0.9 and back.shared.heading_rw == 0.1 and back.shared.uwb.sigma == 0.12

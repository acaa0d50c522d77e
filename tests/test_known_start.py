"""A known start point: survey points in the site, `--start`, and every back-end starting there."""

import math
import subprocess
import sys

import numpy as np
import pytest

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Decision, Estimate, Gating
from fieldnav.core.site import SiteError, load_site
from fieldnav.engine.settings import PipelineSettings, SettingsError, StartPoint, start_point
from fieldnav.sensing.pdr import PdrConfig
from fieldnav.simulator import simulate


def test_site_survey_points_are_read_and_checked(demo_site, tmp_path):
    assert demo_site.points["seamless-start"] == (-45.0, -2.5)
    assert list(demo_site.points)[0] == "seamless-start"
    text = demo_site.path.read_text()
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "demo_buildings.geojson").write_bytes((demo_site.path.parent / "demo_buildings.geojson").read_bytes())
    for extra, why in (('[[points]]\nname = "x"\ne = 1.0\n', "survey point 4 needs name, e and n"),
                       ('[[points]]\nname = "indoor-start"\ne = 1.0\nn = 2.0\n', "two survey points named")):
        (folder / "site.toml").write_text(text + "\n" + extra)
        with pytest.raises(SiteError, match=why):
            load_site(folder / "site.toml")


def test_start_point_by_name_or_coordinates(demo_site):
    assert start_point(demo_site, "indoor-start", 0.3) == StartPoint(4.0, 4.0, 0.3, "indoor-start")
    assert start_point(demo_site, " 12.5, -3 ") == StartPoint(12.5, -3.0, 0.5)
    for bad in ("nowhere", "1,2,3", "1,nan", ""):
        with pytest.raises(SettingsError, match="neither a survey point"):
            start_point(demo_site, bad)
    for sd in (0.0, -1.0, math.nan):
        with pytest.raises(SettingsError, match="start-sd"):
            start_point(demo_site, "indoor-start", sd)
    with pytest.raises(SettingsError, match="more than 300 m beyond"):
        start_point(demo_site, "1e6,1e6")


def _first(settings, run):
    pipe = settings.build(run.site, MapConstraint(run.site))
    first, starts = {}, []
    for o in pipe.run(m for m in run.messages() if m.t < 40.0):
        if isinstance(o, Estimate):
            first.setdefault(o.estimator, o)
        elif isinstance(o, Gating) and o.source == "start":
            starts.append(o)
    return first, starts


def test_every_back_end_starts_at_the_known_point_at_once():
    run = simulate("seamless", 0)
    st = PipelineSettings(pdr=PdrConfig(k=0.45))
    first, starts = _first(st, run)
    assert all(e.t > 5.0 for e in first.values()) and not starts  # from the fixes: seconds in
    st.start = start_point(run.site, "seamless-start")
    first, starts = _first(st, run)
    t0 = next(run.messages()).t
    assert sorted(first) == ["eskf", "fgo", "pf"]
    for e in first.values():
        assert e.t == t0 and math.hypot(e.e + 45.0, e.n + 2.5) < 0.2, e
        assert 0.2 < math.sqrt(e.cov[0]) < 0.8  # about the sd given
    assert len(starts) == 3 and all(g.decision == Decision.ACCEPTED and "seamless-start" in g.reason for g in starts)


def test_a_timed_start_moves_a_running_back_end_and_keeps_what_it_learned():
    """Live, the operator says where the walker stands when the recording starts: back-ends
    already running (from the pre-roll's fixes) are moved there, their step scale and heading
    bias kept."""
    run = simulate("outdoor", 0)
    st = PipelineSettings(estimators=["eskf", "pf"], pdr=PdrConfig(k=0.45))
    pipe = st.build(run.site, MapConstraint(run.site))
    msgs = list(run.messages())
    cut = next(i for i, m in enumerate(msgs) if m.t >= 60.0)
    for m in msgs[:cut]:
        pipe.push(m)
    before = {e.name: e.calibration() for e in pipe.estimators}
    te, tn, _ = (np.interp(60.0, run.truth.t, run.truth.e), np.interp(60.0, run.truth.t, run.truth.n), 0)
    pipe.start = StartPoint(float(te) + 3.0, float(tn), 0.5, t=60.0)  # 3 m east of the walker
    out = pipe.push(msgs[cut])
    moved = {o.estimator: o for o in out if isinstance(o, Estimate)}
    for e in pipe.estimators:
        assert math.hypot(moved[e.name].e - te - 3.0, moved[e.name].n - tn) < 0.5
        s0, b0 = before[e.name]
        s1, b1 = e.calibration()
        assert abs(s1 - s0) < 0.03 and abs(b1 - b0) < math.radians(2.0), (e.name, before, e.calibration())
    assert pipe.start is None


def test_random_worlds_write_their_start_points_into_the_site():
    run = simulate("seamless", 0, 3)
    e, n = run.site.points["seamless-start"]
    assert math.hypot(e - run.truth.e[0], n - run.truth.n[0]) < 0.3
    assert {"seamless-start", "outdoor-start", "indoor-start"} <= set(run.site.points)


def test_record_with_a_known_start_labels_it_and_replays_it(tmp_path):
    def fieldnav(*args):
        r = subprocess.run([sys.executable, "-m", "fieldnav", *args], capture_output=True, text=True, cwd=tmp_path,
                           timeout=300)
        assert r.returncode == 0, r.stderr
        return r

    fieldnav("record", "--headless", "--simulate", "indoor", "--fast", "--duration", "40", "--estimators", "eskf",
             "--start", "indoor-start", "-o", "a.mcap")
    fieldnav("replay", "a.mcap", "-o", "b.mcap")
    from fieldnav.io.sessions import open_session

    a, b = open_session(tmp_path / "a.mcap"), open_session(tmp_path / "b.mcap")
    assert a.labels["start"] == "indoor-start (4.00, 4.00) ± 0.5 m" == b.labels["start"]
    ea, eb = a.estimates()["eskf"], b.estimates()["eskf"]
    assert ea[0].t < 0.5 and [(e.t, e.e, e.n) for e in ea] == [(e.t, e.e, e.n) for e in eb]


def test_the_known_start_table_reads_per_walk_and_median():
    from fieldnav.bench.start import format_known_start

    cell = lambda f, m, r: {"first_t": f, "max_first_minute": m, "rmse": r}  # noqa: E731
    walk = lambda w, s, k: {"world": w, "seed": s, "fixes": {n: cell(20.0, 9.0 + k, 2.0) for n in ("eskf", "fgo", "pf")},  # noqa: E731
                            "known": {n: {**cell(0.0, 3.0 + k, 1.0), "max_same_seconds": 2.0 + k}
                                      for n in ("eskf", "fgo", "pf")}}
    text = format_known_start({"point": "seamless-start", "first_s": 60.0, "walks": [walk(None, 0, 0), walk(1000, 0, 2)]})
    rows = text.splitlines()
    assert any(r.startswith("demo s0     fixes |  20.0        9.00      2.00 |") for r in rows), text
    assert any(r.startswith("world 1000  fixes |  20.0       11.00      2.00 |") for r in rows), text
    assert rows[-2].startswith("median      known |   0.0        4.00      1.00 |"), text
    assert rows[-1].startswith("median      known |              3.00           |"), text


def test_a_start_west_or_south_of_the_origin_needs_no_equals_sign():
    from fieldnav.cli.main import _join_points, build_parser

    args = build_parser().parse_args(_join_points(["record", "--headless", "--start", "-3,10", "--start-sd", "1"]))
    assert args.start == "-3,10" and args.start_sd == 1.0
    assert _join_points(["record", "--start", "indoor-start", "-o", "x.mcap"])[-2:] == ["-o", "x.mcap"]

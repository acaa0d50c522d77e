"""Step-length calibration and anchor surveying."""

import math

import numpy as np
import pytest

from fieldnav.core.messages import ImuSample
from fieldnav.sensing.calibration import (
    CalibrationError,
    Profile,
    Walk,
    amplitudes_from_imu,
    combine,
    k_from_walk,
    load_profiles,
    save_profiles,
)
from fieldnav.sensing.survey import (
    SurveyError,
    fit_similarity,
    hdop_map,
    live_check,
    solve_survey,
)
from fieldnav.simulator import simulate


def calibration_walks(n=3, first=0):
    """30 m walks of one walker on one day (the simulator's gait is not Weinberg: no true K)."""
    walks = []
    for k in range(first, first + n):
        run = simulate("line30", 0, repeat=k)
        imu = [m for m in run.messages() if isinstance(m, ImuSample)]
        dist = float(np.sum(np.hypot(np.diff(run.truth.e), np.diff(run.truth.n))))
        walks.append(Walk(dist, tuple(amplitudes_from_imu(imu))))
    return walks


def _k_ref() -> float:
    """The K that walks four more 30 m lines of the same walker best (a held-out check)."""
    walks = calibration_walks(4, first=10)
    return sum(w.distance for w in walks) / sum(np.sum(np.asarray(w.amplitudes) ** 0.25) for w in walks)


def test_three_30m_walks_recover_k_within_2_percent():
    walks = calibration_walks()
    assert all(29.0 < w.distance < 31.0 for w in walks)
    res = combine(walks)
    k_ref = _k_ref()
    err = abs(res.k / k_ref - 1)
    print(f"K {res.k:.4f} vs {k_ref:.4f} on other walks ({100 * err:.2f} %), walks {[round(k, 4) for k in res.ks]}, "
          f"spread {res.spread:.4f}")
    assert err < 0.02
    assert res.spread < 0.02


def test_an_outlier_walk_is_flagged():
    walks = calibration_walks()
    wrong = Walk(walks[0].distance * 1.15, walks[0].amplitudes)  # a tape read 15 % long
    res = combine([*walks, wrong])
    assert res.outliers == [3] and abs(res.k / _k_ref() - 1) < 0.02


@pytest.mark.parametrize("distance", [0.0, -3.0, float("nan"), 2.0])
def test_bad_distance_is_refused(distance):
    with pytest.raises(CalibrationError, match="distance"):
        k_from_walk(distance, [3.0] * 40)


def test_too_few_steps_and_units():
    with pytest.raises(CalibrationError, match="steps"):
        k_from_walk(30.0, [3.0, 3.0])
    k_ms2 = k_from_walk(30.0, [3.0] * 40, "m/s2")
    k_g = k_from_walk(30.0, [3.0] * 40, "g")
    assert k_g / k_ms2 == pytest.approx(9.80665 ** 0.25, rel=1e-3)  # the unit matters: store it


def test_profiles_persist(tmp_path):
    path = tmp_path / "profiles.toml"
    profiles = {"anna": Profile("anna", 0.471, "m/s2", 2.5, 'chest plate, "new" shoes', [0.47, 0.472]),
                "ben": Profile("ben", 0.5)}
    save_profiles(profiles, "anna", path)
    back, active = load_profiles(path)
    assert active == "anna" and back == profiles
    with pytest.raises(CalibrationError):
        Profile("x", k=0.0)
    path.write_text("[[broken")
    with pytest.raises(CalibrationError, match="profiles file"):
        load_profiles(path)


# -- survey --------------------------------------------------------------------------------------
SURVEY_POINTS = np.array([[1.5, 1.5, 1.2], [28.5, 1.5, 1.2], [28.5, 18.5, 1.2], [1.5, 18.5, 1.2],  # by the corners
                          [15, 10, 1.2], [8, 5, 1.2], [22, 15, 1.2], [15, 16, 1.2]], float)  # and inside


def survey_data(demo_site, seed=0, samples=100, noise=0.05):
    """8 marked points, 10 s standing at each (100 ranges per anchor, σ 5 cm each)."""
    rng = np.random.default_rng(seed)
    pts = SURVEY_POINTS
    anchors = {a.id: np.array([a.e, a.n, a.u]) for a in demo_site.anchors}
    bias = {aid: rng.normal(0.0, 0.05) for aid in anchors}  # per-anchor bias N(0, 5 cm), DESIGN.md §5
    ranges = {aid: np.array([np.mean(np.linalg.norm(a - p) + bias[aid] + rng.normal(0, noise, samples))
                             for p in pts]) for aid, a in anchors.items()}
    return pts, anchors, bias, ranges


def test_survey_recovers_anchors_within_5_cm(demo_site):
    pts, anchors, bias, ranges = survey_data(demo_site)
    heights = {aid: a[2] for aid, a in anchors.items()}
    prior = {aid: (a[0] + 0.3, a[1] - 0.2) for aid, a in anchors.items()}  # tape-measured, roughly
    res = solve_survey(pts, ranges, heights, prior, noise=0.05 / math.sqrt(100), flag_moved=1.0)
    worst = max(math.dist((r.e, r.n), anchors[r.id][:2]) for r in res)
    print(f"worst anchor error {100 * worst:.1f} cm; biases {[round(r.bias, 3) for r in res]}")
    assert worst < 0.05
    assert all(abs(r.bias - bias[r.id]) < 0.05 for r in res)
    assert all(r.sigma < 0.05 and not r.flag for r in res)
    assert all(math.dist((r.e, r.n), anchors[r.id][:2]) < 3 * r.sigma + 0.01 for r in res)  # honest σ


def test_a_mis_entered_anchor_is_flagged(demo_site):
    pts, anchors, _, ranges = survey_data(demo_site, seed=1)
    heights = {aid: a[2] for aid, a in anchors.items()}
    prior = {aid: tuple(a[:2]) for aid, a in anchors.items()}
    prior["0A03"] = (anchors["0A03"][0] - 2.0, anchors["0A03"][1])  # typed 27.5 for 29.5
    res = {r.id: r for r in solve_survey(pts, ranges, heights, prior, noise=0.005)}
    assert "mis-entered" in res["0A03"].flag
    assert not any(r.flag for aid, r in res.items() if aid != "0A03")
    moved = dict(ranges)
    moved["0A05"] = ranges["0A05"] + np.array([0.0, 0.9, 0.0, -0.8, 0.0, 1.1, 0.0, -0.7])  # a faulty anchor
    res = {r.id: r for r in solve_survey(pts, moved, heights, prior, noise=0.005)}
    assert "fit badly" in res["0A05"].flag


def test_survey_refuses_bad_points(demo_site):
    pts, anchors, _, ranges = survey_data(demo_site)
    heights = {aid: a[2] for aid, a in anchors.items()}
    with pytest.raises(SurveyError, match="at least 3"):
        solve_survey(pts[:2], {k: v[:2] for k, v in ranges.items()}, heights)
    line = np.array([[x, 5.0, 1.2] for x in range(2, 26, 3)], float)  # 8 points in a row
    with pytest.raises(SurveyError, match="one line"):
        solve_survey(line, ranges, heights)


def test_tape_distances_join_the_solution(demo_site):
    pts, anchors, _, ranges = survey_data(demo_site, seed=2)
    heights = {aid: a[2] for aid, a in anchors.items()}
    tapes = [("0A01", "0A02", 29.0), ("0A02", "0A03", 19.0)]
    res = {r.id: r for r in solve_survey(pts, ranges, heights, tapes=tapes, noise=0.005)}
    assert math.dist((res["0A01"].e, res["0A01"].n), (res["0A02"].e, res["0A02"].n)) == pytest.approx(29.0, abs=0.05)


def test_similarity_transform():
    enu = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]])
    ang = math.radians(30)
    rot = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    local = (enu - [3.0, -2.0]) @ rot  # the inverse mapping
    sim = fit_similarity(local, enu)
    assert np.allclose(sim.apply(local), enu, atol=1e-9) and sim.residuals.max() < 1e-9
    assert sim.scale == pytest.approx(1.0)
    with pytest.raises(SurveyError):
        fit_similarity(local[:1], enu[:1])
    with pytest.raises(SurveyError, match="coincide"):
        fit_similarity([[1, 1], [1, 1]], [[0, 0], [1, 1]])


def test_geometry_map_and_live_check(demo_site):
    ee, nn, hd = hdop_map(demo_site, step=2.0)
    inside = np.isfinite(hd) | np.isinf(hd)
    assert inside.sum() > 50
    good = hd[np.isfinite(hd)]
    assert len(good) > 0.5 * inside.sum() and np.median(good) < 2.0
    a = demo_site.anchors[0]
    rows = live_check((a.e + 3.0, a.n + 4.0, a.u), {a.id: 5.1}, demo_site)
    assert rows[0][0] == a.id and rows[0][2] == pytest.approx(5.0) and rows[0][3] == pytest.approx(0.1)


def test_calibrate_and_survey_commands_on_recorded_sessions(tmp_path, monkeypatch, demo_site):
    """`fieldnav calibrate` on recorded walks and `fieldnav survey` on a recorded survey."""
    import heapq
    import shutil
    import subprocess
    import sys

    from fieldnav.core.site import DEMO_SITE, load_site
    from fieldnav.engine.runner import run_into
    from fieldnav.engine.settings import PipelineSettings
    from fieldnav.io.recorder import Labels, Recorder
    from fieldnav.simulator import truth_messages

    monkeypatch.setenv("FIELDNAV_CONFIG_DIR", str(tmp_path / "cfg"))
    files = []
    for seed in range(3):
        run = simulate("line30", 0, repeat=seed)
        st = PipelineSettings(estimators=["eskf"])
        f = tmp_path / f"walk{seed}.mcap"
        rec = Recorder(f, run.site, st, Labels(f"walk{seed}"), epoch_offset=1.8e9, start_t=0.0)
        run_into(heapq.merge(run.messages(), truth_messages(run), key=lambda m: m.t), st.build(run.site), rec)
        files.append(str(f))
    env = {**__import__("os").environ, "FIELDNAV_CONFIG_DIR": str(tmp_path / "cfg")}
    res = subprocess.run([sys.executable, "-m", "fieldnav", "calibrate", *files, "--distance", "30", "--profile", "zoe"],
                         capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    profiles, active = load_profiles(tmp_path / "cfg" / "profiles.toml")
    assert active == "zoe" and abs(profiles["zoe"].k / _k_ref() - 1) < 0.02
    # The same 30 m walk given as 60 m: an implausible K is warned about and, without a terminal
    # to ask on, not kept (it used to be saved and made active without a word).
    before = (tmp_path / "cfg" / "profiles.toml").read_text()
    res = subprocess.run([sys.executable, "-m", "fieldnav", "calibrate", files[0], "--distance", "60", "--profile", "max"],
                         capture_output=True, text=True, env=env, stdin=subprocess.DEVNULL)
    assert res.returncode == 1 and "warning" in res.stderr and "outside" in res.stderr and "--yes" in res.stderr
    assert (tmp_path / "cfg" / "profiles.toml").read_text() == before
    res = subprocess.run([sys.executable, "-m", "fieldnav", "calibrate", files[0], "--distance", "60", "--profile", "max",
                          "--yes"], capture_output=True, text=True, env=env, stdin=subprocess.DEVNULL)
    assert res.returncode == 0 and load_profiles(tmp_path / "cfg" / "profiles.toml")[1] == "max"
    # a survey: the tag 10 s on each marked point, a marker `survey NAME` on arrival
    from tests.test_field_flows import SURVEY, survey_stream

    for fn in ("demo_site.toml", "demo_buildings.geojson"):
        shutil.copy(DEMO_SITE.parent / fn, tmp_path / fn)
    site = load_site(tmp_path / "demo_site.toml")
    msgs, true = survey_stream(site, {"0A02": (0.0, 0.7)})
    f = tmp_path / "survey.mcap"
    rec = Recorder(f, site, PipelineSettings(estimators=["eskf"]), Labels("survey"), epoch_offset=1.8e9, start_t=0.0)
    for i, (name, _, _) in enumerate(SURVEY):
        rec.marker(20.0 * i + 1.9, f"survey {name}")
    for m in msgs:
        rec.write(m)
    rec.close()
    pts = tmp_path / "points.csv"
    pts.write_text("name,e,n\n" + "\n".join(f"{n},{e},{no}" for n, e, no in SURVEY))
    res = subprocess.run([sys.executable, "-m", "fieldnav", "survey", str(f), "--points", str(pts), "--dwell", "11",
                          "--save", str(tmp_path / "demo_site.toml")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "mis-entered" in res.stdout and "0A02" in res.stdout
    saved = {a.id: a for a in load_site(tmp_path / "demo_site.toml").anchors}
    assert abs(saved["0A02"].n - true["0A02"][1]) < 0.05
    bad = subprocess.run([sys.executable, "-m", "fieldnav", "calibrate", files[0], "--distance", "0"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "distance" in bad.stderr and "Traceback" not in bad.stderr


def test_anchor_import_tied_by_similarity(tmp_path):
    """Anchors taped in a local grid, tied to the site by three points with known lat/lon."""
    import shutil
    import subprocess
    import sys

    from fieldnav.core.site import DEMO_SITE, load_site

    for fn in ("demo_site.toml", "demo_buildings.geojson"):
        shutil.copy(DEMO_SITE.parent / fn, tmp_path / fn)
    site = load_site(tmp_path / "demo_site.toml")
    ang = math.radians(-25.0)

    def local(e, n):
        x, y = e - 10.0, n + 4.0
        return x * math.cos(ang) + y * math.sin(ang), -x * math.sin(ang) + y * math.cos(ang)

    (tmp_path / "a.csv").write_text("id,e,n,u\n" + "\n".join(f"N{i},{local(e, n)[0]},{local(e, n)[1]},2.5"
                                                             for i, (e, n) in enumerate([(2, 2), (28, 18)])))
    ties = []
    for e, n in [(0, 0), (30, 0), (30, 20)]:
        lat, lon, _ = site.frame.to_geodetic(e, n)
        ties.append(f"T,{local(e, n)[0]},{local(e, n)[1]},{float(lat)!r},{float(lon)!r}")
    (tmp_path / "t.csv").write_text("name,x,y,lat,lon\n" + "\n".join(ties))
    res = subprocess.run([sys.executable, "-m", "fieldnav", "anchors", str(tmp_path / "a.csv"), "--site",
                          str(tmp_path / "demo_site.toml"), "--tie", str(tmp_path / "t.csv")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert "rotation -25.000°" in res.stdout and "residuals" in res.stdout
    got = {a.id: a for a in load_site(tmp_path / "demo_site.toml").anchors}
    assert abs(got["N0"].e - 2) < 1e-3 and abs(got["N1"].n - 18) < 1e-3 and len(got) == 8
    one_tie = tmp_path / "t1.csv"
    one_tie.write_text("name,x,y,lat,lon\n" + ties[0])
    res = subprocess.run([sys.executable, "-m", "fieldnav", "anchors", str(tmp_path / "a.csv"), "--site",
                          str(tmp_path / "demo_site.toml"), "--tie", str(one_tie)], capture_output=True, text=True)
    assert res.returncode == 2 and "at least two points" in res.stderr


def test_anchor_import_edits_the_site_in_place_and_says_what_changed(tmp_path):
    """`fieldnav anchors` used to rewrite the site TOML: every comment gone, no backup, an omitted
    `u` reset to 2.50, "wrote 0 anchors" for a header-only CSV, and no word of what changed."""
    import shutil
    import subprocess
    import sys

    from fieldnav.core.site import DEMO_SITE, load_site

    for fn in ("demo_site.toml", "demo_buildings.geojson"):
        shutil.copy(DEMO_SITE.parent / fn, tmp_path / fn)
    toml = tmp_path / "demo_site.toml"
    original = toml.read_text()

    def anchors(csv_text):
        (tmp_path / "a.csv").write_text(csv_text)
        return subprocess.run([sys.executable, "-m", "fieldnav", "anchors", str(tmp_path / "a.csv"), "--site",
                               str(toml)], capture_output=True, text=True)

    res = anchors("id,e,n\n0A02,29.7,0.4\nB7,12.0,3.0\n")
    assert res.returncode == 0, res.stderr
    assert "0A02" in res.stdout and "29.500 →   29.700" in res.stdout and "(new)" in res.stdout
    assert "1 anchors added, 1 changed" in res.stdout
    text = toml.read_text()
    assert "# UWB anchors: id = the DWM1001 16-bit address" in text  # comments kept
    assert (tmp_path / "demo_site.toml.bak").read_text() == original
    got = {a.id: a for a in load_site(toml).anchors}
    assert (got["0A02"].e, got["0A02"].n, got["0A02"].u) == (29.7, 0.4, 2.6)  # u kept as surveyed
    assert got["B7"].u == 2.5 and got["0A01"].e == 0.5  # a new one at the default height; others untouched
    edited = toml.read_text()
    for empty in ("id,e,n\n", "id,e,n\n# nothing yet\n"):
        res = anchors(empty)
        assert res.returncode == 2 and "no anchors" in res.stderr and "Traceback" not in res.stderr
        assert toml.read_text() == edited
    res = anchors("id,e,n\n0A02,29.7,0.4\n")
    assert res.returncode == 0 and "nothing written" in res.stdout and toml.read_text() == edited


def test_calibration_walk_doubts():
    """K outside walkers' range, a cadence that is not walking, a walk that was not straight."""
    from fieldnav.sensing.calibration import Walk

    amps = (3.0,) * 40
    good = Walk(30.0, amps, cadence=1.8, heading_spread_deg=6.0)
    assert 0.3 < good.k < 0.65 and good.doubts() == []
    assert any("outside" in d for d in Walk(60.0, amps, cadence=1.8, heading_spread_deg=6.0).doubts())
    assert any("not walking" in d for d in Walk(30.0, amps, cadence=3.4, heading_spread_deg=6.0).doubts())
    assert any("not straight" in d for d in Walk(30.0, amps, cadence=1.8, heading_spread_deg=70.0).doubts())
    assert Walk(30.0, amps, "g", 1.8, 6.0).doubts() == []  # the same walk with K in g units

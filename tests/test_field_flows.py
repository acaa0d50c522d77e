"""The guided calibration and survey flows in the app, on canned data (no wall clock)."""

import asyncio
import shutil
from pathlib import Path

import numpy as np
import pytest

from fieldnav.core.messages import ImuSample, UwbRange, UwbRanges
from fieldnav.core.site import DEMO_SITE, load_site
from fieldnav.engine.engine import CannedSource, Engine
from fieldnav.engine.server import LocalClient
from fieldnav.sensing.calibration import amplitudes_from_imu, k_from_walk, load_profiles
from fieldnav.simulator import simulate
from screens.app import FieldnavApp


@pytest.fixture()
def config(tmp_path, monkeypatch):
    monkeypatch.setenv("FIELDNAV_CONFIG_DIR", str(tmp_path / "config"))
    monkeypatch.chdir(tmp_path)
    return tmp_path / "config"


class Rig:
    def __init__(self, site, msgs, tmp_path):
        self.t = 0.0
        self.engine = Engine(site, sources=[CannedSource("sim", msgs, lambda: self.t)], clock=lambda: self.t,
                             mode="canned", sessions_dir=tmp_path / "sessions")
        self.app = FieldnavApp(LocalClient(self.engine), sessions_dir=tmp_path / "sessions")

    async def tick(self, pilot, seconds=0.0):
        """Every command answered, then ``seconds`` of canned input pumped, the screen refreshed."""
        await self.app.answered()
        await pilot.pause()
        for _ in range(int(seconds * 10)):
            self.t += 0.1
            self.app.client.pump()  # under the client's lock: the app's commands run in a thread
        self.app.screen.refresh_state()
        await pilot.pause()

    def text(self):
        return "\n".join(str(w.render()) for w in self.app.screen.query("Static"))


def calibration_walk():
    run = simulate("line30", 0)
    return run, [m for m in run.messages() if isinstance(m, ImuSample)]


def library_k(imu) -> float:
    """K the calibration library gets from the same samples over the taped 30 m."""
    return k_from_walk(30.0, amplitudes_from_imu(imu))


def test_calibration_walk_flow_saves_a_profile_that_persists(config, tmp_path):
    run, imu = calibration_walk()
    walk_start, walk_end = float(run.walk.t_start[0]), float(run.walk.t_end[-1])
    rig = Rig(run.site, imu, tmp_path)

    async def go():
        async with rig.app.run_test(size=(100, 30)) as pilot:
            await pilot.press("k")
            await rig.tick(pilot)
            assert rig.app.screen.name == "calibrate" and "K in use" in rig.text()
            await rig.tick(pilot, walk_start - 0.5)
            await pilot.press("ctrl+b")
            await rig.tick(pilot, walk_end - walk_start + 2.0)
            assert "walking" in rig.text()
            dist = rig.app.screen.query_one("#distance")
            dist.value = "0"
            await pilot.press("ctrl+e")  # a zero distance: refused, the walk goes on
            await rig.tick(pilot)
            assert rig.engine.calibration.amplitudes is not None and not rig.engine.calibration.walks
            dist.value = "30"
            await pilot.press("ctrl+e")
            await rig.tick(pilot)
            assert len(rig.engine.calibration.walks) == 1
            k = rig.engine.calibration.walks[0].k
            assert abs(k / library_k(imu) - 1) < 0.01 and "walk 1" in rig.text()
            rig.app.screen.query_one("#profile").value = "anna"
            await pilot.press("ctrl+s")
            await rig.tick(pilot)
            assert rig.engine.settings.pdr.k == pytest.approx(k) and "profile anna" in rig.text()

    asyncio.run(go())
    profiles, active = load_profiles()  # after "restart": read back from disk
    assert active == "anna" and profiles["anna"].walks == [pytest.approx(k := profiles["anna"].k)]
    again = Engine(run.site, sources=[], mode="canned")
    assert again.command({"cmd": "use_profile", "name": "anna"})["ok"] and again.settings.pdr.k == pytest.approx(k)


SURVEY = [("P1", 1.5, 1.5), ("P2", 28.5, 1.5), ("P3", 28.5, 18.5), ("P4", 1.5, 18.5), ("P5", 15.0, 10.0),
          ("P6", 8.0, 5.0), ("P7", 22.0, 15.0), ("P8", 15.0, 16.0)]


def survey_stream(site, true_shift=None):
    """The tag standing 10 s on each point in turn, 10 Hz ranges (σ 5 cm) to every anchor."""
    rng = np.random.default_rng(3)
    true = {a.id: np.array([a.e, a.n, a.u]) for a in site.anchors}
    for aid, d in (true_shift or {}).items():
        true[aid][:2] += d
    msgs = []
    for i, (_, e, n) in enumerate(SURVEY):
        for k in range(100):
            t = 20.0 * i + 2.0 + k * 0.1
            msgs.append(UwbRanges(t, tuple(UwbRange(aid, float(np.linalg.norm(p - [e, n, 1.2]) + rng.normal(0, 0.05)),
                                                    100, tuple(p)) for aid, p in true.items())))
    return msgs, true


def test_survey_flow_solves_flags_and_saves_into_the_site(config, tmp_path):
    for f in ("demo_site.toml", "demo_buildings.geojson"):
        shutil.copy(Path(DEMO_SITE).parent / f, tmp_path / f)
    site = load_site(tmp_path / "demo_site.toml")
    msgs, true = survey_stream(site, {"0A03": (-0.0, 0.0), "0A06": (0.8, 0.0)})  # 0A06 is 0.8 m off in the file
    rig = Rig(site, msgs, tmp_path)

    async def go():
        async with rig.app.run_test(size=(110, 36)) as pilot:
            await pilot.press("v")
            await rig.tick(pilot)
            scr = rig.app.screen
            assert scr.name == "survey"
            scr.query_one("#points").text = "P1,1.5,1.5\nP2,1.5,1.5\n"  # a mistake first: coinciding points
            for i, (name, _, _) in enumerate(SURVEY):
                scr.query_one("#point").value = name
                await rig.tick(pilot, 20.0 * i + 1.9 - rig.t)
                await pilot.press("ctrl+b")
                await rig.tick(pilot, 10.5)
                await pilot.press("ctrl+e")
            await rig.tick(pilot)
            assert "P8:" in rig.text()
            await pilot.press("ctrl+o")  # only two (coinciding) points typed: refused, nothing changes
            await rig.tick(pilot)
            assert not rig.engine.survey.results
            scr.query_one("#points").text = "\n".join(f"{n},{e},{no}" for n, e, no in SURVEY)
            scr.query_one("#tapes").value = "0A01,0A02,29.0"
            await pilot.press("ctrl+o")
            await rig.tick(pilot)
            res = {r.id: r for r in rig.engine.survey.results}
            assert len(res) == 6 and "mis-entered" in res["0A06"].flag
            assert all(np.hypot(r.e - true[r.id][0], r.n - true[r.id][1]) < 0.05 for r in res.values())
            await pilot.press("ctrl+g")
            await pilot.pause()
            assert "HDOP" in rig.text()
            await pilot.press("ctrl+s")
            await rig.tick(pilot)

    asyncio.run(go())
    saved = load_site(tmp_path / "demo_site.toml")  # after "restart"
    got = {a.id: a for a in saved.anchors}
    assert abs(got["0A06"].e - true["0A06"][0]) < 0.05 and abs(got["0A06"].n - true["0A06"][1]) < 0.05


def test_survey_refuses_too_few_points_and_changes_nothing(config, tmp_path):
    site = load_site(DEMO_SITE)
    msgs, _ = survey_stream(site)
    eng = Engine(site, sources=[CannedSource("sim", msgs, lambda: 100.0)], clock=lambda: 100.0, mode="canned")
    eng.command({"cmd": "survey_start", "point": "P1"})
    eng.pump()
    eng.command({"cmd": "survey_stop"})
    reply = eng.command({"cmd": "survey_solve", "points": {"P1": [1.5, 1.5, 1.2]}})
    assert not reply["ok"] and "at least 3" in reply["message"] and not eng.survey.results
    assert not eng.command({"cmd": "survey_save"})["ok"]
    assert not eng.command({"cmd": "survey_start", "point": ""})["ok"]
    assert not eng.command({"cmd": "calib_stop", "distance": 30})["ok"]
    assert not eng.command({"cmd": "calib_save", "profile": ""})["ok"]


def test_anchor_import_in_the_app_shows_the_tie_residuals(config, tmp_path):
    for f in ("demo_site.toml", "demo_buildings.geojson"):
        shutil.copy(Path(DEMO_SITE).parent / f, tmp_path / f)
    site = load_site(tmp_path / "demo_site.toml")
    (tmp_path / "a.csv").write_text("id,e,n,u\nN1,5.0,5.0,2.5\n")  # local grid = site shifted by (1, 1)
    ties = []
    for e, n in [(0, 0), (30, 0), (30, 20)]:
        lat, lon, _ = site.frame.to_geodetic(e, n)
        ties.append(f"T,{e - 1},{n - 1},{float(lat)!r},{float(lon)!r}")
    (tmp_path / "t.csv").write_text("name,x,y,lat,lon\n" + "\n".join(ties))
    rig = Rig(site, [], tmp_path)

    async def go():
        async with rig.app.run_test(size=(110, 36)) as pilot:
            await pilot.press("v")
            await rig.tick(pilot)
            scr = rig.app.screen
            scr.query_one("#anchor_file").value = str(tmp_path / "nothing.csv")
            await pilot.press("ctrl+t")  # a missing file: a message, the site unchanged
            await pilot.pause()
            assert len(rig.engine.site.anchors) == 6
            scr.query_one("#anchor_file").value = str(tmp_path / "a.csv")
            scr.query_one("#tie_file").value = str(tmp_path / "t.csv")
            await pilot.press("ctrl+t")
            await pilot.pause()
            assert "residuals" in rig.text()
            n1 = next(a for a in rig.engine.site.anchors if a.id == "N1")
            assert abs(n1.e - 6.0) < 1e-3 and abs(n1.n - 6.0) < 1e-3

    asyncio.run(go())
    assert any(a.id == "N1" for a in load_site(tmp_path / "demo_site.toml").anchors)  # persisted


def test_calibration_distance_from_fixes(config, tmp_path):
    """The line's length measured by UWB fixes at both ends; GNSS refuses a line under 50 m."""
    run, imu = calibration_walk()
    start, end = (-25.0, -2.5), (5.0, -2.5)  # the line's ends; the walker stands at each a few seconds
    t_now = [0.0]
    eng = Engine(run.site, sources=[CannedSource("sim", imu, lambda: t_now[0])], clock=lambda: t_now[0],
                 mode="canned")
    while t_now[0] < run.walk.t_start[0] - 0.5:  # fixes at the start (as the trilateration node gives)
        t_now[0] += 0.1
        eng.pump()
        eng.tracks["uwb"].add(t_now[0], start[0], start[1], 0.0)
        eng.tracks["gnss"].add(t_now[0], start[0], start[1], 0.0)
    assert eng.command({"cmd": "calib_start"})["ok"]
    while t_now[0] < run.walk.t_end[-1] + 4.0:
        t_now[0] += 0.1
        eng.pump()
        if t_now[0] > run.walk.t_end[-1]:
            eng.tracks["uwb"].add(t_now[0], end[0], end[1], 0.0)
            eng.tracks["gnss"].add(t_now[0], end[0], end[1], 0.0)
    reply = eng.command({"cmd": "calib_stop", "distance": "gnss"})
    assert not reply["ok"] and "50 m" in reply["message"] and eng.calibration.amplitudes is not None
    reply = eng.command({"cmd": "calib_stop", "distance": "uwb"})
    assert reply["ok"], reply
    assert eng.calibration.walks[0].distance == pytest.approx(30.0) and abs(reply["k"] / library_k(imu) - 1) < 0.01

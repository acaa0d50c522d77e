import json
import math
import subprocess
import sys

import numpy as np
import pytest

from fieldnav.bench.evaluation import Reference, ecdf, horizontal_errors, metrics

KEYS = {"mean", "median", "rmse", "std", "max", "p95", "update_us_median", "update_us_p99"}
ABL = {"rmse_map", "rmse_nomap", "p95_map", "p95_nomap", "inside_forbidden", "through_walls"}


def test_metrics_and_interpolation():
    import numpy as np

    ref = Reference(np.array([0.0, 10.0]), np.array([0.0, 10.0]), np.array([0.0, 0.0]))
    traj = np.array([[5.0, 5.0, 3.0], [2.0, 2.0, 4.0], [20.0, 0.0, 0.0]])  # last is outside the reference
    err = horizontal_errors(traj, ref)
    assert np.allclose(err, [3.0, 4.0])
    m = metrics(err)
    assert m["rmse"] == np.sqrt(12.5) and m["max"] == 4.0 and m["median"] == 3.5
    x, p = ecdf(err)
    assert list(x) == [3.0, 4.0] and list(p) == [0.5, 1.0]
    assert np.isnan(metrics(np.array([]))["rmse"])


def test_cli_bench_writes_json(tmp_path):
    out = tmp_path / "b.json"
    r = subprocess.run([sys.executable, "-m", "fieldnav", "bench", "--seeds", "1", "--scenarios", "indoor",
                        "--realtime-seconds", "0", "-q", "--json", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "indoor" in r.stdout and "paper eskf" in r.stdout
    doc = json.loads(out.read_text())
    assert doc["seeds"] == 1 and set(doc) == {"seeds", "first_seed", "scenarios", "ablation", "gnss_only",
                                              "settled", "realtime_factor", "realtime_factor_one_process",
                                              "realtime_seconds", "wall_s"}
    table = doc["scenarios"]["indoor"]
    settled = doc["settled"]["indoor"]
    assert set(settled) == {"eskf", "fgo", "pf", "batch"} and "from 40 s after the first estimate" in r.stdout
    for name, row in settled.items():  # a subset of the walk: no larger a max
        assert set(row) == {"rmse", "max"} and 0 < row["max"] <= table[name]["max"]
    assert {"eskf", "fgo", "pf", "batch", "gnss_raw", "uwb_ls", "pdr_only"} <= set(table)
    for name, row in table.items():
        assert set(row) - {"worst_window"} == KEYS | ({"nees"} if name in ("eskf", "fgo", "pf") else set()), name
        assert row["rmse"] > 0
    for name in ("eskf", "fgo", "pf", "batch"):
        assert set(doc["ablation"]["indoor"][name]) == ABL
    best = min(("eskf", "fgo", "pf"), key=lambda n: table[n]["rmse"])  # the online-vs-batch ratio
    assert f"best online ({best}) / batch RMSE: {table[best]['rmse'] / table['batch']['rmse']:.2f}×" in r.stdout
    # --first-seed: the table says which seeds, and seed 7 is another walk (the ESKF alone, in
    # this process: a second whole bench would cost half a minute for one number).
    from fieldnav.bench.walks import format_table, run_walk
    from fieldnav.cli.main import build_parser
    from fieldnav.core.site import DEMO_SITE, load_site
    from fieldnav.engine.settings import PipelineSettings

    assert build_parser().parse_args(["bench", "--first-seed", "7"]).first_seed == 7
    assert "1 seed (7)" in format_table({**doc, "first_seed": 7})
    eskf_only = PipelineSettings(estimators=["eskf"])
    demo = load_site(DEMO_SITE)
    seed0, seed7 = (run_walk("indoor", k, demo, make=eskf_only.build_estimators, ablation=False, baselines=False,
                             offline=False) for k in (0, 7))
    assert math.sqrt(np.mean(seed0.errors["eskf"] ** 2)) == pytest.approx(table["eskf"]["rmse"], abs=1e-3)
    assert math.sqrt(np.mean(seed7.errors["eskf"] ** 2)) != table["eskf"]["rmse"]
    bad = subprocess.run([sys.executable, "-m", "fieldnav", "bench", "--scenarios", "mars"], capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown scenario" in bad.stderr and "Traceback" not in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "fieldnav", "bench", "--site", str(tmp_path / "none.toml")],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "cannot read site file" in bad.stderr and "Traceback" not in bad.stderr


def test_gnss_only_walks_withhold_every_uwb_message(demo_site, demo_map):
    """The paper's outdoor column is GNSS+PDR: the bench's GNSS-only run hears no UWB at all."""
    from fieldnav.bench.walks import format_table, run_walk, summarise
    from fieldnav.estimators.baselines import GnssRaw, UwbLs

    ids, anchors = [a.id for a in demo_site.anchors], demo_site.anchor_array()

    def make(site, mc):
        return [UwbLs(ids, anchors), GnssRaw()]

    heard = run_walk("seamless", 0, demo_site, make=make, ablation=False, baselines=False, offline=False)
    deaf = run_walk("seamless", 0, demo_site, make=make, ablation=False, baselines=False, offline=False,
                    gnss_only=True)
    assert len(heard.errors["uwb_ls"]) > 100 and len(deaf.errors["uwb_ls"]) == 0
    # Raw fixes jump about (multipath, indoors): some of their moves go through walls, and the
    # bench counts them with the same test the PF uses.
    raw = heard.trajectories["gnss_raw"][:, 1:3]
    assert heard.through_walls["gnss_raw"] == int(demo_map.crossing_mask(raw[:-1], raw[1:]).sum()) > 0
    assert len(deaf.errors["gnss_raw"]) == len(heard.errors["gnss_raw"])
    deaf.scenario = "seamless~gnss_only"
    res = summarise([heard, deaf], 1, {"realtime_factor": float("nan"), "realtime_factor_one_process": float("nan")})
    assert set(res["gnss_only"]) == {"seamless"} and "gnss_raw" in res["gnss_only"]["seamless"]
    assert "GNSS+PDR only" in format_table(res)


def test_cli_bench_on_random_worlds(tmp_path):
    """--worlds walks random worlds; the table compares each back-end with the raw fixes."""
    out = tmp_path / "w.json"
    r = subprocess.run([sys.executable, "-m", "fieldnav", "bench", "--worlds", "1", "--first-world", "3", "--seeds",
                        "0", "--scenarios", "outdoor", "-q", "--json", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "random worlds 3–3" in r.stdout and "GNSS+PDR only" in r.stdout
    doc = json.loads(out.read_text())["worlds"]
    assert doc["first_world"] == 3 and set(doc["gnss_only"]) == {"outdoor"}
    table = doc["scenarios"]["outdoor"]
    assert {"eskf", "fgo", "pf", "batch", "gnss_raw"} <= set(table)
    for name in ("eskf", "fgo", "pf"):
        assert table[name]["nees"] > 0 and table[name]["worst_window"] > 0
    assert [w["world"] for w in doc["per_world"]] == [3, 3]
    assert all(w["nees"]["eskf"] > 0 for w in doc["per_world"])  # which world is overconfident
    cal = doc["selfcal"]
    assert "self-calibration" in r.stdout and [w["world"] for w in cal["per_world"]] == [3]
    for name in ("eskf", "fgo", "pf"):
        w = cal["per_world"][0][name]
        assert 0.8 < w["scale_true"] < 1.0  # K was set 10 % too long
        assert cal["summary"][name]["walks"] == 1
    bad = subprocess.run([sys.executable, "-m", "fieldnav", "bench", "--worlds", "-1"], capture_output=True, text=True)
    assert bad.returncode == 2 and "must not be negative" in bad.stderr


def test_true_calibration_recovers_a_known_scale_and_bias():
    """The truth the self-calibration is scored against: a walk whose PDR steps are 8 % short
    and whose PDR heading is 6° clockwise of the true direction."""
    from fieldnav.bench.selfcal import true_calibration
    from fieldnav.simulator import Truth

    t = np.arange(0.0, 60.0, 0.5)
    head = np.radians(40.0) + 0.3 * np.sin(t / 10.0)  # true direction of travel (from north)
    step = 0.7
    e = np.concatenate([[0.0], np.cumsum(step * np.sin(head[1:]))])
    n = np.concatenate([[0.0], np.cumsum(step * np.cos(head[1:]))])
    truth = Truth(t, e, n, head, np.zeros(len(t), bool))
    steps = np.column_stack([t[1:], np.full(len(t) - 1, step / 1.08), head[1:] + np.radians(6.0)])
    scale, bias = true_calibration(steps, truth, 10.0, 50.0)
    assert scale == pytest.approx(1.08, rel=2e-3)
    assert math.degrees(bias) == pytest.approx(6.0, abs=0.05)


def test_cli_latency_bench_reports_each_command(tmp_path):
    out = tmp_path / "cli.json"
    r = subprocess.run([sys.executable, "-m", "fieldnav", "bench", "--cli", "--json", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert set(doc) == {"--help", "sessions", "engine --status"}
    assert all(0 < v["median_s"] <= v["max_s"] for v in doc.values())
    assert "fieldnav engine --status" in r.stdout


def test_the_command_line_does_not_import_the_estimators_to_parse():
    """`fieldnav --help` took 2.5 s: main() imported the engine, scipy.signal and the estimators
    before argparse ran."""
    code = ("import sys; from fieldnav.cli import main as cli\n"
            "try:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('fieldnav.engine.engine', 'fieldnav.engine.settings', 'fieldnav.estimators', "
            "'scipy.signal', 'gtsam') if m in sys.modules]\n"
            "print(heavy)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"

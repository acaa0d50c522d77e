"""Independent jobs on Dask: the same results as in one process, failures by name, and sweeps."""

import math
import subprocess
import sys

import pytest

from fieldnav.bench.tasks import Task, failures, run_tasks
from fieldnav.bench.walks import bench_worlds


def test_tasks_on_a_local_cluster_match_serial_and_a_failure_keeps_the_rest():
    tasks = [Task(f"sqrt {x}", math.sqrt, (x,)) for x in (4.0, -1.0, 9.0, 16.0)]
    serial = run_tasks(tasks, serial=True, show=False)
    local = run_tasks(tasks, show=False, workers=2)
    assert [(o.name, o.value, o.error) for o in serial] == [(o.name, o.value, o.error) for o in local]
    assert [o.value for o in local] == [2.0, None, 3.0, 4.0]
    assert failures(local) == ["sqrt -1.0: ValueError: math domain error"]


def _untimed(obj):
    """The bench's numbers without its clock readings (update times, wall time)."""
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items() if not k.startswith("update_us") and k != "wall_s"}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


def _same(a, b) -> bool:
    """Equal, numbers to 1e-9 relative (NaN equal to NaN): gtsam's smoother gives the same walk
    last-bit differences depending on what the process ran before it."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float):
        return (math.isnan(a) and math.isnan(b)) or math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-12)
    return a == b


def test_bench_worlds_on_a_local_cluster_gives_the_serial_numbers():
    kw = dict(worlds=2, first_world=5, scenarios=("indoor",), progress=False)
    serial, local = bench_worlds(serial=True, **kw), bench_worlds(**kw)
    assert local["failed"] == [] and len(local["per_world"]) == 2
    assert _same(_untimed(serial), _untimed(local))


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sweep")
    for seed in (1, 2):
        r = subprocess.run([sys.executable, "-m", "fieldnav", "record", "--headless", "--simulate", "indoor", "--seed",
                            str(seed), "--fast", "--duration", "40", "--estimators", "eskf", "-o", f"s{seed}.mcap"],
                           capture_output=True, text=True, cwd=folder, timeout=300)
        assert r.returncode == 0, r.stderr
    return folder, [str(folder / "s1.mcap"), str(folder / "s2.mcap")]


def test_sweep_over_sessions_one_table_per_value_and_the_recorded_value_reproduces_eval(sessions):
    from fieldnav.bench.review import evaluate
    from fieldnav.bench.sweep import sweep
    from fieldnav.io.sessions import open_session

    _, paths = sessions
    res = sweep(paths, ["shared.uwb_temper=0.3,1.0"], serial=True, progress=False)
    assert [s["set"] for s in res["settings"]] == [["shared.uwb_temper=0.3"], ["shared.uwb_temper=1.0"]]
    recorded = res["settings"][0]  # 0.3 is the default the sessions were recorded with
    for run, path in zip(recorded["per_session"], paths):
        ev = evaluate(open_session(path))
        assert run["estimators"]["eskf"]["rmse"] == pytest.approx(ev["estimators"]["eskf"]["rmse"], abs=1e-12)
    other = res["settings"][1]["pooled"]["eskf"]["rmse"]
    assert other != recorded["pooled"]["eskf"]["rmse"] and math.isfinite(other)


def test_sweep_command_refuses_a_bad_setting_and_reports_a_broken_session_by_name(sessions):
    folder, paths = sessions
    run = lambda *a: subprocess.run([sys.executable, "-m", "fieldnav", "sweep", *a], capture_output=True,  # noqa: E731
                                    text=True, cwd=folder, timeout=300)
    r = run(*paths, "--set", "eskf.nope=1,2")
    assert r.returncode == 2 and "no setting 'eskf.nope'" in r.stderr and "Traceback" not in r.stderr
    r = run(*paths, "--set", "pdr.k=0.4,oops")
    assert r.returncode == 2 and "pdr.k wants a number, not 'oops'" in r.stderr
    r = run(*paths, "--set", "pdr.k=0.4", "--set", "pdr.k=0.5")
    assert r.returncode == 2 and "pdr.k given twice" in r.stderr
    r = run(*paths, "--set", "estimators=eskf,pf")
    assert r.returncode == 2 and "cannot be swept" in r.stderr
    size = (folder / "s2.mcap").stat().st_size
    r = run(paths[0], "--set", "pdr.k=0.4", "--json", "s2.mcap")  # a session given by mistake
    assert r.returncode == 2 and "not a .json file" in r.stderr and (folder / "s2.mcap").stat().st_size == size
    r = run(paths[0], "--set", "shared.uwb_temper=0.5", "--reference", "nowhere.csv", "--serial")
    assert r.returncode == 1 and "failed: s1.mcap shared.uwb_temper=0.5:" in r.stdout and "Traceback" not in r.stderr

"""Back-ends in worker processes: the same estimates as in one process, and a worker that dies
is restarted while the walk goes on."""

import math
import os
import signal
import time

from fieldnav.core.messages import Decision, Estimate, Gating, Step
from fieldnav.engine.parallel import ParallelPipeline, plan
from fieldnav.engine.settings import PipelineSettings
from fieldnav.simulator import simulate


def _estimates(outs, name):
    return [(o.t, o.e, o.n, o.cov, o.psi if math.isfinite(o.psi) else None, o.status)
            for o in outs if isinstance(o, Estimate) and o.estimator == name]


def test_plan_gives_the_costliest_a_core_each_and_keeps_one():
    assert plan(["eskf", "fgo", "pf"], cores=1) == [["eskf", "fgo", "pf"]]
    assert plan(["eskf", "fgo", "pf"], cores=2) == [["eskf", "pf"], ["fgo"]]
    assert plan(["eskf", "fgo", "pf"], cores=4) == [["eskf"], ["fgo"], ["pf"]]
    assert plan(["pf"], cores=8) == [["pf"]]


def test_workers_compute_exactly_what_one_process_does(demo_site):
    run = simulate("seamless", 2, demo_site, distance=60.0)
    msgs = [m for m in run.messages() if m.t <= 45.0]
    settings = PipelineSettings()
    serial = list(settings.build(demo_site).run(msgs))
    pipe = ParallelPipeline(settings, demo_site, [["eskf"], ["fgo"], ["pf"]])
    try:
        parallel = list(pipe.run(msgs))
    finally:
        pipe.close()
    for name in ("eskf", "fgo", "pf"):
        assert len(_estimates(serial, name)) > 50
        assert _estimates(parallel, name) == _estimates(serial, name), name
    # Steps and the pipeline's own refusals are reported once, from this process.
    assert sum(isinstance(o, Step) for o in parallel) == sum(isinstance(o, Step) for o in serial)


def test_a_worker_that_dies_is_restarted_and_its_back_end_starts_again(demo_site, monkeypatch):
    monkeypatch.setattr("fieldnav.engine.parallel.MAX_RESTARTS", 1)
    run = simulate("outdoor", 1, demo_site, distance=260.0)
    msgs = [m for m in run.messages() if m.t <= 170.0]
    pipe = ParallelPipeline(PipelineSettings(estimators=["eskf", "fgo"]), demo_site, [["eskf"], ["fgo"]])
    outs = []
    try:
        assert pipe.wait_ready()
        for m in msgs:
            outs += pipe.push(m)
            # Kill the FGO's worker (as a C++ abort would) once it has estimated, at 40 s and again at 110 s.
            due = (pipe.restarts == 0 and m.t > 40.0) or (pipe.restarts == 1 and m.t > 110.0)
            if due and pipe.workers and not pipe.workers[0].dead and any(
                    isinstance(o, Estimate) and o.estimator == "fgo" and o.t > 40.0 * (1 + pipe.restarts) for o in outs):
                os.kill(pipe.workers[0].proc.pid, signal.SIGKILL)
                time.sleep(0.5)
        outs += pipe.flush()
    finally:
        pipe.close()
    lost = [o for o in outs if isinstance(o, Gating) and o.source == "worker"]
    assert pipe.restarts == 2 and [g.estimator for g in lost] == ["fgo", "fgo"]
    assert all(g.decision is Decision.REJECTED for g in lost)
    assert "restarted" in lost[0].reason and "stays stopped" in lost[1].reason and not pipe.workers
    fgo = [t for t, *_ in _estimates(outs, "fgo")]
    assert any(lost[0].t < t < lost[1].t for t in fgo)  # the fresh FGO started again
    assert not any(t > lost[1].t + 1.0 for t in fgo)  # and after the cap, stayed stopped
    eskf = [t for t, *_ in _estimates(outs, "eskf")]
    assert eskf[-1] > 165.0 and len(eskf) > 300  # the back-end in this process never noticed


def test_engine_records_with_workers_and_the_replay_reproduces_it(tmp_path, monkeypatch):
    from fieldnav.engine.engine import CannedSource, Engine
    from fieldnav.engine.runner import replay, simulated_inputs
    from fieldnav.engine.server import LocalClient
    from fieldnav.io.sessions import open_session

    monkeypatch.setattr("fieldnav.engine.parallel.os.cpu_count", lambda: 2)  # the FGO apart, on any machine
    run, msgs = simulated_inputs("indoor", 0, 60.0)
    clock = type("Clock", (), {"t": 0.0, "__call__": lambda self: self.t})()
    eng = Engine(run.site, sources=[CannedSource("sim", list(msgs), clock)], clock=clock, mode="canned",
                 sessions_dir=tmp_path / "sessions", parallel=True)
    c = LocalClient(eng)

    def advance(seconds):
        for _ in range(int(seconds * 10)):
            clock.t += 0.1
            eng.pump()
            time.sleep(0.002)  # the workers' outputs come back a pump later

    advance(5)
    before = [w.proc.pid for w in eng.pipe.workers]
    r = c.request({"cmd": "start_recording", "labels": {"name": "lab", "scenario": "indoor"}})
    assert r["ok"]
    assert [w.proc.pid for w in eng.pipe.workers] == before  # fresh back-ends, the same processes
    advance(40)
    snap, _ = c.snapshot()
    assert set(snap["estimators"]["state"]) == {"eskf", "fgo", "pf"}
    assert c.request({"cmd": "stop_recording"})["ok"]
    workers = [w.proc for w in eng.pipe.workers]
    assert [w.names for w in eng.pipe.workers] == [["fgo"]]
    eng.close()
    assert not any(p.is_alive() for p in workers)
    out = tmp_path / "replay.mcap"
    replay(open_session(r["path"]), out)  # in one process
    a, b = open_session(r["path"]).estimates(), open_session(out).estimates()
    assert set(a) == {"eskf", "fgo", "pf"}
    for name in a:
        assert len(a[name]) > 50
        assert [(x.t, x.e, x.n) for x in a[name]] == [(x.t, x.e, x.n) for x in b[name]], name

"""``fieldnav bench``: every scenario × walk × estimator on the simulator, the paper's table.

Each walk runs once through one pipeline holding every estimator (so all see identical
inputs), plus the back-ends without the map for the ablation. Errors are pooled per scenario
and estimator; update costs are per estimator call (microseconds). ``--worlds N`` walks N random
worlds (:mod:`fieldnav.simulator.world`) the estimators were never tuned on; the demo world is
reported apart. Every pipeline is set up as a field team would: K from a taped 30 m calibration
walk by the same walker in the same world, the site file the world's lossy map.
"""

from __future__ import annotations

import gc
import json
import math
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fieldnav.bench.evaluation import (
    METRICS,
    Reference,
    estimates_array,
    horizontal_errors,
    metrics,
    nees_values,
    timed_errors,
)
from fieldnav.bench.selfcal import AFTER, format_selfcal, run_selfcal, summarise_selfcal
from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Estimate, UwbPosition, UwbRanges
from fieldnav.core.progress import progress as progress_bar
from fieldnav.core.site import DEMO_SITE, Site, load_site
from fieldnav.engine.parallel import plan
from fieldnav.engine.pipeline import Pipeline
from fieldnav.engine.runner import calibrated_k
from fieldnav.engine.settings import PipelineSettings
from fieldnav.estimators import (
    BatchSmoother,
    Eskf,
    EskfConfig,
    Estimator,
    Fgo,
    FgoConfig,
    GnssRaw,
    ParticleFilter,
    PdrOnly,
    PfConfig,
    UwbLs,
)
from fieldnav.sensing.pdr import PdrConfig
from fieldnav.sensing.uwb import WallCrossings
from fieldnav.simulator import SCENARIOS, SimRun, simulate

# The paper's results (Zhang et al., ANT 2026), metres: mean, median, RMSE, STD, max.
PAPER = {
    "indoor": {"eskf": (0.441, 0.415, 0.499, 0.235, 1.309), "pf": (0.491, 0.447, 0.552, 0.253, 1.374),
               "fgo": (0.836, 0.715, 0.992, 0.535, 3.303)},
    "outdoor": {"eskf": (1.726, 1.491, 2.186, 1.341, 8.181), "pf": (2.284, 1.681, 2.816, 1.648, 7.357),
                "fgo": (1.995, 1.946, 2.389, 1.315, 7.619)},
    "seamless": {"eskf": (1.085, 0.997, 1.248, 0.617, 2.631), "pf": (1.292, 1.017, 1.653, 1.031, 5.108),
                 "fgo": (2.070, 1.962, 2.302, 1.008, 5.351)},
}
BASELINES = ("gnss_raw", "uwb_ls", "pdr_only")
ONLINE = ("eskf", "fgo", "pf")  # back-ends with a covariance, scored for consistency (NEES)
NOMAP = "~nomap"
# The outdoor walk passes the Lab, whose anchors are heard through its walls; the paper's outdoor
# column is GNSS+PDR, so the bench also runs it with every UWB message withheld.
GNSS_ONLY = ("outdoor",)
GNSS_ONLY_SUFFIX = "~gnss_only"
# s after a back-end's first estimate: what follows is "settled". A start is fitted to up to 20 s
# of fixes; in a street canyon every one of them shares the same multipath, so a walk's largest
# errors are often its first estimates. The bench reports both (JSON key "settled").
SETTLE = 40.0
WINDOW = 60.0  # s: the outdoor windows each back-end's RMSE is compared with the raw fixes' in
WINDOW_STEP = 10.0


def online_estimators(site: Site, mc: MapConstraint) -> list[Estimator]:
    """The fused back-ends with their default settings, each with the map constraint."""
    return PipelineSettings().build_estimators(site, mc)


def offline_estimators(site: Site, mc: MapConstraint) -> list[Estimator]:
    """The batch reference: the best these measurements allow."""
    ids, anchors = [a.id for a in site.anchors], site.anchor_array()
    return [BatchSmoother(ids, anchors, mc, FgoConfig(), name="batch", walls=site.wall_segments())]


def ablation_estimators(site: Site, mc: MapConstraint) -> list[Estimator]:
    """The same back-ends without the building map (no constraint, no façade or indoor awareness)."""
    ids, anchors = [a.id for a in site.anchors], site.anchor_array()
    walls = WallCrossings(site.wall_segments())
    return [Eskf(ids, anchors, mc, EskfConfig(use_map=False), name="eskf" + NOMAP, walls=walls),
            Fgo(ids, anchors, mc, FgoConfig(use_map=False), name="fgo" + NOMAP, walls=walls),
            ParticleFilter(ids, anchors, mc, PfConfig(use_map=False), name="pf" + NOMAP, walls=walls),
            BatchSmoother(ids, anchors, mc, FgoConfig(use_map=False), name="batch" + NOMAP, walls=walls)]


def baseline_estimators(site: Site, run: SimRun) -> list[Estimator]:
    ids, anchors = [a.id for a in site.anchors], site.anchor_array()
    return [GnssRaw(), UwbLs(ids, anchors), PdrOnly((float(run.truth.e[0]), float(run.truth.n[0])))]


@dataclass
class WalkResult:
    scenario: str
    seed: int
    errors: dict[str, np.ndarray]
    nees: dict[str, np.ndarray]
    inside_forbidden: dict[str, int]
    update_ns: dict[str, list[int]]
    trajectories: dict[str, np.ndarray] = field(default_factory=dict)
    through_walls: dict[str, int] = field(default_factory=dict)  # estimate-to-estimate moves through a wall
    settled: dict[str, np.ndarray] = field(default_factory=dict)  # errors from SETTLE s after the first estimate
    windows: dict[str, np.ndarray] = field(default_factory=dict)  # per 60-s window: RMSE / the raw fixes' RMSE
    world: int | None = None


def run_walk(scenario: str, seed: int, world=None,
             make: Callable[[Site, MapConstraint], list[Estimator]] = online_estimators,
             ablation: bool = True, baselines: bool = True, offline: bool = True, gnss_only: bool = False,
             k: float | None = None) -> WalkResult:
    """Simulate one walk and run every estimator over it in one pipeline; ``gnss_only`` withholds
    every UWB message (GNSS+PDR, as the paper's outdoor column); ``k`` overrides the calibrated K."""
    run = simulate(scenario, seed, world)
    site = run.site
    mc = MapConstraint(site)
    ests = make(site, mc) + (offline_estimators(site, mc) if offline else [])
    if ablation:
        ests += ablation_estimators(site, mc)
    if baselines or "gnss_raw" not in {e.name for e in ests}:
        ests += baseline_estimators(site, run) if baselines else [GnssRaw()]
    pipe = Pipeline(site.frame, ests, PdrConfig(k=k if k is not None else calibrated_k(seed, world)), timing=True)
    per: dict[str, list[Estimate]] = {e.name: [] for e in ests}
    msgs = run.messages()
    if gnss_only:
        msgs = (m for m in msgs if not isinstance(m, (UwbRanges, UwbPosition)))
    for out in pipe.run(msgs):
        if isinstance(out, Estimate):
            per[out.estimator].append(out)
    ref = Reference(run.truth.t, run.truth.e, run.truth.n)
    errors, nees, inside, trajs, walls, settled = {}, {}, {}, {}, {}, {}
    for name, lst in per.items():
        traj = estimates_array(lst)
        trajs[name] = traj
        errors[name] = horizontal_errors(traj, ref)
        settled[name] = horizontal_errors(traj[traj[:, 0] >= traj[0, 0] + SETTLE], ref) if len(traj) else np.zeros(0)
        nees[name] = nees_values(lst, ref)
        inside[name] = int(mc.forbidden_mask(traj[:, 1], traj[:, 2]).sum()) if len(traj) else 0
        walls[name] = int(mc.crossing_mask(traj[:-1, 1:3], traj[1:, 1:3]).sum()) if len(traj) > 1 else 0
    raw_t, raw_err = timed_errors(trajs["gnss_raw"], ref)
    windows = {name: window_ratios(*timed_errors(trajs[name], ref), raw_t, raw_err)
               for name in per if name in ONLINE or name == "batch"}
    return WalkResult(scenario, seed, errors, nees, inside, pipe.update_ns, trajs, walls, settled, windows,
                      world if isinstance(world, int) else None)


def window_ratios(t: np.ndarray, err: np.ndarray, raw_t: np.ndarray, raw_err: np.ndarray) -> np.ndarray:
    """Per 60-s window (10-s steps): the back-end's RMSE over the raw fixes' RMSE in that window,
    for windows where both have at least 10 values (a window indoors without fixes has none)."""
    if not len(t) or not len(raw_t):
        return np.zeros(0)
    out = []
    t0, t1 = max(t[0], raw_t[0]), min(t[-1], raw_t[-1])
    for a in np.arange(t0, t1 - WINDOW + 1e-9, WINDOW_STEP):
        m = (t >= a) & (t < a + WINDOW)
        r = (raw_t >= a) & (raw_t < a + WINDOW)
        if m.sum() >= 10 and r.sum() >= 10:
            out.append(math.sqrt(np.mean(err[m] ** 2)) / max(math.sqrt(np.mean(raw_err[r] ** 2)), 1e-9))
    return np.array(out)


def realtime_factor(site: Site, mc: MapConstraint, seconds: float = 3600.0, seed: int = 1000,
                    parallel: bool = True) -> float:
    """Simulated seconds per wall-clock second for a long seamless walk through every online
    back-end at once: as the engine runs them (``parallel``: the costliest each in a worker
    process while cores allow, :mod:`fieldnav.engine.parallel`), or all in this one process. Timed
    once the workers are up (their interpreters start once per engine, not per walk)."""
    run = simulate("seamless", 0, site, distance=seconds * 1.3)
    msgs = [m for m in run.messages() if m.t <= seconds + 10.0]
    pipe = PipelineSettings(pdr=PdrConfig(k=calibrated_k(0, site))).build(run.site, MapConstraint(run.site),
                                                                       parallel=parallel)
    # The hour of messages held in memory is the benchmark's, not the engine's (a live engine
    # holds a few seconds); keep the garbage collector from rescanning it.
    gc.collect()
    gc.freeze()
    try:
        pipe.wait_ready()
        t0 = time.perf_counter()
        for m in msgs:
            pipe.push(m)
        pipe.flush()
        wall = time.perf_counter() - t0
    finally:
        gc.unfreeze()
        pipe.close()
    return min(run.duration, msgs[-1].t) / wall


def soak(hours: float = 4.0, seed: int = 2000, progress: bool = True) -> dict:
    """A long walk through the FGO alone: does its per-update cost and memory stay flat?

    Returns the median smoother-update cost (µs) of the first and last hour and the process's
    resident memory (MiB) after each hour.
    """
    site = load_site(DEMO_SITE)
    mc = MapConstraint(site)
    run = simulate("seamless", seed, site, distance=hours * 3600.0 * 1.35)
    ids, anchors = [a.id for a in site.anchors], site.anchor_array()
    fgo = Fgo(ids, anchors, mc, FgoConfig(), walls=site.wall_segments())
    pipe = Pipeline(site.frame, [fgo], PdrConfig(k=calibrated_k(seed, site)))
    end = hours * 3600.0
    rss, hour = [], 1
    with _progress(progress, int(math.ceil(hours))) as advance:
        for m in run.messages():
            if m.t > end:
                break
            pipe.push(m)
            if m.t >= hour * 3600.0:
                rss.append(_rss_mib())
                advance(f"soak hour {hour}")
                hour += 1
    if len(rss) < hour:
        rss.append(_rss_mib())
    t = np.array([c[0] for c in fgo.node_cost])
    ns = np.array([c[1] for c in fgo.node_cost], float)
    first, last = ns[t < 3600.0], ns[t >= end - 3600.0]
    return {"hours": hours, "nodes": len(ns), "first_hour_us_median": float(np.median(first) / 1e3),
            "last_hour_us_median": float(np.median(last) / 1e3), "first_hour_us_p99": float(np.percentile(first, 99) / 1e3),
            "last_hour_us_p99": float(np.percentile(last, 99) / 1e3), "rss_mib_per_hour": rss,
            "rebuilds": fgo.stats["rebuilds"], "refreshes": fgo.stats["refreshes"]}


def _rss_mib() -> float:
    """Resident memory of this process now (MiB), from /proc where there is one."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def bench(seeds: int = 3, scenarios: tuple[str, ...] = SCENARIOS, site_path: Path = DEMO_SITE,
          progress: bool = True, rt_seconds: float = 3600.0, first_seed: int = 0) -> dict:
    """Run the benchmark on seeds first_seed … first_seed + seeds − 1; returns the JSON-ready
    result. Another range of seeds is a held-out check: walks nobody tuned anything on."""
    site = load_site(site_path)
    mc = MapConstraint(site)
    results: list[WalkResult] = []
    ks = range(first_seed, first_seed + seeds)
    jobs = [(s, k, False) for s in scenarios for k in ks]
    jobs += [(s, k, True) for s in GNSS_ONLY if s in scenarios for k in ks]
    with _progress(progress, len(jobs) + 1) as advance:
        for sc, seed, gnss_only in jobs:
            if gnss_only:
                results.append(run_walk(sc, seed, site, ablation=False, baselines=False, offline=False, gnss_only=True))
                results[-1].scenario = sc + GNSS_ONLY_SUFFIX
            else:
                results.append(run_walk(sc, seed, site))
            advance(f"{sc} seed {seed}" + (" (GNSS only)" if gnss_only else ""))
        rtf = {"realtime_factor": realtime_factor(site, mc, rt_seconds) if rt_seconds > 0 else float("nan"),
               "realtime_factor_one_process": realtime_factor(site, mc, rt_seconds, parallel=False)
               if rt_seconds > 0 else float("nan"), "realtime_seconds": rt_seconds}
        advance("realtime factor")
    return summarise(results, seeds, rtf, first_seed)


def summarise(results: list[WalkResult], seeds: int, rtf: dict, first_seed: int = 0) -> dict:
    """The JSON-ready result; ``rtf``: the realtime factors, as the engine runs the back-ends
    and in one process (:func:`realtime_factor`)."""
    out: dict = {"seeds": seeds, "first_seed": first_seed, "scenarios": {}, "ablation": {}, "gnss_only": {},
                 "settled": {}, **rtf}
    for sc in dict.fromkeys(r.scenario for r in results):
        rs = [r for r in results if r.scenario == sc]
        if sc.endswith(GNSS_ONLY_SUFFIX):
            table = _table(rs, list(rs[0].errors))
            for name, row in table.items():
                row["through_walls"] = int(sum(r.through_walls.get(name, 0) for r in rs))
            out["gnss_only"][sc.removesuffix(GNSS_ONLY_SUFFIX)] = table
            continue
        names = [n for n in rs[0].errors if not n.endswith(NOMAP)]
        out["scenarios"][sc] = _table(rs, names)
        out["settled"][sc] = {}
        for name in names:
            if name in ONLINE or name == "batch":
                m = metrics(np.concatenate([r.settled[name] for r in rs]))
                out["settled"][sc][name] = {"rmse": m["rmse"], "max": m["max"]}
        abl = {}
        for name in names:
            if name + NOMAP not in rs[0].errors:
                continue
            with_map = metrics(np.concatenate([r.errors[name] for r in rs]))
            no_map = metrics(np.concatenate([r.errors[name + NOMAP] for r in rs]))
            abl[name] = {"rmse_map": with_map["rmse"], "rmse_nomap": no_map["rmse"], "p95_map": with_map["p95"],
                         "p95_nomap": no_map["p95"], "inside_forbidden": int(sum(r.inside_forbidden[name] for r in rs)),
                         "through_walls": int(sum(r.through_walls.get(name, 0) for r in rs))}
        out["ablation"][sc] = abl
    return out


def _table(rs: list[WalkResult], names: list[str]) -> dict:
    """Metrics pooled over the seeds' walks, per estimator, with update cost and NEES."""
    table = {}
    for name in names:
        m = metrics(np.concatenate([r.errors[name] for r in rs]))
        ns = np.concatenate([np.asarray(r.update_ns.get(name, []), float) for r in rs])
        m["update_us_median"] = float(np.median(ns) / 1e3) if len(ns) else float("nan")
        m["update_us_p99"] = float(np.percentile(ns, 99) / 1e3) if len(ns) else float("nan")
        if name in ONLINE:
            m["nees"] = float(np.mean(np.concatenate([r.nees[name] for r in rs])))
        wins = np.concatenate([r.windows.get(name, np.zeros(0)) for r in rs])
        if len(wins):
            m["worst_window"] = float(wins.max())
        table[name] = m
    return table


def world_walk(scenario: str, seed: int, world: int, gnss_only: bool) -> WalkResult:
    """One walk of the worlds' bench (a task: :mod:`fieldnav.bench.tasks`)."""
    r = run_walk(scenario, seed, world, ablation=False, baselines=not gnss_only, offline=not gnss_only,
                 gnss_only=gnss_only)
    if gnss_only:
        r.scenario = scenario + GNSS_ONLY_SUFFIX
    return r


def world_selfcal(world: int, seed: int) -> dict:
    return {"world": world, **run_selfcal(world, seed)}


def bench_worlds(worlds: int = 5, first_world: int = 0, scenarios: tuple[str, ...] = SCENARIOS,
                 progress: bool = True, seed: int = 0, scheduler: str | None = None, serial: bool = False) -> dict:
    """Random worlds first_world … first_world + worlds − 1, one walker (``seed``) each, every
    scenario plus the outdoor walk GNSS+PDR only. Worlds from 1000 on are held out. The walks
    are tasks on Dask (a LocalCluster over the cores, ``scheduler``, or ``serial``): the same
    numbers however they run; a walk that fails is listed under ``failed``."""
    from fieldnav.bench.tasks import Task, failures, run_tasks

    ws = range(first_world, first_world + worlds)
    tasks = [Task(f"world {w} {sc}", world_walk, (sc, seed, w, False)) for w in ws for sc in scenarios]
    tasks += [Task(f"world {w} {sc} GNSS only", world_walk, (sc, seed, w, True))
              for w in ws for sc in GNSS_ONLY if sc in scenarios]
    tasks += [Task(f"world {w} self-calibration", world_selfcal, (w, seed)) for w in ws if "outdoor" in scenarios]
    done = run_tasks(tasks, scheduler, serial, progress, "bench")
    results: list[WalkResult] = [o.value for o in done if o.error is None and isinstance(o.value, WalkResult)]
    selfcal: list[dict] = [o.value for o in done if o.error is None and isinstance(o.value, dict)]
    out: dict = {"worlds": worlds, "first_world": first_world, "seed": seed, "scenarios": {}, "gnss_only": {},
                 "per_world": [], "failed": failures(done)}
    for sc in dict.fromkeys(r.scenario for r in results):
        rs = [r for r in results if r.scenario == sc]
        table = _table(rs, list(rs[0].errors))
        if sc.endswith(GNSS_ONLY_SUFFIX):
            out["gnss_only"][sc.removesuffix(GNSS_ONLY_SUFFIX)] = table
        else:
            out["scenarios"][sc] = table
    for r in results:
        out["per_world"].append({"world": r.world, "scenario": r.scenario, "rmse": {
            n: float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan") for n, e in r.errors.items()},
            "worst_window": {n: float(v.max()) for n, v in r.windows.items() if len(v)},
            "nees": {n: float(np.mean(v)) for n, v in r.nees.items() if len(v)}})
    if selfcal:
        out["selfcal"] = {"k_error": 0.10, "after_s": AFTER, "summary": summarise_selfcal(selfcal), "per_world": selfcal}
    return out


def format_worlds(res: dict) -> str:
    """The worlds' tables, with each back-end's RMSE against the raw fixes'."""
    first, n = res["first_world"], res["worlds"]
    head = (f"{'estimator':<14}" + "".join(f"{m:>8}" for m in METRICS) + f"{'µs med':>9}{'NEES':>8}"
            f"{'/raw':>7}{'win':>7}")
    lines = [f"random worlds {first}–{first + n - 1} (walker {res['seed']}), horizontal error (m); "
             "/raw: RMSE over the raw fixes' RMSE; win: the worst 60-s window's RMSE over the raw fixes' there"]
    for title, group in (("", res["scenarios"]), (" GNSS+PDR only", res["gnss_only"])):
        for sc, table in group.items():
            raw = table.get("gnss_raw", {}).get("rmse")
            lines += ["", f"{sc}{title}", head, "-" * len(head)]
            for name, m in table.items():
                nees = m.get("nees")
                lines.append(f"{name:<14}" + "".join(f"{m[k]:8.3f}" for k in METRICS) + f"{m['update_us_median']:9.1f}"
                             + (f"{nees:8.2f}" if nees is not None and nees < 1e4 else f"{nees:8.0f}" if nees else f"{'':8}")
                             + (f"{m['rmse'] / raw:7.2f}" if raw else f"{'':7}")
                             + (f"{m['worst_window']:7.2f}" if "worst_window" in m else ""))
    if "selfcal" in res:
        lines += ["", format_selfcal(res["selfcal"]["summary"], res["selfcal"]["k_error"])]
    return "\n".join(lines)


@contextmanager
def _progress(enabled: bool, total: int):
    """A bar on stderr (:mod:`fieldnav.core.progress`) advanced by one per finished walk."""
    with progress_bar("bench", total, quiet=not enabled) as update:
        done = 0

        def advance(desc: str) -> None:
            nonlocal done
            done += 1
            update(done, desc)

        yield advance


def format_table(res: dict) -> str:
    """The paper-style table, the paper's own rows beside ours, and the ablation."""
    lines = []
    head = f"{'estimator':<14}" + "".join(f"{m:>8}" for m in METRICS) + f"{'µs med':>9}{'µs p99':>9}{'NEES':>7}"
    for sc, table in res["scenarios"].items():
        lines += ["", f"{sc} — {_seed_range(res)}, horizontal error (m)", head, "-" * len(head)]
        lines += [_row(name, m) for name, m in table.items()]
        for name, row in PAPER.get(sc, {}).items():
            mean, med, rmse, std, mx = row
            lines.append(f"{'paper ' + name:<14}{mean:8.3f}{med:8.3f}{rmse:8.3f}{std:8.3f}{mx:8.3f}{'':>8}")
        gap = _batch_gap(table)
        if gap:
            lines.append(gap)
        settled = res.get("settled", {}).get(sc, {})
        if settled:
            lines.append(f"from {SETTLE:.0f} s after the first estimate, rmse / max: "
                         + ", ".join(f"{n} {m['rmse']:.3f} / {m['max']:.2f}" for n, m in settled.items()))
    for sc, table in res.get("gnss_only", {}).items():
        lines += ["", f"{sc}, GNSS+PDR only (every UWB message withheld, as the paper's {sc} column) — "
                  f"{_seed_range(res)}", head, "-" * len(head)]
        lines += [_row(name, m) for name, m in table.items()]
        lines.append("moves through a wall: " + ", ".join(f"{n} {m['through_walls']}" for n, m in table.items()))
    lines += ["", "map-constraint ablation", f"{'scenario':<10}{'estimator':<10}{'rmse map':>10}{'rmse no':>10}"
              f"{'p95 map':>10}{'p95 no':>10}{'inside':>8}{'walls':>7}"]
    for sc, abl in res["ablation"].items():
        for name, a in abl.items():
            lines.append(f"{sc:<10}{name:<10}{a['rmse_map']:10.3f}{a['rmse_nomap']:10.3f}{a['p95_map']:10.3f}"
                         f"{a['p95_nomap']:10.3f}{a['inside_forbidden']:8d}{a.get('through_walls', 0):7d}")
    lines += ["inside: estimates inside a forbidden building; walls: moves from one estimate to the next",
              "through a wall (a building outline off its doorways, an interior wall)",
              "", "NEES: mean of eᵀP⁻¹e over the estimates (2 = an honest 2-D covariance; larger is overconfident)",
              f"realtime factor ({res.get('realtime_seconds', 3600.0) / 60:.0f}-min seamless walk, every online back-end at once): "
              f"{res['realtime_factor']:.0f}× "
              f"as the engine runs them ({_workers()}), {res['realtime_factor_one_process']:.0f}× in one process"]
    return "\n".join(lines)


def _workers() -> str:
    """How the engine spreads the back-ends on this machine (fieldnav.engine.parallel.plan)."""
    groups = plan(list(ONLINE))
    apart = [g[0] for g in groups[1:]]
    if not apart:
        return "in one process: a single core"
    return f"{' and '.join(apart)} {'each ' if len(apart) > 1 else ''}in a worker process of {'their' if len(apart) > 1 else 'its'} own"


def _batch_gap(table: dict) -> str:
    """The best online back-end's RMSE against the batch's, which sees the whole walk."""
    online = {n: table[n]["rmse"] for n in ONLINE if n in table}
    batch = table.get("batch", {}).get("rmse")
    if not online or not batch:
        return ""
    best = min(online, key=online.get)
    return f"best online ({best}) / batch RMSE: {online[best] / batch:.2f}×"


def _seed_range(res: dict) -> str:
    first, n = res.get("first_seed", 0), res["seeds"]
    return f"{n} seeds ({first}–{first + n - 1})" if n > 1 else f"1 seed ({first})"


def _row(name: str, m: dict) -> str:
    """One estimator's line of a table: metrics, update cost, and NEES when it has one."""
    nees = m.get("nees")
    # NEES in 7 columns: two decimals while they fit, then whole numbers.
    shown = "" if nees is None else f"{nees:7.2f}" if abs(nees) < 1000 else f"{nees:7.0f}"
    return (f"{name:<14}" + "".join(f"{m[k]:8.3f}" for k in METRICS)
            + f"{m['update_us_median']:9.1f}{m['update_us_p99']:9.1f}{shown}")


def write_json(res: dict, path: Path) -> None:
    Path(path).write_text(json.dumps(res, indent=2) + "\n")


def recording_cost(seconds: float = 300.0, seed: int = 0) -> dict:
    """CPU share of one core the recorder takes at full sensor rates (100 Hz IMU, GNSS, 10 Hz
    UWB, truth, three estimators' outputs), fsync'd once per recorded second as live."""
    import tempfile

    from fieldnav.engine.runner import simulated_inputs
    from fieldnav.io.recorder import Labels, Recorder

    run, msgs = simulated_inputs("seamless", seed, seconds)
    settings = PipelineSettings()
    settings.pdr.k = calibrated_k(seed)
    pipe = settings.build(run.site)
    items = []
    for m in msgs:
        items.append(m)
        if type(m).__name__ != "GroundTruth":
            items += pipe.push(m)
    items += pipe.flush()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench.mcap"
        rec = Recorder(path, run.site, settings, Labels("bench", "seamless"), epoch_offset=1.8e9, start_t=0.0,
                       flush_every=float("inf"))
        next_flush = 1.0
        c0, w0 = time.process_time(), time.perf_counter()
        for it in items:
            rec.write(it)
            if it.t >= next_flush:
                rec.flush()
                next_flush += 1.0
        rec.close()
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        size = path.stat().st_size
    return {"seconds": seconds, "messages": len(items), "cpu_s": cpu, "wall_s": wall,
            "core_percent": 100.0 * cpu / seconds, "mib_per_hour": size / 2**20 * 3600.0 / seconds}

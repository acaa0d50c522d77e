"""``fieldnav sweep SESSION… --set NAME=V1,V2,…``: re-run the estimators over recorded sessions
for each value (every combination when several are swept) and score each against the session's
reference — one table per setting, the sessions pooled.

Each (session, setting) pair is one task (:mod:`fieldnav.bench.tasks`): a replay in memory, nothing
written, so many settings over many sessions spread over the cores or a cluster.
"""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Estimate, GroundTruth
from fieldnav.engine.settings import PipelineSettings, SettingsError
from fieldnav.estimators.base import Estimator


def combinations(sets: list[str]) -> list[list[str]]:
    """``NAME=V1,V2`` items → every combination of their values as ``--set`` overrides, each
    checked on the default settings first (a bad name or value is one line, before any work)."""
    axes, names = [], set()
    for item in sets:
        name, sep, values = item.partition("=")
        name = name.strip()
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not sep or not name or not vals:
            raise SettingsError(f"--set needs NAME=V1,V2,…, not {item!r}")
        if name in names:
            raise SettingsError(f"--set {name} given twice: give all its values in one --set {name}=V1,V2,…")
        if name.split(".")[-1] == "estimators":
            raise SettingsError("--set estimators cannot be swept (a list): sweep sessions recorded with the back-ends wanted")
        names.add(name)
        axes.append([f"{name}={v}" for v in vals])
    combos = [list(c) for c in itertools.product(*axes)]
    for c in combos:
        PipelineSettings().with_overrides(c)
    return combos


def replay_scores(path: str, overrides: list[str], reference: str | None) -> dict:
    """One task: the session's inputs through its own settings with ``overrides``; per
    estimator the metrics against the reference, and the errors (for pooling)."""
    from fieldnav.bench.review import score, session_reference
    from fieldnav.io.sessions import open_session

    session = open_session(Path(path))
    settings = PipelineSettings.recorded(session).with_overrides(overrides)
    site = session.site()
    pipe = settings.build(site, MapConstraint(site))
    per: dict[str, list[Estimate]] = {e.name: [] for e in pipe.estimators if isinstance(e, Estimator)}
    for o in pipe.run(m for m in session.inputs() if not isinstance(m, GroundTruth)):
        if isinstance(o, Estimate):
            per.setdefault(o.estimator, []).append(o)
    ref, name = session_reference(session, reference)
    table, errors = score(per, ref)
    return {"session": str(path), "set": overrides, "reference": name, "estimators": table, "_errors": errors}


def sweep(sessions: list[str], sets: list[str], reference: str | None = None, scheduler: str | None = None,
          serial: bool = False, progress: bool = True) -> dict:
    """Every combination of ``sets`` over every session; per combination the metrics of the
    sessions' errors pooled, and per session."""
    from fieldnav.bench.evaluation import metrics
    from fieldnav.bench.tasks import Task, failures, run_tasks

    combos = combinations(sets)
    tasks = [Task(f"{Path(p).name} {' '.join(c)}", replay_scores, (str(p), c, reference)) for c in combos for p in sessions]
    done = run_tasks(tasks, scheduler, serial, progress, "sweep")
    out: dict = {"sessions": [str(p) for p in sessions], "settings": [], "failed": failures(done)}
    for c in combos:
        runs = [o.value for o in done if o.error is None and o.value["set"] == c]
        pooled: dict[str, list[np.ndarray]] = {}
        for r in runs:
            for est, err in r.pop("_errors").items():
                pooled.setdefault(est, []).append(err)
        table = {est: {**metrics(np.concatenate(errs)), "nees": float(np.mean([r["estimators"][est]["nees"] for r in runs
                                                                              if est in r["estimators"]]))}
                 for est, errs in pooled.items()}
        out["settings"].append({"set": c, "pooled": table, "per_session": runs})
    return out


def format_sweep(res: dict) -> str:
    cols = ("mean", "median", "rmse", "p95", "max", "nees")
    lines = [f"{len(res['sessions'])} session(s), pooled horizontal error (m) per setting"]
    for s in res["settings"]:
        lines += ["", " ".join(s["set"]) + f"   ({len(s['per_session'])} session(s))",
                  f"{'estimator':<10}" + "".join(f"{c:>8}" for c in cols) + "   rmse per session"]
        for est, m in s["pooled"].items():
            each = " ".join(f"{r['estimators'][est]['rmse']:.2f}" for r in s["per_session"] if est in r["estimators"])
            lines.append(f"{est:<10}" + "".join(f" {m[c]:>7.3f}" if abs(m[c]) < 1000 else f" {m[c]:>7.0f}"
                                                for c in cols) + f"   {each}")
    for f in res["failed"]:
        lines.append(f"failed: {f}")
    return "\n".join(lines)

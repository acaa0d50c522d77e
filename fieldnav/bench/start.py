"""``fieldnav bench --known-start``: seamless walks started from the first survey point of the
site (the operator's known start) against the same walks started from the fixes.

A walk starts standing on the site's ``seamless-start`` point (the simulator writes the survey
points it starts its walks from into the site file, with the anchors' survey error; the demo
site has them too). Reported per back-end: when its first estimate came, the largest error in
the walk's first minute, and the whole walk's RMSE — with and without the known start.
"""

from __future__ import annotations

import numpy as np

from fieldnav.bench.evaluation import Reference, estimates_array, timed_errors
from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.messages import Estimate
from fieldnav.engine.runner import calibrated_k
from fieldnav.engine.settings import ONLINE, PipelineSettings, start_point
from fieldnav.sensing.pdr import PdrConfig
from fieldnav.simulator import simulate

POINT = "seamless-start"
FIRST = 60.0  # s: the first minute


def start_walk(world: int | None, seed: int) -> dict:
    """One seamless walk, run with and without the known start: per mode and back-end, the
    first estimate's time, the first minute's largest error and the walk's RMSE."""
    run = simulate("seamless", seed, world)
    site = run.site
    ref = Reference(run.truth.t, run.truth.e, run.truth.n)
    out: dict = {"world": world, "seed": seed}
    errs: dict = {}
    for mode in ("fixes", "known"):
        st = PipelineSettings(pdr=PdrConfig(k=calibrated_k(seed, world)))
        if mode == "known":
            st.start = start_point(site, POINT)
        pipe = st.build(site, MapConstraint(site))
        per: dict[str, list[Estimate]] = {n: [] for n in st.estimators}
        for o in pipe.run(run.messages()):
            if isinstance(o, Estimate):
                per[o.estimator].append(o)
        out[mode] = {}
        for name, lst in per.items():
            t, err = timed_errors(estimates_array(lst), ref)
            errs[mode, name] = (t, err)
            first = err[t < FIRST]
            out[mode][name] = {"first_t": float(t[0]) if len(t) else float("nan"),
                               "max_first_minute": float(first.max()) if len(first) else float("nan"),
                               "rmse": float(np.sqrt(np.mean(err**2))) if len(err) else float("nan")}
    for name, cell in out["known"].items():
        # Over the seconds the start from the fixes has estimates too (its first 15-20 s have none).
        t, err = errs["known", name]
        both = (t >= out["fixes"][name]["first_t"]) & (t < FIRST)
        cell["max_same_seconds"] = float(err[both].max()) if both.any() else float("nan")
    return out


def bench_known_start(worlds: int, first_world: int, seeds: int, first_seed: int = 0) -> dict:
    """The demo world's seeds and ``worlds`` random worlds (walker 0)."""
    walks = [start_walk(None, s) for s in range(first_seed, first_seed + seeds)]
    walks += [start_walk(w, 0) for w in range(first_world, first_world + worlds)]
    return {"point": POINT, "first_s": FIRST, "walks": walks}


def format_known_start(res: dict) -> str:
    lines = [f"seamless walks started at the site's {res['point']!r} survey point (known) and from the fixes; "
             f"first estimate (s), the largest error in the first {res['first_s']:.0f} s (m), the walk's RMSE (m)"]
    head = f"{'walk':<17}" + "".join(f" | {n:^27}" for n in ONLINE)
    sub = f"{'':<17}" + "".join(f" | {'first':>5} {'max 1st min':>11} {'rmse':>9}" for _ in ONLINE)
    lines += [head, sub, "-" * len(sub)]
    for w in res["walks"]:
        label = f"demo s{w['seed']}" if w["world"] is None else f"world {w['world']}"
        for mode in ("fixes", "known"):
            cells = "".join(f" | {w[mode][n]['first_t']:5.1f} {w[mode][n]['max_first_minute']:11.2f} "
                            f"{w[mode][n]['rmse']:9.2f}" for n in ONLINE)
            lines.append(f"{(label if mode == 'fixes' else ''):<11} {mode:>5}" + cells)
    lines.append("-" * len(sub))
    for mode in ("fixes", "known"):
        cells = ""
        for n in ONLINE:
            mx = np.median([w[mode][n]["max_first_minute"] for w in res["walks"]])
            rm = np.median([w[mode][n]["rmse"] for w in res["walks"]])
            ft = np.median([w[mode][n]["first_t"] for w in res["walks"]])
            cells += f" | {ft:5.1f} {mx:11.2f} {rm:9.2f}"
        lines.append(f"{'median':<11} {mode:>5}" + cells)
    same = "".join(f" | {'':5} {np.median([w['known'][n]['max_same_seconds'] for w in res['walks']]):11.2f} {'':9}"
                   for n in ONLINE)
    lines.append(f"{'median':<11} {'known':>5}" + same + "   (max over the seconds the fixes' start has estimates)")
    return "\n".join(lines)

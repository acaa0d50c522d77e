"""Field-procedure commands: ``calibrate``, ``survey``, ``profile`` (part of the CLI composition root)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from fieldnav.cli.sessions import open_recorded
    from fieldnav.engine.settings import PipelineSettings
    from fieldnav.sensing.calibration import add_walk, calibrate_session, combine, plural

    sessions = [open_recorded(p) for p in args.sessions]
    walks = [calibrate_session(s, args.distance, PipelineSettings.recorded(s).pdr, args.unit) for s in sessions]
    for p, w in zip(args.sessions, walks):
        print(f"{Path(p).name}: {len(w.amplitudes)} steps over {w.distance:g} m → K = {w.k:.4f} ({w.unit})")
    res = combine(walks)
    if len(walks) > 1:
        print(res.describe())
    doubts = [f"{Path(p).name}: {d}" for p, w in zip(args.sessions, walks) for d in w.doubts()]
    for d in doubts:
        print(f"warning: {d}", file=sys.stderr)
    if args.profile and doubts and not args.yes:
        if not (sys.stdin and sys.stdin.isatty()):
            print(f"fieldnav calibrate: not added to profile {args.profile} (see the warnings); "
                  "walk again, or add --yes to keep it anyway", file=sys.stderr)
            return 1
        if input(f"add to profile {args.profile} and make it active anyway? [y/N] ").strip().lower() not in ("y", "yes"):
            print(f"profile {args.profile} left as it was")
            return 1
    if args.profile:
        for w in walks:
            prof, res = add_walk(args.profile, w.k, w.unit)
        print(f"profile {prof.name}: K = {prof.k:.4f} ({prof.k_unit}) from {plural(len(prof.walks), 'walk')}, "
              f"spread {res.spread:.4f}; now the active profile")
    return 0


def _cmd_survey(args: argparse.Namespace) -> int:
    from fieldnav.cli.sessions import open_recorded
    from fieldnav.sensing.survey import (
        read_points,
        save_anchors,
        session_ranges,
        solve_from_samples,
    )

    s = open_recorded(args.session)
    site = s.site()
    points = read_points(args.points)
    samples = session_ranges(s, args.dwell)
    tapes = []
    for t in args.tape or []:
        try:
            a, b, d = t.split(",")
            tapes.append((a.strip(), b.strip(), float(d)))
        except ValueError:
            print(f"fieldnav survey: --tape wants A,B,METRES, not {t!r}")
            return 2
    results = solve_from_samples(points, samples, site, args.noise, tapes)
    print(f"{'anchor':<8} {'e':>8} {'n':>8} {'bias':>7} {'σ':>6} {'rms':>6} {'moved':>6}  flag")
    for r in results:
        moved = f"{r.moved:.2f}" if r.moved is not None else "-"
        print(f"{r.id:<8} {r.e:8.3f} {r.n:8.3f} {r.bias:7.3f} {r.sigma:6.3f} {r.rms:6.3f} {moved:>6}  {r.flag}")
    if args.save:
        save_anchors(site, results, Path(args.save))
        print(f"wrote the surveyed anchors into {args.save}")
    return 0


def _cmd_anchors(args: argparse.Namespace) -> int:
    from fieldnav.core.site import load_site
    from fieldnav.sensing.survey import import_anchors, read_anchor_file, read_ties

    site = load_site(args.site)
    anchors, kind = read_anchor_file(args.file, site.frame)
    if kind == "geodetic" and args.tie:
        print("fieldnav anchors: geodetic anchors are already in the site frame; --tie is for local coordinates")
        return 2
    ties = read_ties(args.tie, site.frame) if args.tie else None
    site, sim, changes = import_anchors(site, anchors, ties)
    if sim is not None:
        print(f"tie: scale {sim.scale:.5f}, rotation {math.degrees(sim.rotation):.3f}°, shift "
              f"({sim.shift[0]:.3f}, {sim.shift[1]:.3f}) m; residuals " + ", ".join(f"{r:.3f}" for r in sim.residuals)
              + " m")
    if not changes:
        print(f"{site.path}: its {len(anchors)} anchors already are where {args.file} puts them; nothing written")
        return 0
    for line in changes:
        print("  " + line)
    added = sum(line.startswith("+") for line in changes)
    print(f"{site.path}: {added} anchors added, {len(changes) - added} changed ({kind}{', tied' if sim else ''}); "
          f"the previous file is {site.path.name}.bak")
    return 0


def _cmd_profile(args: argparse.Namespace) -> int:
    from fieldnav.sensing.calibration import (
        Profile,
        load_profiles,
        profiles_path,
        save_profiles,
    )

    profiles, active = load_profiles()
    if args.action == "add":
        if not args.name or args.k is None:
            print("usage: fieldnav profile add NAME --k K [--unit m/s2|g] [--misalign DEG] [--notes TEXT]")
            return 2
        profiles[args.name] = Profile(args.name, args.k, args.unit, args.misalign, args.notes,
                                      profiles.get(args.name, Profile(args.name)).walks)
        save_profiles(profiles, active or args.name)
        print(f"saved profile {args.name} in {profiles_path()}")
    elif args.action == "use":
        if args.name not in profiles:
            print(f"no profile {args.name!r} (have: {', '.join(profiles) or 'none'})")
            return 2
        save_profiles(profiles, args.name)
        print(f"active profile: {args.name} (K = {profiles[args.name].k:.4f} {profiles[args.name].k_unit}); "
              "a running engine takes it at the next `fieldnav engine` start or from the app")
    else:
        if not profiles:
            print(f"no operator profiles yet ({profiles_path()}); `fieldnav calibrate … --profile NAME` makes one")
        for name, p in profiles.items():
            mark = "*" if name == active else " "
            print(f"{mark} {name:<16} K {p.k:.4f} ({p.k_unit})  misalignment {p.misalignment_deg:g}°  "
                  f"{len(p.walks)} walks  {p.notes}")
    return 0


def add_parsers(sub) -> None:
    c = sub.add_parser("calibrate", help="Weinberg K from recorded walks of known length")
    c.add_argument("sessions", nargs="+", metavar="SESSION", help="one or more recorded walks")
    c.add_argument("--distance", type=float, required=True, help="the walk's length in metres (each session)")
    c.add_argument("--unit", default="m/s2", choices=("m/s2", "g"), help="acceleration unit of K")
    c.add_argument("--profile", help="add the walks to this operator profile and make it active")
    c.add_argument("--yes", action="store_true", help="keep a walk the plausibility checks doubt (K, cadence, straightness)")
    c.set_defaults(func=_cmd_calibrate)

    s = sub.add_parser("survey", help="solve a recorded anchor survey (markers `survey NAME` at each point)")
    s.add_argument("session")
    s.add_argument("--points", required=True, help="CSV name,e,n[,u] of the marked points (site metres)")
    s.add_argument("--dwell", type=float, default=60.0, help="seconds after each marker that belong to its point")
    s.add_argument("--noise", type=float, default=0.05, help="1-σ of one range (m)")
    s.add_argument("--tape", action="append", metavar="A,B,METRES", help="a taped distance between two anchors")
    s.add_argument("--save", metavar="SITE", help="write the surveyed anchors into this site file")
    s.set_defaults(func=_cmd_survey)

    a = sub.add_parser("anchors", help="enter anchors into a site from a CSV (local metres or lat/lon)")
    a.add_argument("file", help="id,e,n[,u] (local or site metres) or id,lat,lon[,u]")
    a.add_argument("--site", required=True, help="the site file to update")
    a.add_argument("--tie", metavar="CSV", help="name,x,y,lat,lon: ≥ 2 points tying local coordinates to the site")
    a.set_defaults(func=_cmd_anchors)

    p = sub.add_parser("profile", help="operator profiles: list, add NAME --k K, use NAME")
    p.add_argument("action", nargs="?", default="list", choices=("list", "add", "use"))
    p.add_argument("name", nargs="?")
    p.add_argument("--k", type=float)
    p.add_argument("--unit", default="m/s2", choices=("m/s2", "g"))
    p.add_argument("--misalign", type=float, default=0.0, help="body-to-sensor heading offset (degrees)")
    p.add_argument("--notes", default="")
    p.set_defaults(func=_cmd_profile)


def errors() -> tuple[type[Exception], ...]:
    from fieldnav.sensing.calibration import CalibrationError
    from fieldnav.sensing.survey import SurveyError

    return (CalibrationError, SurveyError)

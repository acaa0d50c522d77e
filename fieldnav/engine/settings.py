"""Pipeline settings: which estimators run and every tunable, as one JSON-able record.

The same settings build the pipeline live, in ``fieldnav bench`` and in ``fieldnav replay``;
a recording stores them, so a replay with unchanged settings recomputes exactly what the
operator saw. ``--set eskf.uwb_iterations=1`` style overrides reach any field, nested ones too.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field

from fieldnav.core.mapconstraint import MapConstraint
from fieldnav.core.site import Site
from fieldnav.engine.pipeline import Pipeline
from fieldnav.estimators.base import Estimator, SharedConfig
from fieldnav.estimators.eskf import Eskf, EskfConfig
from fieldnav.estimators.fgo import Fgo
from fieldnav.estimators.graph import FgoConfig
from fieldnav.estimators.pf import ParticleFilter, PfConfig
from fieldnav.sensing.pdr import PdrConfig
from fieldnav.sensing.uwb import WallCrossings

ONLINE = ("eskf", "fgo", "pf")
_CLASSES = {"eskf": (Eskf, EskfConfig), "fgo": (Fgo, FgoConfig), "pf": (ParticleFilter, PfConfig)}


class SettingsError(ValueError):
    """A bad estimator list or ``--set`` override; the message is one line for the operator."""


@dataclass
class StartPoint:
    """Where the walk starts, as the operator said (a survey point of the site, or a typed
    point): every back-end starts there, with this 1-sigma per axis, instead of waiting for
    fixes — a start in a street canyon otherwise fits its first 20 s of multipath."""

    east: float
    north: float
    sd: float = 0.5  # m: standing on a surveyed mark, the chest plate within half a metre of it
    name: str = ""  # the survey point's name, or "" for a typed point
    t: float | None = None  # session time the walker stood there; None: the first input

    def describe(self) -> str:
        where = f"{self.name} " if self.name else ""
        return f"{where}({self.east:.2f}, {self.north:.2f}) ± {self.sd:g} m"


def start_point(site: Site, text: str, sd: float = 0.5) -> StartPoint:
    """``NAME`` (a survey point of the site) or ``E,N`` (metres in the site frame)."""
    text = text.strip()
    if not (math.isfinite(sd) and sd > 0):
        raise SettingsError(f"--start-sd must be a number of metres above 0, not {sd}")
    if text in site.points:
        e, n = site.points[text]
        return StartPoint(e, n, sd, text)
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError(text)
        e, n = float(parts[0]), float(parts[1])
        if not (math.isfinite(e) and math.isfinite(n)):
            raise ValueError(text)
    except ValueError:
        known = ", ".join(site.points) or "none in this site file ([[points]] name, e, n)"
        raise SettingsError(f"--start {text!r}: neither a survey point of {site.name} (known: {known}) "
                            "nor E,N in metres") from None
    far = _beyond_site(site, e, n)
    if far:
        raise SettingsError(f"--start {text}: {far}")
    return StartPoint(e, n, sd)


START_MARGIN = 300.0  # m beyond the site's buildings: a start farther out is a typo, not a walk


def _beyond_site(site: Site, e: float, n: float) -> str:
    """Why (e, n) cannot be where a walk on this site starts ("" if it can)."""
    import shapely

    bounds = shapely.union_all([b.polygon for b in site.buildings]).bounds if site.buildings else None
    if bounds is None:
        return ""
    x0, y0, x1, y1 = bounds
    if x0 - START_MARGIN <= e <= x1 + START_MARGIN and y0 - START_MARGIN <= n <= y1 + START_MARGIN:
        return ""
    return (f"({e:g}, {n:g}) is more than {START_MARGIN:.0f} m beyond {site.name}'s buildings "
            f"(east {x0:.0f} … {x1:.0f}, north {y0:.0f} … {y1:.0f} m)")


@dataclass
class PipelineSettings:
    estimators: list[str] = field(default_factory=lambda: list(ONLINE))
    primary: str = "eskf"
    pdr: PdrConfig = field(default_factory=PdrConfig)
    shared: SharedConfig = field(default_factory=SharedConfig)  # what the back-ends assume alike
    eskf: EskfConfig = field(default_factory=EskfConfig)
    fgo: FgoConfig = field(default_factory=FgoConfig)
    pf: PfConfig = field(default_factory=PfConfig)
    lag: float = 0.5
    standing_gap: float = 1.2
    start: StartPoint | None = None  # a known start point, or None: start from the fixes

    def __post_init__(self) -> None:
        bad = [e for e in self.estimators if e not in _CLASSES]
        if bad or not self.estimators:
            raise SettingsError(f"unknown estimator {bad[0]!r} (choose from {', '.join(ONLINE)})" if bad
                                else "choose at least one estimator")
        if self.primary not in self.estimators:
            self.primary = self.estimators[0]
        _check_ranges(self)

    def build_estimators(self, site: Site, mc: MapConstraint) -> list[Estimator]:
        ids, anchors = [a.id for a in site.anchors], site.anchor_array()
        walls = WallCrossings(site.wall_segments())  # one cache for all of them
        out = []
        for name in self.estimators:
            cls, _ = _CLASSES[name]
            out.append(cls(ids, anchors, mc, getattr(self, name), name=name, walls=walls, shared=self.shared))
        return out

    def build(self, site: Site, mc: MapConstraint | None = None, timing: bool = False, parallel: bool = False,
              replacing=None):
        """The pipeline of these settings; ``parallel``: the costliest back-ends each in a worker
        process of its own, as many as the cores allow (:mod:`fieldnav.engine.parallel`; same outputs).
        ``replacing``: the pipeline this one replaces, closed here (its workers are reused)."""
        pipe = None
        if parallel:
            from fieldnav.engine.parallel import ParallelPipeline, plan

            groups = plan(self.estimators)
            if len(groups) > 1:
                pipe = ParallelPipeline(self, site, groups, mc, timing=timing, reuse=replacing)
        if pipe is None:
            mc = mc or MapConstraint(site)
            pipe = Pipeline(site.frame, self.build_estimators(site, mc), self.pdr, lag=self.lag,
                            standing_gap=self.standing_gap, timing=timing, start=self.start)
        if replacing is not None:
            replacing.close()
        return pipe

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> PipelineSettings:
        return _from_dict(cls, _lift_shared(data))

    @classmethod
    def recorded(cls, session) -> PipelineSettings:
        """The settings a session (:class:`fieldnav.io.sessions.Session`) was recorded with. One
        recorded before the PDR had a gyro heading (no ``pdr.gyro``) replays without it, as it ran."""
        data = session.settings
        pdr = data.get("pdr") if isinstance(data, dict) else None
        if isinstance(pdr, dict) and "gyro" not in pdr:
            data = {**data, "pdr": {**pdr, "gyro": {"enabled": False}}}
        return cls.from_dict(data)

    def with_overrides(self, assignments: list[str]) -> PipelineSettings:
        """Apply ``NAME=VALUE`` overrides (``pdr.k=0.48``, ``pf.n=500``)."""
        data = self.to_dict()
        for item in assignments:
            name, sep, value = item.partition("=")
            if not sep or not name:
                raise SettingsError(f"--set needs NAME=VALUE, not {item!r}")
            _assign(data, name.strip(), value.strip(), _optional(name.strip()))
        try:
            return PipelineSettings.from_dict(data)
        except SettingsError:
            raise  # says what is wrong already (an unknown estimator, from --estimators too)
        except (TypeError, ValueError) as exc:
            raise SettingsError(f"--set: {exc}") from None


# Where a setting's range differs from its type's default: ints at least 1, floats at least 0
# (every number finite). (low, high), None for no bound; both inclusive.
RANGES: dict[str, tuple[float | None, float | None]] = {
    "n": (10, None), "seed": (0, None), "sky_num_sv": (0, None), "jump_sv_step": (0, None),
    "adapt": (0.0, 1.0), "gnss_outlier": (0.0, 1.0), "uwb_outlier": (0.0, 1.0), "uwb_nlos": (0.0, 1.0),
    "ess_threshold": (0.0, 1.0), "forbidden_weight": (0.0, 1.0), "wall_weight": (0.0, 1.0),
    "uwb_temper": (1e-3, 1.0), "k": (0.05, 2.0), "fs": (10.0, 2000.0),
    "heading_offset": (None, None), "east": (None, None), "north": (None, None), "lost_loglik": (None, None),
    "lost_loglik_uwb": (None, None),
}
# Used as divisors or as the width of a distribution: zero is as wrong as negative.
POSITIVE = {"sd", "white_sigma", "bias_tau", "facade_tau", "indoor_sigma", "hacc_prior_ratio", "hacc_prior_count",
            "hacc_memory", "lowpass", "min_interval", "max_interval", "max_length", "uwb_nlos_mean", "lag",
            "gnss_gate", "gnss_soft", "uwb_gate", "gnss_huber", "uwb_cauchy", "anchor_sd", "map_sd", "footprint_sd",
            "step_min_sd", "init_spread", "jump_timeout", "facade_far", "standing_gap", "sigma", "huber", "cauchy",
            "max_hdop", "nlos_tau", "learn_tau", "ahrs_sd", "disturbance_tau", "look_interval", "still_sd"}


def describe(obj=None, prefix: str = "") -> list[str]:
    """Every setting ``--set`` reaches: its name, default and the range it is checked against."""
    obj = obj if obj is not None else PipelineSettings()
    out = []
    for f in dataclasses.fields(obj):
        v, name = getattr(obj, f.name), prefix + f.name
        if dataclasses.is_dataclass(v):
            out += describe(v, name + ".")
            continue
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            lo, hi = RANGES.get(f.name, (1 if isinstance(v, int) else 0.0, None))
            if f.name in POSITIVE:
                span = "> 0"
            elif lo is None and hi is None:
                span = "any number"
            else:
                span = f"{lo} … {hi}" if hi is not None else f"≥ {lo}"
        elif isinstance(v, bool):
            span = "true / false"
        elif v is None:
            span = "off, or a value to turn it on"
        else:
            span = ""
        out.append(f"{name} = {v!r}" + (f"   ({span})" if span else ""))
    return out


def _check_ranges(obj, prefix: str = "") -> None:
    """Every number of the settings within its range (one line naming the setting if not): a
    count of zero particles or a negative sigma would otherwise end in a traceback mid-walk."""
    for f in dataclasses.fields(obj):
        v, name = getattr(obj, f.name), prefix + f.name
        if dataclasses.is_dataclass(v):
            _check_ranges(v, name + ".")
        elif isinstance(v, tuple) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
            if not (all(math.isfinite(x) for x in v) and 0 < v[0] < v[1]):
                raise SettingsError(f"{name} must be two positive numbers, the first smaller, not {list(v)}")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            lo, hi = RANGES.get(f.name, (1 if isinstance(v, int) else 0.0, None))
            if not math.isfinite(v):
                raise SettingsError(f"{name} must be a finite number, not {v}")
            if f.name in POSITIVE and v <= 0:
                raise SettingsError(f"{name} must be more than 0, not {v}")
            if (lo is not None and v < lo) or (hi is not None and v > hi):
                span = f"between {lo} and {hi}" if lo is not None and hi is not None else f"at least {lo}" \
                    if lo is not None else f"at most {hi}"
                raise SettingsError(f"{name} must be {span}, not {v}")


def _optional(dotted: str) -> bool:
    """Whether the setting at ``dotted`` may be None (``X | None``), from the dataclass hints."""
    cls = PipelineSettings
    tp = None
    for part in dotted.split("."):
        if cls is None or not dataclasses.is_dataclass(cls):
            return False
        tp = typing.get_type_hints(cls).get(part)
        cls = next((a for a in (typing.get_args(tp) or (tp,)) if dataclasses.is_dataclass(a)), None)
    return type(None) in typing.get_args(tp)


def _assign(data: dict, dotted: str, text: str, optional: bool = False) -> None:
    parts = dotted.split(".")
    node = data
    for p in parts[:-1]:
        if not isinstance(node.get(p), dict):
            raise SettingsError(f"--set: no setting {dotted!r}")
        node = node[p]
    key = parts[-1]
    shared = _OLD_NAMES.get(key, key)
    if key not in node and len(parts) == 2 and parts[0] in ONLINE and shared in _SHARED:
        raise SettingsError(f"--set: {dotted} is one setting for every back-end now: shared.{shared}")
    if key not in node:
        raise SettingsError(f"--set: no setting {dotted!r} (in {'.'.join(parts[:-1]) or 'top level'}: "
                            f"{', '.join(sorted(node))})")
    if optional and text.lower() in ("none", "null", "off", ""):
        node[key] = None  # switch an optional setting off
        return
    node[key] = _parse(text, node[key], dotted)


def _parse(text: str, current, name: str):
    if current is None:  # an optional setting that is off: a number turns it on
        for cast in (int, float):
            try:
                return cast(text)
            except ValueError:
                pass
        return text
    try:
        if isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError(text)
            return text.lower() in ("true", "1", "yes")
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
        if isinstance(current, (list, tuple)):
            items = [t for t in text.strip("[]()").split(",") if t.strip()]
            if name.endswith("estimators"):
                return [t.strip() for t in items]
            return [float(t) for t in items]
        return text
    except ValueError:
        kind = {"int": "an integer", "float": "a number", "bool": "true or false"}.get(type(current).__name__, "a list of numbers")
        raise SettingsError(f"--set: {name} wants {kind}, not {text!r}") from None


# Names the ESKF's and the PF's blocks gave fields of the shared block, in settings recorded before it.
_OLD_NAMES = {"bias_rw": "heading_rw", "init_bias_sd": "init_heading_sd"}
_SHARED = frozenset(f.name for f in dataclasses.fields(SharedConfig))


def _lift_shared(data: dict) -> dict:
    """Settings recorded before the ``shared`` block kept its fields in each back-end's block (all
    equal unless an operator set one alone): the primary back-end's values, so a replay of an old
    session computes what its operator saw on the primary."""
    if isinstance(data.get("shared"), dict):
        return data
    lifted: dict = {}
    for name in reversed([data.get("primary", "eskf"), *ONLINE]):  # the primary's last: it wins
        for key, value in (data.get(name) or {}).items():
            key = _OLD_NAMES.get(key, key)
            if key in _SHARED and value is None:
                lifted.pop(key, None)  # None (the uwb model): the defaults, as it ran
            elif key in _SHARED:
                lifted[key] = value
    return {**data, "shared": lifted}


def _from_dict(cls, data):
    """Rebuild a (nested) config dataclass from its asdict() form; tuples come back as tuples."""
    hints = typing.get_type_hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            continue
        value = data[f.name]
        kwargs[f.name] = _coerce(hints.get(f.name), value)
    return cls(**kwargs)


def _coerce(tp, value):
    if value is None:
        return None
    for cand in typing.get_args(tp) or (tp,):
        if dataclasses.is_dataclass(cand) and isinstance(value, dict):
            return _from_dict(cand, value)
    origin = typing.get_origin(tp)
    if origin is tuple and isinstance(value, list):
        return tuple(value)
    return value

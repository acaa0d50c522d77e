"""Step-length calibration: Weinberg K from walks of known length, and operator profiles.

Over a walk of known length D the detected steps' peak–valley amplitudes ΔA give
K = D / Σ ΔA^¼ (ΔA in the profile's acceleration unit: m/s² and g differ by 9.81^¼). Several
walks are combined by their median; a walk more than 4 % from the median of the others is
flagged (a missed or extra step on a 40-step walk moves K by 2.5 %, a miscounted tape more).
Profiles — K, its unit, body misalignment, notes — live in one TOML file per user.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from fieldnav.core.paths import config_dir
from fieldnav.sensing.pdr import _ACC_UNITS, PdrConfig, StepDetector

OUTLIER = 0.04  # relative distance from the others' median that flags a walk
MIN_DISTANCE = 5.0  # m: shorter walks cannot calibrate (too few steps)


class CalibrationError(ValueError):
    """Bad input to a calibration; the message is one line for the operator."""



def plural(n: int, word: str) -> str:
    """``1 walk``, ``3 walks``."""
    return f"{n} {word}{'' if n == 1 else 's'}"

@dataclass(frozen=True)
class Walk:
    distance: float  # m
    amplitudes: tuple[float, ...]  # m/s², as the step detector measured them
    unit: str = "m/s2"
    cadence: float = float("nan")  # steps per second over the walk
    heading_spread_deg: float = float("nan")  # circular standard deviation of the steps' headings

    @property
    def k(self) -> float:
        return k_from_walk(self.distance, self.amplitudes, self.unit)

    def doubts(self) -> list[str]:
        """Why this walk may not calibrate K: a K no walker has, a cadence that is not walking,
        or a walk that was not straight (the taped distance is then not what was walked)."""
        out = []
        lo, hi = (k * _ACC_UNITS[self.unit] ** -0.25 for k in PLAUSIBLE_K)
        if not lo <= self.k <= hi:
            out.append(f"K = {self.k:.4f} is outside {lo:.2f}–{hi:.2f} ({self.unit}), where walkers' K lie")
        if math.isfinite(self.cadence) and not PLAUSIBLE_CADENCE[0] <= self.cadence <= PLAUSIBLE_CADENCE[1]:
            out.append(f"{self.cadence:.2f} steps/s is not walking ({PLAUSIBLE_CADENCE[0]}–{PLAUSIBLE_CADENCE[1]}): "
                       "steps were missed or doubled")
        if math.isfinite(self.heading_spread_deg) and self.heading_spread_deg > MAX_HEADING_SPREAD:
            out.append(f"the heading spread {self.heading_spread_deg:.0f}° says the walk was not straight "
                       f"(≤ {MAX_HEADING_SPREAD:.0f}° on a taped line): the distance walked is not the one given")
        return out


# Plausibility of a calibration walk (Walk.doubts). Weinberg K with the amplitude in m/s²: about
# 0.4–0.5 for adults with a waist or chest IMU (Weinberg 2002; Jimenez et al. 2009), widened
# for children, tall walkers and sensor placements; normal walking cadence 1.4–2.2 steps/s,
# widened; the sway of a chest IMU along a straight line is 5–10°.
PLAUSIBLE_K = (0.30, 0.65)
PLAUSIBLE_CADENCE = (1.2, 2.6)
MAX_HEADING_SPREAD = 20.0


def k_from_walk(distance: float, amplitudes, unit: str = "m/s2") -> float:
    if not (isinstance(distance, (int, float)) and math.isfinite(distance) and distance >= MIN_DISTANCE):
        raise CalibrationError(f"the walk's distance must be at least {MIN_DISTANCE:g} m, not {distance!r}")
    if unit not in _ACC_UNITS:
        raise CalibrationError(f"acceleration unit must be one of {', '.join(_ACC_UNITS)}, not {unit!r}")
    amp = np.asarray(amplitudes, dtype=float)
    amp = amp[np.isfinite(amp) & (amp > 0)]
    if len(amp) < 5:
        raise CalibrationError(f"only {len(amp)} steps detected: walk at least 5 steps")
    return float(distance / np.sum((amp * _ACC_UNITS[unit]) ** 0.25))


@dataclass
class CalibrationResult:
    k: float
    unit: str
    ks: list[float]
    spread: float  # sample standard deviation of the kept walks' K
    outliers: list[int] = field(default_factory=list)  # indices of flagged walks

    def describe(self) -> str:
        walks = ", ".join(f"{k:.4f}{' (outlier)' if i in self.outliers else ''}" for i, k in enumerate(self.ks))
        return f"K = {self.k:.4f} ({self.unit}) from {plural(len(self.ks) - len(self.outliers), 'walk')}; " \
               f"spread {self.spread:.4f}; walks: {walks}"


def combine(walks: list[Walk]) -> CalibrationResult:
    """Several walks → one K (median of the walks not flagged), their spread, the outliers."""
    if not walks:
        raise CalibrationError("no calibration walks yet")
    units = {w.unit for w in walks}
    if len(units) > 1:
        raise CalibrationError(f"walks in different acceleration units: {', '.join(sorted(units))}")
    return combine_ks([w.k for w in walks], units.pop())


def combine_ks(ks: list[float], unit: str = "m/s2") -> CalibrationResult:
    """The K of several walks (in one unit) → the calibration."""
    if not ks:
        raise CalibrationError("no calibration walks yet")
    outliers = []
    if len(ks) >= 3:
        for i, k in enumerate(ks):
            others = np.median([x for j, x in enumerate(ks) if j != i])
            if abs(k / others - 1) > OUTLIER:
                outliers.append(i)
    kept = [k for i, k in enumerate(ks) if i not in outliers] or ks
    spread = float(np.std(kept, ddof=1)) if len(kept) > 1 else 0.0
    return CalibrationResult(float(np.median(kept)), unit, list(ks), spread, outliers)


def steps_from_imu(samples, config: PdrConfig | None = None) -> list:
    """Run the step detector over IMU samples; the detected steps."""
    det = StepDetector(config or PdrConfig())
    out = []
    for s in samples:
        step = det.push(s)
        if step is not None:
            out.append(step)
    return out


def amplitudes_from_imu(samples, config: PdrConfig | None = None) -> list[float]:
    """The detected steps' amplitudes."""
    return [st.amplitude for st in steps_from_imu(samples, config)]


# -- operator profiles ----------------------------------------------------------------------------
@dataclass
class Profile:
    name: str
    k: float = 0.45
    k_unit: str = "m/s2"
    misalignment_deg: float = 0.0  # body-to-sensor heading offset
    notes: str = ""
    walks: list[float] = field(default_factory=list)  # the K of each calibration walk

    def __post_init__(self) -> None:
        if not self.name.strip():
            raise CalibrationError("a profile needs a name")
        if not (self.k > 0 and math.isfinite(self.k)):
            raise CalibrationError(f"K must be a positive number, not {self.k}")
        if self.k_unit not in _ACC_UNITS:
            raise CalibrationError(f"acceleration unit must be one of {', '.join(_ACC_UNITS)}")


def profiles_path() -> Path:
    return config_dir() / "profiles.toml"


def load_profiles(path: Path | None = None) -> tuple[dict[str, Profile], str | None]:
    """All profiles and the active one's name; a broken file is an error, a missing one empty."""
    path = path or profiles_path()
    if not path.exists():
        return {}, None
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
        profiles = {name: Profile(name=name, **{k: v for k, v in p.items() if k != "name"})
                    for name, p in doc.get("profiles", {}).items()}
    except (tomllib.TOMLDecodeError, TypeError, OSError) as exc:
        raise CalibrationError(f"{path}: not a valid profiles file ({exc})") from None
    active = doc.get("active")
    return profiles, active if active in profiles else None


def save_profiles(profiles: dict[str, Profile], active: str | None, path: Path | None = None) -> Path:
    path = path or profiles_path()
    path.parent.mkdir(parents=True, exist_ok=True)

    def q(s: str) -> str:
        return '"' + s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'

    lines = [f"active = {q(active)}" if active else "", ""]
    for name, p in profiles.items():
        d = asdict(p)
        lines.append(f"[profiles.{q(name)}]")
        lines += [f"k = {d['k']!r}", f"k_unit = {q(d['k_unit'])}", f"misalignment_deg = {d['misalignment_deg']!r}",
                  f"notes = {q(d['notes'])}", f"walks = [{', '.join(repr(float(w)) for w in d['walks'])}]", ""]
    tmp = path.with_suffix(".tmp")
    tmp.write_text("\n".join(lines), encoding="utf-8")
    tmp.replace(path)
    return path


def calibrate_session(session, distance: float, pdr: PdrConfig, unit: str = "m/s2") -> Walk:
    """A recorded walk of known length → its calibration walk (steps detected afresh with the
    step detector ``pdr`` the session was recorded with)."""
    from fieldnav.core.messages import ImuSample

    imu = [m for m in session.inputs() if isinstance(m, ImuSample)]
    if not imu:
        raise CalibrationError(f"{session.path.name}: no IMU data to count steps in")
    steps = steps_from_imu(imu, pdr)
    walk = Walk(distance, tuple(st.amplitude for st in steps), unit, *_gait(steps))
    walk.k  # noqa: B018 - validates distance and step count now, with the operator's message
    return walk


def _gait(steps) -> tuple[float, float]:
    """(cadence in steps/s, circular standard deviation of the step headings in degrees)."""
    if len(steps) < 3:
        return float("nan"), float("nan")
    span = steps[-1].t - steps[0].t
    cadence = (len(steps) - 1) / span if span > 0 else float("nan")
    psi = np.array([st.psi for st in steps if math.isfinite(st.psi)])
    if len(psi) < 3:
        return cadence, float("nan")
    r = min(float(np.hypot(np.cos(psi).mean(), np.sin(psi).mean())), 1.0)
    return cadence, math.degrees(math.sqrt(-2.0 * math.log(max(r, 1e-12))))


def add_walk(name: str, k: float, unit: str, path: Path | None = None,
             activate: bool = True) -> tuple[Profile, CalibrationResult]:
    """Append a calibration walk to a profile (created if new), recompute its K, and make it
    the active profile (unless ``activate`` is False: the active one stays)."""
    profiles, active = load_profiles(path)
    prof = profiles.get(name) or Profile(name, k, unit)
    if prof.k_unit != unit:
        raise CalibrationError(f"profile {name} is calibrated in {prof.k_unit}, this walk in {unit}")
    prof.walks.append(k)
    res = combine_ks(prof.walks, unit)
    prof.k = res.k
    profiles[name] = prof
    save_profiles(profiles, name if activate else active, path)
    return prof, res

"""Typed records that flow through fieldnav.

Every sensor record carries ``t``: host time at receipt (monotonic seconds), the one clock the
pipeline orders by, and where the device has one, its own timestamp (``t_device``). Positions
are in the site's local ENU frame (metres) unless the field says lat/lon. Heading ``psi`` is
clockwise from north in radians (DESIGN.md §3); only ``fieldnav.core.orientation`` converts from the
Xsens ENU yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # w, x, y, z


@dataclass(frozen=True, slots=True)
class ImuSample:
    """One raw IMU sample: specific force (incl. gravity), rate of turn, magnetic field, orientation.

    ``quat`` rotates sensor-frame vectors into the ENU frame (Xsens default: yaw CCW from east).
    """

    t: float
    acc: Vec3  # m/s^2, sensor frame, including gravity
    gyr: Vec3  # rad/s, sensor frame
    mag: Vec3 | None = None  # arbitrary units (Xsens a.u.), sensor frame
    quat: Quat | None = None
    counter: int | None = None
    t_device: float | None = None  # SampleTimeFine / 10 kHz, seconds


@dataclass(frozen=True, slots=True)
class GnssFix:
    """A GNSS position fix. ``h_acc`` is what the receiver claims; DESIGN.md §5: do not trust it."""

    t: float
    lat: float
    lon: float
    height: float
    h_acc: float = float("nan")
    fix_type: int = 3  # u-blox fixType: 0 none, 2 2-D, 3 3-D, 4 GNSS+DR
    num_sv: int = 0
    t_device: float | None = None  # iTOW or seconds of day


@dataclass(frozen=True, slots=True)
class UwbRange:
    """A range to one anchor; ``anchor`` is where the tag says the anchor is (may be None)."""

    anchor_id: str
    range: float  # metres
    quality: int = 100
    anchor: Vec3 | None = None


@dataclass(frozen=True, slots=True)
class UwbRanges:
    """All ranges the tag reported in one measurement epoch."""

    t: float
    ranges: tuple[UwbRange, ...]
    t_device: float | None = None


@dataclass(frozen=True, slots=True)
class UwbPosition:
    """A position in the local frame: the tag's own PANS solution or our trilateration node."""

    t: float
    e: float
    n: float
    u: float = 0.0
    quality: int = 100
    sigma: float = float("nan")  # metres, 1-sigma horizontal, when the source estimates it
    source: str = "pans"


@dataclass(frozen=True, slots=True)
class Step:
    """A confirmed step. ``t`` is the step's event time (its acceleration peak), not detection time."""

    t: float
    length: float  # metres, Weinberg with the configured K
    psi: float  # heading at the step, clockwise from north, radians
    amplitude: float  # peak-valley of the dynamic acceleration magnitude, m/s^2
    index: int = 0
    t_detected: float = float("nan")

    @property
    def de(self) -> float:
        return self.length * math.sin(self.psi)

    @property
    def dn(self) -> float:
        return self.length * math.cos(self.psi)


@dataclass(frozen=True, slots=True)
class Motion:
    """A displacement increment handed to the estimators: a whole step or a fraction of one.

    The pipeline splits a step at the time of each absolute fix that falls inside it, so every
    back-end sees the position at the fix's own time (no half-step lag).
    """

    t: float
    length: float
    psi: float
    fraction: float = 1.0  # share of the step this increment is
    step_index: int = 0
    step_end: bool = True  # last piece of its step


@dataclass(frozen=True, slots=True)
class GroundTruth:
    """Simulator truth at 100 Hz."""

    t: float
    e: float
    n: float
    psi: float
    indoor: bool = False


@dataclass(frozen=True, slots=True)
class Estimate:
    """One estimator's output after a motion or measurement update."""

    t: float
    estimator: str
    e: float
    n: float
    cov: tuple[float, float, float]  # var_e, cov_en, var_n
    psi: float = float("nan")
    status: str = "ok"  # "init", "ok", "degraded"


class Decision(str, Enum):
    ACCEPTED = "accepted"
    REJECTED = "rejected"
    PROJECTED = "projected"


@dataclass(frozen=True, slots=True)
class Gating:
    """What an estimator (or the map constraint) did with one measurement, and why."""

    t: float
    estimator: str
    source: str  # "gnss", "uwb", "uwb:<anchor>", "state"
    decision: Decision
    reason: str = ""
    nis: float = float("nan")
    extra: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class RawBytes:
    """Bytes exactly as a device sent them, for recordings that keep the raw stream too."""

    t: float
    device: str
    data: bytes


SensorMessage = ImuSample | GnssFix | UwbRanges | UwbPosition

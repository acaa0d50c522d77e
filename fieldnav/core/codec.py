"""fieldnav records ↔ JSON-ready dicts, losslessly.

Python's JSON writes floats with the shortest repr that reads back to the same double, so a
recorded message decodes to exactly the message that was recorded, bit for bit: what makes a
replay reproduce its recording. JSON has no NaN, so non-finite floats become ``null`` and come
back as NaN.
"""

from __future__ import annotations

import dataclasses
import math
from enum import Enum

from fieldnav.core.messages import (
    Decision,
    Estimate,
    Gating,
    GnssFix,
    GroundTruth,
    ImuSample,
    Step,
    UwbPosition,
    UwbRange,
    UwbRanges,
)

TYPES = {cls.__name__: cls for cls in (ImuSample, GnssFix, UwbRanges, UwbPosition, GroundTruth, Step, Estimate, Gating)}
SENSOR_TYPES = ("ImuSample", "GnssFix", "UwbRanges", "UwbPosition")
_NAN_FIELDS = {"h_acc", "sigma", "t_detected", "psi", "nis", "range"}


def _plain(v):
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, Enum):
        return v.value
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if dataclasses.is_dataclass(v):
        return {f.name: _plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
    return v


def encode(obj) -> dict:
    """A message dataclass → a dict of JSON types."""
    return _plain(obj)


def _tuple(v):
    return tuple(v) if v is not None else None


def decode(type_name: str, d: dict):
    """The inverse of :func:`encode` for the record types fieldnav stores."""
    d = dict(d)
    for k in _NAN_FIELDS & d.keys():
        if d[k] is None:
            d[k] = math.nan
    if type_name == "ImuSample":
        for k in ("acc", "gyr", "mag", "quat"):
            d[k] = _tuple(d.get(k))
    elif type_name == "UwbRanges":
        d["ranges"] = tuple(decode("UwbRange", r) for r in d["ranges"])
    elif type_name == "UwbRange":
        d["anchor"] = _tuple(d.get("anchor"))
        return UwbRange(**d)
    elif type_name == "Estimate":
        d["cov"] = tuple(math.nan if c is None else c for c in d["cov"])
    elif type_name == "Gating":
        d["decision"] = Decision(d["decision"])
        d["extra"] = {k: math.nan if v is None else v for k, v in d.get("extra", {}).items()}
    return TYPES[type_name](**d)

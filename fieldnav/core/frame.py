"""The local ENU tangent plane every measurement and estimate lives in.

A pyproj topocentric pipeline (geodetic -> ECEF -> ENU at the site origin), never UTM: no
grid-north offset and no zone jumps (DESIGN.md §3). Both directions accept scalars or arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pyproj import Transformer


@dataclass(frozen=True)
class LocalFrame:
    """ENU frame anchored at (lat0, lon0, h0): degrees, degrees, metres above the ellipsoid."""

    lat0: float
    lon0: float
    h0: float = 0.0
    _tf: Transformer = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (-90.0 <= self.lat0 <= 90.0 and -180.0 <= self.lon0 <= 180.0):
            raise ValueError(f"ENU origin out of range: lat {self.lat0}, lon {self.lon0}")
        pipeline = (
            "+proj=pipeline +step +proj=unitconvert +xy_in=deg +xy_out=rad "
            "+step +proj=cart +ellps=WGS84 "
            f"+step +proj=topocentric +ellps=WGS84 +lat_0={self.lat0!r} +lon_0={self.lon0!r} "
            f"+h_0={self.h0!r}"
        )
        object.__setattr__(self, "_tf", Transformer.from_pipeline(pipeline))

    def to_enu(self, lat, lon, h=None):
        """Geodetic (deg, deg, m) -> (e, n, u) metres. ``h`` defaults to the origin height."""
        if h is None:
            h = np.full_like(np.asarray(lat, dtype=float), self.h0)
        e, n, u = self._tf.transform(lon, lat, h)
        return e, n, u

    def to_geodetic(self, e, n, u=None):
        """(e, n, u) metres -> (lat, lon, h). ``u`` defaults to 0 (the origin's height)."""
        if u is None:
            u = np.zeros_like(np.asarray(e, dtype=float))
        lon, lat, h = self._tf.transform(e, n, u, direction="INVERSE")
        return lat, lon, h

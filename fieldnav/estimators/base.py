"""The one small interface every back-end implements (ESKF here; FGO and PF plug in beside it).

The pipeline hands each estimator, in event-time order: :class:`Motion` increments (whole or
partial steps), GNSS fixes already converted to local ENU, UWB range sets and UWB positions.
Each update call returns the gating decisions it made; :meth:`Estimator.estimate` gives the
current position and covariance (``None`` until initialised).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

from fieldnav.messages import Estimate, GnssFix, Gating, Motion, UwbPosition, UwbRanges


@dataclass(frozen=True)
class EnuFix:
    """A GNSS fix in the local frame, with the original record for its metadata."""

    t: float
    e: float
    n: float
    raw: GnssFix


class Estimator(ABC):
    """Base of every back-end and baseline."""

    name: str = "estimator"

    def motion(self, m: Motion) -> list[Gating]:
        """Apply a PDR displacement increment."""
        return []

    def gnss(self, fix: EnuFix) -> list[Gating]:
        """Correct with a GNSS fix."""
        return []

    def uwb_ranges(self, msg: UwbRanges) -> list[Gating]:
        """Correct with UWB ranges to surveyed anchors (tight coupling)."""
        return []

    def uwb_position(self, pos: UwbPosition) -> list[Gating]:
        """Correct with a UWB position (trilateration node or the tag's PANS solution)."""
        return []

    @abstractmethod
    def estimate(self, t: float) -> Estimate | None:
        """Current estimate stamped ``t``, or None before initialisation."""

    def finish(self) -> list[Estimate]:
        """End of the stream: an offline back-end returns its whole answer here."""
        return []

"""Estimation back-ends behind one interface (:class:`~fieldnav.estimators.base.Estimator`)."""

from fieldnav.estimators.base import EnuFix, Estimator
from fieldnav.estimators.baselines import GnssRaw, PdrOnly, UwbLs
from fieldnav.estimators.eskf import Eskf, EskfConfig

__all__ = ["EnuFix", "Estimator", "Eskf", "EskfConfig", "GnssRaw", "PdrOnly", "UwbLs"]

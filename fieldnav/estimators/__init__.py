"""Estimation back-ends behind one interface (:class:`~fieldnav.estimators.base.Estimator`)."""

from fieldnav.estimators.base import EnuFix, Estimator
from fieldnav.estimators.baselines import GnssRaw, PdrOnly, UwbLs
from fieldnav.estimators.batch import BatchSmoother
from fieldnav.estimators.eskf import Eskf, EskfConfig
from fieldnav.estimators.fgo import Fgo
from fieldnav.estimators.graph import FgoConfig
from fieldnav.estimators.pf import ParticleFilter, PfConfig

__all__ = ["BatchSmoother", "EnuFix", "Eskf", "EskfConfig", "Estimator", "Fgo", "FgoConfig", "GnssRaw", "ParticleFilter",
           "PdrOnly", "PfConfig", "UwbLs"]

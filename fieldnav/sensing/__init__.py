"""Turning one sensor's data into something an estimator can use: pedestrian dead reckoning
(steps, Weinberg lengths), UWB ranging models and trilateration, the step-constant calibration
and the anchor survey.

May import: ``fieldnav.core``.
"""

"""fieldnav: the headless core (types, geodesy, site and map, PDR, UWB, estimators, pipeline,
simulator, evaluation, CLI). Imports neither Textual nor a serial port."""

__version__ = "0.1.0"

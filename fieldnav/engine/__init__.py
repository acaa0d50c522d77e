"""Running the estimators: the one pipeline (PDR, then every back-end), its settings, the
worker processes, replaying and simulating walks into it, and the field engine that pumps
devices, records and serves the app and live Foxglove.

May import: ``fieldnav.core``, ``fieldnav.sensing``, ``fieldnav.estimators``, ``fieldnav.simulator``
(simulated walks), ``fieldnav.io``.
"""

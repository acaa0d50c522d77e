"""The ``fieldnav`` command: its parser and one module per group of sub-commands (field work,
sessions, site, the Pi as a service).

May import: everything in fieldnav, ``drivers`` and ``screens``.
"""

SITE_HELP = "site file (default: the one given before the command, else the demo site)"

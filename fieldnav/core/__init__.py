"""The vocabulary every other part speaks: messages, frames and orientation, the site and its
map, paths, the JSON codec, progress lines.

May import: the standard library, numpy, shapely, pyproj and tomlkit — no other fieldnav package,
and never ``drivers`` or ``screens`` (tests/test_layout.py holds these rules).
"""

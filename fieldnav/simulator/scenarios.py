"""The paper's three scenarios as walks: hand-made on the demo site (maps/demo_site.toml); a
random world makes its own (:mod:`fieldnav.simulator.world`).

A walk is a list of waypoints ``(e, n, pause_s)`` in the site's ENU metres: the walker goes
straight from one to the next and stands ``pause_s`` seconds on arrival.
"""

from __future__ import annotations

Waypoint = tuple[float, float, float]

SCENARIOS = ("indoor", "outdoor", "seamless")

# Indoor: a square loop three times in the UWB building, around the two steel racks.
_LOOP = [(26.0, 4.0, 0.0), (26.0, 16.0, 0.0), (4.0, 16.0, 0.0), (4.0, 4.0, 0.0)]
INDOOR: list[Waypoint] = [(4.0, 4.0, 0.0)] + _LOOP + [_LOOP[-1][:2] + (4.0,)] + _LOOP + _LOOP

# Outdoor: façade sidewalks (two street canyons, the plaza's edges, a façade-lined alley), twice.
_OUT_LOOP = [
    (-5.0, -2.5, 0.0),  # north sidewalk along the West hall
    (36.0, -2.5, 0.0),  # past the Lab's front
    (85.0, -2.5, 3.0),  # along the East hall; wait to cross
    (85.0, -7.5, 0.0),
    (41.0, -7.5, 0.0),  # south sidewalk along the SE block
    (41.0, -33.0, 0.0),  # alley between the SE block and the plaza
    (-11.0, -33.0, 0.0),  # along the Library's north façade
    (-11.0, -7.5, 0.0),  # the plaza's west edge along the SW block
    (-50.0, -7.5, 3.0),  # south sidewalk along the SW block; wait to cross
    (-50.0, -2.5, 0.0),
]
OUTDOOR: list[Waypoint] = [(-50.0, -2.5, 0.0)] + _OUT_LOOP + _OUT_LOOP

# Seamless: along the street, through the Lab's doorway, two loops inside, out across the plaza.
SEAMLESS: list[Waypoint] = [
    (-45.0, -2.5, 0.0),
    (15.0, -2.5, 0.0),
    (15.0, 0.0, 0.0),  # doorway
    (15.0, 4.0, 0.0),
    *_LOOP[:1],
    *_LOOP[1:],
    (15.0, 4.0, 2.0),
    *_LOOP,
    (15.0, 4.0, 0.0),
    (15.0, 0.0, 0.0),  # doorway, on the way out
    (15.0, -2.5, 0.0),
    (36.0, -2.5, 0.0),
    (36.0, -20.0, 0.0),  # into the open plaza
    (5.0, -20.0, 0.0),
    (5.0, -7.5, 0.0),
]


# A calibration walk: 30 m straight along the north sidewalk, in the open (not a bench scenario).
LINE30 = [(-25.0, -2.5, 0.0), (5.0, -2.5, 0.0)]


def demo_routes() -> dict[str, list[Waypoint]]:
    """The demo site's routes by scenario (and the calibration line)."""
    return {"indoor": list(INDOOR), "outdoor": list(OUTDOOR), "seamless": list(SEAMLESS), "line30": list(LINE30)}


def waypoints(routes: dict[str, list[Waypoint]], scenario: str, repeat_to: float | None = None) -> list[Waypoint]:
    """Waypoints of a scenario; ``repeat_to`` (metres) repeats its loop until the walk is that long."""
    base = routes.get(scenario)
    if base is None:
        raise ValueError(f"unknown scenario {scenario!r}: choose one of {', '.join(SCENARIOS)}")
    if repeat_to is None:
        return list(base)
    out = list(base)
    while path_length(out) < repeat_to:
        # Walk back to the start and go round again (every scenario's loop is closed or nearly).
        out.extend(base)
    return out


def path_length(wps: list[Waypoint]) -> float:
    return sum(((b[0] - a[0]) ** 2 + (b[1] - a[1]) ** 2) ** 0.5 for a, b in zip(wps, wps[1:]))

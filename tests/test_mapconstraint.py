import numpy as np

from fieldnav.core.messages import Decision


def test_point_tests_match_shapely(demo_map):
    import shapely

    rng = np.random.default_rng(1)
    e, n = rng.uniform(-80, 100, 5000), rng.uniform(-80, 40, 5000)
    exact = shapely.contains_xy(demo_map.forbidden, e, n)
    assert np.array_equal(demo_map.forbidden_mask(e, n), exact)
    assert all(demo_map.is_forbidden(a, b) == x for a, b, x in zip(e[:300], n[:300], exact[:300]))


def test_allowed_building_is_free(demo_map):
    assert not demo_map.is_forbidden(15.0, 10.0)  # inside the Lab
    assert demo_map.is_forbidden(-30.0, 10.0)  # inside the West hall


def test_projection_lands_outside_at_nearest_boundary(demo_map):
    e, n = demo_map.nearest_admissible(-30.0, 1.0)  # 1 m inside the West hall's south façade
    assert not demo_map.is_forbidden(e, n)
    assert abs(e + 30.0) < 1e-3 and -0.5 < n < 0.0


def test_fix_decisions(demo_map):
    acc = demo_map.check_fix(1.0, 15.0, -5.0)
    assert acc.gating.decision is Decision.ACCEPTED and acc.sigma_scale == 1.0
    prj = demo_map.check_fix(1.0, -30.0, 2.0)
    assert prj.gating.decision is Decision.PROJECTED and prj.sigma_scale > 1.0
    assert not demo_map.is_forbidden(prj.e, prj.n) and "projected" in prj.gating.reason
    deep = demo_map.check_fix(1.0, -30.0, 12.0)
    assert deep.gating.decision is Decision.REJECTED
    from fieldnav.core.mapconstraint import MapConstraint

    rej = MapConstraint.__new__(MapConstraint)
    rej.__dict__.update(demo_map.__dict__, mode="reject")
    assert rej.check_fix(1.0, -30.0, 2.0).gating.decision is Decision.REJECTED


def test_state_projection_and_penalty(demo_map):
    e, n, g = demo_map.project_state(2.0, -30.0, 0.5)
    assert g is not None and g.decision is Decision.PROJECTED and not demo_map.is_forbidden(e, n)
    assert demo_map.project_state(2.0, 15.0, -5.0)[2] is None
    assert demo_map.penetration(-30.0, 2.0) > 1.9
    assert demo_map.penetration(15.0, -5.0) == 0.0
    assert abs(demo_map.facade_distance(15.0, -10.0) - 10.0) < 1.0


def test_steps_through_walls_are_found_and_doorways_let_them_pass(demo_site, demo_map):
    """The particle filter's wall test: exact (it agrees with the segment test against every
    wall) however the steps lie, and a step through the doorway is not through a wall."""
    import numpy as np

    from fieldnav.core.geometry import count_crossings

    rng = np.random.default_rng(4)
    walls = demo_site.wall_segments()
    for centre, spread, step in (((15, 5), 6.0, 0.8), ((20, -3), 30.0, 2.0), ((900, 900), 5.0, 0.7)):
        p = rng.normal(centre, spread, (3000, 2))
        q = p + rng.normal(0, step, (3000, 2))
        assert np.array_equal(demo_map.crossing_mask(p, q), count_crossings(p, q, walls) > 0)
    door = np.array([[15.0, -0.5]]), np.array([[15.0, 0.5]])  # through the Lab's doorway (x 14-16 on y = 0)
    beside = np.array([[12.0, -0.5]]), np.array([[12.0, 0.5]])  # through its wall
    assert not demo_map.crossing_mask(*door)[0] and demo_map.crossing_mask(*beside)[0]


def test_admissible_moments_slide_round_a_corner(demo_map):
    """Half a metre inside the SW block's north-east corner (its faces at e = -14 and n = -10),
    the moments of what lies outside keep the mass both east and north of the corner, where a
    truncation on the nearest face alone keeps only one side; nowhere near a building the
    Gaussian keeps its moments exactly."""
    mean, cov = np.array([-14.6, -10.6]), np.diag([9.0, 4.0])
    m, c = demo_map.admissible_moments(mean, cov)
    assert not demo_map.is_forbidden(*m)
    assert m[0] > mean[0] and m[1] > mean[1]  # east and north: out through both faces
    assert np.all(np.linalg.eigvalsh(c) > 0) and c[0, 1] < 0  # the L-shape: east or north
    m, c = demo_map.admissible_moments(np.array([20.0, -5.0]), np.diag([4.0, 1.0]))
    assert np.allclose(m, [20.0, -5.0]) and np.allclose(c, np.diag([4.0, 1.0]))
    assert demo_map.admissible_moments(np.array([-30.0, 15.0]), np.eye(2)) is None  # deep inside


def test_depth_inside_a_forbidden_building(demo_map):
    e = np.array([-30.0, -30.0, -30.0, 15.0])
    n = np.array([-1.0, 1.0, 5.0, 10.0])  # outside the West hall, 1 m and 5 m inside, in the Lab
    d = demo_map.depth_mask(e, n)
    assert d[0] == 0.0 and d[3] == 0.0
    assert abs(d[1] - 1.0) <= 0.5 and abs(d[2] - 5.0) <= 0.5


def test_inside_tests_are_exact_at_the_allowed_buildings_outline(demo_map):
    """A centimetre either side of the allowed building's outline the raster's cell centre
    answers for both sides: the wall rule asks there, and took a walker leaving for one
    already outside. (The demo Lab's outline lies on cell edges; a random world's does not.)"""
    import shapely

    from fieldnav.core.mapconstraint import MapConstraint
    from fieldnav.simulator import get_world

    site = get_world(4).site()
    mc = MapConstraint(site)
    poly = site.allowed.polygon
    ring, centre = poly.exterior, poly.centroid
    e, n = [], []
    for d in np.linspace(0.0, ring.length, 400, endpoint=False):
        p = ring.interpolate(d)
        v = np.array([centre.x - p.x, centre.y - p.y])
        v /= np.linalg.norm(v)
        for s in (0.03, -0.03):
            e.append(p.x + s * v[0])
            n.append(p.y + s * v[1])
    e, n = np.array(e), np.array(n)
    exact = shapely.contains_xy(poly, e, n) & ~shapely.contains_xy(mc.forbidden, e, n)
    assert exact.sum() > 300 and (~exact).sum() > 300
    assert np.array_equal(mc.allowed_mask(e, n), exact)
    assert [mc.building_at(a, b) == -1 for a, b in zip(e, n)] == list(exact)
    assert demo_map.building_at(-30.0, 10.0) == 1 and demo_map.building_at(15.0, -10.0) == 0
    assert demo_map.building_at(15.0, 10.0) == -1

import numpy as np
import pytest

from fieldnav.core.frame import LocalFrame
from fieldnav.core.orientation import (
    heading_from_quat,
    psi_to_enu_yaw,
    quat_from_euler_enu,
    wrap,
)


def test_enu_round_trip_scalar_and_array():
    f = LocalFrame(60.4556, 22.2843, 30.0)
    e, n, u = f.to_enu(60.4556, 22.2843, 30.0)
    assert abs(e) < 1e-6 and abs(n) < 1e-6 and abs(u) < 1e-6
    rng = np.random.default_rng(0)
    ee, nn, uu = rng.uniform(-2000, 2000, 50), rng.uniform(-2000, 2000, 50), rng.uniform(-10, 50, 50)
    lat, lon, h = f.to_geodetic(ee, nn, uu)
    e2, n2, u2 = f.to_enu(lat, lon, h)
    assert np.allclose(e2, ee, atol=1e-6) and np.allclose(n2, nn, atol=1e-6) and np.allclose(u2, uu, atol=1e-6)


def test_enu_axes_point_east_and_north():
    f = LocalFrame(45.0, 10.0)
    e, n, _ = f.to_enu(45.0, 10.001)
    assert e > 70 and abs(n) < 0.1  # one millidegree of longitude at 45°N is ~78.8 m east
    e, n, _ = f.to_enu(45.001, 10.0)
    assert n > 110 and abs(e) < 0.1


def test_bad_origin_is_refused():
    with pytest.raises(ValueError):
        LocalFrame(95.0, 0.0)


@pytest.mark.parametrize("psi_deg", [0, 30, 90, 135, 180, -90, -45])
def test_heading_from_xsens_enu_quaternion(psi_deg):
    psi = np.radians(psi_deg)
    q = quat_from_euler_enu(0.05, -0.08, psi_to_enu_yaw(psi))
    assert abs(wrap(heading_from_quat(q, "ENU") - psi)) < 1e-9


def test_heading_conventions_agree_across_frames():
    # Facing north-east (ψ = 45°): ENU yaw is +45° (CCW from east); NED yaw is +45° (CW from north).
    q_enu = quat_from_euler_enu(0.0, 0.0, np.radians(45))
    assert np.isclose(heading_from_quat(q_enu, "ENU"), np.radians(45))
    half = np.radians(45) / 2
    q_ned = np.array([np.cos(half), 0, 0, np.sin(half)])  # yaw +45° about NED down = CW from north
    assert np.isclose(heading_from_quat(q_ned, "NED"), np.radians(45))
    q_nwu = np.array([np.cos(-half), 0, 0, np.sin(-half)])  # NWU z up: CW is negative yaw
    assert np.isclose(heading_from_quat(q_nwu, "NWU"), np.radians(45))

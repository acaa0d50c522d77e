"""Orientation conventions, converted in exactly one place (DESIGN.md §3).

Estimators use heading ψ clockwise from north. The Xsens MTi reports a quaternion that rotates
sensor-frame vectors into its local frame: ENU by default (yaw counter-clockwise from east), or
NED / NWU when so configured. The body's forward axis is the sensor x axis.
"""

from __future__ import annotations

import math

import numpy as np


def wrap(angle):
    """Wrap an angle (or array) to [-π, π). A Python float stays a float (the hot paths)."""
    if isinstance(angle, float):
        return (angle + math.pi) % (2 * math.pi) - math.pi
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z); arrays of shape (..., 4) allowed."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def heading_from_quat(q, frame: str = "ENU"):
    """Heading ψ (clockwise from north, radians) of the sensor x axis.

    ``frame`` is the quaternion's reference frame as the Xsens XDI says: "ENU", "NED" or "NWU".
    Accepts one quaternion or an array of them.
    """
    if isinstance(q, tuple) and len(q) == 4:  # one sample (the 100 Hz path): plain floats, no numpy
        w, x, y, z = q
        c0, c1 = 1 - 2 * (y * y + z * z), 2 * (x * y + w * z)
        if frame == "ENU":
            return math.atan2(c0, c1)
        if frame == "NED":
            return math.atan2(c1, c0)
        if frame == "NWU":
            return math.atan2(-c1, c0)
        raise ValueError(f"unknown orientation frame {frame!r}")
    q = np.asarray(q, dtype=float)
    w, x, y, z = np.moveaxis(q, -1, 0)
    # First column of the rotation matrix: the sensor x axis expressed in the reference frame.
    c0 = 1 - 2 * (y * y + z * z)
    c1 = 2 * (x * y + w * z)
    if frame == "ENU":
        east, north = c0, c1
    elif frame == "NED":
        north, east = c0, c1
    elif frame == "NWU":
        north, east = c0, -c1
    else:
        raise ValueError(f"unknown orientation frame {frame!r}")
    psi = np.arctan2(east, north)
    return float(psi) if psi.ndim == 0 else psi


_TO_ENU = {  # quaternion of the rotation taking the named frame's axes onto ENU
    "ENU": (1.0, 0.0, 0.0, 0.0),
    "NED": (0.0, math.sqrt(0.5), math.sqrt(0.5), 0.0),  # (n, e, d) -> (e, n, u): 180° about (1, 1, 0)
    "NWU": (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)),  # (n, w, u) -> (e, n, u): +90° about up
}


def quat_to_enu(q: tuple[float, float, float, float], frame: str) -> tuple[float, float, float, float]:
    """Re-express a sensor→``frame`` quaternion as sensor→ENU, the one frame ImuSample carries."""
    try:
        a0, a1, a2, a3 = _TO_ENU[frame]
    except KeyError:
        raise ValueError(f"unknown orientation frame {frame!r}") from None
    b0, b1, b2, b3 = q
    return (a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3, a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1, a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0)


def quat_from_euler_enu(roll, pitch, yaw_enu) -> np.ndarray:
    """Quaternion (w, x, y, z) sensor→ENU from roll, pitch and yaw (yaw CCW from east), ZYX order."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw_enu) / 2), np.sin(np.asarray(yaw_enu) / 2)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        -1,
    )


def psi_to_enu_yaw(psi):
    """Heading clockwise from north → yaw counter-clockwise from east (the Xsens ENU convention)."""
    return wrap(math.pi / 2 - np.asarray(psi))

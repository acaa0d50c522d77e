"""Raw 100 Hz IMU of a chest-mounted MTi: specific force with gravity, rate of turn, magnetic
field and the AHRS orientation quaternion (ENU, yaw counter-clockwise from east).

The chest rides the centre of mass, which vaults over the stance leg as an inverted pendulum:
over a step of length s and duration T on a leg of length L it rises and falls by
L (1 - cos θ0), sin θ0 = s / 2L, and the leg's compliance at heel strike (double support)
smooths the pendulum's cusp into the acceleration peak a step detector sees. The peak-to-valley
amplitude therefore depends on leg, cadence and step length in the way a body does, not by a
Weinberg law: K is something calibration has to find. Shuffles at turns and doors barely move
the chest (missed steps); a door pushed open is an impact that looks like one (an extra step).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal
from scipy.ndimage import gaussian_filter1d

from fieldnav.core.orientation import quat_from_euler_enu, quat_to_matrix
from fieldnav.simulator.params import ImuParams, WalkParams
from fieldnav.simulator.walker import Walk, Walker

GRAVITY = 9.80665  # m/s2, standard gravity
# Earth's field, normalised as the MTi reports it (a.u.): a mid-latitude inclination.
_MAG_ENU = np.array([0.0, 15.5, -49.0]) / math.hypot(15.5, 49.0)


@dataclass
class ImuStream:
    t: np.ndarray  # sample times (device clock), s
    acc: np.ndarray  # (n, 3) m/s², sensor frame, with gravity
    gyr: np.ndarray  # (n, 3) rad/s
    mag: np.ndarray  # (n, 3) a.u.
    quat: np.ndarray  # (n, 4) w, x, y, z sensor -> ENU as the AHRS estimates it
    heading_error: np.ndarray  # (n,) rad: measured heading minus true body heading
    misalignment: float  # rad: the plate's yaw on this chest (part of heading_error)


def synth_imu(walk: Walk, walker: Walker, indoor: np.ndarray, steel: np.ndarray, misalign: float,
              p: ImuParams, wp: WalkParams, rng: np.random.Generator) -> ImuStream:
    """The IMU for a walk. ``indoor`` / ``steel`` (per 1/rate sample): inside a building, within
    3 m of steel; ``misalign`` (rad) is how the plate sits on this walker."""
    dt = 1.0 / p.rate
    t = np.arange(0.0, walk.duration, dt)
    n = len(t)
    a_v, a_f, phase, walking = _pendulum(t, walk, walker)
    a_v += _door_bumps(t, walk, wp, rng)
    a_l = walker.sway * np.sin(np.pi * phase) * walking
    psi_true = _smooth_heading(walk, t)
    u = lambda r: float(rng.uniform(*r))  # noqa: E731
    roll = math.radians(u(p.roll_amp_deg)) * np.sin(np.pi * phase) * walking
    pitch = math.radians(u(p.lean_deg)) + math.radians(u(p.pitch_amp_deg)) * np.sin(2 * np.pi * phase) * walking
    psi_sensor = psi_true + misalign
    q_true = quat_from_euler_enu(roll, pitch, np.pi / 2 - psi_sensor)
    r_true = quat_to_matrix(q_true)
    sp, cp = np.sin(psi_true), np.cos(psi_true)
    a_world = np.stack([a_f * sp + a_l * cp, a_f * cp - a_l * sp, a_v + GRAVITY], -1)
    vib = signal.sosfilt(signal.butter(2, 8.0, fs=p.rate, output="sos"), rng.normal(0, 1, (n, 3)), axis=0)
    vib *= walker.vibration / max(vib.std(), 1e-9)
    acc = (np.einsum("nji,nj->ni", r_true, a_world) + vib + rng.normal(0, p.acc_bias_sd, 3)
           + rng.normal(0, p.acc_noise, (n, 3)))
    # Rate of turn from the true attitude: R^T dR/dt = [ω]x.
    dr = np.gradient(r_true, dt, axis=0)
    w_skew = np.einsum("nji,njk->nik", r_true, dr)
    gyr = np.stack([w_skew[:, 2, 1], w_skew[:, 0, 2], w_skew[:, 1, 0]], -1)
    gyr += rng.normal(0, p.gyr_bias_sd, 3) + rng.normal(0, p.gyr_noise, (n, 3))
    # The AHRS heading: random-walk drift, white noise, magnetic excursions near steel.
    drift_sd = math.radians(u(p.drift_deg_per_min)) * math.sqrt(dt / 60.0)
    drift = np.cumsum(drift_sd * rng.normal(0, 1, n))
    mag_exc = _magnetic_excursions(t, indoor, steel, p, rng)
    white = math.radians(p.heading_noise_deg) * rng.normal(0, 1, n)
    heading_error = drift + mag_exc + white
    psi_meas = psi_sensor + heading_error
    quat = quat_from_euler_enu(roll, pitch, np.pi / 2 - psi_meas)
    # The field the AHRS saw: consistent with the heading it reports (a disturbed field rotates it).
    r_meas = quat_to_matrix(quat)
    mag = np.einsum("nji,j->ni", r_meas, _MAG_ENU) + rng.normal(0, 0.005, (n, 3))
    return ImuStream(t, acc, gyr, mag, quat, heading_error + misalign, misalign)


def _pendulum(t: np.ndarray, walk: Walk, walker: Walker):
    """Vertical and forward acceleration of the centre of mass vaulting over each stance leg."""
    dt = t[1] - t[0]
    L = walker.leg
    h = np.zeros_like(t)
    x_acc = np.zeros_like(t)
    phase = np.zeros_like(t)
    walking = np.zeros(len(t), bool)
    for k in range(len(walk.length)):
        t0, t1 = walk.t_start[k], walk.t_end[k]
        i0, i1 = np.searchsorted(t, [t0, t1])
        if i1 <= i0:
            continue
        tau = (t[i0:i1] - t0) / (t1 - t0)
        th0 = math.asin(min(walk.length[k] / (2 * L), 0.7))
        th = -th0 + 2 * th0 * tau
        w = 2 * th0 / (t1 - t0)
        h[i0:i1] = L * (np.cos(th) - 1.0)
        x_acc[i0:i1] = L * np.sin(th) * w * w
        phase[i0:i1] = k + tau
        walking[i0:i1] = True
    # Standing: the chest is upright (h = 0); the leg's compliance smooths every transition.
    sigma = walker.double_support / dt
    h = gaussian_filter1d(h, sigma, mode="nearest")
    a_v = np.gradient(np.gradient(h, dt), dt)
    a_f = gaussian_filter1d(x_acc, sigma, mode="nearest")
    return a_v, a_f, phase, walking


def _door_bumps(t: np.ndarray, walk: Walk, wp: WalkParams, rng: np.random.Generator) -> np.ndarray:
    """A door pushed open: a short impact between steps near a doorway."""
    out = np.zeros_like(t)
    door_steps = np.flatnonzero(walk.door)
    if not len(door_steps):
        return out
    # One chance per passage: runs of consecutive door steps.
    starts = door_steps[np.concatenate([[True], np.diff(door_steps) > 1])]
    for k in starts:
        if rng.random() < wp.bump_rate:
            tb = walk.t_start[k] + rng.uniform(0.2, 0.8) * (walk.t_end[k] - walk.t_start[k])
            out += rng.uniform(3.0, 7.0) * np.exp(-0.5 * ((t - tb) / 0.03) ** 2)
    return out


def _smooth_heading(walk: Walk, t: np.ndarray) -> np.ndarray:
    """Body heading: the step chord headings, unwrapped and eased over ~half a second."""
    psi = np.unwrap(np.concatenate([[walk.psi[0]], walk.psi]))
    mid = np.concatenate([[0.0], 0.5 * (walk.t_start + walk.t_end)])
    h = np.interp(t, mid, psi)
    win = max(1, int(0.5 / (t[1] - t[0])))
    kernel = np.ones(win) / win
    padded = np.concatenate([np.full(win, h[0]), h, np.full(win, h[-1])])
    return np.convolve(padded, kernel, mode="same")[win:-win]


def _magnetic_excursions(t: np.ndarray, indoor: np.ndarray, steel: np.ndarray, p: ImuParams,
                         rng: np.random.Generator) -> np.ndarray:
    """Heading excursions of 5-15° lasting tens of seconds: mostly near steel, some indoors,
    rarely outdoors (parked cars)."""
    out = np.zeros_like(t)
    dt = t[1] - t[0]
    rate = np.where(steel, p.mag_rate_steel, np.where(indoor, rng.uniform(*p.mag_rate_indoor), p.mag_rate_outdoor))
    starts = np.flatnonzero(rng.random(len(t)) < rate * dt)
    busy_until = -math.inf
    for s in starts:
        if t[s] < busy_until:
            continue
        dur = rng.uniform(*p.mag_duration)
        busy_until = t[s] + dur
        amp = math.radians(rng.uniform(*p.mag_amp_deg)) * rng.choice([-1.0, 1.0])
        m = (t >= t[s]) & (t < t[s] + dur)
        out[m] += amp * np.sin(np.pi * (t[m] - t[s]) / dur) ** 2
    return out

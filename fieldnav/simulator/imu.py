"""Raw 100 Hz IMU of a chest-mounted MTi: specific force with gravity, rate of turn, magnetic
field and the AHRS orientation quaternion (ENU, yaw counter-clockwise from east).

The vertical acceleration swings from a valley mid-step to a peak at each heel strike, with a
peak–valley amplitude that follows Weinberg for the walker's true K, a per-walk scale error and
a per-step model error, so a PDR calibrated for K sees exactly the errors DESIGN.md §5 lists.
Missed steps are swings too shallow to detect; extra steps are spurious double bumps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from fieldnav.orientation import quat_from_euler_enu, quat_to_matrix
from fieldnav.pdr import G
from fieldnav.simulator.params import ImuParams, WalkParams
from fieldnav.simulator.walker import Walk

# Earth's field at the demo site (Turku), normalised as the MTi reports it (a.u.).
_MAG_ENU = np.array([0.0, 15.5, -49.0]) / math.hypot(15.5, 49.0)


@dataclass
class ImuStream:
    t: np.ndarray  # sample times (device clock), s
    acc: np.ndarray  # (n, 3) m/s², sensor frame, with gravity
    gyr: np.ndarray  # (n, 3) rad/s
    mag: np.ndarray  # (n, 3) a.u.
    quat: np.ndarray  # (n, 4) w, x, y, z sensor -> ENU as the AHRS estimates it
    heading_error: np.ndarray  # (n,) rad: measured heading minus true body heading
    k_true: float
    walk_scale: float
    missed: np.ndarray  # (k,) bool per true step
    extra: np.ndarray


def synth_imu(walk: Walk, indoor_at, p: ImuParams, wp: WalkParams, rng: np.random.Generator) -> ImuStream:
    """Synthesise the IMU for a walk; ``indoor_at(t)`` tells whether the walker is inside."""
    dt = 1.0 / p.rate
    t = np.arange(0.0, walk.duration, dt)
    n = len(t)
    k_true = rng.uniform(*p.k_true)
    walk_scale = rng.normal(1.0, p.walk_scale_sd)
    model_sd = rng.uniform(*p.model_error)
    nstep = len(walk.length)
    # Amplitude that makes K_true * ΔA^(1/4) * scale * (1 + ε) equal the true length.
    eps = rng.normal(0.0, model_sd, nstep)
    amp = (walk.length / (k_true * walk_scale * (1 + eps))) ** 4
    hard = walk.turn | walk.door
    rate_mult = np.where(hard, wp.turn_door_factor, 1.0)
    missed = rng.random(nstep) < wp.miss_rate * rate_mult
    extra = ~missed & (rng.random(nstep) < wp.extra_rate * rate_mult)
    a_v = _vertical(t, walk, amp, missed, extra)
    # Continuous gait phase (steps) for sway; amplitude envelope for horizontal components.
    phase = np.interp(t, np.concatenate([[walk.t_start[0]], walk.t_end]), np.arange(nstep + 1.0))
    walking = (t > walk.t_start[0]) & (t < walk.t_end[-1]) & (np.abs(a_v) > 1e-9)
    env = np.interp(t, walk.t_end, amp) * walking
    a_f = 0.25 * env * np.sin(2 * np.pi * phase)
    a_l = 0.12 * env * np.sin(np.pi * phase)
    psi_true = _smooth_heading(walk, t)
    # True sensor attitude: body heading + misalignment; gait sway in roll and pitch.
    misalign = math.radians(rng.uniform(*p.misalignment_deg)) * rng.choice([-1.0, 1.0])
    roll = math.radians(p.roll_amp_deg) * np.sin(np.pi * phase) * walking
    pitch = math.radians(p.lean_deg) + math.radians(p.pitch_amp_deg) * np.sin(2 * np.pi * phase) * walking
    psi_sensor = psi_true + misalign
    q_true = quat_from_euler_enu(roll, pitch, np.pi / 2 - psi_sensor)
    r_true = quat_to_matrix(q_true)
    sp, cp = np.sin(psi_true), np.cos(psi_true)
    a_world = np.stack([a_f * sp + a_l * cp, a_f * cp - a_l * sp, a_v + G], -1)
    vib = signal.sosfilt(signal.butter(2, 8.0, fs=p.rate, output="sos"), rng.normal(0, 1, (n, 3)), axis=0)
    vib *= p.body_vibration / max(vib.std(), 1e-9)
    acc = np.einsum("nji,nj->ni", r_true, a_world) + vib + rng.normal(0, p.acc_noise, (n, 3))
    # Rate of turn from the true attitude: R^T dR/dt = [ω]x.
    dr = np.gradient(r_true, dt, axis=0)
    w_skew = np.einsum("nji,njk->nik", r_true, dr)
    gyr = np.stack([w_skew[:, 2, 1], w_skew[:, 0, 2], w_skew[:, 1, 0]], -1)
    gyr += rng.normal(0, p.gyr_bias_sd, 3) + rng.normal(0, p.gyr_noise, (n, 3))
    # The AHRS heading: drift (random walk, faster indoors), white noise, magnetic excursions.
    indoor = indoor_at(t)
    rw_sd = np.where(indoor, math.radians(rng.uniform(*p.drift_indoor_deg)), math.radians(p.drift_outdoor_deg))
    drift = np.cumsum(rw_sd * math.sqrt(dt / 60.0) * rng.normal(0, 1, n))
    mag_exc = _magnetic_excursions(t, indoor, p, rng)
    white = math.radians(p.heading_noise_deg) * rng.normal(0, 1, n)
    heading_error = drift + mag_exc + white
    psi_meas = psi_sensor + heading_error
    quat = quat_from_euler_enu(roll, pitch, np.pi / 2 - psi_meas)
    # The field the AHRS saw: consistent with the heading it reports (a disturbed field rotates it).
    r_meas = quat_to_matrix(quat)
    mag = np.einsum("nji,j->ni", r_meas, _MAG_ENU) + rng.normal(0, 0.005, (n, 3))
    return ImuStream(t, acc, gyr, mag, quat, heading_error + misalign, k_true, walk_scale, missed, extra)


def _vertical(t: np.ndarray, walk: Walk, amp: np.ndarray, missed: np.ndarray, extra: np.ndarray) -> np.ndarray:
    """Vertical acceleration: half-cosine swings through (valley mid-step, peak at heel strike)."""
    kt: list[float] = [0.0]
    kv: list[float] = [0.0]
    prev_end = -math.inf
    for k in range(len(amp)):
        a = amp[k] * (0.12 if missed[k] else 1.0)
        t0, t1 = walk.t_start[k], walk.t_end[k]
        if t0 - prev_end > 0.3:  # starting from rest: settle, then the first swing
            kt += [prev_end + 0.25, t0] if math.isfinite(prev_end) else [t0]
            kv += [0.0, 0.0] if math.isfinite(prev_end) else [0.0]
        if extra[k]:
            q = (t1 - t0) / 4
            kt += [t0 + q, t0 + 2 * q, t0 + 3 * q]
            kv += [-0.45 * a * 0.8, 0.55 * a * 0.8, -0.45 * a * 0.8]
        else:
            kt.append(0.5 * (t0 + t1))
            kv.append(-0.45 * a)
        kt.append(t1)
        kv.append(0.55 * a)
        prev_end = t1
    kt += [prev_end + 0.25, t[-1] + 1.0]
    kv += [0.0, 0.0]
    kt_a, kv_a = np.array(kt), np.array(kv)
    i = np.clip(np.searchsorted(kt_a, t, side="right") - 1, 0, len(kt_a) - 2)
    u = (t - kt_a[i]) / np.maximum(kt_a[i + 1] - kt_a[i], 1e-9)
    return kv_a[i] + (kv_a[i + 1] - kv_a[i]) * (1 - np.cos(np.pi * np.clip(u, 0, 1))) / 2


def _smooth_heading(walk: Walk, t: np.ndarray) -> np.ndarray:
    """Body heading: the step chord headings, unwrapped and eased over ~half a second."""
    psi = np.unwrap(np.concatenate([[walk.psi[0]], walk.psi]))
    mid = np.concatenate([[0.0], 0.5 * (walk.t_start + walk.t_end)])
    h = np.interp(t, mid, psi)
    win = max(1, int(0.5 / (t[1] - t[0])))
    kernel = np.ones(win) / win
    padded = np.concatenate([np.full(win, h[0]), h, np.full(win, h[-1])])
    return np.convolve(padded, kernel, mode="same")[win:-win]


def _magnetic_excursions(t: np.ndarray, indoor: np.ndarray, p: ImuParams, rng: np.random.Generator) -> np.ndarray:
    """Heading excursions of 5–15° lasting tens of seconds, near steel (indoors)."""
    out = np.zeros_like(t)
    dt = t[1] - t[0]
    starts = np.flatnonzero(indoor & (rng.random(len(t)) < p.mag_rate_indoor * dt))
    for s in starts:
        dur = rng.uniform(*p.mag_duration)
        amp = math.radians(rng.uniform(*p.mag_amp_deg)) * rng.choice([-1.0, 1.0])
        m = (t >= t[s]) & (t < t[s] + dur)
        out[m] += amp * np.sin(np.pi * (t[m] - t[s]) / dur) ** 2
    return out

"""Every simulator parameter, in one documented place (DESIGN.md §5).

Ranges are drawn once per walk from the seeded generator (so two seeds are two different
walkers, receivers and buildings' moods); fixed numbers are the published magnitudes the
design notes give. Changing a default here changes what every benchmark means: do it only to
model the world better, never to make an estimator look good.
"""

from __future__ import annotations

from dataclasses import dataclass, field

Range = tuple[float, float]  # drawn uniformly per walk


@dataclass
class WalkParams:
    cadence_mean: float = 1.9  # steps/s, per-walk mean ~ N(cadence_mean, cadence_sd)
    cadence_sd: float = 0.15
    interval_jitter: float = 0.05  # step-to-step interval jitter (fraction)
    speed_mean: float = 1.3  # m/s
    speed_sd: float = 0.08
    length_jitter: float = 0.03  # true step-length variation (fraction)
    stand_start: float = 3.0  # s standing still before walking
    door_radius: float = 2.5  # m around a doorway where the walker slows and stumbles
    door_slowdown: float = 0.8  # step length factor at doorways
    turn_threshold_deg: float = 30.0  # heading change that makes a step a "turn" step
    turn_slowdown: float = 0.85
    miss_rate: float = 0.015  # steps the IMU barely sees (1–3 %)
    extra_rate: float = 0.015  # spurious extra bumps (1–3 %)
    turn_door_factor: float = 3.0  # miss/extra rates multiply by this at turns and doors


@dataclass
class ImuParams:
    rate: float = 100.0  # Hz
    k_true: Range = (0.40, 0.50)  # Weinberg K of this walker (m/s² unit)
    walk_scale_sd: float = 0.07  # per-walk step-scale error N(1, sd): what calibration removes
    model_error: Range = (0.03, 0.05)  # per-step Weinberg model error (fraction of length)
    misalignment_deg: Range = (2.0, 10.0)  # constant body misalignment, random sign
    drift_indoor_deg: Range = (0.5, 1.0)  # heading random walk, deg per sqrt(minute)
    drift_outdoor_deg: float = 0.2
    heading_noise_deg: float = 0.3  # white heading noise of the AHRS
    mag_rate_indoor: float = 1 / 60.0  # magnetic excursions per second indoors (near steel)
    mag_amp_deg: Range = (5.0, 15.0)
    mag_duration: Range = (15.0, 45.0)  # s ("tens of seconds")
    acc_noise: float = 0.02  # m/s² white (MTi-300 class)
    body_vibration: float = 0.15  # m/s², soft tissue and clothing, low-passed
    gyr_noise: float = 0.005  # rad/s
    gyr_bias_sd: float = 0.002  # rad/s per axis, constant per walk
    roll_amp_deg: float = 2.0  # gait sway at stride frequency
    pitch_amp_deg: float = 1.5  # gait bob at step frequency
    lean_deg: float = 4.0
    latency: Range = (0.001, 0.003)  # host receipt delay, s


@dataclass
class GnssParams:
    rate: float = 5.0  # Hz (1–10)
    base_sigma: Range = (1.0, 1.3)  # m per axis, first-order Gauss–Markov
    base_tau: Range = (60.0, 300.0)  # s
    white_sigma: Range = (0.05, 0.1)  # m
    facade_sigma: Range = (3.0, 10.0)  # m horizontal RMS of multipath at a façade
    facade_tau: Range = (10.0, 30.0)  # s: multipath decorrelates as the walker moves
    facade_near: float = 3.0  # m: full exposure at or below this façade distance
    facade_far: float = 12.0  # m: no multipath beyond this
    jump_rate: float = 1 / 45.0  # jumps per second at full exposure
    jump_size: Range = (5.0, 30.0)  # m
    jump_duration: Range = (1.0, 8.0)  # s ("several epochs")
    jump_into_building: float = 0.7  # share of jumps thrown toward the nearest footprint
    indoor_availability: float = 0.3  # chance of any fix per epoch deep indoors
    indoor_sigma: Range = (8.0, 25.0)  # m, wild indoor fixes
    indoor_tau: float = 20.0
    dropout: float = 0.01  # outdoor epochs without a fix
    h_acc_outdoor: Range = (0.7, 1.6)  # reported hAcc: drawn independently, optimistic
    h_acc_indoor: Range = (2.0, 5.0)
    antenna_height: float = 1.3  # m above ground
    latency: Range = (0.04, 0.08)  # s from epoch to host receipt


@dataclass
class UwbParams:
    rate: float = 10.0  # Hz
    max_anchors: int = 4  # the DWM1001 tag ranges to at most 4
    max_range: float = 35.0  # m
    max_walls: int = 2  # more walls in the way and the anchor is not heard
    tag_height: float = 1.3  # chest
    los_sigma: Range = (0.03, 0.1)  # m
    anchor_bias_sd: float = 0.05  # m, constant per anchor
    nlos_soft_mean: float = 0.4  # m, Exp mean per wall
    nlos_hard_share: float = 0.3  # share of NLOS time on a reflected path
    nlos_hard: Range = (0.5, 3.0)  # m excess on a reflected path
    nlos_tau: float = 1.0  # s correlation of the NLOS excess (geometry changes slowly)
    nlos_sigma_factor: float = 2.0
    body_angle_deg: float = 110.0  # anchor this far behind the wearer's heading is shadowed
    body_mean: float = 0.3  # m, Exp mean
    body_share: float = 0.7
    dropout: float = 0.015
    outlier: float = 0.004
    latency: Range = (0.01, 0.03)


@dataclass
class SimParams:
    """All of the simulator's knobs."""

    walk: WalkParams = field(default_factory=WalkParams)
    imu: ImuParams = field(default_factory=ImuParams)
    gnss: GnssParams = field(default_factory=GnssParams)
    uwb: UwbParams = field(default_factory=UwbParams)

"""Every parameter of the simulated world, with the range it is drawn from and where that comes from.

A world seed draws each ``Range`` uniformly once (one site, one walker, one receiver, one
building's radio conditions); fixed numbers are device or physics magnitudes. The estimators
never see any of it: they get a lossy site file and the sensor messages, nothing else.
Changing a range here changes what every benchmark means: do it only to model the world
better, never to make an estimator look good. Sources are given per field: "DESIGN §5" is
../shared/DESIGN.md, which collects published magnitudes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

Range = tuple[float, float]  # drawn uniformly per world (or per walker)


@dataclass
class SiteParams:
    """The procedural site (DESIGN §5: blocks, heights, streets 8-30 m, a UWB building 20-60 m)."""

    street_width: Range = (8.0, 30.0)  # m, facade to facade (DESIGN §5)
    block_width: Range = (40.0, 80.0)  # m along the street: European city blocks
    block_depth: Range = (35.0, 65.0)  # m
    height: Range = (6.0, 40.0)  # m: two to twelve storeys
    split_chance: float = 0.4  # a block holds two buildings with an alley between them
    alley: Range = (3.0, 6.0)  # m
    uwb_size: Range = (20.0, 60.0)  # m across (DESIGN §5)
    uwb_height: Range = (5.0, 12.0)  # m: one to three storeys
    anchors: tuple[int, int] = (4, 8)  # DESIGN §5
    anchor_spacing: float = 25.0  # m of wall per anchor at most: coverage an installer plans for
    anchor_height: Range = (2.2, 3.0)  # m above the floor: on walls under the ceiling
    anchor_survey_sd: float = 0.03  # m: a total-station survey's error in the site file
    door_width: Range = (1.6, 2.6)  # m
    interior_walls: tuple[int, int] = (1, 4)
    pillars: tuple[int, int] = (0, 6)  # concrete, 0.4-0.6 m square, never in the map
    shelves: tuple[int, int] = (0, 3)  # steel shelving, never in the map
    # The map is not the world: OSM footprints are offset and rotated (DESIGN §5: 0.3-2 m).
    map_offset: Range = (0.3, 2.0)  # m per building
    map_rotation_deg: float = 1.5  # +- per building
    map_wall_missing: float = 0.35  # chance an interior wall is missing from the site file
    sidewalk: Range = (1.8, 3.2)  # m from the facade the walker keeps


@dataclass
class WalkParams:
    """The walker: an inverted-pendulum gait, not Weinberg (DESIGN §5)."""

    leg_length: Range = (0.80, 1.00)  # m (DESIGN §5)
    cadence: Range = (1.6, 2.1)  # Hz per walker (DESIGN §5)
    # Step length s = L (a + b f) per walker (gait studies: step length grows with cadence and leg
    # length; a, b chosen so 1.6-2.1 Hz gives 0.55-0.85 m for these legs).
    stride_a: Range = (0.28, 0.38)
    stride_b: Range = (0.20, 0.26)
    cadence_jitter: Range = (0.02, 0.05)  # step-to-step interval variation (fraction)
    length_jitter: Range = (0.02, 0.05)  # step-to-step length variation beyond the cadence relation
    double_support: Range = (0.05, 0.08)  # s: the smoothing of the pendulum's heel-strike cusp
    stand_start: float = 3.0  # s standing still before walking
    door_radius: float = 2.5  # m around a doorway where the walker slows (doors, thresholds)
    door_cadence: float = 0.85  # cadence factor at doorways and turns
    turn_threshold_deg: float = 30.0
    shuffle_chance: float = 0.25  # a turn or door passage starts with a shuffle (a tiny step)
    bump_rate: float = 0.3  # per door passage: an impact (door push) that looks like a step
    chest_vibration: Range = (0.08, 0.25)  # m/s2: clothing and soft tissue, low-passed
    sway: Range = (0.2, 0.6)  # m/s2 lateral sway at stride frequency


@dataclass
class ImuParams:
    """MTi-300 on a chest plate (Xsens MTi-300 datasheet magnitudes; DESIGN §5 for heading)."""

    rate: float = 100.0  # Hz
    acc_noise: float = 0.01  # m/s2 (MTi-300: 60 ug/sqrt(Hz) at 100 Hz is ~0.006)
    acc_bias_sd: float = 0.02  # m/s2 per axis, constant per walk
    gyr_noise: float = 0.002  # rad/s (0.01 deg/s/sqrt(Hz) at 100 Hz)
    gyr_bias_sd: float = 0.001  # rad/s
    misalignment_deg: float = 10.0  # +-: how the plate sits on this person's chest (DESIGN §5)
    drift_deg_per_min: Range = (0.5, 1.0)  # heading random walk (DESIGN §5)
    heading_noise_deg: float = 0.2
    mag_rate_indoor: Range = (1 / 120.0, 1 / 40.0)  # excursions per second indoors
    mag_rate_steel: float = 1 / 10.0  # per second within 3 m of steel
    mag_rate_outdoor: float = 1 / 300.0  # parked cars, street furniture
    mag_amp_deg: Range = (5.0, 15.0)  # DESIGN §5
    mag_duration: Range = (10.0, 40.0)  # s ("tens of seconds")
    roll_amp_deg: Range = (1.0, 3.0)
    pitch_amp_deg: Range = (0.8, 2.0)
    lean_deg: Range = (-3.0, 8.0)
    latency: Range = (0.001, 0.004)  # s host receipt delay over USB


@dataclass
class GnssParams:
    """A ZED-F9P without RTK, from satellites and the world's buildings (DESIGN §5)."""

    rate: float = 5.0  # Hz (1-10)
    satellites: tuple[int, int] = (24, 38)  # above a 10 deg mask, GPS+Galileo+GLONASS+BeiDou
    mask_deg: float = 10.0
    antenna_height: float = 1.35  # m: chest plate
    atmos_sigma: Range = (0.4, 1.2)  # m per satellite, slow (iono/tropo residuals, orbit, clock)
    atmos_tau: Range = (60.0, 400.0)  # s
    code_noise: Range = (0.2, 0.5)  # m at zenith, grows as 1/sin(elevation)
    los_multipath: Range = (0.2, 1.0)  # m near facades on direct signals
    multipath_tau: Range = (2.0, 10.0)  # s
    reflect_chance: Range = (0.3, 0.8)  # a blocked satellite is tracked through a facade reflection
    reflect_range: float = 40.0  # m: farther facades reflect too weakly to be tracked
    indoor_penetration: Range = (0.3, 0.7)  # chance per satellite near a wall indoors
    indoor_depth: float = 3.0  # m: penetration falls off with depth indoors
    indoor_excess: Range = (2.0, 20.0)  # m extra path through walls and floors
    raim_sigma: float = 3.0  # m: the receiver's own residual test
    rx_smoothing: Range = (0.5, 2.0)  # s: the receiver's navigation filter
    h_acc_factor: Range = (0.4, 0.8)  # reported hAcc / HDOP x residual RMS: optimistic
    dropout: float = 0.01
    latency: Range = (0.03, 0.09)  # s from epoch to host receipt


@dataclass
class UwbParams:
    """DWM1001 tag and anchors in the world's walls (DESIGN §5, hanyang_static real ranges)."""

    rate: float = 10.0  # Hz
    max_anchors: int = 4  # the DWM1001 tag ranges to at most 4 (DWM1001 datasheet)
    max_range: Range = (30.0, 50.0)  # m indoors (DWM1001: about 60 m line of sight)
    max_loss: float = 7.0  # attenuation units beyond which an anchor is not heard
    tag_height: Range = (1.2, 1.45)  # m: chest
    los_sigma: Range = (0.03, 0.1)  # m (DESIGN §5)
    # Range-dependent bias of real DWM1001 ranges (hanyang_static, LOS, 1 m height): metres at
    # 2, 10, 20, 30 m; a world scales it (antenna delay calibration differs per unit).
    bias_curve: tuple[tuple[float, float], ...] = ((2.0, -0.07), (10.0, 0.08), (20.0, 0.21), (30.0, 0.23))
    bias_scale: Range = (0.5, 1.5)
    anchor_bias_sd: float = 0.05  # m (DESIGN §5)
    drywall_excess: Range = (0.3, 0.6)  # m, Exp mean per drywall crossing (DESIGN §5)
    hard_excess: Range = (0.5, 3.0)  # m per concrete/steel/exterior crossing (DESIGN §5)
    nlos_tau: Range = (0.5, 4.0)  # s: how long an excess holds as the walker moves
    body_angle_deg: Range = (100.0, 135.0)  # anchor this far off the heading is behind the torso
    body_excess: Range = (0.15, 0.5)  # m, Exp mean
    passer_rate: float = 1 / 90.0  # per anchor per second: a passer-by in the line of sight
    passer_duration: Range = (1.0, 4.0)  # s
    dropout: Range = (0.01, 0.03)  # DESIGN §5
    outlier: Range = (0.0, 0.005)  # DESIGN §5
    latency: Range = (0.01, 0.03)


@dataclass
class SimParams:
    """All of the simulator's knobs."""

    site: SiteParams = field(default_factory=SiteParams)
    walk: WalkParams = field(default_factory=WalkParams)
    imu: ImuParams = field(default_factory=ImuParams)
    gnss: GnssParams = field(default_factory=GnssParams)
    uwb: UwbParams = field(default_factory=UwbParams)


# Attenuation (UWB) and NLOS class of each material the world builds with.
MATERIALS = {
    "drywall": (1.0, "soft"),
    "glass": (1.5, "soft"),
    "brick": (3.0, "hard"),
    "concrete": (3.5, "hard"),
    "steel": (3.5, "hard"),
    "exterior": (4.0, "hard"),
    "person": (1.0, "soft"),
}

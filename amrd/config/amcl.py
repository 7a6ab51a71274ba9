"""AMCL (seed §2.3, §4.3; parameter names follow ROS amcl)."""

from __future__ import annotations

from typing import Literal

from pydantic import model_validator

from .base import Field, Section


class InitialPose(Section):
    x_m: float = Field(0.0, description="initial x in map (m); the seed starts at the map origin")
    y_m: float = Field(0.0, description="initial y in map (m)")
    theta_rad: float = Field(0.0, description="initial heading (rad)")
    sigma_xy_m: float = Field(0.25, gt=0, description="initial position std dev (m)")
    sigma_theta_rad: float = Field(0.2, gt=0, description="initial heading std dev (rad)")


class AmclConfig(Section):
    min_particles: int = Field(500, ge=10, description="KLD lower bound on the particle count")
    max_particles: int = Field(5000, ge=10, description="KLD upper bound on the particle count")
    kld_err: float = Field(0.01, gt=0, lt=1, description="KLD bound on the approximation error")
    kld_z: float = Field(0.99, gt=0.5, lt=1, description="probability 1 - delta that the KLD bound holds (Fox 2003); "
                         "the formula uses z = Phi^-1(kld_z) = 2.33 (ROS amcl plugs 0.99 in as z itself, fewer particles)")
    kld_bin_xy_m: float = Field(0.5, gt=0, description="histogram bin size in x/y for KLD (m)")
    kld_bin_theta_rad: float = Field(0.1745, gt=0, description="histogram bin size in theta for KLD (rad)")
    update_min_d_m: float = Field(0.01, ge=0, description="translation before a filter update (m), seed value")
    update_min_a_rad: float = Field(0.015, ge=0, description="rotation before a filter update (rad), seed value")
    update_while_not_localized: bool = Field(True, description="while the covariance is not localized "
                                             "(localized_max_std_*), every scan updates the filter, moving or not "
                                             "(Nav2's no-motion update, automatic): a robot stopped because its pose is "
                                             "uncertain gets no motion, and without these updates stays uncertain and "
                                             "stopped for good")
    resample_interval: int = Field(1, ge=1, description="filter updates between resamplings")
    selective_resampling: bool = Field(True, description="resample only when N_eff < N/2")
    recovery_alpha_slow: float = Field(0.001, ge=0, le=1, description="long-term likelihood average rate (0 disables recovery)")
    recovery_alpha_fast: float = Field(0.1, ge=0, le=1, description="short-term likelihood average rate (0 disables recovery)")
    recovery_max_random_fraction: float = Field(
        0.05, gt=0, le=1, description="at most this share of a resampling's particles is random (Nav2's "
        "1 - w_fast / w_slow, bounded): a kidnapped robot (1 - w_fast / w_slow at 0.05-0.06) still recovers in "
        "seconds; on the hospital floor a fit fallen to w_fast / w_slow 0.6-0.75 injected 23-25 % a resampling "
        "at 0.25, grew clusters 15-42 m away and moved the estimate 42 m")
    global_jump_distance_m: float = Field(
        1.0, gt=0, description="an estimate farther than this from where the odometry moved the last one is a "
        "jump (m) ...")
    global_jump_min_weight: float = Field(
        0.9, gt=0, le=1, description="... and is taken only when its cluster holds at least this share of the "
        "particle weight for global_jump_min_updates updates in a row, or at once when no particle is left near "
        "the tracked pose (nothing to hold on to: a kidnapped robot); else the cluster at the tracked pose stays the estimate (a robot on a repetitive floor must not "
        "teleport on an even split)")
    global_jump_min_updates: int = Field(
        15, ge=1, description="... the filter updates in a row (at the same place) a far cluster must hold that weight "
        "before the estimate moves there (15: a second of scans at the A3's 15 Hz; a not-localized robot updates on "
        "every scan, moving or not); meanwhile the estimate stays at the tracked pose with a covariance spanning "
        "both places, so the controller holds the robot rather than drive on either")
    global_jump_min_loss_per_beam: float = Field(
        0.0, ge=0, description="... and only while the tracked pose no longer explains the scan as well: its "
        "log-likelihood per beam (the laser model at the tracked cluster's mean, or at the far cluster's pose carried "
        "back there, whichever fits better) at least this far below the far cluster's (nats a beam). A far majority "
        "against a tracked pose that still fits is dismissed: the cloud is placed back at the tracked pose with its "
        "covariance. 0 by default: a far cluster is dismissed only where the tracked pose explains the scan better "
        "than it; the seed room's half-turn look-alike fits its scans only 0.08 below the truth, and at 0.2 a kidnapped "
        "robot's cloud converged there was held there (the e2e kidnapped-robot test)")
    global_jump_degenerate_min_loss_per_beam: float = Field(
        0.2, ge=0, description="... but along a direction the scan hardly constrains (sliding the tracked pose "
        "global_jump_degenerate_slide_m along the jump costs it less than this, nats a beam: a corridor), at least "
        "this: there the one or two beams that reach the corridor's ends carry all the evidence of where along it "
        "the robot is, and people occluding them make a single scan's loss noise (the hospital floor's five trips, "
        "offline, seeds 1-5: a pose 1-5 m along the corridor from the truth fits a moving scan better than the truth "
        "on 5-8 % of them, by up to 0.19, p99.9 0.09-0.12; last session a 3.3 m split along a corridor was taken at "
        "0.02-0.12)")
    global_jump_degenerate_slide_m: float = Field(
        0.5, gt=0, description="... the slide along the jump that tells a constrained direction from a degenerate "
        "one (m): 2.5 sigma_hit, every beam on a wall across it then misses (about 1-3 nats a beam in a room)")
    kidnapped_min_loss_per_beam: float = Field(
        0.5, gt=0, description="a tracked pose whose own fit to the scan (the laser model's log-likelihood per beam, on the "
        "readings that are not short of the map's prediction from it (a person in the way only shortens a reading), at "
        "the best particle within global_jump_distance_m of the tracked pose) lies this far below the filter's long-term fit (ln w_slow) for "
        "kidnapped_min_updates updates in a row is lost (a kidnapped robot), and the filter relocalizes globally, as "
        "amcl/global_localization does (nats a beam): every place then competes from an even start, where random "
        "injection alone let the first look-alike it found take the cloud (the seed room's kidnapped robot: the "
        "tracked pose falls 0.6-3.3 below, the room's half-turn look-alike of the truth 0.08 below the truth; "
        "relocalizing, 30 of 30 offline kidnappings were back within 5 updates, against 48 of 50 without, some only "
        "after 100 updates; part of the recovery: off with recovery_alpha_* 0)")
    kidnapped_min_updates: int = Field(
        3, ge=1, description="... the updates in a row the tracked pose must fail by that much (one scan is not "
        "sustained evidence: a person passing, a match glitch)")
    kidnapped_min_beams: int = Field(
        10, ge=1, description="... judged only on at least this many readings that are not short (of the "
        "laser_max_beams chosen from them): a robot walled in by people has too few for any evidence, and the count "
        "of failed updates neither grows nor restarts")
    laser_model: Literal["likelihood_field"] = "likelihood_field"
    laser_deskew: bool = Field(True, description="undo the robot's motion during a revolution (LaserScan.time_offset "
                               "and the odometry) before weighing")
    laser_max_range_m: float = Field(25.0, gt=0, description="beams beyond are ignored (m), seed value")
    laser_min_range_m: float = Field(0.2, ge=0, description="beams nearer are ignored (m)")
    laser_max_beams: int = Field(60, ge=2, description="beams used per update, evenly chosen")
    laser_z_hit: float = Field(0.95, ge=0, le=1, description="likelihood-field hit weight")
    laser_z_rand: float = Field(0.05, ge=0, le=1, description="likelihood-field random weight")
    laser_sigma_hit_m: float = Field(0.2, gt=0, description="std dev of the hit model (m)")
    laser_sigma_hit_range_pct: float = Field(
        0.0, ge=0, le=20, description="the LiDAR's range noise, std dev as a share of the range (%): a beam's hit "
        "sigma is sqrt(laser_sigma_hit_m^2 + (this / 100 x range x cos(incidence))^2), the noise moving its endpoint "
        "along the beam, so a surface seen head-on takes all of it and one at a grazing angle little (the RPLIDAR "
        "A3's datasheet: 1 % to 3 m, 2 % to 5 m, 2.5 % beyond: 0.5 m at 20 m, against laser_sigma_hit_m's 0.2, "
        "which then stands for the map's and the model's errors). 0 (every beam has laser_sigma_hit_m, as Nav2) by "
        "default: on the hospital floor (offline, seeds 1-5) 2.5 left the truth outside the 95 % ellipse less often "
        "(6.6-12.9 against 16.8-24.9 % of the updates) and the median error 18-28 % smaller, but the largest error "
        "grew on two seeds (0.74 against 0.70, 1.31 against 1.13 m): the long beams it trusts less were what pulled "
        "the cloud back from the matcher's slides along a corridor; with odom_alpha3 0.5 or odom_use_covariance as "
        "well, 2.8-6.1 % outside and the p95 smaller on every seed, the largest error larger on one or two "
        "(docs/architecture.md, 'The bulk and the tails')")
    laser_likelihood_max_dist_m: float = Field(2.0, gt=0, description="distance-field saturation (m)")
    laser_short_reading_rejection: bool = Field(True, description="leave out the readings much shorter than the map "
                                                "predicts from every pose the estimate holds likely (a person or a cart "
                                                "between the robot and the wall): they must not drag the pose, also while the "
                                                "cloud still converges; see laser_short_reading_sigmas")
    laser_short_reading_sigmas: float = Field(1.0, ge=0.0, le=5.0, description="the poses a reading must fall short of, "
                                              "all of them, to be left out: the estimate moved by the odometry, and that "
                                              "pose plus and minus this many standard deviations along each principal axis "
                                              "of its covariance (x, y, heading); a reading any of them explains as the map "
                                              "stays, so a spread estimate rejects little, a tight one all that stands in "
                                              "front of the walls")
    laser_short_reading_max_std_m: float = Field(0.3, gt=0.0, le=5.0, description="the rejection stops while the "
                                                 "estimate's position std dev (major axis) is above this (m), except while "
                                                 "the cloud converges from a given initial pose: a cloud that was placed and "
                                                 "spread out may be wrong (a kidnapping), and every reading must vote; while "
                                                 "tracking, as long as the tracked pose still fits the readings that are not "
                                                 "short (kidnapped_min_loss_per_beam), the rejection goes on")
    laser_short_reading_margin_m: float = Field(0.3, gt=0, description="a reading is short when it is under the predicted range "
                                                "minus this margin (m) ...")
    laser_short_reading_margin_pct: float = Field(5.0, ge=0, le=50, description="... minus this share of the predicted range (%)")
    laser_short_reading_max_fraction: float = Field(0.6, gt=0, le=1, description="when more than this fraction of the readings "
                                                    "is short, the prediction is suspect rather than the scan: keep them all, "
                                                    "unless the tracked pose still fits the readings that are not short (a crowd "
                                                    "round the robot, kidnapped_min_loss_per_beam)")
    laser_beam_skip: bool = Field(False, description="Nav2's do_beamskip: leave out of an update the beams whose endpoint "
                                  "few particles put near a mapped obstacle (a person or a cart in front of the wall). "
                                  "Off by default as in Nav2: with the short-reading rejection on it adds little "
                                  "(five people in the seed room: 1.9 against 2.0 cm mean error) at the cost of a "
                                  "vote over up to laser_beam_skip_max_particles particles per update; alone it "
                                  "leaves 15 cm")
    laser_beam_skip_distance_m: float = Field(0.5, gt=0, description="a particle agrees with a beam when it puts the endpoint "
                                              "within this distance of a mapped obstacle (Nav2 beam_skip_distance, m)")
    laser_beam_skip_threshold: float = Field(0.3, gt=0, le=1, description="a beam is skipped when fewer than this fraction "
                                             "of the particles agree with it (Nav2 beam_skip_threshold)")
    laser_beam_skip_error_threshold: float = Field(0.9, gt=0, le=1, description="when more than this fraction of the beams "
                                                   "would be skipped, the filter is probably lost rather than occluded: "
                                                   "all beams are used (Nav2 beam_skip_error_threshold)")
    laser_beam_skip_max_particles: int = Field(500, ge=10, description="at most this many particles (evenly strided) vote "
                                               "on each beam: the vote is a fraction, a sample of the set estimates it")
    odom_jump_check: bool = Field(True, description="an odometry increment faster than the robot can move "
                                  "(robot.max_linear_speed_mps and max_angular_speed_radps over the time between the "
                                  "two poses, plus the margins below) is a jump of the virtual odometry (a scan-matcher "
                                  "recovery, a match dragged by people walking past), not motion: the particles stay "
                                  "where they were, spread by what the robot could have done meanwhile")
    odom_jump_margin_m: float = Field(0.05, ge=0, description="... translation the odometry may exceed the robot's "
                                      "top speed by before it is a jump (match jitter, stamp jitter) (m)")
    odom_jump_margin_rad: float = Field(0.1, ge=0, description="... rotation the odometry may exceed the robot's top "
                                        "turn rate by before it is a jump (rad)")
    odom_use_covariance: bool = Field(
        False, description="the odometry's own covariance (the accumulated pose covariance of ``odom``; the scan "
        "matcher's grows along a direction its scan did not constrain, where the wheel odometry held the pose) "
        "spreads the particles by what a step's part of it has beyond the alphas' noise: along a featureless "
        "corridor the cloud spreads as the odometry's error does, across it and where the scan constrains the "
        "pose the alphas' noise stays. Off by default: on the hospital floor (offline, seeds 1-3) it took the "
        "truth outside the 95 % ellipse less often (15-18 against 19-26 % of the updates) but the largest error "
        "grew (1.07-1.59 against 0.58-0.89 m): a cloud spread past laser_short_reading_max_std_m along a "
        "corridor stops the short-reading rejection, and the people walking the corridor then drag it")
    odom_alpha1: float = Field(0.2, ge=0, description="rotation noise from rotation")
    odom_alpha2: float = Field(0.2, ge=0, description="rotation noise from translation")
    odom_alpha3: float = Field(0.2, ge=0, description="translation noise from translation")
    odom_alpha4: float = Field(0.2, ge=0, description="translation noise from rotation")
    initial_pose: InitialPose = Field(default_factory=InitialPose)
    global_localization_at_start: bool = Field(False, description="spread particles over all free space at start")
    global_localization_particles_per_m2: float = Field(
        100.0, gt=0, description="density of the global spread over the free area (particles per m^2); "
        "the first update weighs them all and resamples down to [min_particles, max_particles]")
    global_localization_max_particles: int = Field(
        1_000_000, ge=10, description="cap on the global spread (about 100 bytes and 60 lookups each, once)")
    roughening_k: float = Field(
        0.2, ge=0, description="resampling jitter K * extent * n^(-1/3) per cluster (Gordon et al. 1993); "
        "keeps a posterior narrower than the particle spacing from collapsing onto one particle (0 disables)")
    tempering_min_n_eff_fraction: float = Field(
        0.02, ge=0, lt=1, description="temper the likelihood (power beta < 1) when fewer than this fraction of "
        "the particles would stay effective: keeps hypotheses alive while the posterior is narrower than the "
        "particle spacing (global localization, kidnapping); 0 disables")
    nonfree_log_penalty: float = Field(
        -13.8, le=0, description="log-weight added to a particle standing in an occupied, unknown or "
        "off-map cell (-13.8 = factor 1e-6; 0 disables)")
    localized_max_std_xy_m: float = Field(0.15, gt=0, le=1.0, description="localized when the largest position std dev is below (m)")
    localized_max_std_theta_rad: float = Field(0.1, gt=0, le=1.0, description="... and the heading std dev is below (rad)")
    localized_min_n_eff: float = Field(20.0, ge=1, description="... and the estimate rests on at least this many effective particles")
    particles_publish_every: int = Field(5, ge=1, description="publish amcl/particles every N filter updates")
    particles_publish_max: int = Field(500, ge=1, description="at most this many particles per amcl/particles message")
    seed: int | None = Field(None, description="random seed (None: from the OS)")

    @model_validator(mode="after")
    def _particle_bounds_are_ordered(self) -> AmclConfig:
        if self.min_particles > self.max_particles:
            raise ValueError(f"min_particles ({self.min_particles}) must not exceed max_particles ({self.max_particles})")
        if self.laser_z_hit + self.laser_z_rand <= 0.0:
            raise ValueError("laser_z_hit + laser_z_rand must be > 0 (the likelihood of a beam endpoint would be 0 everywhere)")
        if self.laser_min_range_m >= self.laser_max_range_m:
            raise ValueError(f"laser_min_range_m ({self.laser_min_range_m}) must be below laser_max_range_m "
                             f"({self.laser_max_range_m})")
        return self

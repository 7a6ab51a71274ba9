"""Hector-style scan matcher (seed §2.2.1, §4.1, §4.2)."""

from __future__ import annotations

from typing import Literal

from pydantic import model_validator

from .base import Field, Section
from .slam_loop import LoopClosureConfig


class SlamConfig(Section):
    mode: Literal["odometry", "mapping"] = Field("odometry", description="odometry: publish base_link in 'odom' (virtual odometry); mapping: build and publish the map in 'map'")
    resolution_m: float = Field(0.05, gt=0, description="finest map cell size (m)")
    size_cells: int = Field(2048, ge=64, le=8192, description="side of the map window the matcher works in, at the finest level (cells); the map itself grows without limit (map_recentre_margin_m)")
    levels: int = Field(3, ge=1, le=6, description="multi-resolution levels (1x, 2x, 4x, ...)")
    iterations_per_level: list[int] = Field(default_factory=lambda: [5, 5, 10], description="Gauss-Newton iterations, finest level first")
    convergence_tol_cells: float = Field(0.003, ge=0.0, le=1.0, description="the finest Gauss-Newton level stops when its step moves every endpoint by less than this fraction of a cell")
    coarse_convergence_tol_cells: float = Field(0.003, ge=0.0, le=1.0, description="the same for the coarser levels, in their own cells: they only hand the next level a start, whose optimum lies up to half of its cell away")
    subcell_switch_cells: float = Field(0.1, ge=0.0, le=1.0, description="the finest level switches to matching where the hits fell (per-cell mean hit position) instead of cell centres once a Gauss-Newton step is below this many cells; 0 turns the sub-cell surface off (hector's cell-centre optimum)")
    update_factor_free: float = Field(0.4, gt=0, lt=0.5, description="hector update factor for free cells (probability)")
    update_factor_occupied: float = Field(0.9, gt=0.5, lt=1, description="hector update factor for occupied cells (probability)")
    map_recentre_margin_m: float = Field(10.0, gt=0.0, description="the map has no size limit: its grids are a window of size_cells round the robot, moved (centred on it) when the robot comes this close to an edge; what the window leaves is kept for the saved and published map")
    local_map_length_m: float = Field(0.0, ge=0.0, le=1000.0, description="the front end matches each scan against the space of its latest travel only (Cartographer's active submaps, slam/grid.py ActiveSubmaps): a local multi-resolution map (its window this plus the laser's range each way, at most size_cells) holding between half this and this much travel (m); the whole map (saved, published) is kept apart, and space mapped earlier re-enters only through a loop closure. 8 m keeps the drift between a local map's oldest and newest scans within a half cell to a cell at 25 m (ACES: 0.1 mrad/m heading, 0.4 % of the path); with loop closure ACES is then 0.0368 m without odometry, 0.0356 m with it (whole map 0.0379 / 0.0365 m), without it worse (0.101 m: the loop relations). 0: the front end matches against the whole map")
    map_update_distance_m: float = Field(0.1, ge=0, description="update the map after this much travel (m)")
    map_update_angle_rad: float = Field(0.06, ge=0, description="update the map after this much rotation (rad)")
    laser_min_range_m: float = Field(0.2, ge=0, description="ignore returns nearer than this (m)")
    laser_max_range_m: float = Field(25.0, gt=0, description="ignore returns farther than this (m)")
    map_publish_period_s: float = Field(2.0, gt=0, description="period of map publications in mapping mode (s)")
    map_dir: str = Field("maps", description="folder where 'amrctl map save NAME' writes NAME.pgm and NAME.yaml")
    logodds_limit: float = Field(10.0, gt=1.0, le=100.0, description="log-odds of a cell are clamped to +-this, so it can still change its mind")
    scan_min_spacing_m: float = Field(0.0, ge=0.0, le=0.5, description="scan filter: drop an endpoint nearer than this to the previous kept one (m; 0 keeps all)")
    motion_prediction: bool = Field(True, description="predict each pose with constant velocity (or odometry, when there is some) before matching")
    nonholonomic_prediction: bool = Field(True, description="constant-velocity model of a differential drive: arcs, no sideways velocity (False: free 2-D velocity)")
    max_speed_mps: float = Field(1.5, gt=0.0, description="constant-velocity model: the speed estimate is clamped to this (m/s); a faster match is an error, not motion")
    max_turn_radps: float = Field(6.0, gt=0.0, description="constant-velocity model: the turn-rate estimate is clamped to this (rad/s)")
    velocity_baseline_s: float = Field(0.06, ge=0.0, le=2.0, description="constant-velocity model: the velocity is measured over at least this long (the latest pose this far back, or the span is read as this long), so stamps a few ms apart (a real log's middleware bursts) cannot make a tiny time step of a normal increment")
    per_scan_prediction_ratio: float = Field(0.5, ge=0.0, le=1.0, description="constant-velocity model: predict per scan (the last increment again) instead of per second once the per-scan prediction's recent error is below this fraction of the per-second one: a log stamped on receipt, in bursts, whose gaps say little about the motion; 0: always per second")
    velocity_condition: float = Field(0.3, ge=0.0, le=1.0, description="constant-velocity model: along a translation direction whose Hessian eigenvalue ratio is below this, the match corrects the velocity only in proportion (0: always fully)")
    lost_remap_s: float = Field(3.0, ge=0.0, description="lost for this long (s): resume mapping from the best estimate (the robot has left the mapped area); 0 never")
    max_correction_m: float = Field(0.3, gt=0.0, le=10.0, description="a tracking match that corrects the prediction by more than this (m: the match's, the map's and an irregular clock's error; ACES: 99.9 % of corrections are below 0.22 m) plus what correction_speed_mps and max_accel_mps2 move the robot in the time since the last scan is no motion the robot can have made (a coarse level slid onto space mapped before, with the drift since then); it is reported as a recovery, its covariance covering the correction, so a back end takes the step across it as unknown")
    correction_speed_mps: float = Field(0.3, ge=0.0, le=10.0, description="see max_correction_m: how far the speed of the motion model may be off (m/s)")
    max_accel_mps2: float = Field(1.0, ge=0.0, le=50.0, description="the robot's largest acceleration (m/s^2): see max_correction_m; and the constant-velocity model's speed changes by at most this times the time between two matches (a match that implies more is a slide along a corridor or onto space mapped before, not motion); 0: no bound on the velocity's change")
    max_angular_accel_radps2: float = Field(5.0, ge=0.0, le=100.0, description="the robot's largest angular acceleration (rad/s^2): the constant-velocity model's turn rate changes by at most this times the time between two matches (a differential drive's wheels at max_accel_mps2 in opposite senses: 2 max_accel_mps2 / axle, 5 rad/s^2 for a 0.4 m axle); 0: no bound")
    standstill_turn_check_rad: float = Field(0.1, ge=0.0, le=1.0, description="without odometry, from rest: a match that moved the robot more than standstill_jump_m is also tried from turns in place of +-this and twice this (rad); 0 disables")
    standstill_jump_m: float = Field(0.1, gt=0.0, description="see standstill_turn_check_rad (m)")
    prior_weight_translation: float = Field(4.0, ge=0.0, description="weight of the prediction in Gauss-Newton, translation (1/m^2); holds unconstrained directions")
    odometry_prior_weight_translation: float = Field(4.0, ge=0.0, description="weight of the prediction in Gauss-Newton, translation (1/m^2), when the prediction is an odometry increment (a measurement, not an extrapolation): along a corridor the scan hardly constrains the motion and good odometry should hold it (hospital floor, 2 % odometry: 1000 keeps the error near 1 m where 4 lets the match slide 10.8 m; ACES, poor odometry: 1000 gives 0.0421 m against 0.0381 m at 4); the rotation keeps prior_weight_rotation")
    mapping_odometry_prior_weight_translation: float = Field(1.0e5, ge=0.0, description="the live scan matcher in mapping mode with wheel odometry: odometry_prior_weight_translation for it (1/m^2). The wheels' increment over a scan (3 cm at 0.5 m/s, 1 % off: 0.3 mm) is far surer along a corridor than the match, whose map moves with it: in the simulated hospital corridor, a straight 8 m drive at 0.5 m/s with the wheels 0.3 % off, the matcher's pose fell 1.03 m short at the weight of 4 (13 %), 0.48 m at 1000, 3 mm at 1e5. The offline default (4) stays for logs whose odometry is poor (ACES, a step 15 % off)")
    odometry_match_sigma_m: float = Field(0.0025, ge=0.0, le=1.0, description="with odometry: the match's precision along the direction its scan constrains best (m); along a direction with condition c its variance is this^2 / c, and where that exceeds the odometry's variance, learned from the log (slam/odometry.py OdometryTrust), the pose is held at the odometry's prediction along it (a corridor); 0: never, the match's own degenerate_condition only")
    odometry_max_degenerate_condition: float = Field(0.3, ge=0.0, le=1.0, description="with odometry: the condition below which the odometry may hold a direction is at most this (however good the odometry, a scan this well conditioned is matched in full)")
    odometry_learn_condition: float = Field(0.4, ge=0.0, le=1.0, description="with odometry: the odometry's variance is learned from matches at least this well conditioned (above odometry_max_degenerate_condition, so a held direction never teaches it)")
    prior_weight_rotation: float = Field(4.0, ge=0.0, description="weight of the prediction in Gauss-Newton, rotation (1/rad^2)")
    min_match_fraction: float = Field(0.5, ge=0.0, le=1.0, description="a match is bad when fewer endpoints than this fraction touch a cell believed occupied")
    min_matched_points: int = Field(20, ge=3, le=100000, description="a match that falls short of min_match_fraction / min_inside_fraction is still good when at least this many endpoints touch occupied cells and they are min_match_fraction of the endpoints in mapped space (a hall with far walls: most endpoints land where no ray has been)")
    min_mapped_match_fraction: float = Field(0.8, ge=0.0, le=1.0, description="see min_matched_points: the share of the endpoints in mapped space that must touch occupied cells (stricter than min_match_fraction: in a hall a right pose puts nearly all of them on walls, a wrong one puts them in the mapped free floor)")
    judge_after_map_updates: int = Field(3, ge=1, le=1000, description="until the map holds this many scans, a match judged by its support (min_matched_points) needs only min_match_fraction of its endpoints with evidence on walls, not min_mapped_match_fraction: a young map holds far walls as dots a beam apart (a hall seen with 1-degree beams), and a lost scan would not be inserted, so the map would stay that young")
    min_inside_fraction: float = Field(0.3, ge=0.0, le=1.0, description="a match is bad when fewer endpoints than this fraction land inside the map grid")
    degenerate_condition: float = Field(0.02, ge=0.0, le=1.0, description="translation Hessian eigenvalue ratio below which the scan constrains one direction only (a corridor)")
    presearch_below_match_fraction: float = Field(0.85, ge=0.0, le=1.0, description="a first match with fewer than this share of its mapped endpoints on occupied cells is also tried from the best pose of a small correlative search on the coarsest level (presearch_*), the clearly better of the two kept; 0 disables")
    presearch_window_m: float = Field(0.2, ge=0.0, le=2.0, description="half-width of that search, translation (m), plus presearch_speed_mps x the time since the last scan")
    presearch_window_rad: float = Field(0.2, ge=0.0, le=3.1416, description="half-width of that search, rotation (rad), plus presearch_turn_radps x the time since the last scan")
    presearch_speed_mps: float = Field(0.3, ge=0.0, description="see presearch_window_m (m/s)")
    presearch_turn_radps: float = Field(0.5, ge=0.0, description="see presearch_window_rad (rad/s)")
    presearch_angle_step_rad: float = Field(0.035, gt=0.0, le=0.2, description="rotation step of that search (rad)")
    recovery_window_m: float = Field(0.6, gt=0.0, le=5.0, description="half-width of the correlative recovery search, translation (m)")
    recovery_window_rad: float = Field(0.6, gt=0.0, le=3.1416, description="half-width of the correlative recovery search, rotation (rad)")
    recovery_angle_step_rad: float = Field(0.0175, gt=0.0, le=0.2, description="rotation step of the correlative recovery search (rad)")
    recovery_speed_mps: float = Field(0.5, ge=0.0, description="the recovery window grows by this speed times the time since the last good match (m/s)")
    recovery_turn_radps: float = Field(1.0, ge=0.0, description="the recovery window grows by this turn rate times the time since the last good match (rad/s)")
    recovery_max_window_m: float = Field(2.0, gt=0.0, le=10.0, description="largest half-width of the recovery search, translation (m)")
    recovery_distance_penalty: float = Field(0.1, ge=0.0, le=1.0, description="recovery score penalty at the window edge (a fraction of a perfect score), favours the prediction in ambiguous places")
    recovery_min_match_fraction: float = Field(0.6, ge=0.0, le=1.0, description="a recovery (a jump) is accepted only when at least this fraction of endpoints then lands on occupied cells (of those in mapped space, see min_matched_points)")
    use_wheel_odometry: bool | None = Field(None, description="live scan_matcher: predict each pose from the MCU's wheel speeds (the omega_wheels frame of mcu/feedback, integrated with robot.wheel_radius_m / axle_length_m) instead of the constant-velocity model, and de-skew scans with them; a scan without wheel speeds around its stamp uses the motion model; None (the default): on in mapping mode, off in odometry mode (the seed's set-up: its final test's input is the matcher alone). In the simulated mapping phase on the hospital floor without it the match slid along the corridors (a 45 m tour: worst 14.0 m off, the map 41 % of the walls seen, 41 % precision), with it 0.45 m, 85 % / 63 %")
    odometry_max_gap_s: float = Field(0.5, gt=0.0, le=10.0, description="wheel odometry: a gap between wheel-speed samples longer than this (s) breaks the odometry (the motion across it is unknown); the scan after it uses the motion model")
    odometry_max_extrapolation_s: float = Field(0.1, ge=0.0, le=1.0, description="wheel odometry: a scan stamped up to this long (s) after the newest wheel-speed sample gets that sample's speeds carried on; later, no odometry for it")
    velocity_smoothing: float = Field(0.0, ge=0.0, lt=1.0, description="constant-velocity model: weight of the previous velocity estimate (0 = last increment only)")
    lost_velocity_decay: float = Field(0.9, ge=0.0, le=1.0, description="while lost, the constant-velocity model's velocity is multiplied by this every scan")
    log_reorder_window_s: float = Field(1.0, ge=0.0, le=60.0, description="offline logs: a scan may be stamped up to this much earlier than scans before it in the file and is put back in its place (logs recorded through a middleware hold scans up to 0.6 s out of order); more is an error naming the line")
    recovery_max_lookups: float = Field(8e6, ge=1e4, description="largest recovery search (poses x endpoints scored; about 2.5 ns each here): a wider window is searched on a coarser level, then with fewer endpoints, then narrower. Without it a window grown by a long loss (2 m, pi) cost up to 0.7 s per scan")
    loop_closure: LoopClosureConfig = Field(default_factory=LoopClosureConfig, description="pose graph and loop closure over the matcher's poses")
    recovery_max_points: int = Field(240, ge=10, le=100000, description="endpoints scored by the correlative search (every k-th is taken)")

    @model_validator(mode="after")
    def _consistent(self) -> SlamConfig:
        if len(self.iterations_per_level) != self.levels:
            raise ValueError(f"iterations_per_level has {len(self.iterations_per_level)} entries for "
                             f"{self.levels} levels; give one per level, finest first")
        if any(n < 0 for n in self.iterations_per_level):
            raise ValueError(f"iterations_per_level must be >= 0, got {self.iterations_per_level}")
        if not self.laser_min_range_m < self.laser_max_range_m:
            raise ValueError(f"laser_min_range_m ({self.laser_min_range_m}) must be < laser_max_range_m ({self.laser_max_range_m})")
        if not self.map_recentre_margin_m < 0.5 * self.size_cells * self.resolution_m:
            raise ValueError(f"map_recentre_margin_m ({self.map_recentre_margin_m}) must be less than half the map window "
                             f"(size_cells x resolution_m / 2 = {0.5 * self.size_cells * self.resolution_m:g} m)")
        if self.odometry_match_sigma_m > 0.0 and not self.odometry_learn_condition > self.odometry_max_degenerate_condition:
            raise ValueError(f"odometry_learn_condition ({self.odometry_learn_condition}) must be above odometry_max_degenerate_condition "
                             f"({self.odometry_max_degenerate_condition}): a direction the odometry held would teach it its own increment")
        if self.size_cells % (1 << (self.levels - 1)):
            raise ValueError(f"size_cells {self.size_cells} must be divisible by 2**(levels-1) = {1 << (self.levels - 1)}")
        return self


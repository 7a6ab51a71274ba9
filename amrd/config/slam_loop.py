"""Loop closure of the scan matcher (the ``slam.loop_closure`` section): key poses, submaps,
the branch-and-bound loop search and the pose graph (``amrd/slam/loopclosure.py``)."""

from __future__ import annotations

from typing import Literal

from .base import Field, Section


class LoopClosureConfig(Section):
    enabled: bool = Field(False, description="the live scan matcher in mapping mode: build a pose graph, search loops and optimise on a thread of its own (slam/pose, slam/map and map/save from the optimised poses); off by default there, not yet measured in the simulated mapping phase. amrd slam runs it unless --no-loop-closure (offline, whole map: ACES without odometry 0.0399 -> 0.0379 m, its variants 10 -> 12 of 17 under GMapping's 0.060 m with none worse, with odometry 0.0361 -> 0.0365 m; the simulated hospital route with 2 % odometry worst error 0.85 m either way, map 68.8 / 72.8 -> 72.1 / 75.0 % of walls right, without odometry 47.1 / 43.3 -> 53.2 / 48.5 %; it adds 31-36 % to the matcher's CPU time on ACES, bench slam_loop, where issue 13 allows 20 %)")
    node_distance_m: float = Field(0.5, gt=0.0, le=10.0, description="a key pose (graph node) every this much travel (ACES: 0.3 m cost 40 % more loop-closure CPU than 0.5 m for the same relative error, 0.0382 m)")
    node_angle_rad: float = Field(0.3, gt=0.0, le=3.1416, description="or every this much rotation")
    submap_nodes: int = Field(30, ge=2, le=10000, description="key poses whose scans make one submap (the grid a later scan is searched in)")
    submap_size_cells: int = Field(1024, ge=64, le=8192, description="side of a submap's grid while it is built, round its first key pose (cells of slam.resolution_m); kept cropped to what it saw")
    submap_max_range_m: float = Field(10.0, gt=0.0, description="endpoints farther than this from the laser do not go into submaps nor into the loop search (far walls are seen from few poses and blur; ray-casting is most of what a submap costs, in proportion to the range: ACES, 15 -> 10 m: loop-closure CPU -4 % of the matcher's, the relative error 0.0382 -> 0.0384 m)")
    search_every_nodes: int = Field(4, ge=1, le=1000, description="a loop search for every this many key poses (every 2 m at the default spacing)")
    search_voxel_m: float = Field(0.1, ge=0.0, le=1.0, description="branch and bound searches the scan thinned to one endpoint per square of this side, each weighted by the endpoints of its square (m; Cartographer's voxel filter of a loop search's scan); the refinement and the ambiguity test use every endpoint; 0: every endpoint. ACES at 0.1 m: endpoints looked up 41.9 -> 32.5 M, 38 -> 40 loops, 0.0379 -> 0.0380 m, its 17 variants the same 12 under GMapping's 0.060 m with no lost event, none of those 12 more than 0.0006 m worse; the hospital route the same loops within one and the same errors and maps; 0.15 m: 27.5 M, ACES 0.0382 m")
    search_max_submaps: int = Field(3, ge=1, le=100, description="submaps searched per loop search, the nearest first")
    min_separation_submaps: int = Field(2, ge=1, le=1000, description="the newest submaps are not searched (the front end already matches against them)")
    window_min_m: float = Field(1.0, gt=0.0, le=50.0, description="half-width of a loop search in translation, at least (m)")
    window_max_m: float = Field(6.0, gt=0.0, le=100.0, description="and at most (m)")
    window_min_rad: float = Field(0.25, gt=0.0, le=3.1416, description="half-width of a loop search in rotation, at least (rad)")
    window_max_rad: float = Field(0.8, gt=0.0, le=3.1416, description="and at most (rad)")
    window_sigmas: float = Field(3.0, gt=0.0, le=10.0, description="the window is this many standard deviations of the drift accumulated since the submap (or the last closure, if later)")
    branch_depth: int = Field(6, ge=1, le=10, description="levels of the max-pooled grid stack of the branch-and-bound search (the coarsest cell covers 2**(depth-1) cells)")
    min_score: float = Field(0.6, gt=0.0, le=1.0, description="a loop candidate's mean cell probability under its endpoints must reach this")
    min_refined_match_fraction: float = Field(0.7, gt=0.0, le=1.0, description="after Gauss-Newton refinement, at least this share of the endpoints in the submap must touch occupied cells")
    min_condition: float = Field(0.1, ge=0.0, le=1.0, description="the refined loop's translation Hessian must have an eigenvalue ratio of at least this (a scan in a corridor fits a submap of it anywhere along it)")
    ambiguity_distance_m: float = Field(0.5, gt=0.0, le=10.0, description="a loop's pose is also scored moved this far in eight directions (m): a unique fit loses score there")
    max_ambiguity: float = Field(0.95, gt=0.0, le=10.0, description="a loop whose best moved score exceeds this share of its own is ambiguous (a corridor: it fits about as well a metre along) and is not matched (the simulated hospital route: its three false loops, 1.0-1.6 m off, 0.995-1.01; its true ones 0.39-0.98, the median 0.74)")
    lone_loop_min_score: float = Field(0.8, gt=0.0, le=1.0, description="a loop that no second loop confirms enters the graph only with this score (a graph with one true loop cannot tell a false one from it)")
    confirm_window_nodes: int = Field(30, ge=1, le=10000, description="a loop waits this many key poses for a second loop that agrees with it")
    confirm_chi2: float = Field(11.34, gt=0.0, le=1e6, description="two loops agree when the cycle they close with the chains between their key poses and between their submaps has a squared whitened error below this (11.34: chi-square 99 %, 3 dof)")
    min_points: int = Field(40, ge=3, le=100000, description="a scan with fewer endpoints in range is not searched")
    odometry_sigma_m: float = Field(0.02, gt=0.0, le=10.0, description="standard deviation of a front-end step between key poses, translation, on top of the match's own (m)")
    odometry_sigma_per_m: float = Field(0.03, ge=0.0, le=10.0, description="and per metre travelled")
    odometry_sigma_rad: float = Field(0.001, gt=0.0, le=3.0, description="standard deviation of a front-end step, rotation (rad), on top of the match's own: a matcher against its map drifts little in heading (the simulated hospital route: 0.0035 rad at most over 327 m); with 0.005 + 0.01 rad/m the optimisation bent headings to take up translation errors (key-pose heading error 0.0013 -> 0.0049 rad on average, the map drawn from them 73.9 -> 62.0 % of walls on true walls; ACES unchanged)")
    odometry_sigma_rad_per_m: float = Field(0.002, ge=0.0, le=3.0, description="and per metre travelled (rad/m)")
    loop_anchor: Literal["first", "nearest"] = Field("first", description="the key pose a loop edge is measured from: the submap's first (first: the edge then also holds the front end's drift inside the submap, up to submap_nodes x node_distance_m of travel), or its key pose drawn nearest to where the loop matched (nearest: the simulated hospital route with 2 % odometry, seeds 1-3, 154 loops against the truth: 0.47 cm off at the median, 1.4 cm at p90, where from the first key pose 2.8 and 12.5 cm; ACES without odometry 0.0379 -> 0.0374 m, but with odometry 0.0365 -> 0.0378 m: loops into one submap are then tied only by its chain, whose floor lets it bend, and two false loops there are no longer outvoted; so first stays the default)")
    loop_sigma_m: float = Field(0.05, gt=0.0, le=10.0, description="standard deviation of a loop constraint, translation (m): about a cell, what the search's grid resolves")
    loop_sigma_rad: float = Field(0.01, gt=0.0, le=3.0, description="standard deviation of a loop constraint, rotation (rad)")
    robust_loss: Literal["cauchy", "huber", "linear"] = Field("cauchy", description="robust loss of the final solve on loop edges (see amrd/slam/posegraph.py)")
    robust_loss_scale: float = Field(3.0, gt=0.0, le=100.0, description="its scale, in standard deviations")
    reject_chi2: float = Field(16.27, ge=0.0, le=1e6, description="a loop edge whose squared whitened error after least squares exceeds this is dropped (16.27: chi-square 99.9 %, 3 dof; 0: never)")
    render_distance_m: float = Field(0.1, ge=0.0, le=10.0, description="the map drawn from the optimised poses (amrd slam --map-out, slam/map and map/save with loop closure) also draws the scans between key poses, one every this much travel, each moved with the key pose before it (the front end draws its own map as often, slam.map_update_distance_m: key poses alone leave out walls seen from between them: the simulated hospital route with 2 % odometry, the map from the optimised poses 70.6 / 67.2 % of walls right -> 72.1 / 75.0 %, the front end's own 68.8 / 72.8 %; bench.slam_hospital); their endpoints are kept (8 bytes each, e.g. 5.8 KB a 720-beam scan); 0: key poses only")
    render_angle_rad: float = Field(0.06, gt=0.0, le=3.1416, description="or every this much rotation (rad; the front end's slam.map_update_angle_rad)")
    render_voxel_m: float = Field(0.025, ge=0.0, le=1.0, description="the scans kept between key poses for the map drawn from the optimised poses keep one endpoint per square of this side (m; half a 5 cm cell), each in 4 bytes (int16 millimetres), so the live loop closer's memory for them follows the area seen rather than the beams; 0 keeps every endpoint")
    optimise_every_loops: int = Field(40, ge=1, le=10000, description="optimise after this many new accepted loops (and at the end of a log)")

"""The control laws behind ``controller.law``: the seed's P law unchanged, and Nav2's regulated
pure pursuit (carrot on the look-ahead circle, curvature, the speed regulated by curvature,
obstacle proximity and the approach, turning in place to a carrot behind)."""

import math

import numpy as np
import pytest

from amrd.config import ConfigError, config_from_dict
from amrd.config.nav import RppConfig
from amrd.control import LawInput, RegulatedPurePursuit, SeedP, control_command, make_law
from amrd.control.laws import nearest_obstacle_distance, occupied_cells, path_carrot

STRAIGHT = np.column_stack([np.linspace(0.0, 4.0, 17), np.zeros(17)])


def rpp(**kw):
    kw.setdefault("desired_linear_speed_mps", 0.45)  # under max_v: the regulations show
    kw.setdefault("lookahead_m", 0.25)
    law = RegulatedPurePursuit(RppConfig(**kw), max_v=0.5, max_w=1.5)
    law.reset(STRAIGHT)
    return law


def test_make_law_picks_the_configured_law_and_rpp_looks_ahead_T_by_default():
    cfg = config_from_dict({})
    law = make_law(cfg.controller, cfg.tracker)
    assert isinstance(law, SeedP) and law.name == "seed_p"
    inp = LawInput((0.0, 0.0, 0.2), (0.25, 0.1), 3.0)
    c = cfg.controller
    assert (law.command(inp).v_mps, law.command(inp).omega_radps) == control_command(
        inp.pose, inp.target, c.kv, c.kw, c.max_linear_speed_mps, c.max_angular_speed_radps)
    cfg = config_from_dict({"controller": {"law": "rpp"}, "tracker": {"threshold_m": 0.35}})
    law = make_law(cfg.controller, cfg.tracker)
    assert isinstance(law, RegulatedPurePursuit) and law.p.lookahead_m == 0.35
    cfg = config_from_dict({"controller": {"law": "rpp", "rpp": {"lookahead_m": 0.6}}})
    assert make_law(cfg.controller, cfg.tracker).p.lookahead_m == 0.6
    with pytest.raises(ConfigError, match="mcu"):
        config_from_dict({"controller": {"law": "rpp"}, "mcu": {"control_mode": "mcu"}})
    with pytest.raises(ConfigError, match="controller.law"):
        config_from_dict({"controller": {"law": "dwb"}})


def test_carrot_is_where_the_path_leaves_the_lookahead_circle():
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(STRAIGHT, axis=0).T))])
    carrot, seg = path_carrot(STRAIGHT, cum, 1.05, 0.3, 0.5, 0, 2.0)
    # on y = 0 at distance 0.5 from (1.05, 0.3): x = 1.05 + 0.4
    assert carrot == pytest.approx((1.45, 0.0)) and seg == 4
    # near the end: the last point
    carrot, _ = path_carrot(STRAIGHT, cum, 3.9, 0.0, 0.5, seg, 2.0)
    assert carrot == pytest.approx((4.0, 0.0))
    # progress is monotone: a robot back at the start still looks ahead from its last segment
    carrot, seg2 = path_carrot(STRAIGHT, cum, 0.0, 0.0, 0.5, 12, 2.0)
    assert seg2 == 12


def test_pure_pursuit_curvature_and_its_regulation():
    law = rpp(lookahead_m=0.5, desired_linear_speed_mps=0.45, min_radius_m=0.9, min_speed_mps=0.15)
    # on the path, heading along it: straight at the desired speed
    out = law.command(LawInput((1.0, 0.0, 0.0), (0, 0), 3.0))
    assert out.v_mps == pytest.approx(0.45) and out.omega_radps == pytest.approx(0.0, abs=1e-12)
    # 0.2 m beside the path: kappa = 2 y_c / L^2, towards the path
    law = rpp(lookahead_m=0.5, min_radius_m=0.01)
    out = law.command(LawInput((1.0, 0.2, 0.0), (0, 0), 3.0))
    yc = -0.2
    assert out.omega_radps / out.v_mps == pytest.approx(2 * yc / 0.5 ** 2)
    # a sharp arc (radius under min_radius_m): slower, by radius / min_radius
    law = rpp(lookahead_m=0.5, min_radius_m=2.0, min_speed_mps=0.0)
    out = law.command(LawInput((1.0, 0.2, 0.0), (0, 0), 3.0))
    radius = 0.5 ** 2 / (2 * 0.2)
    assert out.v_mps == pytest.approx(0.45 * radius / 2.0)
    # a short look-ahead bounds the speed: the carrot stays min_lookahead_time_s ahead
    law = rpp(lookahead_m=0.15, min_lookahead_time_s=0.5)
    assert law.command(LawInput((1.0, 0.0, 0.0), (0, 0), 3.0)).v_mps == pytest.approx(0.15 / 0.5)
    # ... but never below min_speed_mps
    law = rpp(lookahead_m=0.5, min_radius_m=2.0, min_speed_mps=0.2)
    assert law.command(LawInput((1.0, 0.2, 0.0), (0, 0), 3.0)).v_mps == pytest.approx(0.2)


def test_obstacle_proximity_and_the_approach_slow_it_down():
    law = rpp(lookahead_m=0.5, cost_scaling_dist_m=0.6, min_speed_mps=0.1)
    assert law.command(LawInput((1.0, 0.0, 0.0), (0, 0), 3.0, obstacle_distance_m=0.3)).v_mps == pytest.approx(0.45 * 0.3 / 0.6)
    assert law.command(LawInput((1.0, 0.0, 0.0), (0, 0), 3.0, obstacle_distance_m=0.05)).v_mps == pytest.approx(0.1)
    assert law.command(LawInput((1.0, 0.0, 0.0), (0, 0), 3.0, obstacle_distance_m=0.9)).v_mps == pytest.approx(0.45)
    # within approach_scaling_dist_m of the end: proportional to the distance left, floored
    law = rpp(lookahead_m=0.5, approach_scaling_dist_m=0.6, min_approach_speed_mps=0.05)
    for x in np.arange(0.0, 3.7, 0.25):  # the robot drives along (the projection only moves forward, within a window)
        law.command(LawInput((float(x), 0.0, 0.0), (0, 0), 4.0 - float(x)))
    assert law.command(LawInput((3.7, 0.0, 0.0), (0, 0), 0.3)).v_mps == pytest.approx(0.45 * 0.3 / 0.6)
    assert law.command(LawInput((3.98, 0.0, 0.0), (0, 0), 0.02)).v_mps == pytest.approx(0.05)


def test_a_carrot_behind_is_turned_to_in_place_and_limits_keep_the_arc():
    law = rpp(lookahead_m=0.5, rotate_speed_radps=1.0)
    out = law.command(LawInput((1.0, 0.0, math.pi), (0, 0), 3.0))  # facing back along the path
    assert out.v_mps == 0.0 and abs(out.omega_radps) == pytest.approx(1.0)
    out = law.command(LawInput((1.0, 0.0, 1.2), (0, 0), 3.0))  # 1.2 rad left of the carrot: turn right
    assert out.v_mps == 0.0 and out.omega_radps == pytest.approx(-1.0)
    # a tight arc at speed: omega above max_w scales v too (same curvature)
    law = RegulatedPurePursuit(RppConfig(lookahead_m=0.3, min_radius_m=0.01, min_speed_mps=0.0), max_v=0.5, max_w=0.5)
    law.reset(STRAIGHT)
    out = law.command(LawInput((1.0, 0.12, 0.0), (0, 0), 3.0))
    assert abs(out.omega_radps) == pytest.approx(0.5) and out.omega_radps / out.v_mps == pytest.approx(2 * -0.12 / 0.3 ** 2, rel=1e-6)


def test_obstacle_cells_of_a_ros_grid_and_the_nearest_distance():
    data = np.zeros((4, 5), dtype=np.int8)
    data[1, 3] = 100
    data[2, 0] = 50
    cells = occupied_cells(data, 0.5, (-1.0, 2.0, 0.0), 65)
    assert cells == pytest.approx(np.array([[-1.0 + 3.5 * 0.5, 2.0 + 1.5 * 0.5]]))
    assert nearest_obstacle_distance(cells, 0.75, 2.75) == pytest.approx(0.0)
    assert nearest_obstacle_distance(np.zeros((0, 2)), 0.0, 0.0) == math.inf

"""``amrd plan``: JSON output, refusal and error exit codes, the Fig. 5.2 debug image."""

import json
import os

import numpy as np
from PIL import Image

from amrd.cli.main import main

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOM = os.path.join(REPO, "etc", "maps", "seed_room.yaml")


def test_plan_prints_the_path_as_json_and_writes_the_debug_image(tmp_path, capsys):
    out_png = tmp_path / "fig52.png"
    rc = main(["plan", "--map", ROOM, "--start", "0", "0", "--goal", "3.8", "2.8", "--inflation", "seed_square",
               "--image", str(out_png)])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert res["ok"] and res["inflation"] == "seed_square" and res["planning_time_s"] >= 0
    pts = np.array(res["points"])
    assert pts[0].tolist() == [0.0, 0.0] and np.allclose(pts[-1], [3.8, 2.8])
    assert res["path_length_m"] > 4.7
    rgb = np.asarray(Image.open(out_png).convert("RGB"))
    k = 6  # 144 cells wide: 6 px per cell is the smallest scale at least 800 px wide
    assert rgb.shape[1] == 144 * k and rgb.shape[0] > 124 * k  # the legend is below the map
    colours = {tuple(c) for c in rgb.reshape(-1, 3)}
    assert {(230, 0, 0), (0, 200, 0), (90, 90, 90), (0, 0, 0), (0, 90, 255), (255, 0, 200)} <= colours
    # the path is drawn where the points are: the goal (3.8, 2.8) is cell (35, 108), a magenta
    # cross over the path's end; the start (0, 0) the corner of cells rows 91-92, columns 31-32
    red = np.all(rgb == (230, 0, 0), axis=2)
    assert np.all(rgb[35 * k + k // 2, 108 * k + k // 2] == (255, 0, 200))
    assert np.all(rgb[92 * k, 32 * k] == (0, 90, 255))
    assert red[40 * k:92 * k, 31 * k:70 * k].any()  # the leg from the start up the left side
    assert not red[49 * k:74 * k, 63 * k:86 * k].any()  # nothing drawn through the central obstacle
    # scale bar: a black bar of 1 m = 20 cells = 120 px in the bottom-left corner of the map
    bar_rows = np.all(rgb[124 * k - 60:124 * k, :400] == (0, 0, 0), axis=2).sum(axis=1)
    assert bar_rows.max() >= 120
    # legend: a swatch of every colour below the map
    legend = {tuple(c) for c in rgb[124 * k:].reshape(-1, 3)}
    assert {(230, 0, 0), (0, 200, 0), (90, 90, 90), (205, 205, 205), (0, 90, 255), (255, 0, 200)} <= legend


def test_plan_refusal_exit_1_and_bad_map_exit_2(tmp_path, capsys):
    rc = main(["plan", "--map", ROOM, "--start", "0", "0", "--goal", "2.1", "1.5"])
    assert rc == 1
    res = json.loads(capsys.readouterr().out)
    assert res["ok"] is False and res["reason"] == "goal_blocked" and "inside an obstacle" in res["error"]
    rc = main(["plan", "--map", str(tmp_path / "none.yaml"), "--start", "0", "0", "--goal", "1", "1"])
    assert rc == 2 and "does not exist" in capsys.readouterr().err
    rc = main(["plan", "--map", ROOM, "--start", "0", "0", "--goal", "1", "1", "--spacing", "0"])
    assert rc == 2 and "--spacing" in capsys.readouterr().err


def test_plan_rays_option_and_snap(capsys):
    rc = main(["plan", "--map", ROOM, "--start", "0", "0", "--goal", "3.8", "2.8", "--neighbours", "rays",
               "--heuristic", "euclidean"])
    assert rc == 0 and json.loads(capsys.readouterr().out)["neighbours"] == "rays"
    rc = main(["plan", "--map", ROOM, "--start", "0", "0", "--goal", "1.4", "1.5", "--snap", "0.5"])
    res = json.loads(capsys.readouterr().out)
    assert rc == 0 and res["goal_snapped"] is True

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
    assert rgb.shape[:2] == (124, 144)
    colours = {tuple(c) for c in rgb.reshape(-1, 3)}
    assert {(230, 0, 0), (0, 200, 0), (90, 90, 90), (0, 0, 0)} <= colours  # path, explored, inflation, walls
    # the path is drawn where the points are: (0, 0) is the corner of image pixels rows 91-92,
    # columns 31-32 (origin -1.6, 0.05 m, 124 rows); the goal (3.8, 2.8) is pixel (35, 108)
    red = np.all(rgb == (230, 0, 0), axis=2)
    assert red[91:93, 31:33].any() and red[34:37, 107:110].any()
    assert not red[49:74, 63:86].any()  # nothing drawn through the central obstacle (rows 48-74, cols 62-86)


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

"""ROS map_server compatibility of the map files the map server serves: a map_saver-style file
round trip, negate, scale and raw modes, PNG, and the errors that keep the previous map."""

import os

import numpy as np
import pytest
from PIL import Image

from amrd.maps import MapError, OccupancyGrid, load_map, save_map

MAP_SAVER_YAML = """image: {image}
resolution: 0.050000
origin: [-10.000000, -12.500000, 0.000000]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196

"""


def write_pgm(path, img):
    Image.fromarray(np.asarray(img, dtype=np.uint8), mode="L").save(path)


def test_map_saver_style_file_round_trip(tmp_path):
    # the three values ROS map_saver writes: free 254, occupied 0, unknown 205 (top row first)
    img = np.full((6, 8), 254, dtype=np.uint8)
    img[0, :] = 0
    img[5, 3:6] = 205
    write_pgm(tmp_path / "office.pgm", img)
    (tmp_path / "office.yaml").write_text(MAP_SAVER_YAML.format(image="office.pgm"))
    mf = load_map(tmp_path / "office.yaml")
    g = mf.grid
    assert g.shape == (6, 8) and g.resolution == 0.05 and g.origin == (-10.0, -12.5, 0.0)
    assert np.all(g.data[5] == 100)  # image top row = grid row H-1
    assert np.all(g.data[0, 3:6] == -1) and g.data[0, 0] == 0
    out = save_map(g, tmp_path / "again" / "office")
    mf2 = load_map(out)
    assert np.array_equal(mf2.grid.data, g.data) and mf2.grid.origin == g.origin
    # the saved image is byte-identical to what map_saver wrote
    assert np.array_equal(np.asarray(Image.open(mf2.image_path)), img)
    text = open(out).read()
    for key in ("image: office.pgm", "resolution: 0.050000", "origin: [-10.000000, -12.500000, 0.000000]",
                "negate: 0", "occupied_thresh: 0.65", "free_thresh: 0.196"):
        assert key in text


def test_negate_flips_the_probability(tmp_path):
    img = np.array([[0, 255, 128]], dtype=np.uint8)
    write_pgm(tmp_path / "n.pgm", img)
    (tmp_path / "n.yaml").write_text("image: n.pgm\nresolution: 0.1\norigin: [0, 0, 0]\nnegate: 1\n")
    d = load_map(tmp_path / "n.yaml").grid.data
    # negate: p = v / 255 -> black is free, white occupied, 128 (p = 0.502) unknown
    assert list(d[0]) == [0, 100, -1]


def test_scale_mode_keeps_intermediate_values(tmp_path):
    img = np.array([[255, 0, 166, 191]], dtype=np.uint8)
    write_pgm(tmp_path / "s.pgm", img)
    (tmp_path / "s.yaml").write_text("image: s.pgm\nresolution: 0.1\norigin: [0, 0, 0]\nmode: scale\n"
                                     "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    d = load_map(tmp_path / "s.yaml").grid.data
    assert d[0, 0] == 0 and d[0, 1] == 100
    # 166: p = 89/255 = 0.349, ratio (0.349 - 0.196) / (0.65 - 0.196) = 0.337 -> 1 + 98 * 0.337 = 34
    p = (255 - 166) / 255
    assert d[0, 2] == round(1 + 98 * (p - 0.196) / (0.65 - 0.196))
    assert 1 <= d[0, 3] < d[0, 2]  # lighter grey: less occupied


def test_raw_mode_and_png(tmp_path):
    img = np.array([[0, 50, 100, 200]], dtype=np.uint8)
    Image.fromarray(img, mode="L").save(tmp_path / "r.png")
    (tmp_path / "r.yaml").write_text("image: r.png\nresolution: 0.1\norigin: [1, 2, 0.5]\nmode: raw\n")
    g = load_map(tmp_path / "r.yaml").grid
    assert list(g.data[0]) == [0, 50, 100, -1] and g.origin == (1.0, 2.0, 0.5)


def test_save_png_round_trip(tmp_path):
    data = np.zeros((4, 5), dtype=np.int8)
    data[1, 2] = 100
    data[3, :] = -1
    g = OccupancyGrid(data, 0.05, (0.5, -0.5, 0.1))
    out = save_map(g, tmp_path / "p", image_format="png")
    assert os.path.exists(tmp_path / "p.png")
    assert np.array_equal(load_map(out).grid.data, data)


@pytest.mark.parametrize("yaml_text,image,problem", [
    ("image: [unclosed\n", None, "malformed YAML"),
    ("image: missing.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", None, "does not exist"),
    ("image: bad.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", b"this is not an image", "not an image"),
    ("image: ok.pgm\nresolution: -1\norigin: [0, 0, 0]\n", "ok", "resolution"),
    ("image: ok.pgm\nresolution: 0.05\norigin: [0, 0]\n", "ok", "origin"),
    ("image: ok.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", "ok", "mode"),
])
def test_bad_map_files_name_the_file_and_problem(tmp_path, yaml_text, image, problem):
    if image == "ok":
        write_pgm(tmp_path / "ok.pgm", np.full((3, 3), 254))
    elif image is not None:
        (tmp_path / "bad.pgm").write_bytes(image)
    (tmp_path / "m.yaml").write_text(yaml_text)
    with pytest.raises(MapError) as exc:
        load_map(tmp_path / "m.yaml")
    assert problem in str(exc.value)
    assert str(tmp_path) in str(exc.value)

"""ROS map_server maps: a YAML file describing an image (PGM, or PNG/BMP through Pillow).

A map saved here opens in ROS map_server / Nav2 map_server, and their maps open here. Loading
semantics follow ROS: p = (255 - v) / 255 (or v / 255 with ``negate``); in ``trinary`` mode
p > occupied_thresh -> 100, p < free_thresh -> 0, otherwise -1; ``scale`` keeps intermediate
values (1..99); ``raw`` takes the byte as the occupancy percent (> 100 -> unknown). Saving writes
the map_saver trinary convention: free 254, occupied 0, unknown 205.

Every problem raises ``MapError`` naming the file and what is wrong; callers (the map server)
keep their previous map.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import yaml

from ..fsutil import atomic_write_text, atomic_writer
from ..paths import resolve_data_path
from ..validation import as_finite
from .grid import OccupancyGrid

MAX_SIDE = 32768
KNOWN_KEYS = {"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode"}


class MapError(ValueError):
    def __init__(self, path: str | os.PathLike[str], problem: str) -> None:
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


@dataclasses.dataclass
class MapFile:
    grid: OccupancyGrid
    image: np.ndarray  # uint8 (H, W) grey values as stored, top row first
    yaml_path: str
    image_path: str
    negate: bool = False
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196
    mode: str = "trinary"
    warnings: list[str] = dataclasses.field(default_factory=list)

    @property
    def name(self) -> str:
        return Path(self.yaml_path).stem


resolve_map_path = resolve_data_path  # a map path resolves like every other shipped file


def _number(path, key, v) -> float:
    f = as_finite(v)
    if f is None:
        raise MapError(path, f"{key}: must be a finite number, got {v!r}")
    return f


def _read_image(yaml_path: str, image_path: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    if not os.path.exists(image_path):
        raise MapError(yaml_path, f"image file {image_path} does not exist")
    try:
        with Image.open(image_path) as im:
            w, h = im.size
            if w < 1 or h < 1 or w > MAX_SIDE or h > MAX_SIDE:
                raise MapError(image_path, f"image size {w}x{h} is outside 1..{MAX_SIDE}")
            im.load()
            if im.mode in ("L", "P"):
                arr = np.asarray(im.convert("L"), dtype=np.uint8)
            elif im.mode in ("I;16", "I;16B", "I"):
                raise MapError(image_path, f"16-bit images are not supported (mode {im.mode}); save as 8-bit")
            elif im.mode in ("RGB", "RGBA", "LA"):
                # ROS averages the colour channels; the alpha channel is ignored in trinary mode.
                rgb = np.asarray(im.convert("RGB"), dtype=np.float64)
                arr = np.round(rgb.mean(axis=2)).astype(np.uint8)
            elif im.mode == "1":
                arr = np.asarray(im.convert("L"), dtype=np.uint8)
            else:
                raise MapError(image_path, f"unsupported image mode {im.mode}")
    except MapError:
        raise
    except UnidentifiedImageError:
        raise MapError(image_path, "not an image file (PGM, PNG or BMP expected)") from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise MapError(image_path, f"cannot read image: {exc}") from None
    return arr


def grid_from_image(image: np.ndarray, *, resolution: float, origin, negate: bool = False,
                    occupied_thresh: float = 0.65, free_thresh: float = 0.196, mode: str = "trinary") -> OccupancyGrid:
    img = np.asarray(image, dtype=np.uint8)
    if mode == "raw":
        v = img.astype(np.int16)
        data = np.where(v <= 100, v, -1).astype(np.int8)
    else:
        p = (img.astype(np.float64) / 255.0) if negate else ((255.0 - img) / 255.0)
        data = np.full(img.shape, -1, dtype=np.int8)
        data[p > occupied_thresh] = 100
        data[p < free_thresh] = 0
        if mode == "scale":
            mid = (p >= free_thresh) & (p <= occupied_thresh)
            ratio = (p[mid] - free_thresh) / max(occupied_thresh - free_thresh, 1e-12)
            data[mid] = np.clip(np.round(1 + 98 * ratio), 1, 99).astype(np.int8)
    # Image row 0 is the top; grid row 0 is the bottom (the origin row).
    return OccupancyGrid(np.ascontiguousarray(data[::-1]), resolution, tuple(origin))


def load_map(yaml_path: str | os.PathLike[str]) -> MapFile:
    ypath = os.fspath(yaml_path)
    try:
        with open(ypath, encoding="utf-8") as fh:
            meta = yaml.safe_load(fh)
    except FileNotFoundError:
        raise MapError(ypath, "map YAML file does not exist") from None
    except UnicodeDecodeError:
        raise MapError(ypath, "not a YAML text file") from None
    except OSError as exc:
        raise MapError(ypath, f"cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark else ""
        raise MapError(ypath, f"malformed YAML{where}") from None
    if not isinstance(meta, dict):
        raise MapError(ypath, "must be a YAML mapping with image, resolution and origin")
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise MapError(ypath, f"missing required key {key!r}")
    warnings = [f"ignored unknown key {k!r}" for k in meta if k not in KNOWN_KEYS]
    image_name = meta["image"]
    if not isinstance(image_name, str) or not image_name:
        raise MapError(ypath, f"image: must be a file name, got {image_name!r}")
    resolution = _number(ypath, "resolution", meta["resolution"])
    if resolution <= 0:
        raise MapError(ypath, f"resolution: must be > 0, got {resolution}")
    origin = meta["origin"]
    if not isinstance(origin, (list, tuple)) or len(origin) != 3:
        raise MapError(ypath, f"origin: must be a list [x, y, yaw], got {origin!r}")
    origin_t = tuple(_number(ypath, f"origin[{i}]", v) for i, v in enumerate(origin))
    negate = meta.get("negate", 0)
    if negate not in (0, 1) or isinstance(negate, float):
        raise MapError(ypath, f"negate: must be 0 or 1, got {negate!r}")
    occ = _number(ypath, "occupied_thresh", meta.get("occupied_thresh", 0.65))
    free = _number(ypath, "free_thresh", meta.get("free_thresh", 0.196))
    if not (0.0 <= free < occ <= 1.0):
        raise MapError(ypath, f"thresholds: need 0 <= free_thresh < occupied_thresh <= 1, got free {free}, occupied {occ}")
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise MapError(ypath, f"mode: must be trinary, scale or raw, got {mode!r}")
    image_path = image_name if os.path.isabs(image_name) else os.path.join(os.path.dirname(os.path.abspath(ypath)), image_name)
    image = _read_image(ypath, image_path)
    grid = grid_from_image(image, resolution=resolution, origin=origin_t, negate=bool(negate),
                           occupied_thresh=occ, free_thresh=free, mode=mode)
    return MapFile(grid=grid, image=image, yaml_path=ypath, image_path=image_path, negate=bool(negate),
                   occupied_thresh=occ, free_thresh=free, mode=mode, warnings=warnings)


def image_from_grid(grid: OccupancyGrid, occupied_threshold: int = 65, free_threshold: int = 25) -> np.ndarray:
    """map_saver trinary image (top row first): free 254, occupied 0, unknown 205."""
    d = grid.data
    img = np.full(d.shape, 205, dtype=np.uint8)
    img[(d >= 0) & (d <= free_threshold)] = 254
    img[d >= occupied_threshold] = 0
    return np.ascontiguousarray(img[::-1])


def save_map(grid: OccupancyGrid, yaml_path: str | os.PathLike[str], *, image_format: str = "pgm") -> str:
    """Write NAME.yaml + NAME.pgm (map_saver convention). Returns the YAML path."""
    from PIL import Image

    ypath = os.fspath(yaml_path)
    if not ypath.endswith(".yaml"):
        ypath += ".yaml"
    if image_format not in ("pgm", "png"):
        raise ValueError(f"image_format must be pgm or png, got {image_format!r}")
    base = ypath[: -len(".yaml")]
    ipath = f"{base}.{image_format}"
    os.makedirs(os.path.dirname(os.path.abspath(ypath)), exist_ok=True)
    # Image first, YAML last, each replaced whole (temp file, fsync, rename): a failed save
    # (full disk, crash) leaves the previous pair loadable.
    with atomic_writer(ipath) as fh:
        Image.fromarray(image_from_grid(grid), mode="L").save(fh, format="PPM" if image_format == "pgm" else "PNG")
    x, y, yaw = grid.origin
    meta = (
        f"image: {os.path.basename(ipath)}\n"
        f"resolution: {grid.resolution:.6f}\n"
        f"origin: [{x:.6f}, {y:.6f}, {yaw:.6f}]\n"
        "negate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\nmode: trinary\n"
    )
    atomic_write_text(ypath, meta)
    return ypath

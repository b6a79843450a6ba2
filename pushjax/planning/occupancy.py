"""Occupancy maps (map_server YAML + image, or arrays) and their inflation by the car-plus-block outline.

Grid convention: ``occupied (H, W)`` bool, row ``j`` / column ``i`` is the cell whose centre is
``origin + ((i + 0.5) res, (j + 0.5) res)`` m, so row 0 is the bottom of the map (images are flipped on
load, since their first row is the top). Outside the map counts as occupied.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np


class MapError(ValueError):
    """A malformed map file or array; the message names the file and field."""


@dataclasses.dataclass(frozen=True, eq=False)
class OccupancyMap:
    """``occupied (H, W)`` bool grid of ``resolution`` m cells; ``origin`` = (x, y) m of its lower-left corner."""

    occupied: np.ndarray
    resolution: float
    origin: tuple[float, float] = (0.0, 0.0)

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupied.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) m."""
        h, w = self.shape
        x0, y0 = self.origin
        return x0, x0 + w * self.resolution, y0, y0 + h * self.resolution

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """(column i, row j) of the cell holding point (x, y) m; may lie outside the grid."""
        return (
            int(math.floor((x - self.origin[0]) / self.resolution)),
            int(math.floor((y - self.origin[1]) / self.resolution)),
        )

    def centre_of(self, i, j):
        """World (x, y) m of the centre of cell (column i, row j); works on arrays."""
        return (
            self.origin[0] + (np.asarray(i) + 0.5) * self.resolution,
            self.origin[1] + (np.asarray(j) + 0.5) * self.resolution,
        )

    def contains(self, x: float, y: float) -> bool:
        x0, x1, y0, y1 = self.extent
        return x0 <= x < x1 and y0 <= y < y1


def from_array(occupied, resolution: float, origin=(0.0, 0.0)) -> OccupancyMap:
    """Map from an ``(H, W)`` array (bool, or numbers where > 0.5 is occupied); row 0 = bottom."""
    arr = np.asarray(occupied)
    if arr.ndim != 2 or min(arr.shape) < 1:
        raise MapError(f"occupied must be a 2-D array with at least one cell, got shape {arr.shape}")
    if not (math.isfinite(resolution) and resolution > 0):
        raise MapError(f"resolution={resolution} must be > 0 m")
    if len(origin) != 2 or not all(math.isfinite(float(v)) for v in origin):
        raise MapError(f"origin={origin} must be two finite numbers (m)")
    if arr.dtype != bool:
        try:
            arr = np.asarray(arr, dtype=float)
        except (TypeError, ValueError):
            raise MapError(f"occupied must hold bools or numbers, got dtype {np.asarray(occupied).dtype}") from None
        if not np.isfinite(arr).all():  # a NaN cell is not known to be free
            raise MapError(f"occupied holds {int((~np.isfinite(arr)).sum())} NaN or infinite cells")
    occ = arr if arr.dtype == bool else arr > 0.5
    return OccupancyMap(occ, float(resolution), (float(origin[0]), float(origin[1])))


# The planner holds a few (headings, H, W) arrays per map: 4 M cells x 16 headings is ~1 GB of them.
MAX_EMPTY_CELLS = 4_000_000


def empty(extent, resolution: float) -> OccupancyMap:
    """An obstacle-free map covering ``extent`` = (x_min, x_max, y_min, y_max) m."""
    if len(extent) != 4 or not all(math.isfinite(float(v)) for v in extent):
        raise MapError(f"extent={list(extent)} must be four finite numbers x_min x_max y_min y_max (m)")
    if not (math.isfinite(resolution) and resolution > 0):
        raise MapError(f"resolution={resolution} must be > 0 m")
    x0, x1, y0, y1 = (float(v) for v in extent)
    if not (x1 > x0 and y1 > y0):
        raise MapError(f"extent={list(extent)} must have x_max > x_min and y_max > y_min")
    w = max(1, int(math.ceil((x1 - x0) / resolution - 1e-9)))
    h = max(1, int(math.ceil((y1 - y0) / resolution - 1e-9)))
    if w * h > MAX_EMPTY_CELLS:
        raise MapError(
            f"an empty map over x [{x0:g}, {x1:g}], y [{y0:g}, {y1:g}] m at {resolution} m cells "
            f"would have {float(w) * h:.3g} cells, over the {MAX_EMPTY_CELLS:,} allowed; use a coarser "
            f"resolution or a map file"
        )
    return from_array(np.zeros((h, w), dtype=bool), resolution, (x0, y0))


def load_yaml(path) -> OccupancyMap:
    """Loads a map_server map: YAML with ``image``, ``resolution``, ``origin`` [x, y, yaw] and optional
    ``negate``, ``occupied_thresh`` (0.65), ``free_thresh`` (0.196). Black = occupied; cells between
    the thresholds (unknown) count as occupied."""
    import yaml  # map files only: the planner's empty and array maps need no YAML parser
    from PIL import Image  # nor image decoding

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"map file {path} does not exist")
    try:
        meta = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise MapError(f"{path}: not valid YAML: {e}") from None
    if not isinstance(meta, dict):
        raise MapError(f"{path}: must hold a mapping with image, resolution and origin")
    for key in ("image", "resolution", "origin"):
        if key not in meta:
            raise MapError(f"{path}: missing field '{key}'")
    res = meta["resolution"]
    if isinstance(res, bool) or not isinstance(res, (int, float)) or not res > 0:
        raise MapError(f"{path}: resolution={res!r} must be a number > 0 (m per cell)")
    origin = meta["origin"]
    if (
        not isinstance(origin, (list, tuple))
        or len(origin) not in (2, 3)
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in origin)
    ):
        raise MapError(f"{path}: origin={origin!r} must be [x, y, yaw] (m, m, rad)")
    if len(origin) == 3 and abs(origin[2]) > 1e-9:
        raise MapError(f"{path}: origin yaw={origin[2]} is not supported; only 0")
    occ_t = meta.get("occupied_thresh", 0.65)
    free_t = meta.get("free_thresh", 0.196)
    for name, v in (("occupied_thresh", occ_t), ("free_thresh", free_t)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
            raise MapError(f"{path}: {name}={v!r} must be in [0, 1]")
    negate = meta.get("negate", 0)
    if negate not in (0, 1, True, False):
        raise MapError(f"{path}: negate={negate!r} must be 0 or 1")
    if not (isinstance(meta["image"], str) and meta["image"].strip()):
        raise MapError(f"{path}: image={meta['image']!r} must be the image file's path")
    image = Path(meta["image"])
    if not image.is_absolute():
        image = path.parent / image
    if not image.is_file():
        raise MapError(f"{path}: image {image} does not exist")
    try:
        with Image.open(image) as im:
            grey = np.asarray(im.convert("L"), dtype=float)
    except Exception as e:  # noqa: BLE001  (PIL raises several types for broken images)
        raise MapError(f"{path}: cannot read image {image}: {e}") from None
    shade = grey / 255.0
    p_occ = shade if negate else 1.0 - shade
    occupied = ~(p_occ < free_t)  # occupied and unknown cells are both obstacles
    return from_array(occupied[::-1].copy(), float(res), (float(origin[0]), float(origin[1])))


def save_yaml(path, grid: OccupancyMap) -> Path:
    """Writes ``grid`` as map_server YAML + PNG (same stem); returns the YAML path."""
    from PIL import Image  # map files only, as in load_yaml

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    png = path.with_suffix(".png")
    Image.fromarray(np.where(grid.occupied[::-1], 0, 254).astype(np.uint8)).save(png)
    path.write_text(
        f"image: {png.name}\nresolution: {grid.resolution}\n"
        f"origin: [{grid.origin[0]}, {grid.origin[1]}, 0.0]\nnegate: 0\n"
        f"occupied_thresh: 0.65\nfree_thresh: 0.196\n"
    )
    return path


# --------------------------------------------------------------------------------------------------
# Inflation: configuration-space obstacles of the block centre, one layer per heading bin.


def footprint_rectangles(scene) -> list[tuple[float, float, float, float]]:
    """Outline of block + bumper + car as rectangles (x0, x1, y0, y1) m in the block frame.

    ``scene`` is a :class:`pushjax.sim.scene.SceneConfig`; the block centre is the origin and the car
    extends behind it (negative x).
    """
    a = scene.block_side
    car = scene.car
    face = -0.5 * a
    origin_x = face - scene.bumper_offset  # car body origin
    length, width, _ = scene.chassis_size
    rear_axle = origin_x - car.rear_to_origin
    front_axle = rear_axle + car.wheelbase
    r = car.wheel_radius
    return [
        (-0.5 * a, 0.5 * a, -0.5 * a, 0.5 * a),
        (face - scene.bumper_thickness, face, -0.5 * scene.bumper_length, 0.5 * scene.bumper_length),
        (origin_x - 0.5 * length, origin_x + 0.5 * length, -0.5 * width, 0.5 * width),
        (rear_axle - r, front_axle + r, -0.5 * car.track - 0.02, 0.5 * car.track + 0.02),
    ]


def footprint_kernels(rectangles, resolution: float, num_headings: int) -> list[np.ndarray]:
    """Cell offsets ``(K, 2)`` (di, dj) the outline covers, per heading bin (union over the bin).

    ``rectangles`` None or empty means a point footprint (offset (0, 0) only). Sampling is dense
    (a third of a cell, and several headings per bin) so the kernel covers every touched cell.
    """
    if not rectangles:
        return [np.zeros((1, 2), dtype=int) for _ in range(num_headings)]
    step = resolution / 3.0
    pts = []
    for x0, x1, y0, y1 in rectangles:
        xs = np.linspace(x0, x1, max(2, int(math.ceil((x1 - x0) / step)) + 1))
        ys = np.linspace(y0, y1, max(2, int(math.ceil((y1 - y0) / step)) + 1))
        gx, gy = np.meshgrid(xs, ys)
        pts.append(np.stack([gx.ravel(), gy.ravel()], axis=-1))
    pts = np.concatenate(pts)
    kernels = []
    bin_width = 2.0 * math.pi / num_headings
    for b in range(num_headings):
        offs = set()
        for t in np.linspace(-0.5, 0.5, 7):
            th = (b + t) * bin_width
            c, s = math.cos(th), math.sin(th)
            x = c * pts[:, 0] - s * pts[:, 1]
            y = s * pts[:, 0] + c * pts[:, 1]
            # a point in the cell of the centre's neighbour (di, dj): half a cell of slack either way
            offs.update(zip(np.floor(x / resolution + 0.5).astype(int), np.floor(y / resolution + 0.5).astype(int)))
        kernels.append(np.array(sorted(offs), dtype=int))
    return kernels


def inflate(grid: OccupancyMap, kernels) -> np.ndarray:
    """Blocked centre cells ``(num_headings, H, W)`` bool: the outline at that cell and heading bin
    overlaps an occupied cell or leaves the map."""
    h, w = grid.shape
    m = max(int(np.abs(k).max()) for k in kernels)
    padded = np.pad(grid.occupied, m, constant_values=True)
    out = np.zeros((len(kernels), h, w), dtype=bool)
    for b, kernel in enumerate(kernels):
        layer = out[b]
        for di, dj in kernel:
            layer |= padded[m + dj : m + dj + h, m + di : m + di + w]
    return out

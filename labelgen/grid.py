"""Grid geometry and label codes: the one place where cells and metres meet.

The grid lies in the target radar's sensor frame (nuScenes: x forward, y left, metres).
Row i covers x in [x_min + i*res, x_min + (i+1)*res); column j covers y in
[y_min + j*res, y_min + (j+1)*res). Arrays are indexed (row, col) = (x, y).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

FREE, OCCUPIED, UNOBSERVED, IGNORE = 0, 1, 2, 255
LABEL_CODES = {"free": FREE, "occupied": OCCUPIED, "unobserved": UNOBSERVED, "ignore": IGNORE}
CLASS_NAMES = ("free", "occupied", "unobserved")  # index == label code for the 3 classes
N_CLASSES = len(CLASS_NAMES)
# The paper's colours as gray levels (0 black .. 1 white): white occupied, black free, light gray
# unobserved, dark gray ignore. Every picture of labels (show-labels, the report's figures) uses these.
LABEL_COLORS = {FREE: 0.0, OCCUPIED: 1.0, UNOBSERVED: 0.75, IGNORE: 0.35}

RADAR_CHANNELS = ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT", "RADAR_BACK_RIGHT")


@dataclass(frozen=True)
class GridSpec:
    """Metric extent (metres, sensor frame) and cell size of the occupancy grid."""

    x_min: float = 0.0
    x_max: float = 86.0
    y_min: float = -10.0
    y_max: float = 10.0
    res: float = 0.4

    def __post_init__(self):
        if self.res <= 0 or self.x_max <= self.x_min or self.y_max <= self.y_min:
            raise ValueError(f"invalid grid: {self}")
        for lo, hi in ((self.x_min, self.x_max), (self.y_min, self.y_max)):
            n = (hi - lo) / self.res
            if abs(n - round(n)) > 1e-6:
                raise ValueError(f"grid extent {hi - lo} m is not a whole number of {self.res} m cells")

    @property
    def rows(self) -> int:
        return int(round((self.x_max - self.x_min) / self.res))

    @property
    def cols(self) -> int:
        return int(round((self.y_max - self.y_min) / self.res))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    def origin_cell(self) -> tuple[float, float]:
        """Sensor origin (x=0, y=0) in continuous cell coordinates (row, col)."""
        return ((0.0 - self.x_min) / self.res, (0.0 - self.y_min) / self.res)

    def to_fractional(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Metres (N, 2) in the sensor frame -> continuous cell coordinates (row_f, col_f), float;
        cell (i, j) covers [i, i + 1) x [j, j + 1), its centre is (i + 0.5, j + 0.5)."""
        return (xy[:, 0] - self.x_min) / self.res, (xy[:, 1] - self.y_min) / self.res

    def to_cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Metres (N, 2) in the sensor frame -> integer (row, col) and an in-grid mask."""
        rf, cf = self.to_fractional(xy)
        r = np.floor(rf).astype(np.int64)
        c = np.floor(cf).astype(np.int64)
        inside = (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)
        return r, c, inside

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """Cell-centre coordinates in metres, each (rows, cols): x and y."""
        x = self.x_min + (np.arange(self.rows) + 0.5) * self.res
        y = self.y_min + (np.arange(self.cols) + 0.5) * self.res
        return np.meshgrid(x, y, indexing="ij")

    def params(self) -> tuple[float, float, float, int, int]:
        """Plain tuple for numba kernels: (x_min, y_min, res, rows, cols)."""
        return (float(self.x_min), float(self.y_min), float(self.res), self.rows, self.cols)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "GridSpec":
        return cls(**{k: float(d[k]) for k in ("x_min", "x_max", "y_min", "y_max", "res")})


DEFAULT_GRID = GridSpec()

RANGE_BAND_EDGES_M = (0.0, 30.0, 60.0)  # band starts (m, sensor x); the last band ends at the grid's far edge


def range_bands(grid: GridSpec) -> list[tuple[str, int, int]]:
    """(name, row_start, row_stop) per range band of RANGE_BAND_EDGES_M, rows chosen by cell-centre x (m,
    sensor frame; rows ascend in x, so a band is a row range); the scores and the label statistics share them.
    The bands partition the rows: a grid reaching behind the sensor (x_min < 0) gets a band from x_min."""
    x = grid.cell_centers()[0][:, 0]
    start = min(grid.x_min, RANGE_BAND_EDGES_M[0])
    edges = [start] + [e for e in RANGE_BAND_EDGES_M if start < e < grid.x_max] + [grid.x_max]
    out = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        rows = np.flatnonzero((x >= lo) & ((x < hi) | (hi == grid.x_max)))
        if rows.size:
            out.append((f"{lo:g}-{hi:g}", int(rows[0]), int(rows[-1]) + 1))
    return out

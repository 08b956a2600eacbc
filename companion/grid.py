"""The ground-plane grid over the room (room frame, ENU, metres).

Cell (iy, ix) covers x in [x0_m + ix*cell_m, x0_m + (ix+1)*cell_m) and likewise for y; arrays over
the grid are indexed [iy, ix] (row = north, column = east).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Room:
    """An axis-aligned room in the room frame (metres)."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    z_min_m: float = 0.0
    z_max_m: float = 2.0

    def __post_init__(self) -> None:
        for lo, hi, axis in (
            (self.x_min_m, self.x_max_m, "x"),
            (self.y_min_m, self.y_max_m, "y"),
            (self.z_min_m, self.z_max_m, "z"),
        ):
            if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
                raise ValueError(
                    f"room {axis} bounds must be finite with min < max, got [{lo}, {hi}]"
                )

    def contains_xy(self, x_m: float, y_m: float, margin_m: float = 0.0) -> bool:
        return (
            self.x_min_m - margin_m <= x_m <= self.x_max_m + margin_m
            and self.y_min_m - margin_m <= y_m <= self.y_max_m + margin_m
        )


@dataclass(frozen=True)
class Grid:
    """A regular grid of square cells of side ``cell_m`` whose origin corner is (x0_m, y0_m)."""

    x0_m: float
    y0_m: float
    cell_m: float
    nx: int
    ny: int

    def __post_init__(self) -> None:
        if not (self.cell_m > 0 and math.isfinite(self.cell_m)):
            raise ValueError(f"cell size must be positive, got {self.cell_m}")
        if self.nx < 1 or self.ny < 1:
            raise ValueError(f"grid must have at least one cell, got {self.nx} x {self.ny}")

    @staticmethod
    def over_room(room: Room, cell_m: float) -> Grid:
        """The smallest grid of ``cell_m`` cells that covers the room's floor."""
        nx = max(1, math.ceil((room.x_max_m - room.x_min_m) / cell_m - 1e-9))
        ny = max(1, math.ceil((room.y_max_m - room.y_min_m) / cell_m - 1e-9))
        return Grid(room.x_min_m, room.y_min_m, cell_m, nx, ny)

    @staticmethod
    def with_cells(room: Room, nx: int, ny: int) -> Grid:
        """A grid of exactly nx x ny cells over the room (square cells: the larger side rules)."""
        cell_m = max((room.x_max_m - room.x_min_m) / nx, (room.y_max_m - room.y_min_m) / ny)
        return Grid(room.x_min_m, room.y_min_m, cell_m, nx, ny)

    @property
    def cells(self) -> int:
        return self.nx * self.ny

    @property
    def x_max_m(self) -> float:
        return self.x0_m + self.nx * self.cell_m

    @property
    def y_max_m(self) -> float:
        return self.y0_m + self.ny * self.cell_m

    def centers_m(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Cell-centre coordinates, each of shape (ny, nx)."""
        xs = self.x0_m + (np.arange(self.nx) + 0.5) * self.cell_m
        ys = self.y0_m + (np.arange(self.ny) + 0.5) * self.cell_m
        return np.meshgrid(xs, ys)

    def to_cell_float(self, x_m: float, y_m: float) -> tuple[float, float]:
        """Continuous cell coordinates (ix, iy) of a point: cell centres sit at integers."""
        return (x_m - self.x0_m) / self.cell_m - 0.5, (y_m - self.y0_m) / self.cell_m - 0.5

"""Tactile layouts (``schemas/layouts/*.json``): sensor order, names and the glove grid.

The vector order is what models see; a model pretrained on one order is useless on another, so the
simulated hand and every reader map through this one definition.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass

import numpy as np

from vtdata.contract import load_json, schemas_dir

_LAYOUT_ID = re.compile(r"^[a-z0-9_\-]+$")


@dataclass(frozen=True)
class Sensor:
    index: int
    name: str
    finger: str
    segment: str
    grid: tuple[int, int]


@dataclass(frozen=True)
class Calibration:
    """Glove law ``U = a * F**b + c`` (volts from newtons) and its inverse."""

    a: float
    b: float
    c: float
    fit_range_n: tuple[float, float]

    def volts(self, force_n: np.ndarray | float) -> np.ndarray:
        return self.a * np.power(np.maximum(force_n, 0.0), self.b) + self.c

    def newtons(self, volts: np.ndarray | float) -> np.ndarray:
        return np.power(np.maximum((np.asarray(volts) - self.c) / self.a, 0.0), 1.0 / self.b)


@dataclass(frozen=True)
class Layout:
    id: str
    sensors: tuple[Sensor, ...]
    rows: tuple[str, ...]
    cols: tuple[str, ...]
    calibration: Calibration | None
    """The sensors' law (volts from newtons); None for a layout without one (or without sensors)."""
    full_scale_v: float
    glove_threshold: float
    sim_force_threshold_n: float

    def __len__(self) -> int:
        return len(self.sensors)

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.sensors]

    @property
    def grid_shape(self) -> tuple[int, int]:
        return len(self.rows), len(self.cols)

    def index(self, name: str) -> int:
        for s in self.sensors:
            if s.name == name:
                return s.index
        raise KeyError(f"layout {self.id!r} has no sensor {name!r}; sensors: {', '.join(self.names)}")

    def grid_to_vector(self, grid: np.ndarray) -> np.ndarray:
        """``(..., rows, cols)`` glove grid to ``(..., n_sensors)`` vectors in layout order."""
        grid = np.asarray(grid)
        if grid.shape[-2:] != self.grid_shape:
            raise ValueError(f"expected a grid of shape (..., {self.grid_shape}), got {grid.shape}")
        r, c = self._cells
        return grid[..., r, c]

    def vector_to_grid(self, vector: np.ndarray, fill: float = 0.0) -> np.ndarray:
        """Inverse of :meth:`grid_to_vector`; cells without a sensor get ``fill``."""
        vector = np.asarray(vector)
        if vector.shape[-1] != len(self):
            raise ValueError(f"expected vectors of length {len(self)}, got shape {vector.shape}")
        grid = np.full(vector.shape[:-1] + self.grid_shape, fill, dtype=vector.dtype)
        r, c = self._cells
        grid[..., r, c] = vector
        return grid

    @functools.cached_property
    def _cells(self) -> tuple[np.ndarray, np.ndarray]:
        cells = np.array([s.grid for s in self.sensors])
        return cells[:, 0], cells[:, 1]


@functools.cache
def load_layout(layout_id: str = "glove20") -> Layout:
    if not _LAYOUT_ID.match(layout_id):
        raise ValueError(f"bad layout id {layout_id!r}: expected lowercase letters, digits, '_' or '-'")
    if not (schemas_dir() / "layouts" / f"{layout_id}.json").exists():
        known = sorted(p.stem for p in (schemas_dir() / "layouts").glob("*.json"))
        raise KeyError(f"unknown tactile layout {layout_id!r}; known: {', '.join(known)}")
    doc = load_json("layouts", f"{layout_id}.json")
    sensors = tuple(
        Sensor(s["index"], s["name"], s["finger"], s["segment"], (s["grid"][0], s["grid"][1]))
        for s in doc["sensors"]
    )
    if [s.index for s in sensors] != list(range(len(sensors))):
        raise ValueError(f"layout {layout_id}: sensor indices must be 0..n-1 in order")
    cal = doc.get("calibration")
    binz = doc.get("binarize", {})  # a layout without sensors (none) has neither
    return Layout(
        id=doc["id"],
        sensors=sensors,
        rows=tuple(doc["grid"]["rows"]),
        cols=tuple(doc["grid"]["cols"]),
        calibration=Calibration(cal["a"], cal["b"], cal["c"], tuple(cal["fit_range_N"])) if cal else None,
        full_scale_v=float(binz.get("full_scale_V", 1.0)),
        glove_threshold=float(binz.get("glove_normalized_threshold", 0.5)),
        sim_force_threshold_n=float(binz.get("sim_force_threshold_N", 0.0)),
    )

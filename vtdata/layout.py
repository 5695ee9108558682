"""Tactile layouts (``schemas/layouts/*.json``): sensor order, names and the glove grid.

The vector order is what models see; a model pretrained on one order is useless on another, so the
simulated hand and every reader map through this one definition.
"""

from __future__ import annotations

import functools
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtdata.contract import load_json, schemas_dir

_LAYOUT_ID = re.compile(r"^[a-z0-9_\-]+$")
MAX_SENSORS = 4096


@dataclass(frozen=True)
class Sensor:
    index: int
    name: str
    finger: str = ""
    segment: str = ""
    grid: tuple[int, int] | None = None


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
    raw_threshold: tuple[float, ...] | None = None
    """A layout of your own: contact where the raw value exceeds this (one per sensor); None with no
    ``binarize.threshold`` (then only raw values are stored) or for the glove (its own law below)."""
    doc: dict | None = None
    """The layout file's document, for layouts not in ``schemas/layouts`` (stores keep it in their manifest)."""

    @property
    def binarizes(self) -> bool:
        """Whether contact events can be made from raw values (the glove's law, or thresholds of its own)."""
        return self.raw_threshold is not None or self.calibration is not None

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
        if any(s.grid is None for s in self.sensors):
            raise ValueError(f"layout {self.id!r} has no grid cell for every sensor")
        cells = np.array([s.grid for s in self.sensors]).reshape(-1, 2)
        return cells[:, 0], cells[:, 1]


@functools.cache
def load_layout(layout_id: str = "glove20") -> Layout:
    """A built-in layout (``schemas/layouts/ID.json``)."""
    if not _LAYOUT_ID.match(layout_id):
        raise ValueError(f"bad layout id {layout_id!r}: expected lowercase letters, digits, '_' or '-'")
    if not (schemas_dir() / "layouts" / f"{layout_id}.json").exists():
        raise KeyError(f"unknown tactile layout {layout_id!r}; known: {', '.join(builtin_layouts())} (or a layout "
                       "file ID.json next to the profile)")
    return layout_from_doc(load_json("layouts", f"{layout_id}.json"), f"schemas/layouts/{layout_id}.json", builtin=True)


def builtin_layouts() -> list[str]:
    return sorted(p.stem for p in (schemas_dir() / "layouts").glob("*.json"))


def find_layout(layout_id: str, near: Path | None = None) -> Layout:
    """Layout ``layout_id``: built in, or the file ``ID.json`` in the folder ``near`` (a profile's)."""
    if layout_id in builtin_layouts() or near is None or not (Path(near) / f"{layout_id}.json").is_file():
        return load_layout(layout_id)
    path = Path(near) / f"{layout_id}.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not JSON ({exc}); a layout is a JSON object (docs/profiles.md)") from None
    return layout_from_doc(doc, str(path))


def store_layout_of(manifest: dict) -> Layout:
    """The layout of a store: its manifest's copy of a layout file, else the built-in one it names."""
    from vtdata.store.manifest import MANIFEST  # here: the layouts do not import the store (pyarrow)

    doc = manifest.get("layout_doc")
    return layout_from_doc(doc, f"{MANIFEST} layout_doc") if doc else load_layout(manifest["layout"])


def layout_from_doc(doc, source: str, builtin: bool = False) -> Layout:
    """A layout from its JSON document; ValueError in one line naming ``source`` and the key."""
    def bad(key: str, what: str) -> ValueError:
        return ValueError(f"{source}: {key}: {what} (docs/profiles.md, layouts)")

    if not isinstance(doc, dict):
        raise bad("(top level)", "expected a JSON object")
    lid = doc.get("id")
    if not isinstance(lid, str) or not _LAYOUT_ID.match(lid):
        raise bad("id", f"expected lowercase letters, digits, '_' or '-', got {lid!r:.40}")
    raw_sensors = doc.get("sensors")
    if not isinstance(raw_sensors, list) or len(raw_sensors) > MAX_SENSORS:
        raise bad("sensors", f"expected a list of at most {MAX_SENSORS} sensors")
    sensors = []
    for i, s in enumerate(raw_sensors):
        if not isinstance(s, dict) or not isinstance(s.get("name"), str) or not s["name"]:
            raise bad(f"sensors/{i}", "expected an object with a name")
        if s.get("index", i) != i:
            raise bad(f"sensors/{i}/index", f"sensor indices must be 0..n-1 in order, got {s.get('index')!r}")
        grid = s.get("grid")
        sensors.append(Sensor(i, s["name"], str(s.get("finger", "")), str(s.get("segment", "")),
                              (int(grid[0]), int(grid[1])) if grid is not None else None))
    names = [s.name for s in sensors]
    if len(set(names)) != len(names):
        raise bad("sensors", "sensor names must be unique")
    grid = doc.get("grid") or {"rows": [], "cols": []}
    cal = doc.get("calibration")
    binz = doc.get("binarize") or {}
    raw_threshold = None
    if "threshold" in binz:
        thr = binz["threshold"]
        thr = [thr] * len(sensors) if isinstance(thr, (int, float)) and not isinstance(thr, bool) else thr
        if not isinstance(thr, list) or len(thr) != len(sensors) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in thr):
            raise bad("binarize/threshold", f"expected one number or {len(sensors)} (one per sensor)")
        raw_threshold = tuple(float(v) for v in thr)
    try:
        calibration = Calibration(cal["a"], cal["b"], cal["c"], tuple(cal["fit_range_N"])) if cal else None
    except (KeyError, TypeError) as exc:
        raise bad("calibration", f"expected a, b, c and fit_range_N ({exc})") from None
    return Layout(
        id=lid,
        sensors=tuple(sensors),
        rows=tuple(grid.get("rows", ())),
        cols=tuple(grid.get("cols", ())),
        calibration=calibration,
        full_scale_v=float(binz.get("full_scale_V", 1.0)),
        glove_threshold=float(binz.get("glove_normalized_threshold", 0.5)),
        sim_force_threshold_n=float(binz.get("sim_force_threshold_N", 0.0)),
        raw_threshold=raw_threshold,
        doc=None if builtin else doc,
    )

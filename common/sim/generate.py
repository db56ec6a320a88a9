"""Reproducible city-disaster scenes: a street grid of standing and collapsed buildings and ruins, with
PoIs on and around building walls, on roofs and on the ground (for P in 175..475 and any U).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from disastervc.common.sim.scene import Scene, scene_from_dict

DEFAULT_START_M = (500.0, 500.0, 100.0)
WALL_OFFSET_M = 1.0
"""PoIs on a wall sit this far outside it, so a UV can hover beside them."""


@dataclass(frozen=True)
class CitySpec:
    """What the generator builds; defaults are the paper's 1000 x 1000 x 200 m workzone."""

    n_pois: int = 250
    n_uvs: int = 2
    seed: int = 0
    name: str = ""
    workzone_m: tuple[float, float, float] = (1000.0, 1000.0, 200.0)
    block_m: float = 125.0
    """City block pitch; streets between blocks stay free for flying and driving."""
    plaza_radius_m: float = 90.0
    """No building within this horizontal radius of the UV start, so every move out of it is possible."""
    data_mbit: float = 10.0

    def __post_init__(self) -> None:
        if self.n_pois < 1:
            raise ValueError(f"n_pois must be at least 1, got {self.n_pois}")
        if self.n_uvs < 1:
            raise ValueError(f"n_uvs must be at least 1, got {self.n_uvs}")
        if self.data_mbit <= 0:
            raise ValueError(f"data_mbit must be positive, got {self.data_mbit}")


def generate_city(spec: CitySpec) -> Scene:
    """A scene for ``spec``; the same spec always gives the same scene."""
    rng = np.random.default_rng(spec.seed)
    workzone = np.asarray(spec.workzone_m, dtype=float)
    start = np.array([workzone[0] / 2, workzone[1] / 2, min(DEFAULT_START_M[2], workzone[2] / 2)])
    obstacles = _buildings(rng, workzone, start, spec)
    pois = _pois(rng, workzone, obstacles, spec)
    raw = {
        "format": "disastervc-scene/1",
        "name": spec.name or f"city-p{spec.n_pois}-u{spec.n_uvs}-s{spec.seed}",
        "workzone_m": workzone.tolist(),
        "obstacles": obstacles,
        "pois": [{"position_m": [round(v, 2) for v in p], "data_mbit": spec.data_mbit} for p in pois],
        "uv_start_m": [start.tolist()] * spec.n_uvs,
        "params": {},
    }
    return scene_from_dict(raw, source=raw["name"])


def _buildings(rng: np.random.Generator, workzone: np.ndarray, start: np.ndarray,
               spec: CitySpec) -> list[dict]:
    obstacles: list[dict] = []
    street = 0.28 * spec.block_m
    for bx in np.arange(0.0, workzone[0] - 1.0, spec.block_m):
        for by in np.arange(0.0, workzone[1] - 1.0, spec.block_m):
            low = np.array([bx + street / 2, by + street / 2])
            high = np.array([bx + spec.block_m - street / 2, by + spec.block_m - street / 2])
            centre = (low + high) / 2
            if np.hypot(*(centre - start[:2])) < spec.plaza_radius_m + spec.block_m / 2:
                continue
            kind = rng.choice(["building", "building", "collapsed", "ruin"])
            size = high - low
            if kind == "building":
                shrink = rng.uniform(0.55, 0.95, size=2) * size
                height = rng.uniform(40.0, 0.85 * workzone[2])
            elif kind == "collapsed":
                shrink = rng.uniform(0.7, 1.0, size=2) * size
                height = rng.uniform(8.0, 30.0)
            else:
                shrink = rng.uniform(0.2, 0.45, size=2) * size
                height = rng.uniform(3.0, 12.0)
            corner = low + rng.uniform(0.0, 1.0, size=2) * (size - shrink)
            obstacles.append({"min_m": [round(corner[0], 1), round(corner[1], 1), 0.0],
                              "max_m": [round(corner[0] + shrink[0], 1), round(corner[1] + shrink[1], 1),
                                        round(float(height), 1)],
                              "kind": str(kind)})
    return obstacles


def _pois(rng: np.random.Generator, workzone: np.ndarray, obstacles: list[dict], spec: CitySpec) -> list:
    """PoIs: 45% on building walls at any height, 15% on roofs, 40% on the ground (streets, rubble)."""
    box_min = np.array([o["min_m"] for o in obstacles]).reshape(-1, 3)
    box_max = np.array([o["max_m"] for o in obstacles]).reshape(-1, 3)
    pois: list[np.ndarray] = []
    while len(pois) < spec.n_pois:
        roll = rng.uniform()
        if obstacles and roll < 0.45:
            point = _on_wall(rng, box_min, box_max)
        elif obstacles and roll < 0.60:
            i = rng.integers(len(obstacles))
            point = np.array([rng.uniform(box_min[i, 0], box_max[i, 0]),
                              rng.uniform(box_min[i, 1], box_max[i, 1]), box_max[i, 2]])
        else:
            point = np.array([rng.uniform(0, workzone[0]), rng.uniform(0, workzone[1]), rng.uniform(0.0, 2.0)])
        inside_box = np.any(np.all((point > box_min) & (point < box_max), axis=1)) if obstacles else False
        if np.all(point >= 0) and np.all(point <= workzone) and not inside_box:
            pois.append(point)
    return pois


def _on_wall(rng: np.random.Generator, box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    i = rng.integers(box_min.shape[0])
    low, high = box_min[i], box_max[i]
    axis = rng.integers(2)
    side = rng.integers(2)
    point = rng.uniform(low, high)
    point[axis] = (high[axis] + WALL_OFFSET_M) if side else (low[axis] - WALL_OFFSET_M)
    return point


def tiny_scene() -> Scene:
    """The test scene: 300 x 300 x 100 m, two buildings, 12 PoIs near the start, 2 UVs, T = 60."""
    raw = {
        "format": "disastervc-scene/1",
        "name": "tiny",
        "workzone_m": [300.0, 300.0, 100.0],
        "obstacles": [{"min_m": [40.0, 40.0, 0.0], "max_m": [100.0, 90.0, 70.0], "kind": "building"},
                      {"min_m": [190.0, 200.0, 0.0], "max_m": [260.0, 260.0, 20.0], "kind": "collapsed"}],
        "pois": [{"position_m": p, "data_mbit": 10.0} for p in (
            [101.0, 60.0, 30.0], [70.0, 91.0, 50.0], [39.0, 70.0, 10.0], [80.0, 60.0, 70.0],
            [220.0, 230.0, 20.0], [189.0, 230.0, 5.0], [150.0, 150.0, 0.0], [250.0, 60.0, 0.0],
            [60.0, 250.0, 1.0], [280.0, 280.0, 0.0], [150.0, 40.0, 0.0], [40.0, 150.0, 0.0])],
        "uv_start_m": [[150.0, 150.0, 50.0], [150.0, 150.0, 50.0]],
        "params": {"T": 60, "e0_kj": 300.0},
    }
    return scene_from_dict(raw, source="tiny")

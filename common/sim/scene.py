"""Scene files: the workzone, its obstacles, PoIs and UV start positions (format ``disastervc-scene/1``).

A scene file is JSON::

    {
      "format": "disastervc-scene/1",
      "name": "example",
      "workzone_m": [1000, 1000, 200],
      "obstacles": [{"min_m": [100, 100, 0], "max_m": [160, 150, 80], "kind": "building"}],
      "pois": [{"position_m": [120, 160, 40], "data_mbit": 10.0}],
      "uv_start_m": [[500, 500, 100], [500, 500, 100]],
      "params": {"T": 400, "snr0_db": 15.0}
    }

Obstacles are axis-aligned boxes; ``kind`` (``building``, ``collapsed``, ``ruin``) is optional and only
used for drawing. A PoI may sit on an obstacle's surface but not strictly inside it. The number of
UVs is the number of start positions. ``params`` overrides any field of :class:`SimParams`.

Loading checks everything and raises :class:`SceneError` naming the offending field.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from disastervc.common.sim.params import SimParams, check_param_names

SCENE_FORMAT = "disastervc-scene/1"
OBSTACLE_KINDS = ("building", "collapsed", "ruin")
MAX_GRID_CUBES = 4_000_000
"""Largest observation grid a scene may make (each env holds 2 float32 channels of it: 32 MB here)."""
_TOP_LEVEL_KEYS = {"format", "name", "workzone_m", "obstacles", "pois", "uv_start_m", "params"}


class SceneError(ValueError):
    """A scene file or scene object is not valid; the message names the field and the file."""


@dataclass(frozen=True)
class Scene:
    """An immutable, validated scene. Arrays are float64 metres / Mbit."""

    name: str
    workzone_m: np.ndarray  # (3,)
    obstacle_min_m: np.ndarray  # (K, 3)
    obstacle_max_m: np.ndarray  # (K, 3)
    poi_position_m: np.ndarray  # (P, 3)
    poi_data_mbit: np.ndarray  # (P,)
    uv_start_m: np.ndarray  # (U, 3)
    params: dict[str, Any] = field(default_factory=dict)
    obstacle_kinds: tuple[str, ...] = ()

    @property
    def n_pois(self) -> int:
        return int(self.poi_position_m.shape[0])

    @property
    def n_uvs(self) -> int:
        return int(self.uv_start_m.shape[0])

    @property
    def n_obstacles(self) -> int:
        return int(self.obstacle_min_m.shape[0])

    def sim_params(self, **overrides: Any) -> SimParams:
        """The scene's parameters on top of the defaults, then ``overrides`` on top of those."""
        return SimParams().replace(**self.params).replace(**overrides)

    def to_dict(self) -> dict[str, Any]:
        obstacles = []
        for i in range(self.n_obstacles):
            entry: dict[str, Any] = {"min_m": _plain(self.obstacle_min_m[i]),
                                     "max_m": _plain(self.obstacle_max_m[i])}
            if self.obstacle_kinds:
                entry["kind"] = self.obstacle_kinds[i]
            obstacles.append(entry)
        return {
            "format": SCENE_FORMAT,
            "name": self.name,
            "workzone_m": _plain(self.workzone_m),
            "obstacles": obstacles,
            "pois": [{"position_m": _plain(self.poi_position_m[i]),
                      "data_mbit": float(self.poi_data_mbit[i])} for i in range(self.n_pois)],
            "uv_start_m": [_plain(p) for p in self.uv_start_m],
            "params": dict(self.params),
        }

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1) + "\n")


def _plain(values: np.ndarray) -> list[float]:
    return [round(float(v), 3) for v in values]


def bundled_scene_names() -> list[str]:
    folder = resources.files("disastervc.common.sim").joinpath("scenes")
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".json"))


def load_scene(name_or_path: str | Path | Scene) -> Scene:
    """A bundled scene by name (``city-earthquake``, ``tiny``, ...) or a scene file by path."""
    if isinstance(name_or_path, Scene):
        return name_or_path
    text_name = str(name_or_path)
    if text_name in bundled_scene_names():
        resource = resources.files("disastervc.common.sim").joinpath("scenes", f"{text_name}.json")
        return scene_from_json(resource.read_text(), source=f"bundled scene {text_name!r}")
    path = Path(text_name)
    if not path.is_file():
        raise SceneError(f"scene {text_name!r}: no such file, and not a bundled scene "
                         f"(bundled: {', '.join(bundled_scene_names())})")
    return scene_from_json(path.read_text(), source=str(path))


def scene_from_json(text: str, source: str = "<string>") -> Scene:
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneError(f"{source}: not valid JSON: {exc}") from None
    except RecursionError:
        raise SceneError(f"{source}: nested too deeply to be a scene (a scene is at most four levels deep)") from None
    return scene_from_dict(raw, source)


def scene_from_dict(raw: Any, source: str = "<dict>") -> Scene:
    """Validate a parsed scene document and build a :class:`Scene`."""
    if not isinstance(raw, dict):
        raise SceneError(f"{source}: a scene is a JSON object, got {type(raw).__name__}")
    fmt = raw.get("format")
    if fmt != SCENE_FORMAT:
        raise SceneError(f"{source}: format: expected {SCENE_FORMAT!r}, got {fmt!r}")
    unknown = sorted(set(raw) - _TOP_LEVEL_KEYS)
    if unknown:
        raise SceneError(f"{source}: unknown top-level field {', '.join(map(repr, unknown))}")
    for key in ("workzone_m", "pois", "uv_start_m"):
        if key not in raw:
            raise SceneError(f"{source}: {key}: missing")
    name = raw.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        raise SceneError(f"{source}: name: expected a non-empty string, got {name!r}")

    workzone = _vector(raw["workzone_m"], f"{source}: workzone_m")
    if np.any(workzone <= 0):
        raise SceneError(f"{source}: workzone_m: every side must be positive, got {workzone.tolist()}")
    from disastervc.common.sim.observation import CUBE_M  # observation imports this module

    cubes = float(np.prod(np.ceil(workzone / CUBE_M)))
    if cubes > MAX_GRID_CUBES:
        raise SceneError(f"{source}: workzone_m: {workzone.tolist()} is {cubes:.3g} observation cubes of {CUBE_M:g} m; "
                         f"at most {MAX_GRID_CUBES:,} (the paper's 1000 x 1000 x 200 m is 25,000)")

    obstacle_min, obstacle_max, kinds = _obstacles(raw.get("obstacles", []), workzone, source)
    poi_pos, poi_data = _pois(raw["pois"], workzone, obstacle_min, obstacle_max, source)
    uv_start = _uv_starts(raw["uv_start_m"], workzone, obstacle_min, obstacle_max, source)

    params = raw.get("params", {})
    if not isinstance(params, dict):
        raise SceneError(f"{source}: params: expected an object, got {type(params).__name__}")
    try:
        check_param_names(params, where=f"{source}: params")
        SimParams().replace(**params)
    except (ValueError, TypeError) as exc:
        raise SceneError(f"{source}: {exc}") from None
    return Scene(name=name, workzone_m=workzone, obstacle_min_m=obstacle_min, obstacle_max_m=obstacle_max,
                 poi_position_m=poi_pos, poi_data_mbit=poi_data, uv_start_m=uv_start, params=dict(params),
                 obstacle_kinds=kinds)


def _vector(value: Any, where: str) -> np.ndarray:
    if (not isinstance(value, list | tuple) or len(value) != 3
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise SceneError(f"{where}: expected [x, y, z] numbers, got {value!r}")
    vector = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(vector)):
        raise SceneError(f"{where}: values must be finite, got {value!r}")
    return vector


def _inside_workzone(point: np.ndarray, workzone: np.ndarray) -> bool:
    return bool(np.all(point >= 0) and np.all(point <= workzone))


def _strictly_inside_any(point: np.ndarray, box_min: np.ndarray, box_max: np.ndarray) -> int:
    """Index of the first box that holds ``point`` strictly inside, or -1."""
    if box_min.shape[0] == 0:
        return -1
    inside = np.all((point > box_min) & (point < box_max), axis=1)
    hits = np.flatnonzero(inside)
    return int(hits[0]) if hits.size else -1


def _obstacles(raw: Any, workzone: np.ndarray, source: str) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    if not isinstance(raw, list):
        raise SceneError(f"{source}: obstacles: expected a list, got {type(raw).__name__}")
    mins, maxs, kinds = [], [], []
    for i, entry in enumerate(raw):
        where = f"{source}: obstacles[{i}]"
        if not isinstance(entry, dict) or set(entry) - {"min_m", "max_m", "kind"} or "min_m" not in entry \
                or "max_m" not in entry:
            raise SceneError(f"{where}: expected {{\"min_m\": [x,y,z], \"max_m\": [x,y,z]}} "
                             f"(optional \"kind\"), got {entry!r}")
        low = _vector(entry["min_m"], f"{where}.min_m")
        high = _vector(entry["max_m"], f"{where}.max_m")
        if np.any(high <= low):
            raise SceneError(f"{where}: inverted or flat box: max_m {high.tolist()} must exceed "
                             f"min_m {low.tolist()} on every axis")
        if np.any(low < 0) or np.any(high > workzone):
            raise SceneError(f"{where}: box {low.tolist()}..{high.tolist()} leaves the workzone "
                             f"{workzone.tolist()}")
        kind = entry.get("kind", "building")
        if kind not in OBSTACLE_KINDS:
            raise SceneError(f"{where}.kind: expected one of {OBSTACLE_KINDS}, got {kind!r}")
        mins.append(low)
        maxs.append(high)
        kinds.append(kind)
    shape = (len(mins), 3)
    return (np.asarray(mins, dtype=np.float64).reshape(shape), np.asarray(maxs, dtype=np.float64).reshape(shape),
            tuple(kinds))


def _pois(raw: Any, workzone: np.ndarray, box_min: np.ndarray, box_max: np.ndarray,
          source: str) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(raw, list) or not raw:
        raise SceneError(f"{source}: pois: expected a non-empty list")
    positions, data = [], []
    for i, entry in enumerate(raw):
        where = f"{source}: pois[{i}]"
        if not isinstance(entry, dict) or set(entry) != {"position_m", "data_mbit"}:
            raise SceneError(f"{where}: expected {{\"position_m\": [x,y,z], \"data_mbit\": number}}, "
                             f"got {entry!r}")
        position = _vector(entry["position_m"], f"{where}.position_m")
        amount = entry["data_mbit"]
        if isinstance(amount, bool) or not isinstance(amount, int | float) or not math.isfinite(amount):
            raise SceneError(f"{where}.data_mbit: expected a finite number, got {amount!r}")
        if amount <= 0:
            raise SceneError(f"{where}.data_mbit: must be positive, got {amount}")
        if not _inside_workzone(position, workzone):
            raise SceneError(f"{where}.position_m: {position.tolist()} is outside the workzone "
                             f"{workzone.tolist()}")
        hit = _strictly_inside_any(position, box_min, box_max)
        if hit >= 0:
            raise SceneError(f"{where}.position_m: {position.tolist()} is inside obstacles[{hit}]")
        positions.append(position)
        data.append(float(amount))
    return np.asarray(positions, dtype=np.float64), np.asarray(data, dtype=np.float64)


def _uv_starts(raw: Any, workzone: np.ndarray, box_min: np.ndarray, box_max: np.ndarray,
               source: str) -> np.ndarray:
    if not isinstance(raw, list) or not raw:
        raise SceneError(f"{source}: uv_start_m: expected a non-empty list of [x, y, z]")
    starts = []
    for i, entry in enumerate(raw):
        where = f"{source}: uv_start_m[{i}]"
        position = _vector(entry, where)
        if not _inside_workzone(position, workzone):
            raise SceneError(f"{where}: {position.tolist()} is outside the workzone {workzone.tolist()}")
        hit = _strictly_inside_any(position, box_min, box_max)
        if hit >= 0:
            raise SceneError(f"{where}: {position.tolist()} is inside obstacles[{hit}]")
        starts.append(position)
    return np.asarray(starts, dtype=np.float64)

"""Which (setting, algorithm) runs each experiment of section 6 consists of, at a given preset.

A plan is a list of :class:`RunSpec`; the P and U sweeps also write their generated scenes under
``OUT/scenes/`` (a scene file path is what a TrainConfig and the evaluator take).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from disastervc.common.algos.config import make_algo_config
from disastervc.common.experiments.presets import ALL_ALGORITHMS, PLANNER_NAMES, Preset
from disastervc.common.sim.generate import CitySpec, generate_city
from disastervc.common.sim.scene import Scene, load_scene

DISPLAY_NAMES = {"drl-disastervc": "DRL-DisasterVC(3D)", "impala": "IMPALA", "impact": "IMPACT", "ca2c": "CA2C",
                 "sp-ga": "SP", "random": "Random"}
"""Our algorithm names -> the paper's (the keys of reference_results.json)."""
ABLATION_VARIANTS: tuple[tuple[str, dict[str, Any]], ...] = (
    ("DRL-DisasterVC(3D)", {}),
    ("w/o PC", {"use_pc": False}),
    ("w/o MHRA", {"use_mhra": False}),
    ("w/o PC, MHRA", {"use_pc": False, "use_mhra": False}),
)
"""Table 1's rows (the labels are the reference file's) and the overrides that remove each part."""
SWEEP_VARIABLES = {"pois": "P", "uvs": "U", "snr": "snr0"}
"""The setting key each sweep varies (Figs 4, 5, 6)."""
PAPER_DEFAULT_SETTING = {"P": 250, "U": 2, "snr0": 15.0}
"""Section 6's fixed values when a sweep does not vary them."""


@dataclass(frozen=True)
class RunSpec:
    """One training run (learned algorithms) or none (planners), then one evaluation."""

    experiment: str
    label: str
    """Row or line name in the report: the paper's algorithm name, an ablation variant, or H/b_K."""
    algo: str
    scene: str
    """Bundled scene name or scene file path."""
    setting: dict[str, float] = field(default_factory=dict)
    """P, U, snr0 of the run (and H, b_K for heads-bk): what the report matches the paper's numbers by."""
    algo_overrides: dict[str, Any] = field(default_factory=dict)
    sim_params: dict[str, Any] = field(default_factory=dict)
    run_dir: str = ""
    """Training run directory (learned algorithms only)."""
    seed: int | None = None
    """Training seed of this run (learned, after :func:`expand_seeds`); None for a plan's row or a planner."""
    architecture: str = ""
    """The network that produced a learned row (AlgoConfig.architecture, resolved when planned); "" for planners."""

    @property
    def learned(self) -> bool:
        return self.algo not in PLANNER_NAMES

    @property
    def row(self) -> tuple[str, tuple[tuple[str, float], ...]]:
        """What the seeds of one (setting, algorithm) share: the key intervals are pooled by."""
        return self.label, tuple(sorted(self.setting.items()))

    def describe(self) -> str:
        setting = ", ".join(f"{k}={_short(v)}" for k, v in self.setting.items())
        seed = f", seed {self.seed}" if self.seed is not None else ""
        return f"{self.label} ({setting}{seed})"


def _short(value: float) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _slug(text: str) -> str:
    cleaned = "".join(c if c.isalnum() or c in "-." else "-" for c in text.lower())
    return "-".join(part for part in cleaned.split("-") if part)


def base_setting(scene: Scene, snr0_db: float) -> dict[str, float]:
    return {"P": scene.n_pois, "U": scene.n_uvs, "snr0": float(snr0_db)}


def _spec(experiment: str, label: str, algo: str, scene: str, setting: dict[str, float], preset: Preset,
          out: Path, overrides: dict[str, Any] | None = None, sim: dict[str, Any] | None = None,
          tag: str = "") -> RunSpec:
    learned = algo not in PLANNER_NAMES
    run_dir = str(out / "runs" / _slug(f"{tag}-{label}" if tag else label)) if learned else ""
    algo_overrides = {**(preset.overrides if learned else {}), **(overrides or {})}
    architecture = make_algo_config(algo, **algo_overrides).architecture if learned else ""
    return RunSpec(experiment=experiment, label=label, algo=algo, scene=scene, setting=dict(setting),
                   algo_overrides=algo_overrides, sim_params=preset.sim_params(**(sim or {})), run_dir=run_dir,
                   architecture=architecture)


def expand_seeds(specs: list[RunSpec], seeds: int, first_seed: int = 0) -> list[RunSpec]:
    """One run per training seed of every learned spec (``first_seed`` ... ``first_seed + seeds - 1``,
    each in ``RUN_DIR/seedN``), planners once; the order keeps a plan's rows together."""
    expanded: list[RunSpec] = []
    for spec in specs:
        if not spec.learned:
            expanded.append(spec)
            continue
        for seed in range(first_seed, first_seed + seeds):
            expanded.append(dataclasses.replace(spec, seed=seed, run_dir=str(Path(spec.run_dir) / f"seed{seed}")))
    return expanded


def _scene_snr(scene: Scene, preset: Preset) -> float:
    return float(scene.sim_params(**preset.sim_params()).snr0_db)


def plan_main(preset: Preset, out: Path) -> list[RunSpec]:
    """Section 6.3 at U = 2, P = 250, snr0 = 15 dB: all six algorithms on the preset's scene."""
    scene = load_scene(preset.scene)
    setting = base_setting(scene, _scene_snr(scene, preset))
    return [_spec("main", DISPLAY_NAMES[algo], algo, preset.scene, setting, preset, out) for algo in ALL_ALGORITHMS]


def plan_ablation(preset: Preset, out: Path) -> list[RunSpec]:
    """Table 1: DRL-DisasterVC(3D) with and without pixel control and MHRA."""
    scene = load_scene(preset.scene)
    setting = base_setting(scene, _scene_snr(scene, preset))
    return [_spec("ablation", label, "drl-disastervc", preset.scene, setting, preset, out, overrides)
            for label, overrides in ABLATION_VARIANTS]


PAPER_BEST_CELL = (4, 3)
"""Table 2's best (H, b_K), the centre of the ``cross`` design."""


def heads_bk_cells(preset: Preset) -> list[tuple[int, int]]:
    """(H, b_K) of Table 2 at ``preset``: the full grid, or the cross through H = 4, b_K = 3."""
    if preset.heads_bk_design == "grid":
        return [(heads, b_k) for b_k in preset.bk_grid for heads in preset.heads_grid]
    best_heads, best_bk = PAPER_BEST_CELL
    cells = [(heads, best_bk) for heads in preset.heads_grid]
    cells += [(best_heads, b_k) for b_k in preset.bk_grid if (best_heads, b_k) not in cells]
    return sorted(cells, key=lambda cell: (cell[1], cell[0]))


def plan_heads_bk(preset: Preset, out: Path) -> list[RunSpec]:
    """Table 2: DRL-DisasterVC(3D) at every (H, b_K) of :func:`heads_bk_cells`."""
    scene = load_scene(preset.scene)
    setting = base_setting(scene, _scene_snr(scene, preset))
    return [_spec("heads-bk", f"H={heads}, b_K={b_k}", "drl-disastervc", preset.scene,
                  {**setting, "H": heads, "b_K": b_k}, preset, out, {"heads": heads, "b_K": b_k})
            for heads, b_k in heads_bk_cells(preset)]


def _city_scene(preset: Preset, out: Path, n_pois: int, n_uvs: int) -> tuple[str, Scene]:
    shape = preset.city
    spec = CitySpec(n_pois=n_pois, n_uvs=n_uvs, seed=shape.seed, workzone_m=shape.workzone_m,
                    block_m=shape.block_m, plaza_radius_m=shape.plaza_radius_m)
    scene = generate_city(spec)
    path = out / "scenes" / f"{scene.name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    scene.save(path)
    return str(path), scene


def _sweep(experiment: str, preset: Preset, out: Path,
           settings: list[tuple[str, Scene, dict[str, Any]]]) -> list[RunSpec]:
    specs: list[RunSpec] = []
    variable = SWEEP_VARIABLES[experiment]
    for scene_ref, scene, sim in settings:
        snr0 = float(scene.sim_params(**preset.sim_params(**sim)).snr0_db)
        setting = base_setting(scene, snr0)
        tag = f"{variable}{_short(setting[variable])}"
        specs.extend(_spec(experiment, DISPLAY_NAMES[algo], algo, scene_ref, setting, preset, out, sim=sim, tag=tag)
                     for algo in ALL_ALGORITHMS)
    return specs


def plan_pois(preset: Preset, out: Path) -> list[RunSpec]:
    """Fig 4: P over ``poi_grid`` at U = ``sweep_uvs``, snr0 = 15 dB, on generated cities."""
    settings: list[tuple[str, Scene, dict[str, Any]]] = [
        (*_city_scene(preset, out, p, preset.sweep_uvs), {}) for p in preset.poi_grid]
    return _sweep("pois", preset, out, settings)


def plan_uvs(preset: Preset, out: Path) -> list[RunSpec]:
    """Fig 5: U over ``uv_grid`` at P = ``sweep_pois``, snr0 = 15 dB, on generated cities."""
    settings: list[tuple[str, Scene, dict[str, Any]]] = [
        (*_city_scene(preset, out, preset.sweep_pois, u), {}) for u in preset.uv_grid]
    return _sweep("uvs", preset, out, settings)


def plan_snr(preset: Preset, out: Path) -> list[RunSpec]:
    """Fig 6: snr0 over ``snr_grid_db`` on the preset's scene."""
    scene = load_scene(preset.scene)
    settings = [(preset.scene, scene, {"snr0_db": float(snr)}) for snr in preset.snr_grid_db]
    return _sweep("snr", preset, out, settings)


PLANS: dict[str, Callable[[Preset, Path], list[RunSpec]]] = {
    "main": plan_main, "ablation": plan_ablation, "heads-bk": plan_heads_bk,
    "pois": plan_pois, "uvs": plan_uvs, "snr": plan_snr,
}

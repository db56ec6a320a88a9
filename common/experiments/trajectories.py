"""Trajectory pictures as the paper's Figure 3: the best learned policy's first evaluation episode beside
SP (GA)'s, drawn once when the main comparison has run (they need the checkpoints, which are not kept
with the results; ``--report-only`` keeps the pictures already drawn and lists them from results.json).

"Best" is the learned row with the highest mean xi under sampled actions, and within it the seed whose
own sampled mean xi is highest; the episode is evaluation episode 0 (the same one every policy faced).
"""

from __future__ import annotations

from pathlib import Path

from disastervc.common.evaluation import evaluate, make_policy_factory
from disastervc.common.experiments.results import ExperimentResult, ExperimentRun
from disastervc.common.sim.core import METRIC_NAMES
from disastervc.common.sim.scene import load_scene
from disastervc.common.training.learned_policies import register_learned_policies

FIGURE_EXPERIMENTS = ("main",)
"""The experiments that draw Figure 3's pictures."""


def _best_learned(result: ExperimentResult) -> ExperimentRun | None:
    learned = [row for row in result.rows if row.learned and "sampled" in row.modes]
    if not learned:
        return None
    row = max(learned, key=lambda r: r.interval("sampled", "xi").mean)
    return max(row.runs, key=lambda run: run.evaluations["sampled"].summary("xi")["mean"])


def _draw(run: ExperimentRun, result: ExperimentResult, out: Path, device: str) -> dict[str, object]:
    from disastervc.common.sim.render import render_trajectory_png

    spec = run.spec
    if spec.learned:
        factory = make_policy_factory(spec.algo, checkpoint=Path(spec.run_dir) / "checkpoints" / "latest.pth",
                                      device=device, options={"greedy": False})
    else:
        factory = make_policy_factory(spec.algo)
    evaluation = evaluate(factory, spec.scene, episodes=1, seed=result.eval_seed, params=spec.sim_params,
                          progress=False, algo=spec.algo, keep_first_trajectory=True)
    episode = evaluation.episodes[0]
    assert episode.trajectory_m is not None and episode.poi_collected_mbit is not None
    metrics = {name: float(getattr(episode, name)) for name in METRIC_NAMES}
    seed = f", training seed {spec.seed}" if spec.seed is not None else ""
    title = f"{spec.label} ({'sampled actions' if spec.learned else 'planner'}{seed}), episode seed {episode.seed}"
    path = out / f"trajectory-{spec.algo}.png"
    render_trajectory_png(load_scene(spec.scene), episode.trajectory_m, episode.poi_collected_mbit, path,
                          metrics=metrics, title=title)
    return {"label": spec.label, "algo": spec.algo, "seed": spec.seed, "episode_seed": episode.seed,
            "path": path.name, **metrics}


def draw_trajectories(result: ExperimentResult, out: Path, device: str = "cpu") -> list[dict[str, object]]:
    """Figure 3's pictures into ``out`` (main only); returns what results.json records of them."""
    if result.experiment not in FIGURE_EXPERIMENTS:
        return []
    register_learned_policies()  # with --jobs > 1 only the worker processes had trained (and registered)
    runs = [run for run in (_best_learned(result), next((r for r in result.runs if r.spec.algo == "sp-ga"), None))
            if run is not None]
    return [_draw(run, result, out, device) for run in runs]

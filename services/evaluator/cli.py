"""``dvc-eval``: evaluate a policy on a scene (section 6.2's protocol) and report eqs 4-7.

Examples::

    dvc-eval --algo sp-ga --scene tiny --episodes 5 --json out/sp.json --render out/sp
    dvc-eval --algo random --scene city-earthquake --param snr0_db=17
    dvc-eval --algo impala --checkpoint runs/impala/final.pt --scene city-earthquake --device cuda
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import click

from disastervc.common.config.loader import ConfigError
from disastervc.common.evaluation import (
    DEFAULT_EPISODES,
    POLICY_FACTORIES,
    EvalResult,
    PolicyError,
    evaluate,
    make_policy_factory,
    metrics_table,
    write_json,
)
from disastervc.common.sim.scene import Scene, SceneError, load_scene
from disastervc.common.training.learned_policies import register_learned_policies
from disastervc.common.training.settings import check_device, check_sim_names, parse_assignments
from disastervc.services.options import version_option


def parse_options(pairs: tuple[str, ...], option: str) -> dict[str, Any]:
    """``KEY=VALUE`` strings -> dict by the one parser (:func:`~disastervc.common.training.settings.
    parse_assignments`), its error as a click usage error on ``option``."""
    try:
        return parse_assignments(pairs, option)
    except ConfigError as exc:
        raise click.BadParameter(str(exc).removeprefix(f"{option} "), param_hint=option) from None


def _load_scene_and_params(scene_name: str, overrides: Mapping[str, Any]) -> Scene:
    try:
        check_sim_names(dict(overrides), "--param")  # names the nearest known parameter
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from None
    try:
        scene = load_scene(scene_name)
    except SceneError as exc:
        raise click.BadParameter(str(exc), param_hint="--scene") from None
    try:
        scene.sim_params(**overrides)
    except (TypeError, ValueError) as exc:
        raise click.BadParameter(str(exc), param_hint="--param") from None
    return scene


def _check_output_paths(json_path: Path | None, render_dir: Path | None) -> None:
    """Before any episode runs: --json goes into an existing folder, --render into a folder that
    exists or can be made in an existing one, both writable (not found out after the evaluation)."""
    if json_path is not None:
        folder = json_path.parent
        if not folder.is_dir():
            raise click.BadParameter(f"folder {folder} does not exist: create it first", param_hint="--json")
        if not os.access(folder, os.W_OK):
            raise click.BadParameter(f"folder {folder} is not writable", param_hint="--json")
    if render_dir is not None:
        if render_dir.exists() and not render_dir.is_dir():
            raise click.BadParameter(f"{render_dir} is a file, not a folder", param_hint="--render")
        folder = render_dir if render_dir.is_dir() else render_dir.parent
        if not folder.is_dir():
            raise click.BadParameter(f"folder {folder} does not exist: create it first", param_hint="--render")
        if not os.access(folder, os.W_OK):
            raise click.BadParameter(f"folder {folder} is not writable", param_hint="--render")


def _evaluate_until_stopped(run: Callable[[], EvalResult]) -> EvalResult:
    """``run()`` under the signal policy: Ctrl-C or SIGTERM ends it with the episodes that finished
    (``result.interrupted``); before the first one finishes there is nothing to report (exit 130)."""
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        return run()
    except PolicyError as exc:  # a checkpoint for other observations or actions, found at the first step
        raise click.UsageError(str(exc)) from None
    except KeyboardInterrupt:
        click.echo("interrupted before the first episode finished: nothing to report", err=True)
        sys.exit(130)
    finally:
        signal.signal(signal.SIGTERM, previous)


def _render_first_episode(result: EvalResult, scene: Scene, folder: Path) -> list[Path]:
    from disastervc.common.sim.render import render_trajectory_html, render_trajectory_png

    first = result.episodes[0]
    if first.trajectory_m is None or first.poi_collected_mbit is None:
        raise click.ClickException("internal error: the first episode's trajectory was not kept")
    folder.mkdir(parents=True, exist_ok=True)
    metrics = {"zeta": first.zeta, "sigma": first.sigma, "kappa": first.kappa, "xi": first.xi,
               "energy_kj": first.energy_kj}
    title = f"{result.algo} on {result.scene}, seed {first.seed}"
    stem = f"{result.algo}-{result.scene}-seed{first.seed}"
    trajectory, collected = first.trajectory_m, first.poi_collected_mbit
    png = render_trajectory_png(scene, trajectory, collected, folder / f"{stem}.png", metrics=metrics,
                                title=title)
    html = render_trajectory_html(scene, trajectory, collected, folder / f"{stem}.html", metrics=metrics,
                                  title=title)
    return [Path(png), Path(html)]


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@version_option
@click.option("--algo", required=True, metavar="NAME",
              help="Policy to evaluate: one of the registered names (random, sp-ga, and learned algorithms).")
@click.option("--checkpoint", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
              help="Checkpoint file of a learned algorithm (not for planners).")
@click.option("--scene", "scene_name", default="city-earthquake", show_default=True, metavar="NAME_OR_PATH",
              help="Bundled scene name or path to a scene file.")
@click.option("--episodes", type=click.IntRange(min=1), default=DEFAULT_EPISODES, show_default=True,
              help="Episodes to run (the paper averages 50).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of episode 0; episode i uses seed + i.")
@click.option("--json", "json_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Write the full results (summary and per episode) to this JSON file.")
@click.option("--render", "render_dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Write PNG and HTML trajectory pictures of the first episode into this folder.")
@click.option("--param", "params", multiple=True, metavar="KEY=VALUE",
              help="Override a simulator parameter (a SimParams field), e.g. --param snr0_db=17. Repeatable.")
@click.option("--policy-option", "policy_options", multiple=True, metavar="KEY=VALUE",
              help="Option for the policy builder, e.g. --policy-option generations=50 for sp-ga. "
                   "Repeatable.")
@click.option("--device", default="auto", show_default=True,
              help="Device for learned policies (cpu, cuda, cuda:1; auto = cuda when available).")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bar on stderr.")
def main(algo: str, checkpoint: Path | None, scene_name: str, episodes: int, seed: int,
         json_path: Path | None, render_dir: Path | None, params: tuple[str, ...],
         policy_options: tuple[str, ...], device: str, progress: bool) -> None:
    """Evaluate a policy on a DisasterSim scene and print zeta, sigma, kappa, xi and energy (mean, std)."""
    register_learned_policies()
    if algo not in POLICY_FACTORIES:
        raise click.BadParameter(f"unknown algorithm {algo!r}; known: {', '.join(sorted(POLICY_FACTORIES))}",
                                 param_hint="--algo")
    overrides = parse_options(params, "--param")
    options = parse_options(policy_options, "--policy-option")
    scene = _load_scene_and_params(scene_name, overrides)
    _check_output_paths(json_path, render_dir)
    try:
        if device != "auto":
            check_device(device)
        factory = make_policy_factory(algo, checkpoint=checkpoint, device=device, options=options)
    except (ConfigError, PolicyError, ValueError, OSError) as exc:
        raise click.UsageError(str(exc)) from None
    result = _evaluate_until_stopped(lambda: evaluate(
        factory, scene, episodes=episodes, seed=seed, params=overrides, progress=progress, algo=algo,
        keep_first_trajectory=render_dir is not None))
    if result.interrupted:
        click.echo(f"interrupted: the {len(result.episodes)} of {episodes} episodes that finished", err=True)
    click.echo(metrics_table(result))
    if json_path is not None:
        click.echo(f"\nwrote {write_json(result, json_path)}")
    if render_dir is not None:
        for path in _render_first_episode(result, scene, render_dir):
            click.echo(f"wrote {path}")
    if result.interrupted:
        sys.exit(130)


if __name__ == "__main__":
    main()

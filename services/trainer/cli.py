"""`dvc-train`: train one algorithm in a single process (actors and learner in turn)."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import click

from disastervc.common.algos.config import ALGO_NAMES
from disastervc.common.config.loader import ConfigError
from disastervc.common.evaluation.evaluate import METRIC_NAMES
from disastervc.common.evaluation.report import format_number
from disastervc.common.sim.scene import SceneError
from disastervc.common.training.checkpoint import CheckpointError
from disastervc.common.training.run_dir import RunDirError, claim_run_dir
from disastervc.common.training.serial import SerialTrainer
from disastervc.common.training.settings import parse_assignments, resolve_train_config
from disastervc.services.options import EVAL_EPISODES_HELP, version_option
from disastervc.services.runtime import StopSignal


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@version_option
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="TOML/JSON/YAML file with [train], [algo] and [sim] tables; flags override it.")
@click.option("--algo", type=click.Choice(ALGO_NAMES), help="Algorithm (default drl-disastervc).")
@click.option("--scene", help="Bundled scene name or scene file (default city-earthquake).")
@click.option("--total-env-steps", type=click.IntRange(min=1), help="Env-step budget of the run.")
@click.option("--run-dir", help="Run directory (checkpoints/, tb/, config.json, summary.json).")
@click.option("--seed", type=click.IntRange(min=0))
@click.option("--device", help="Learner device: cpu, cuda or cuda:N.")
@click.option("--actors", type=click.IntRange(min=1), help="Rollout workers (default 2).")
@click.option("--envs-per-actor", type=click.IntRange(min=0), help="Envs per worker (0: one batch's worth).")
@click.option("--eval-episodes", type=click.IntRange(min=0), help=EVAL_EPISODES_HELP)
@click.option("--checkpoint-every", "checkpoint_every_updates", type=click.IntRange(min=1),
              help="Checkpoint every N learner updates.")
@click.option("--resume", is_flag=True, default=None, help="Continue from checkpoints/latest.pth in --run-dir.")
@click.option("--overwrite", is_flag=True,
              help="Delete the previous run's files in --run-dir first (without it a non-empty --run-dir is refused).")
@click.option("--no-pc", is_flag=True, help="Ablation: no pixel control.")
@click.option("--no-mhra", is_flag=True, help="Ablation: no multi-head relational attention.")
@click.option("--heads", type=click.IntRange(min=1), help="MHRA heads H.")
@click.option("--bk", "b_K", type=click.IntRange(min=1), help="RER uses per batch b_K.")
@click.option("--set", "algo_set", multiple=True, metavar="KEY=VALUE", help="Any AlgoConfig field.")
@click.option("--param", "sim_set", multiple=True, metavar="KEY=VALUE", help="Any DisasterSim parameter.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def main(config_file: Path | None, no_pc: bool, no_mhra: bool, heads: int | None, b_K: int | None,
         algo_set: tuple[str, ...], sim_set: tuple[str, ...], quiet: bool, overwrite: bool,
         **train_flags: object) -> None:
    """Train ALGO on SCENE for TOTAL_ENV_STEPS, writing checkpoints and TensorBoard scalars to RUN_DIR.

    Ctrl-C or SIGTERM stops after the current round: it checkpoints, evaluates (a second Ctrl-C
    skips that) and writes summary.json with "stopped_by", then exits with status 130."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s dvc-train[%(process)d] %(name)s: %(message)s")
    try:
        algo_flags = parse_assignments(algo_set, "--set")
        algo_flags.update({k: v for k, v in {"heads": heads, "b_K": b_K}.items() if v is not None})
        if no_pc:
            algo_flags["use_pc"] = False
        if no_mhra:
            algo_flags["use_mhra"] = False
        config = resolve_train_config(config_file, train_flags, algo_flags, parse_assignments(sim_set, "--param"))
        claim_run_dir(Path(config.run_dir), config.resume, overwrite)
    except (ConfigError, RunDirError) as exc:
        raise click.UsageError(str(exc)) from None
    try:
        trainer = SerialTrainer(config, show_progress=not quiet)
    except (SceneError, CheckpointError, FileNotFoundError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    stop = StopSignal(announce="stopping after this round: checkpoint, evaluation, summary.json (Ctrl-C again: "
                               "at once, without the evaluation)", second_interrupts=True).install()
    summary = trainer.run(stop)
    evaluation = summary.evaluation
    click.echo(f"run directory: {Path(config.run_dir).resolve()}")
    click.echo(f"env steps {summary.env_steps}, updates {summary.updates}, episodes {summary.episodes}, "
               f"weight version {summary.weight_version}, {summary.wall_s:.0f} s")
    for label, metrics in (("evaluation", evaluation), ("greedy evaluation", summary.evaluation_greedy)):
        if metrics:
            click.echo(f"{label}: " + ", ".join(f"{k} {format_number(metrics[k], 3)}"  # xi ~1e-4: not 0.000
                                                for k in METRIC_NAMES))
    if summary.stopped_by != "budget":
        click.echo(f"stopped by {summary.stopped_by} before the budget of {config.total_env_steps} env steps; "
                   f"--resume continues the run", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()

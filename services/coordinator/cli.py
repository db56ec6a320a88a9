"""`dvc-cluster up`: start replay, learner and N actors as separate processes on this host, supervise
them, serve metrics, show progress, stop at the budget or on Ctrl-C / SIGTERM, and say where the run is."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import click

from disastervc.common.algos.config import ALGO_NAMES
from disastervc.common.sim.scene import SceneError, load_scene
from disastervc.common.telemetry.logging_setup import setup_logging
from disastervc.services.coordinator.cluster import ClusterRun, loopback_endpoints
from disastervc.services.runtime import StopSignal, load_settings


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
def main() -> None:
    """Run DisasterVC's distributed actor / replay / learner service."""


@main.command()
@click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="TOML/JSON/YAML config with [train], [algo], [sim] and [cluster] tables; flags override it.")
@click.option("--actors", type=click.IntRange(min=1), help="Actor processes (default 2).")
@click.option("--algo", type=click.Choice(ALGO_NAMES), help="Algorithm (default drl-disastervc).")
@click.option("--scene", help="Bundled scene name or scene file (default city-earthquake).")
@click.option("--total-env-steps", type=click.IntRange(min=1), help="Stop after this many env steps.")
@click.option("--run-dir", help="Run directory (default runs/train).")
@click.option("--seed", type=click.IntRange(min=0))
@click.option("--device", help="Learner device: cpu, cuda or cuda:N.")
@click.option("--eval-episodes", type=click.IntRange(min=0), help="Greedy episodes scored at the end.")
@click.option("--resume", is_flag=True, default=None, help="The learner continues from its newest checkpoint.")
@click.option("--metrics-port", type=click.IntRange(min=0, max=65535), default=0,
              help="The coordinator's own /metrics port (0: any free port).")
@click.option("--fixed-endpoints", is_flag=True,
              help="Use the config's endpoints instead of fresh free loopback ports.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
def up(config_file: Path | None, metrics_port: int, fixed_endpoints: bool, quiet: bool, **flags: Any) -> None:
    """Train on this host with separate replay, learner and actor processes."""
    settings = load_settings(config_file, flags, {})
    try:
        load_scene(settings.train.scene)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None
    setup_logging("coordinator", Path(settings.train.run_dir) / "logs" / "coordinator.log")
    cluster = settings.cluster if fixed_endpoints else loopback_endpoints(settings.cluster)
    run = ClusterRun(replace(settings.train), cluster, metrics_port=metrics_port, show_progress=not quiet)
    result = run.run(StopSignal().install())
    summary = result.summary
    click.echo(f"run directory: {result.run_dir}")
    click.echo(f"env steps {summary['env_steps']}, updates {summary['updates']}, episodes {summary['episodes']}, "
               f"weight version {summary['weight_version']}, {summary['wall_s']} s")
    if "zeta" in summary:
        click.echo("greedy evaluation: " + ", ".join(f"{k} {summary[k]:.3f}"
                                                     for k in ("zeta", "sigma", "kappa", "xi", "energy_kj")))
    if summary["failed"]:
        click.echo(f"failed: {', '.join(summary['failed'])} (see {result.run_dir / 'logs'})", err=True)
        sys.exit(1)
    sys.exit(130 if result.interrupted else 0)

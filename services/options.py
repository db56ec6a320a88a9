"""Click options every service command shares, so the three processes read the same flags."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import click

from disastervc.common.algos.config import ALGO_NAMES

TRAIN_KEYS = ("algo", "scene", "run_dir", "seed", "device", "envs_per_actor", "checkpoint_every_updates",
              "resume", "total_env_steps")
CLUSTER_KEYS = ("trajectories", "batches", "weights")
EVAL_EPISODES_HELP = ("Episodes scored at the end (default 3; 0: none), actions sampled from the trained policy "
                      "with a fixed seed, as dvc-eval does.")


def version_option(command: Callable[..., Any]) -> Callable[..., Any]:
    """``--version``: the installed disastervc version, the same on every command."""
    return click.version_option(package_name="disastervc", message="%(prog)s (disastervc) %(version)s")(command)


def service_options(command: Callable[..., Any]) -> Callable[..., Any]:
    """--config, the run's identity (--algo, --scene, --run-dir, --seed), the three endpoints,
    --metrics-port and --log-file."""
    options = [
        click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
                     help="TOML/JSON/YAML config with [train], [algo], [sim] and [cluster] tables."),
        click.option("--algo", type=click.Choice(ALGO_NAMES), help="Algorithm (default drl-disastervc)."),
        click.option("--scene", help="Bundled scene name or scene file (default city-earthquake)."),
        click.option("--run-dir", help="Run directory (checkpoints/, tb/)."),
        click.option("--seed", type=click.IntRange(min=0)),
        click.option("--trajectories", metavar="ADDR", help="Trajectory endpoint (replay binds PULL, actors PUSH)."),
        click.option("--batches", metavar="ADDR", help="Batch endpoint (replay binds ROUTER, learner DEALER)."),
        click.option("--weights", metavar="ADDR", help="Weights endpoint (learner binds PUB, actors SUB)."),
        click.option("--metrics-port", type=click.IntRange(min=0, max=65535),
                     help="Serve Prometheus metrics on http://127.0.0.1:PORT/metrics (0: any free port)."),
        click.option("--log-file", type=click.Path(dir_okay=False, path_type=Path), help="Also log to this file."),
        click.option("--final-metrics", type=click.Path(dir_okay=False, path_type=Path), hidden=True,
                     help="Write the metrics as the process ends to this file (dvc-cluster up reads them)."),
    ]
    for option in reversed(options):
        command = option(command)
    return version_option(command)


def split_flags(flags: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Flags into (train values, cluster values); None means the flag was not given."""
    train = {k: flags.get(k) for k in TRAIN_KEYS if k in flags}
    cluster = {k: flags.get(k) for k in CLUSTER_KEYS if k in flags}
    return train, cluster

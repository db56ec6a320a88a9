"""`dvc-replay`: the RER service (binds --trajectories PULL and --batches ROUTER)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from disastervc.common.sim.scene import SceneError
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.wire.bounds import bounds_for_run
from disastervc.services.options import service_options, split_flags
from disastervc.services.replay.service import ReplayService
from disastervc.services.runtime import (
    DrainRequest,
    StopSignal,
    binding_endpoints,
    load_settings,
    start_process,
    write_final_metrics,
)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@service_options
@click.option("--bm", "b_M", type=click.IntRange(min=1), help="RER capacity b_M (default: the algorithm's).")
@click.option("--bk", "b_K", type=click.IntRange(min=1), help="Uses per batch b_K (default: the algorithm's).")
def main(config_file: Path | None, metrics_port: int | None, log_file: Path | None, b_M: int | None,
         b_K: int | None, **flags: Any) -> None:
    """Hold at most b_M trajectory batches and serve each to the learner at most b_K times."""
    train_flags, cluster_flags = split_flags(flags)
    settings = load_settings(config_file, train_flags, cluster_flags)
    log, metrics = start_process("replay", log_file, metrics_port, settings.cluster.metrics_host)
    try:
        with binding_endpoints():
            run = ResolvedRun.resolve(settings.train)
            service = ReplayService(settings.cluster, b_M or run.algo.b_M, b_K or run.algo.b_K, run.env.obs_shape,
                                    run.env.n_action_components, metrics, action_dims=run.env.action_dims,
                                    bounds=bounds_for_run(run, settings.cluster))
    except (SceneError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    drain = DrainRequest().install()  # dvc-cluster up: the run is stopping, take in what the actors flush
    service.run(StopSignal(announce="stopping the replay").install(), drain)
    write_final_metrics(metrics, flags.get("final_metrics"))
    metrics.stop()
    sys.exit(0)


if __name__ == "__main__":
    main()

"""`dvc-actor`: connects --trajectories PUSH to the replay and --weights SUB to the learner."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from disastervc.common.sim.scene import SceneError
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.common.wire.sockets import terminate_context
from disastervc.services.actor.service import ActorService, NoWeightsError
from disastervc.services.options import service_options, split_flags
from disastervc.services.runtime import EXIT_NO_WEIGHTS, StopSignal, load_settings, start_process, write_final_metrics


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@service_options
@click.option("--actor-id", type=click.IntRange(min=0), default=0, show_default=True,
              help="This actor's number (seeds its envs, labels its metrics).")
@click.option("--envs", "n_envs", type=click.IntRange(min=1), help="Envs stepped together (default: one batch).")
@click.option("--max-env-steps", type=click.IntRange(min=1), help="Stop after this many env steps.")
@click.option("--episode-log", type=click.Path(dir_okay=False, path_type=Path),
              help="Append one JSON line per finished episode to this file (time, env steps, metrics).")
def main(config_file: Path | None, metrics_port: int | None, log_file: Path | None, actor_id: int,
         n_envs: int | None, max_env_steps: int | None, episode_log: Path | None, **flags: Any) -> None:
    """Step DisasterSim envs with the newest weights and push trajectory batches to the replay."""
    train_flags, cluster_flags = split_flags(flags)
    settings = load_settings(config_file, train_flags, cluster_flags)
    log, metrics = start_process(f"actor{actor_id}", log_file, metrics_port, settings.cluster.metrics_host)
    try:
        service = ActorService(actor_id, ResolvedRun.resolve(settings.train), settings.cluster, metrics, n_envs=n_envs,
                               episode_log=episode_log)
    except (SceneError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    try:
        service.run(StopSignal(announce="stopping this actor").install(), max_env_steps=max_env_steps)
    except NoWeightsError as exc:
        log.error("%s", exc)
        write_final_metrics(metrics, flags.get("final_metrics"))
        metrics.stop()
        sys.exit(EXIT_NO_WEIGHTS)
    finally:
        # the process's sockets are closed: let libzmq finish the lingering sends (and release their
        # zero-copy buffers) before the interpreter goes away
        if not terminate_context(service.context, settings.cluster.stop_flush_s + 2.0):
            log.warning("the ZeroMQ context did not terminate within %.1f s of the stop",
                        settings.cluster.stop_flush_s + 2.0)
    write_final_metrics(metrics, flags.get("final_metrics"))
    metrics.stop()
    sys.exit(0)


if __name__ == "__main__":
    main()

"""`dvc-learner`: binds --weights PUB, connects --batches DEALER to the replay."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import click

from disastervc.common.sim.scene import SceneError
from disastervc.common.training.checkpoint import CheckpointError
from disastervc.common.training.run_spec import ResolvedRun
from disastervc.services.learner.service import LearnerService
from disastervc.services.options import service_options, split_flags
from disastervc.services.runtime import StopSignal, binding_endpoints, load_settings, start_process, write_final_metrics


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@service_options
@click.option("--device", help="cpu, cuda or cuda:N.")
@click.option("--resume", is_flag=True, default=None, help="Continue from the newest checkpoint in --run-dir.")
@click.option("--checkpoint-every", "checkpoint_every_updates", type=click.IntRange(min=1),
              help="Checkpoint every N updates (and always at shutdown).")
@click.option("--synchronous", is_flag=True,
              help="Step envs inside the learner (synchronous A2C: ca2c's classical form; no actors or replay).")
def main(config_file: Path | None, metrics_port: int | None, log_file: Path | None, synchronous: bool,
         device: str | None, resume: bool | None, checkpoint_every_updates: int | None, **flags: Any) -> None:
    """Update on batches from the replay; publish versioned weights; checkpoint; serve update statistics."""
    train_flags, cluster_flags = split_flags(flags)
    train_flags.update(device=device, resume=resume, checkpoint_every_updates=checkpoint_every_updates)
    settings = load_settings(config_file, train_flags, cluster_flags)
    held = Path(settings.train.run_dir) / "checkpoints" / "latest.pth"
    if held.is_file() and not settings.train.resume:  # its checkpoints would mix with this run's
        raise click.UsageError(f"--run-dir {settings.train.run_dir} already holds a run ({held}): pass --resume "
                               f"to continue it, or choose another --run-dir")
    log, metrics = start_process("learner", log_file, metrics_port, settings.cluster.metrics_host)
    try:
        with binding_endpoints():
            service = LearnerService(ResolvedRun.resolve(settings.train), settings.cluster, metrics,
                                     synchronous=synchronous)
    except (SceneError, CheckpointError, ValueError) as exc:
        raise click.ClickException(str(exc)) from None
    service.run(StopSignal(announce="stopping the learner: a last checkpoint, then exit").install())
    write_final_metrics(metrics, flags.get("final_metrics"))
    metrics.stop()
    sys.exit(0)


if __name__ == "__main__":
    main()

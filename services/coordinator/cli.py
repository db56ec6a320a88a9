"""`dvc-cluster up`: start replay, learner and N actors as separate processes on this host, supervise
them, serve metrics, show progress, stop at the budget or on Ctrl-C / SIGTERM, and say where the run is."""

from __future__ import annotations

import errno
import sys
from pathlib import Path
from typing import Any

import click

from disastervc.common.algos.config import ALGO_NAMES
from disastervc.common.config.loader import ConfigError
from disastervc.common.evaluation.evaluate import METRIC_NAMES
from disastervc.common.evaluation.report import format_number
from disastervc.common.sim.scene import SceneError, load_scene
from disastervc.common.telemetry.logging_setup import setup_logging
from disastervc.common.training.run_dir import RunDirError, claim_run_dir
from disastervc.common.training.settings import parse_assignments
from disastervc.common.wire.security import (
    AUTHORIZED_DIR_NAME,
    CLIENT_KEY_NAMES,
    SERVER_KEY_NAME,
    CurveKeysError,
    generate_keys,
)
from disastervc.services.coordinator.chaos import DEFAULT_TARGETS, FaultInjector, chaos_report
from disastervc.services.coordinator.cluster import ClusterRun, RunResult, loopback_endpoints
from disastervc.services.coordinator.orphans import COORDINATOR, check_coordinator_kill, up_arguments
from disastervc.services.options import EVAL_EPISODES_HELP, version_option
from disastervc.services.runtime import StopSignal, load_settings


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@version_option
def main() -> None:
    """Run DisasterVC's distributed actor / replay / learner service."""


def cluster_options(command):  # noqa: ANN001, ANN201 - a click decorator
    options = [
        click.option("--config", "config_file", type=click.Path(exists=True, dir_okay=False, path_type=Path),
                     help="TOML/JSON/YAML config with [train], [algo], [sim] and [cluster] tables; flags override it."),
        click.option("--actors", type=click.IntRange(min=1), help="Actor processes (default 2)."),
        click.option("--algo", type=click.Choice(ALGO_NAMES), help="Algorithm (default drl-disastervc)."),
        click.option("--scene", help="Bundled scene name or scene file (default city-earthquake)."),
        click.option("--total-env-steps", type=click.IntRange(min=1), help="Stop after this many env steps."),
        click.option("--run-dir", help="Run directory (default runs/train)."),
        click.option("--seed", type=click.IntRange(min=0)),
        click.option("--device", help="Learner device: cpu, cuda or cuda:N."),
        click.option("--eval-episodes", type=click.IntRange(min=0), help=EVAL_EPISODES_HELP),
        click.option("--set", "algo_set", multiple=True, metavar="KEY=VALUE",
                     help="Any AlgoConfig field, over the config's [algo] (repeatable), as dvc-train's --set."),
        click.option("--param", "sim_set", multiple=True, metavar="KEY=VALUE",
                     help="Any SimParams field, over the config's [sim] (repeatable), as dvc-train's --param."),
        click.option("--resume", is_flag=True, default=None,
                     help="The learner continues from checkpoints/latest.pth in --run-dir."),
        click.option("--overwrite", is_flag=True,
                     help="Delete the previous run's files in --run-dir first (without it a non-empty --run-dir "
                          "is refused)."),
        click.option("--metrics-port", type=click.IntRange(min=0, max=65535), default=0,
                     help="The coordinator's own /metrics port (0: any free port)."),
        click.option("--fixed-endpoints", is_flag=True,
                     help="Use the config's endpoints instead of fresh free loopback ports."),
        click.option("--quiet", is_flag=True, help="No progress bar."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def prepare_run(config_file: Path | None, metrics_port: int, fixed_endpoints: bool, quiet: bool,
                flags: dict[str, Any]) -> ClusterRun:
    overwrite = bool(flags.pop("overwrite", False))
    try:
        algo_flags = parse_assignments(flags.pop("algo_set", ()), "--set")
        sim_flags = parse_assignments(flags.pop("sim_set", ()), "--param")
    except ConfigError as exc:
        raise click.UsageError(str(exc)) from None
    settings = load_settings(config_file, flags, {}, algo_flags, sim_flags)
    try:
        scene = load_scene(settings.train.scene)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None
    try:
        claim_run_dir(Path(settings.train.run_dir), settings.train.resume, overwrite)
    except RunDirError as exc:
        raise click.UsageError(str(exc)) from None
    setup_logging("coordinator", Path(settings.train.run_dir) / "logs" / "coordinator.log")
    cluster = settings.cluster if fixed_endpoints else loopback_endpoints(settings.cluster)
    return ClusterRun(settings.train, cluster, metrics_port=metrics_port, show_progress=not quiet, scene=scene)


def stopping_signal(run: ClusterRun) -> StopSignal:
    """SIGINT / SIGTERM stop the run; the pause that follows is said at once (a second signal does not
    cut it short: the processes must all be stopped)."""
    return StopSignal(announce=f"stopping the actors, the learner and the replay (up to "
                               f"{run.cluster.stop_timeout_s:g} s each), then evaluating the last checkpoint "
                               f"and writing summary.json")


def run_cluster(run: ClusterRun) -> RunResult:
    """The run under the one signal policy; a --metrics-port another process holds is a one-line error
    (the coordinator serves it before it starts any process)."""
    try:
        return run.run(stopping_signal(run).install())
    except OSError as exc:
        if exc.errno != errno.EADDRINUSE or not run.metrics_port:
            raise
        raise click.ClickException(f"--metrics-port {run.metrics_port} is already in use: pick another port "
                                   f"(0, the default, picks a free one) or stop the process holding it") from None


def report_and_exit(result: RunResult) -> None:
    summary = result.summary
    click.echo(f"run directory: {result.run_dir}")
    click.echo(f"env steps {summary['env_steps']}, updates {summary['updates']}, episodes {summary['episodes']}, "
               f"weight version {summary['weight_version']}, {summary['wall_s']} s")
    for label, metrics in (("evaluation", summary if "zeta" in summary else {}),
                           ("greedy evaluation", summary.get("evaluation_greedy") or {})):
        if metrics:
            click.echo(f"{label}: " + ", ".join(f"{k} {format_number(metrics[k], 3)}"  # xi ~1e-4 must not read 0.000
                                                for k in METRIC_NAMES))
    if summary["failed"]:
        click.echo(f"failed: {', '.join(summary['failed'])} (see {result.run_dir / 'logs'})", err=True)
        sys.exit(1)
    if result.interrupted:
        click.echo(f"stopped by {summary['stopped_by']} before the budget; --resume continues the run", err=True)
        sys.exit(130)
    sys.exit(0)


@main.command()
@cluster_options
def up(config_file: Path | None, metrics_port: int, fixed_endpoints: bool, quiet: bool, **flags: Any) -> None:
    """Train with separate replay, learner and actor processes, on this host or on the [[cluster.hosts]] of
    the config (started over SSH)."""
    run = prepare_run(config_file, metrics_port, fixed_endpoints, quiet, flags)
    report_and_exit(run_cluster(run))


@main.command()
@cluster_options
@click.option("--kill", "targets", multiple=True, default=DEFAULT_TARGETS, show_default=True,
              help="Faults in order (repeatable): a process name to kill -9, NAME:TERM to send it SIGTERM, "
                   "'flood' for 100,000 batch requests to the replay from a second identity that never reads, or "
                   "'coordinator' (alone) to kill -9 the coordinator and check that no service outlives it.")
@click.option("--warmup-s", type=click.FloatRange(min=0), default=20.0, show_default=True)
@click.option("--interval-s", type=click.FloatRange(min=0), default=20.0, show_default=True)
def chaos(config_file: Path | None, metrics_port: int, fixed_endpoints: bool, quiet: bool, targets: tuple[str, ...],
          warmup_s: float, interval_s: float, **flags: Any) -> None:
    """A bounded fault-injection run: train while killing processes; print what was injected, what
    recovered and what was lost. ``--kill coordinator`` (alone, with --run-dir) instead runs
    ``dvc-cluster up`` with these options as a child, kill -9s it once it trains and checks that every
    service is gone within 10 s."""
    if COORDINATOR in targets:
        check_orphans(targets, flags, warmup_s)
        return
    run = prepare_run(config_file, metrics_port, fixed_endpoints, quiet, flags)
    injector = FaultInjector(run.run_dir, targets=targets, warmup_s=warmup_s, interval_s=interval_s)
    injector.start()
    result = run_cluster(run)
    injector.stop()
    report = chaos_report(injector.injections, result.summary)
    (result.run_dir / "chaos.md").write_text(report + "\n")
    click.echo(report)
    report_and_exit(result)


def check_orphans(targets: tuple[str, ...], flags: dict[str, Any], warmup_s: float) -> None:
    """``--kill coordinator``: see :mod:`~disastervc.services.coordinator.orphans`; exit 1 if a service
    outlived the coordinator."""
    if targets != (COORDINATOR,):
        raise click.UsageError(f"--kill {COORDINATOR} kills the whole run, so it must be the only --kill "
                               f"(got {', '.join(targets)}); run the other faults in a chaos run of their own")
    if not flags.get("run_dir"):
        raise click.UsageError(f"--kill {COORDINATOR} needs --run-dir (the check reads RUN_DIR/processes.json)")
    run_dir = Path(flags["run_dir"])
    try:
        check = check_coordinator_kill(up_arguments(sys.argv[2:]), run_dir, warmup_s)
    except RuntimeError as exc:
        raise click.ClickException(str(exc)) from None
    report = check.report()
    (run_dir / "chaos.md").write_text(report + "\n")
    click.echo(report)
    sys.exit(1 if check.survivors else 0)


@main.command("keys")
@click.argument("keys_dir", type=click.Path(file_okay=False, path_type=Path))
@click.option("--client", "clients", multiple=True, default=CLIENT_KEY_NAMES, show_default=True,
              help="Client key pairs to make (repeatable); the services use 'actor' and 'learner'.")
@click.option("--force", is_flag=True, help="Replace existing keys (every host then needs the new files).")
def keys_command(keys_dir: Path, clients: tuple[str, ...], force: bool) -> None:
    """Make CURVE key pairs in KEYS_DIR: the servers' pair (replay and learner), one pair per client
    role, and the allow-list authorized_clients/. Then set [cluster] keys_dir = "KEYS_DIR"."""
    try:
        generate_keys(keys_dir, clients, force=force)
    except (CurveKeysError, OSError) as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"CURVE keys in {keys_dir}:")
    click.echo(f"  {SERVER_KEY_NAME}.key + {SERVER_KEY_NAME}.key_secret  replay and learner hosts only")
    for name in clients:
        click.echo(f"  {name}.key + {name}.key_secret  {name} hosts (with {SERVER_KEY_NAME}.key)")
    click.echo(f"  {AUTHORIZED_DIR_NAME}/  client public keys the servers accept (delete one to revoke it)")
    click.echo(f"Set [cluster] keys_dir = \"{keys_dir}\"; keep *.key_secret files private (mode 0600).")

"""``dvc-experiment``: one of the paper's experiments (section 6) at a preset scale, with a report.

Examples::

    dvc-experiment main --preset smoke                 # all six algorithms, a minute on a laptop
    dvc-experiment ablation --preset cpu --out results/ablation
    dvc-experiment pois --preset paper --device cuda --jobs 4
    dvc-experiment uvs --preset cpu --dry-run           # the runs and their estimated cost, nothing trained

Writes OUT/report.md (our numbers beside the paper's), OUT/results.json (every number), PNG plots,
and each training run under OUT/runs/.
"""

from __future__ import annotations

import shlex
import signal
import sys
import tempfile
from pathlib import Path

import click
import torch

from disastervc.common.experiments.presets import EXPERIMENTS, PRESETS, Preset, get_preset
from disastervc.common.experiments.results import PARTIAL_NAME, ResumeError
from disastervc.common.experiments.runner import describe_plan, rewrite_report, run_experiment
from disastervc.services.options import version_option


def _check_device(device: str) -> str:
    if not (device in ("cpu", "cuda") or (device.startswith("cuda:") and device[5:].isdigit())):
        raise click.BadParameter(f"expected cpu, cuda or cuda:N, got {device!r}", param_hint="--device")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise click.BadParameter(f"{device!r} asked for, but torch sees no CUDA device", param_hint="--device")
    return device


def _check_writable(out: Path) -> Path:
    """Create ``out`` and write a probe file, so a bad folder fails now and not after hours of training."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise click.BadParameter(f"cannot write to {str(out)!r}: {exc.strerror or exc}", param_hint="--out") from None
    return out


def _resolve_preset(name: str, experiment: str, env_steps: int | None, eval_episodes: int | None,
                    seeds: int | None) -> Preset:
    """The preset as ``experiment`` runs it (its per-experiment budget), then the command line's overrides."""
    preset = get_preset(name).for_experiment(experiment)
    changes = {k: v for k, v in (("env_steps", env_steps), ("eval_episodes", eval_episodes), ("seeds", seeds))
               if v is not None}
    return preset.replace(**changes) if changes else preset


def _command_line(experiment: str, preset: str, out: Path, device: str, seed: int, jobs: int,
                  env_steps: int | None, eval_episodes: int | None, seeds: int | None = None) -> str:
    """The full command, every option spelled out, so the report's line reproduces the run."""
    words = ["dvc-experiment", experiment, "--preset", preset, "--out", str(out), "--device", device,
             "--seed", str(seed), "--jobs", str(jobs)]
    if env_steps is not None:
        words += ["--env-steps", str(env_steps)]
    if eval_episodes is not None:
        words += ["--eval-episodes", str(eval_episodes)]
    if seeds is not None:
        words += ["--seeds", str(seeds)]
    return shlex.join(words)


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@version_option
@click.argument("experiment", type=click.Choice(EXPERIMENTS))
@click.option("--preset", "preset_name", type=click.Choice(tuple(PRESETS)), default="smoke", show_default=True,
              help="Scale: smoke (minutes, CI), cpu (2 cores: each experiment up to about 2 h by estimate, its "
                   "budget stated in its report; --dry-run lists the runs and their cost), paper (the paper's; GPU).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Output folder (default experiments/EXPERIMENT-PRESET).")
@click.option("--device", default="cpu", show_default=True, help="Learner and evaluation device: cpu, cuda, cuda:N.")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="First training seed (learned rows train at SEED .. SEED + seeds - 1) and the seed of "
                   "evaluation episode 0 of every policy.")
@click.option("--jobs", type=click.IntRange(min=1), default=1, show_default=True,
              help="Runs at once, in worker processes (each gets cpu_count / jobs torch threads).")
@click.option("--env-steps", type=click.IntRange(min=1), default=None,
              help="Override the preset's env steps per training run.")
@click.option("--eval-episodes", type=click.IntRange(min=1), default=None,
              help="Override the preset's evaluation episodes per policy and evaluation mode.")
@click.option("--seeds", type=click.IntRange(min=1), default=None,
              help="Override the preset's training seeds per learned row (planners are evaluated once).")
@click.option("--train-progress/--no-train-progress", default=None,
              help="Draw each trainer's own progress bar (default: the preset's choice).")
@click.option("--resume", is_flag=True,
              help="Keep the runs OUT/partial-results.json holds (an interrupted run of the same command) and run "
                   "only the others.")
@click.option("--dry-run", is_flag=True,
              help="Train nothing: list the runs the experiment would make at this preset, each with its estimated "
                   "cost, and the budget statement.")
@click.option("--report-only", is_flag=True,
              help="Train nothing: render report.md and the plots again from OUT/results.json.")
def main(experiment: str, preset_name: str, out: Path | None, device: str, seed: int, jobs: int,
         env_steps: int | None, eval_episodes: int | None, seeds: int | None, train_progress: bool | None,
         resume: bool, dry_run: bool, report_only: bool) -> None:
    """Run EXPERIMENT (main, ablation, heads-bk, pois, uvs or snr) and write its report."""
    device = _check_device(device)
    if dry_run:
        try:
            lines = describe_plan(experiment, _resolve_preset(preset_name, experiment, env_steps, eval_episodes,
                                                              seeds), seed)
        except ValueError as exc:
            raise click.UsageError(str(exc)) from None
        click.echo("\n".join(lines))
        return
    out = _check_writable(out if out is not None else Path("experiments") / f"{experiment}-{preset_name}")
    if report_only:
        try:
            rewrite_report(out, experiment)
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise click.UsageError(f"cannot use {out / 'results.json'}: {exc}") from None
        click.echo(f"wrote {out / 'report.md'} and the plots from {out / 'results.json'}")
        return
    try:
        preset = _resolve_preset(preset_name, experiment, env_steps, eval_episodes, seeds)
    except ValueError as exc:
        raise click.UsageError(str(exc)) from None
    command = _command_line(experiment, preset_name, out, device, seed, jobs, env_steps, eval_episodes, seeds)
    click.echo(f"{command}\n", err=True)
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops as Ctrl-C does
    try:
        result = run_experiment(experiment, preset, out, device=device, seed=seed, jobs=jobs, command=command,
                                log=lambda line: click.echo(line, err=True), show_progress=train_progress,
                                resume=resume)
    except KeyboardInterrupt:
        click.echo(f"interrupted: no report written; the training runs so far are in {out / 'runs'} "
                   f"(each with its checkpoints), the finished ones in {out / PARTIAL_NAME}: the same command "
                   "with --resume goes on from there", err=True)
        sys.exit(130)
    except ResumeError as exc:  # --resume with a partial-results.json of another preset or seed
        raise click.UsageError(str(exc)) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
    click.echo(f"{experiment} ({preset.name}): {len(result.runs)} runs in {result.wall_s:.1f} s")
    for name in ("report.md", "results.json"):
        click.echo(f"wrote {out / name}")


if __name__ == "__main__":
    main(sys.argv[1:])

"""Learning curves of several runs side by side, from their TensorBoard files.

    .venv/bin/python tools/plot_runs.py runs/a runs/b --label "entropy 0.03" --label "entropy 0.015" \
        --out docs/results/learning/curves.png

Reads ``episode/zeta`` and ``episode/xi`` (the means of the latest 20 finished episodes, on the env-step axis,
as ``dvc-train`` and ``dvc-cluster up`` both write them) of every RUN/tb and draws zeta and xi against env
steps, one line per run, with a horizontal line per ``--reference NAME=ZETA,XI`` (e.g. SP's). Prints a
table of each run's zeta and xi at every ``--every`` env steps, for the text beside the picture.
"""

from __future__ import annotations

import sys
from pathlib import Path

import click
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 (after the backend is chosen)
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator  # noqa: E402

TAGS = ("episode/zeta", "episode/xi")


def read_run(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """(env step, value) pairs of each of TAGS in RUN/tb; a missing tag gives an empty list."""
    accumulator = EventAccumulator(str(run_dir / "tb"), size_guidance={"scalars": 0})
    accumulator.Reload()
    present = set(accumulator.Tags()["scalars"])
    return {tag: [(event.step, event.value) for event in accumulator.Scalars(tag)] if tag in present else []
            for tag in TAGS}


def value_near(points: list[tuple[int, float]], step: int, window: int) -> float | None:
    """Mean of the points in (step - window, step]; None if there are none."""
    values = [value for at, value in points if step - window < at <= step]
    return sum(values) / len(values) if values else None


@click.command()
@click.argument("runs", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--label", "labels", multiple=True, help="One per run, in order (default: the folder names).")
@click.option("--reference", "references", multiple=True, help="NAME=ZETA,XI: a dashed line per metric.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), required=True)
@click.option("--every", type=click.IntRange(min=1), default=100_000, show_default=True,
              help="Env steps between the rows of the printed table.")
@click.option("--title", default="")
def main(runs: tuple[Path, ...], labels: tuple[str, ...], references: tuple[str, ...], out: Path, every: int,
         title: str) -> None:
    if labels and len(labels) != len(runs):
        raise click.UsageError(f"give one --label per run ({len(runs)}), got {len(labels)}")
    names = list(labels) or [run.name for run in runs]
    curves = {name: read_run(run) for name, run in zip(names, runs, strict=True)}
    empty = [name for name, curve in curves.items() if not curve["episode/zeta"]]
    if empty:
        raise click.ClickException(f"no episode/zeta in the TensorBoard files of: {', '.join(empty)}")
    figure, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    for name, curve in curves.items():
        for axis, tag in zip(axes, TAGS, strict=True):
            steps, values = zip(*curve[tag], strict=True) if curve[tag] else ((), ())
            axis.plot(steps, values, label=name, linewidth=1.2)
    for reference in references:
        ref_name, _, numbers = reference.partition("=")
        try:
            zeta, xi = (float(v) for v in numbers.split(","))
        except ValueError:
            raise click.BadParameter(f"{reference!r}: expected NAME=ZETA,XI", param_hint="--reference") from None
        for axis, value in zip(axes, (zeta, xi), strict=True):
            axis.axhline(value, linestyle="--", color="grey", linewidth=1)
            axis.annotate(ref_name, (0, value), xycoords=("axes fraction", "data"), fontsize=8, color="grey",
                          va="bottom")
    for axis, tag in zip(axes, TAGS, strict=True):
        axis.set_xlabel("env steps")
        axis.set_ylabel(f"{tag.split('/')[1]} of the training episodes (mean of the latest 20)")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    if title:
        figure.suptitle(title)
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    last = max(curve["episode/zeta"][-1][0] for curve in curves.values())
    marks = list(range(every, last + 1, every))
    click.echo("| run | " + " | ".join(f"{m // 1000}k" for m in marks) + " |")
    click.echo("|---|" + "---:|" * len(marks))
    for name, curve in curves.items():
        cells = []
        for mark in marks:
            at_zeta, at_xi = (value_near(curve[tag], mark, every // 10) for tag in TAGS)
            cells.append("-" if at_zeta is None or at_xi is None else f"{at_zeta:.2f} / {at_xi:.3f}")
        click.echo(f"| {name} | " + " | ".join(cells) + " |")
    click.echo(f"wrote {out}", err=True)


if __name__ == "__main__":
    sys.exit(main())

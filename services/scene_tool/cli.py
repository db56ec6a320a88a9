"""The ``dvc-scene`` command: generate city-disaster scenes, draw them, check scene files.

::

    dvc-scene generate --pois 250 --uvs 2 --seed 0 --out city.json
    dvc-scene show city.json --out city.png --html city.html
    dvc-scene validate city.json

A user's mistake (a bad scene file, an impossible option) ends with a one-line ``Error: ...`` and exit
status 1, not a traceback; a refused command line (an existing ``--out`` without ``--overwrite``) with 2.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import click
import numpy as np

from disastervc.common.sim.generate import CitySpec, generate_city
from disastervc.common.sim.scene import OBSTACLE_KINDS, Scene, SceneError, load_scene
from disastervc.services.options import version_option

PAPER_POI_RANGE = (175, 475)
"""Section 6.3.1 varies P over 175..475; other counts work but are outside the paper's experiments."""

_OUT_PATH = click.Path(dir_okay=False, writable=True, path_type=Path)


def scene_summary(scene: Scene) -> str:
    """A few lines a person can read: sizes, PoIs and data, UVs, obstacles by kind, parameters."""
    kinds = Counter(scene.obstacle_kinds or ("building",) * scene.n_obstacles)
    by_kind = ", ".join(f"{kinds[kind]} {kind}" for kind in OBSTACLE_KINDS if kinds[kind])
    starts = sorted({tuple(round(float(v), 1) for v in start) for start in scene.uv_start_m})
    params = ", ".join(f"{name}={value}" for name, value in sorted(scene.params.items())) or "defaults"
    x_m, y_m, z_m = (float(v) for v in scene.workzone_m)
    return "\n".join([
        f"scene      {scene.name}",
        f"workzone   {x_m:g} x {y_m:g} x {z_m:g} m",
        f"PoIs       {scene.n_pois}, {float(np.sum(scene.poi_data_mbit)):g} Mbit in total",
        f"UVs        {scene.n_uvs}, starting at {', '.join(str(list(s)) for s in starts)}",
        f"obstacles  {scene.n_obstacles}" + (f" ({by_kind})" if by_kind else ""),
        f"params     {params}",
    ])


def _load(name_or_path: str) -> Scene:
    try:
        return load_scene(name_or_path)
    except SceneError as exc:
        raise click.ClickException(str(exc)) from None


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@version_option
def main() -> None:
    """Generate, draw and check DisasterSim scene files (format disastervc-scene/1)."""


@main.command()
@click.option("--pois", "n_pois", type=click.IntRange(min=1), default=250, show_default=True,
              help=f"Number of PoIs; the paper's experiments use {PAPER_POI_RANGE[0]}..{PAPER_POI_RANGE[1]}.")
@click.option("--uvs", "n_uvs", type=click.IntRange(min=1), default=2, show_default=True,
              help="Number of UVs (all start at the centre of the workzone).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Generator seed: the same options always give the same file.")
@click.option("--out", "out_path", type=_OUT_PATH, required=True, help="Scene file (JSON) to write.")
@click.option("--name", default="", help="Scene name; default city-p<P>-u<U>-s<seed>.")
@click.option("--overwrite", is_flag=True, help="Replace --out if it exists (without it an existing file is kept).")
def generate(n_pois: int, n_uvs: int, seed: int, out_path: Path, name: str, overwrite: bool) -> None:
    """Write a reproducible city-earthquake scene: a street grid of standing and collapsed buildings
    and ruins, PoIs on walls, roofs and the ground."""
    if out_path.exists() and not overwrite:
        raise click.UsageError(f"--out {out_path} exists: pass --overwrite to replace it, or choose another file")
    try:
        scene = generate_city(CitySpec(n_pois=n_pois, n_uvs=n_uvs, seed=seed, name=name))
    except (ValueError, SceneError) as exc:
        raise click.ClickException(str(exc)) from None
    try:
        scene.save(out_path)
    except OSError as exc:
        raise click.ClickException(f"cannot write {out_path}: {exc.strerror or exc}") from None
    click.echo(f"wrote {out_path}")
    click.echo(scene_summary(scene))


@main.command()
@click.argument("scene_name_or_file")
@click.option("--out", "png_path", type=_OUT_PATH, default=None, help="Draw the scene into this PNG.")
@click.option("--html", "html_path", type=_OUT_PATH, default=None,
              help="Draw the scene into this self-contained interactive HTML page.")
def show(scene_name_or_file: str, png_path: Path | None, html_path: Path | None) -> None:
    """Print a summary of a scene (a file or a bundled name such as city-earthquake) and draw it
    where --out / --html say."""
    # imported here: plotly and matplotlib take a while to load and 'validate' needs neither
    from disastervc.common.sim.render import render_scene_png, render_trajectory_html

    scene = _load(scene_name_or_file)
    click.echo(scene_summary(scene))
    try:
        if png_path is not None:
            render_scene_png(scene, png_path)
            click.echo(f"wrote {png_path}")
        if html_path is not None:
            render_trajectory_html(scene, scene.uv_start_m[None], np.zeros(scene.n_pois), html_path)
            click.echo(f"wrote {html_path}")
    except OSError as exc:
        raise click.ClickException(f"cannot write a picture: {exc}") from None


@main.command()
@click.argument("scene_file")
def validate(scene_file: str) -> None:
    """Check a scene file: print OK, or the first problem found and exit with status 1."""
    scene = _load(scene_file)
    click.echo(f"OK: {scene.name} ({scene.n_pois} PoIs, {scene.n_uvs} UVs, {scene.n_obstacles} obstacles)")

"""Pictures: the rgb top view, the PNG (3D + top view) and the self-contained HTML page."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from matplotlib.colors import to_rgb
from matplotlib.image import imread

from disastervc.common.sim import DisasterSimEnv, load_scene
from disastervc.common.sim.render import (
    KIND_COLOURS,
    UNPLAYED_POI_COLOUR,
    UV_COLOURS,
    _title,
    render_scene_png,
    render_trajectory_html,
    render_trajectory_png,
    top_view_rgb,
)


def _played_tiny(steps: int = 30) -> DisasterSimEnv:
    """The tiny scene after UVs flew out in two directions and down, collecting on the way."""
    env = DisasterSimEnv("tiny")
    env.reset(seed=0)
    for step in range(steps):
        # both UVs: a few descents, then back and forth along x (uv 0) and along y (uv 1)
        first = [4, 0, 1] if step < 2 else [2, 0 if step % 8 < 4 else 4, 2]
        second = [4, 0, 1] if step < 2 else [2, 2 if step % 8 < 4 else 6, 2]
        env.step(np.array(first + second))
    return env


def _colour_pixels(image: np.ndarray, hex_colour: str, alpha: float = 1.0, tolerance: float = 0.05) -> int:
    """Pixels of ``hex_colour`` drawn with ``alpha`` over the white background."""
    rgb = alpha * np.array(to_rgb(hex_colour)) + (1.0 - alpha)
    return int((np.linalg.norm(image[..., :3] - rgb, axis=-1) < tolerance).sum())


def test_top_view_rgb_draws_obstacles_pois_uvs_and_a_legend() -> None:
    env = _played_tiny()
    image = top_view_rgb(env.scene, np.asarray(env.trajectory_m), env.core.poi_collected_mbit[0], pixels=300)
    assert image.shape == (300, 300, 3) and image.dtype == np.uint8
    pixels = image.astype(float) / 255.0
    assert _colour_pixels(pixels, KIND_COLOURS["building"], alpha=0.8) > 100
    for colour in UV_COLOURS[:2]:  # each UV's path, markers and legend line: more than a couple of pixels
        assert _colour_pixels(pixels, colour, alpha=0.9, tolerance=0.15) > 40, colour
    assert (image.min(axis=-1) < 60).sum() > 300  # dark text: the legend's labels, the axes and the title


def test_a_scene_alone_shows_its_pois_as_holding_data_not_as_uncollected(tmp_path: Path) -> None:
    scene = load_scene("small-city")
    alone = imread(render_scene_png(scene, tmp_path / "scene.png", dpi=60))[..., :3]
    played = imread(render_trajectory_png(scene, scene.uv_start_m[None].repeat(2, axis=0), np.zeros(scene.n_pois),
                                          tmp_path / "played.png", dpi=60))[..., :3]
    assert _colour_pixels(alone, UNPLAYED_POI_COLOUR, tolerance=0.1) > 20
    uncollected = "#a50026"  # the colour map's 0% collected
    assert _colour_pixels(alone, uncollected, tolerance=0.1) < _colour_pixels(played, uncollected, tolerance=0.1)


def test_trajectory_png_has_both_views_and_every_colour(tmp_path: Path) -> None:
    env = _played_tiny()
    collected = env.core.poi_collected_mbit[0]
    assert collected.sum() > 0  # the picture shows partly served PoIs
    metrics = {"zeta": 0.25, "sigma": 0.1, "kappa": 0.5, "xi": 1.2, "energy_kj": 33.0}
    out = render_trajectory_png(env.scene, np.asarray(env.trajectory_m), collected, tmp_path / "t.png",
                                metrics=metrics, dpi=80)
    assert out == tmp_path / "t.png"
    image = imread(out)
    assert image.shape[:2] == (round(7.6 * 80), 16 * 80)
    left, right = image[:, : image.shape[1] // 2], image[:, image.shape[1] // 2:]
    # top view: boxes at alpha 0.8, paths at alpha 0.9
    assert _colour_pixels(right, KIND_COLOURS["building"], alpha=0.8) > 1000
    assert _colour_pixels(right, KIND_COLOURS["collapsed"], alpha=0.8) > 1000
    for colour in UV_COLOURS[:2]:
        assert _colour_pixels(right, colour, alpha=0.9) > 100, colour
    # the 3D view shows the paths too, over many shades of translucent boxes and grid
    for colour in UV_COLOURS[:2]:
        assert _colour_pixels(left, colour, tolerance=0.1) > 50, colour
    assert np.unique((left[..., :3] * 255).astype(int).reshape(-1, 3), axis=0).shape[0] > 200


def test_the_title_shows_a_small_xi_with_its_digits() -> None:
    scene = load_scene("tiny")
    title = _title(scene, "run", {"zeta": 0.388, "xi": 0.00271, "energy_kj": 2170.0})
    assert "ξ 0.00271 Mbit/kJ" in title and "ζ collected 0.388" in title and "energy 2170 kJ" in title
    assert "ξ 1.44 Mbit/kJ" in _title(scene, "run", {"xi": 1.44})


def test_scene_png_draws_every_kind(tmp_path: Path) -> None:
    scene = load_scene("city-earthquake")
    assert set(scene.obstacle_kinds) == set(KIND_COLOURS)
    image = imread(render_scene_png(scene, tmp_path / "scene.png", dpi=60))
    right = image[:, image.shape[1] // 2:]
    for kind, colour in KIND_COLOURS.items():
        assert _colour_pixels(right, colour, alpha=0.8) > 100, kind


def test_trajectory_html_is_self_contained(tmp_path: Path) -> None:
    env = _played_tiny()
    trajectory = np.asarray(env.trajectory_m)
    collected = env.core.poi_collected_mbit[0]
    out = render_trajectory_html(env.scene, trajectory, collected, tmp_path / "t.html",
                                 metrics={"zeta": 0.25})
    text = out.read_text()
    assert "<script src=\"http" not in text  # nothing fetched from a CDN: it opens offline
    assert len(text) > 1_000_000  # plotly.js itself is embedded
    figure_json = re.search(r"Plotly\.newPlot\(\s*\"[^\"]+\",\s*(\[.*?\]),\s*\{", text, re.DOTALL)
    assert figure_json is not None
    traces = json.loads(figure_json.group(1))
    names = [trace.get("name") for trace in traces]
    assert {"building", "collapsed", "PoIs", "UV 0", "UV 1"} <= set(names)
    assert "ruin" not in names  # tiny has no ruins: no empty trace
    building = traces[names.index("building")]
    assert building["type"] == "mesh3d" and len(_decoded(building["i"])) == 12  # one box, 12 triangles
    pois = traces[names.index("PoIs")]
    np.testing.assert_allclose(_decoded(pois["marker"]["color"]), collected / env.scene.poi_data_mbit)
    path = traces[names.index("UV 0")]
    np.testing.assert_allclose(_decoded(path["z"]), trajectory[:, 0, 2])


def _decoded(value: object) -> np.ndarray:
    """plotly >= 6 writes numeric arrays as {"dtype", "bdata"} base64 blobs; older versions as lists."""
    if isinstance(value, dict):
        import base64

        return np.frombuffer(base64.b64decode(value["bdata"]), dtype=value["dtype"])
    return np.asarray(value, dtype=float)


@pytest.mark.parametrize(("trajectory", "collected", "message"), [
    (np.zeros((5, 3)), np.zeros(12), "trajectory_m"),
    (np.zeros((0, 2, 3)), np.zeros(12), "trajectory_m"),
    (np.zeros((5, 2, 3)), np.zeros(11), "poi_collected_mbit"),
])
def test_bad_shapes_are_refused(tmp_path: Path, trajectory: np.ndarray, collected: np.ndarray,
                                message: str) -> None:
    scene = load_scene("tiny")
    with pytest.raises(ValueError, match=message):
        render_trajectory_png(scene, trajectory, collected, tmp_path / "x.png")
    with pytest.raises(ValueError, match=message):
        render_trajectory_html(scene, trajectory, collected, tmp_path / "x.html")
    assert not list(tmp_path.iterdir())


def test_import_leaves_pyplot_alone() -> None:
    code = ("import sys, matplotlib, disastervc.common.sim.render; "
            "assert 'matplotlib.pyplot' not in sys.modules; print(matplotlib.get_backend())")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                            check=False)
    assert result.returncode == 0, result.stderr

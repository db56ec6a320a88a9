"""Pictures of a scene and UV trajectories (the paper's Figure 3, drawn without Unity).

- :func:`top_view_rgb`: the top view with its legend as an (H, W, 3) uint8 image for ``env.render()``.
- :func:`render_trajectory_png` / :func:`render_scene_png`: a PNG with a 3D view and a top view side by
  side (matplotlib, Agg canvas on a ``Figure`` object, so pyplot's global state is never touched).
- :func:`render_trajectory_html`: a self-contained interactive 3D page (plotly, the library embedded,
  so it opens offline).

Obstacles are coloured by kind (building, collapsed, ruin), PoIs from red (nothing collected) to
green (all collected), and each UV has its own colour with a start (circle) and end (cross) marker.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import plotly.graph_objects as go
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from disastervc.common.sim.scene import OBSTACLE_KINDS, Scene

KIND_COLOURS = {"building": "#7f93ab", "collapsed": "#c8884a", "ruin": "#6e5a4b"}
UV_COLOURS = ("#1f3fbf", "#8e24aa", "#111111", "#00acc1", "#e91e63", "#5d4037")
POI_COLOURMAP = "RdYlGn"
UNPLAYED_POI_COLOUR = "#2b8cbe"
"""PoIs of a scene drawn alone (nothing played, so nothing collected to colour them by)."""
MIN_Z_ASPECT = 0.35
"""The 3D views stretch height up to this fraction of the widest side: a 200 m tall, 1000 m wide
workzone drawn to scale is too flat to see which PoIs sit on walls and roofs."""
METRIC_LABELS = (("zeta", "ζ collected {:.3f}"), ("sigma", "σ lost {:.3f}"), ("kappa", "κ fairness {:.3f}"),
                 ("xi", "ξ {:.3g} Mbit/kJ"), ("energy_kj", "energy {:.0f} kJ"))
"""Title parts; xi in significant digits, since a poor policy's 1e-3 would read 0.00 in fixed point."""


def top_view_rgb(scene: Scene, trajectory_m: np.ndarray, poi_collected_mbit: np.ndarray,
                 pixels: int = 400) -> np.ndarray:
    """The top view of :func:`render_trajectory_png` (obstacles by kind, PoIs from red (full) to green
    (collected), each UV's path in its colour with start and end markers, and a legend) as an (H, W, 3)
    uint8 image about ``pixels`` wide, for ``env.render()``. trajectory_m: (steps, U, 3)."""
    trajectory, served = _checked(scene, trajectory_m, poi_collected_mbit)
    dpi = 100
    figure = Figure(figsize=(pixels / dpi, pixels / dpi * scene.workzone_m[1] / scene.workzone_m[0]), dpi=dpi)
    canvas = FigureCanvasAgg(figure)
    ax = figure.add_axes((0.1, 0.08, 0.88, 0.86))
    _draw_top(ax, scene, trajectory, served, Normalize(vmin=0.0, vmax=1.0))
    ax.set_title(f"slot {trajectory.shape[0] - 1}", fontsize=8)
    ax.tick_params(labelsize=6)
    ax.xaxis.label.set_fontsize(7)
    ax.yaxis.label.set_fontsize(7)
    ax.legend(handles=_legend_handles(scene, trajectory), loc="upper right", fontsize=6, framealpha=0.9)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _checked(scene: Scene, trajectory_m: np.ndarray, poi_collected_mbit: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """(steps, U, 3) positions and (P,) collected fractions in [0, 1], or a ValueError saying what is off."""
    trajectory = np.asarray(trajectory_m, dtype=float)
    if trajectory.ndim != 3 or trajectory.shape[2] != 3 or trajectory.shape[0] < 1:
        raise ValueError(f"trajectory_m must have shape (steps >= 1, U, 3), got {trajectory.shape}")
    collected = np.asarray(poi_collected_mbit, dtype=float)
    if collected.shape != (scene.n_pois,):
        raise ValueError(f"poi_collected_mbit must have shape ({scene.n_pois},), got {collected.shape}")
    return trajectory, np.clip(collected / scene.poi_data_mbit, 0.0, 1.0)


def _title(scene: Scene, title: str | None, metrics: Mapping[str, float] | None) -> str:
    head = title or f"{scene.name}: {scene.n_uvs} UVs, {scene.n_pois} PoIs"
    if not metrics:
        return head
    parts = [label.format(float(metrics[key])) for key, label in METRIC_LABELS if key in metrics]
    return head + "\n" + "   ".join(parts)


def _z_aspect(scene: Scene) -> float:
    widest = float(max(scene.workzone_m[:2]))
    return max(float(scene.workzone_m[2]) / widest, MIN_Z_ASPECT)


def _box_faces(low: np.ndarray, high: np.ndarray) -> list[np.ndarray]:
    """The six faces of an axis-aligned box as (4, 3) corner arrays."""
    x0, y0, z0 = low
    x1, y1, z1 = high
    corners = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                        [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]])
    quads = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))
    return [corners[list(q)] for q in quads]


def _kinds(scene: Scene) -> tuple[str, ...]:
    return scene.obstacle_kinds or ("building",) * scene.n_obstacles


def _poi_colours(served: np.ndarray, played: bool) -> dict:
    """Scatter colours of the PoIs: by collected fraction, or one colour on a scene not played."""
    return {"c": served, "cmap": POI_COLOURMAP, "norm": Normalize(vmin=0.0, vmax=1.0)} if played \
        else {"color": UNPLAYED_POI_COLOUR}


def _draw_3d(ax, scene: Scene, trajectory: np.ndarray, served: np.ndarray, norm: Normalize,
             played: bool = True) -> None:
    kinds = _kinds(scene)
    for kind in OBSTACLE_KINDS:
        faces = [face for i, k in enumerate(kinds) if k == kind
                 for face in _box_faces(scene.obstacle_min_m[i], scene.obstacle_max_m[i])]
        if faces:
            ax.add_collection3d(Poly3DCollection(faces, facecolor=KIND_COLOURS[kind], edgecolor="#33333366",
                                                 linewidths=0.3, alpha=0.45))
    ax.scatter(*scene.poi_position_m.T, **_poi_colours(served, played), s=14, edgecolors="k", linewidths=0.3,
               depthshade=False)
    for uv in range(trajectory.shape[1]):
        colour = UV_COLOURS[uv % len(UV_COLOURS)]
        path = trajectory[:, uv]
        ax.scatter(*path[0], color=colour, marker="o", s=70, edgecolors="white", depthshade=False)
        if len(path) > 1:
            ax.plot(*path.T, color=colour, linewidth=1.8)
            ax.scatter(*path[-1], color=colour, marker="X", s=90, edgecolors="white", depthshade=False)
    ax.set_xlim(0, scene.workzone_m[0])
    ax.set_ylim(0, scene.workzone_m[1])
    ax.set_zlim(0, scene.workzone_m[2])
    ax.set_box_aspect((scene.workzone_m[0] / max(scene.workzone_m[:2]),
                       scene.workzone_m[1] / max(scene.workzone_m[:2]), _z_aspect(scene)))
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.view_init(elev=32, azim=-60)
    ax.set_title("3D view")


def _draw_top(ax, scene: Scene, trajectory: np.ndarray, served: np.ndarray, norm: Normalize,
              played: bool = True):
    """Top view; returns the PoI scatter (for the colour bar)."""
    order = np.argsort(scene.obstacle_max_m[:, 2])  # taller boxes on top, as seen from above
    kinds = _kinds(scene)
    for i in order:
        low, high = scene.obstacle_min_m[i], scene.obstacle_max_m[i]
        ax.add_patch(Rectangle((low[0], low[1]), high[0] - low[0], high[1] - low[1],
                               facecolor=KIND_COLOURS[kinds[i]], edgecolor="#333333", linewidth=0.4,
                               alpha=0.8))
    pois = ax.scatter(scene.poi_position_m[:, 0], scene.poi_position_m[:, 1], **_poi_colours(served, played),
                      s=16, edgecolors="k", linewidths=0.3, zorder=3)
    for uv in range(trajectory.shape[1]):
        colour = UV_COLOURS[uv % len(UV_COLOURS)]
        path = trajectory[:, uv]
        ax.scatter(*path[0, :2], color=colour, marker="o", s=80, edgecolors="white", zorder=5)
        if len(path) > 1:
            ax.plot(path[:, 0], path[:, 1], color=colour, linewidth=1.6, alpha=0.9, zorder=4)
            ax.scatter(*path[-1, :2], color=colour, marker="X", s=100, edgecolors="white", zorder=5)
    ax.set_xlim(0, scene.workzone_m[0])
    ax.set_ylim(0, scene.workzone_m[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("top view")
    return pois


def _legend_handles(scene: Scene, trajectory: np.ndarray, played: bool = True) -> list:
    present = set(_kinds(scene))
    handles: list = [Patch(facecolor=KIND_COLOURS[k], edgecolor="#333333", label=k)
                     for k in OBSTACLE_KINDS if k in present]
    if not played:
        handles.append(Line2D([], [], color=UNPLAYED_POI_COLOUR, marker="o", linestyle="", markersize=6,
                              markeredgecolor="k", label=f"PoI ({scene.n_pois}, holding data)"))
    moved = trajectory.shape[0] > 1
    handles += [Line2D([], [], color=UV_COLOURS[uv % len(UV_COLOURS)], linewidth=2 if moved else 0,
                       marker="" if moved else "o", label=f"UV {uv}") for uv in range(trajectory.shape[1])]
    handles.append(Line2D([], [], color="#555555", marker="o", linestyle="", markersize=8, label="start"))
    if moved:
        handles.append(Line2D([], [], color="#555555", marker="X", linestyle="", markersize=9, label="end"))
    return handles


def render_trajectory_png(scene: Scene, trajectory_m: np.ndarray, poi_collected_mbit: np.ndarray,
                          path: str | Path, metrics: Mapping[str, float] | None = None,
                          title: str | None = None, dpi: int = 110) -> Path:
    """Write a PNG of the 3D view and the top view side by side; returns ``path``.

    trajectory_m: (steps, U, 3) UV positions (e.g. ``env.trajectory_m``); poi_collected_mbit: (P,);
    metrics: optional ``zeta``, ``sigma``, ``kappa``, ``xi``, ``energy_kj`` (an env ``info`` dict or
    ``dataclasses.asdict`` of a finished episode) shown under the title.
    """
    trajectory, served = _checked(scene, trajectory_m, poi_collected_mbit)
    played = trajectory.shape[0] > 1 or bool(served.any())
    figure = Figure(figsize=(16, 7.6), dpi=dpi)
    FigureCanvasAgg(figure)
    norm = Normalize(vmin=0.0, vmax=1.0)
    _draw_3d(figure.add_subplot(1, 2, 1, projection="3d"), scene, trajectory, served, norm, played)
    top = figure.add_subplot(1, 2, 2)
    pois = _draw_top(top, scene, trajectory, served, norm, played)
    if played:  # a scene alone has collected nothing: no scale of what was collected
        colour_bar = figure.colorbar(pois, ax=top, fraction=0.04, pad=0.02)
        colour_bar.set_label("fraction of PoI data collected")
    top.legend(handles=_legend_handles(scene, trajectory, played), loc="upper left",
               bbox_to_anchor=(-0.32, 1.0), fontsize=9, framealpha=0.95)
    figure.suptitle(_title(scene, title, metrics), fontsize=13)
    figure.subplots_adjust(left=0.0, right=0.96, bottom=0.07, top=0.88, wspace=0.28)
    out = Path(path)
    figure.savefig(out, format="png")
    return out


def render_scene_png(scene: Scene, path: str | Path, title: str | None = None, dpi: int = 110) -> Path:
    """Write a PNG of ``scene`` alone (obstacles, full PoIs, UV start positions); returns ``path``."""
    return render_trajectory_png(scene, scene.uv_start_m[None], np.zeros(scene.n_pois), path,
                                 title=title or f"{scene.name}: {scene.n_uvs} UVs, {scene.n_pois} PoIs, "
                                                f"{scene.n_obstacles} obstacles", dpi=dpi)


def _box_mesh(scene: Scene, kind: str) -> go.Mesh3d | None:
    """All boxes of one kind as a single Mesh3d (8 vertices and 12 triangles per box)."""
    rows = [i for i, k in enumerate(_kinds(scene)) if k == kind]
    if not rows:
        return None
    triangles = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                          [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    vertices, faces = [], []
    for n, i in enumerate(rows):
        (x0, y0, z0), (x1, y1, z1) = scene.obstacle_min_m[i], scene.obstacle_max_m[i]
        vertices.append([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                         [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]])
        faces.append(triangles + 8 * n)
    xyz = np.concatenate(vertices)
    ijk = np.concatenate(faces)
    return go.Mesh3d(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2], i=ijk[:, 0], j=ijk[:, 1], k=ijk[:, 2],
                     color=KIND_COLOURS[kind], opacity=0.55, flatshading=True, name=kind, showlegend=True,
                     hoverinfo="name")


def _uv_traces(trajectory: np.ndarray) -> list[go.Scatter3d]:
    traces = []
    for uv in range(trajectory.shape[1]):
        colour, path, group = UV_COLOURS[uv % len(UV_COLOURS)], trajectory[:, uv], f"uv{uv}"
        traces.append(go.Scatter3d(x=path[:, 0], y=path[:, 1], z=path[:, 2], mode="lines",
                                   line={"color": colour, "width": 5}, name=f"UV {uv}", legendgroup=group))
        for index, symbol, label in ((0, "circle", "start"), (-1, "x", "end")):
            traces.append(go.Scatter3d(x=[path[index, 0]], y=[path[index, 1]], z=[path[index, 2]],
                                       mode="markers", marker={"color": colour, "size": 7, "symbol": symbol},
                                       name=f"UV {uv} {label}", legendgroup=group, showlegend=False))
    return traces


def render_trajectory_html(scene: Scene, trajectory_m: np.ndarray, poi_collected_mbit: np.ndarray,
                           path: str | Path, metrics: Mapping[str, float] | None = None,
                           title: str | None = None) -> Path:
    """Write a self-contained interactive 3D HTML page (plotly.js embedded); arguments as
    :func:`render_trajectory_png`. Returns ``path``."""
    trajectory, served = _checked(scene, trajectory_m, poi_collected_mbit)
    traces: list = [mesh for kind in OBSTACLE_KINDS if (mesh := _box_mesh(scene, kind)) is not None]
    hover = [f"PoI {i}: {c:.1f} of {d:.1f} Mbit collected"
             for i, (c, d) in enumerate(zip(served * scene.poi_data_mbit, scene.poi_data_mbit, strict=True))]
    traces.append(go.Scatter3d(
        x=scene.poi_position_m[:, 0], y=scene.poi_position_m[:, 1], z=scene.poi_position_m[:, 2],
        mode="markers", name="PoIs", text=hover, hoverinfo="text",
        marker={"size": 3.5, "color": served, "colorscale": POI_COLOURMAP, "cmin": 0.0, "cmax": 1.0,
                "colorbar": {"title": {"text": "fraction collected"}, "x": 1.02}}))
    traces += _uv_traces(trajectory)
    widest = float(max(scene.workzone_m[:2]))
    figure = go.Figure(data=traces)
    figure.update_layout(
        title={"text": _title(scene, title, metrics).replace("\n", "<br>")},
        scene={"xaxis": {"title": {"text": "x (m)"}, "range": [0, scene.workzone_m[0]]},
               "yaxis": {"title": {"text": "y (m)"}, "range": [0, scene.workzone_m[1]]},
               "zaxis": {"title": {"text": "z (m)"}, "range": [0, scene.workzone_m[2]]},
               "aspectmode": "manual",
               "aspectratio": {"x": scene.workzone_m[0] / widest, "y": scene.workzone_m[1] / widest,
                               "z": _z_aspect(scene)}},
        legend={"x": 0.0, "y": 1.0}, margin={"l": 0, "r": 0, "t": 60, "b": 0})
    out = Path(path)
    figure.write_html(out, include_plotlyjs=True, full_html=True)
    return out

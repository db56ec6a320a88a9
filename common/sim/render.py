"""Pictures of a scene and UV trajectories."""

from __future__ import annotations

import numpy as np

from disastervc.common.sim.scene import Scene


def top_view_rgb(scene: Scene, trajectory_m: np.ndarray, poi_collected_mbit: np.ndarray,
                 pixels: int = 400) -> np.ndarray:
    """A top view as an (H, W, 3) uint8 image: obstacles grey, PoIs from red (full) to green (collected),
    UV positions so far one colour per UV. trajectory_m: (steps, U, 3)."""
    scale = pixels / float(max(scene.workzone_m[0], scene.workzone_m[1]))
    height, width = int(scene.workzone_m[1] * scale), int(scene.workzone_m[0] * scale)
    image = np.full((height, width, 3), 255, dtype=np.uint8)
    for low, high in zip(scene.obstacle_min_m, scene.obstacle_max_m, strict=True):
        x0, y0 = (low[:2] * scale).astype(int)
        x1, y1 = (high[:2] * scale).astype(int)
        image[height - y1:height - y0, x0:x1] = 160
    served = np.clip(poi_collected_mbit / scene.poi_data_mbit, 0.0, 1.0)
    for (x, y, _), fraction in zip(scene.poi_position_m, served, strict=True):
        px, py = min(int(x * scale), width - 1), min(int(y * scale), height - 1)
        image[max(height - 1 - py - 1, 0):height - py + 1, max(px - 1, 0):px + 2] = (
            int(255 * (1 - fraction)), int(200 * fraction), 0)
    palette = np.array([[31, 119, 180], [255, 127, 14], [148, 103, 189], [23, 190, 207], [227, 119, 194]])
    for step in trajectory_m:
        for uv, (x, y, _) in enumerate(step):
            px, py = min(int(x * scale), width - 1), min(int(y * scale), height - 1)
            image[height - 1 - py, px] = palette[uv % len(palette)]
    return image

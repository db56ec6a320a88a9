"""The simulator's fast paths against their general forms.

- the incremental observation (ObservationWriter.write) against the dense encoding recomputed from the
  core's state (write_dense), at every step of long random episodes, single and batched;
- all UVs collected at once (physics.collect_all_uvs) against collect_one_uv UV by UV;
- the column index of obstacles (ObstacleColumns.hits) and the unmasked slab test against a masked
  slab reference written here;
- the cached kappa of SimCore.metrics against eq 6 recomputed.
"""

from __future__ import annotations

import numpy as np
import pytest

from disastervc.common.sim import BatchedDisasterSim, DisasterSimEnv, physics
from disastervc.common.sim.core import SimCore
from disastervc.common.sim.observation import ObservationWriter
from disastervc.common.sim.scene import load_scene


def dense_observation(core: SimCore) -> np.ndarray:
    out = np.full((core.n_envs, *core.observation.shape), np.nan, dtype=np.float32)
    ObservationWriter(core.scene).write_dense(out, core.uv_position_m, core.uv_energy_kj / core.params.e0_kj,
                                              core.poi_remaining_mbit)
    return out


def random_actions(rng: np.random.Generator, n_envs: int, n_uvs: int, hover_share: float) -> np.ndarray:
    """(N, U*3) actions; some envs hover with every UV so UVs stay together and share PoIs."""
    actions = rng.integers(0, np.tile([5, 8, 5], n_uvs), size=(n_envs, 3 * n_uvs))
    actions[rng.random(n_envs) < hover_share] = 0
    return actions


def assert_empty_poi_cubes_read_zero(obs: np.ndarray, core: SimCore, row: int) -> None:
    """A PoI cube whose PoIs are all empty and that holds no UV reads exactly 0.0 in channel 1."""
    writer = core.observation
    empty = np.ones(writer.cells, dtype=bool)
    empty[writer.poi_cells[core.poi_remaining_mbit[row] > 0.0]] = False
    empty[writer.uv_cubes(core.uv_position_m[row:row + 1]).reshape(-1)] = False
    cubes = np.unique(writer.poi_cells)
    assert np.all(obs[1].reshape(-1)[cubes[empty[cubes]]] == 0.0)


def test_single_env_incremental_observation_equals_dense_every_step() -> None:
    env = DisasterSimEnv("city-earthquake", T=300)
    rng = np.random.default_rng(11)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs, dense_observation(env.core)[0])
    drained_cubes_seen = 0
    for _ in range(700):  # two whole episodes and part of a third
        obs, _, terminated, truncated, _ = env.step(random_actions(rng, 1, env.core.n_uvs, 0.2)[0])
        np.testing.assert_array_equal(obs, dense_observation(env.core)[0])
        assert_empty_poi_cubes_read_zero(obs, env.core, 0)
        drained_cubes_seen = max(drained_cubes_seen, int(np.sum(env.core.poi_remaining_mbit[0] == 0.0)))
        if terminated or truncated:
            obs, _ = env.reset()
            np.testing.assert_array_equal(obs, dense_observation(env.core)[0])
    assert drained_cubes_seen > 20  # PoIs really were emptied, so the zero check did work


def test_batched_incremental_observation_equals_dense_every_step() -> None:
    sim = BatchedDisasterSim("city-earthquake", n_envs=8, copy=False, T=120)
    rng = np.random.default_rng(5)
    obs = sim.reset(seed=0)
    np.testing.assert_array_equal(obs, dense_observation(sim.core))
    for _ in range(300):
        obs, *_ = sim.step(random_actions(rng, sim.n_envs, sim.n_uvs, 0.3))
        np.testing.assert_array_equal(obs, dense_observation(sim.core))
    for row in range(sim.n_envs):
        assert_empty_poi_cubes_read_zero(obs[row], sim.core, row)


def test_writer_starts_from_scratch_on_another_array_or_after_forget() -> None:
    sim = BatchedDisasterSim("tiny", n_envs=3, copy=False)
    sim.reset(seed=0)
    sim.step(np.zeros((3, 6), dtype=np.int64))
    core = sim.core
    other = np.full((3, *core.observation.shape), 7.0, dtype=np.float32)
    core.write_observation(other)
    np.testing.assert_array_equal(other, dense_observation(core))
    other[:] = 7.0
    core.observation.forget()
    core.write_observation(other)
    np.testing.assert_array_equal(other, dense_observation(core))
    strided = np.zeros((3, 2, *core.observation.shape), dtype=np.float32)[:, 0]  # not contiguous
    core.write_observation(strided)
    np.testing.assert_array_equal(strided, dense_observation(core))


def collect_sequentially(core: SimCore, collect_s: np.ndarray, active: np.ndarray,
                         state: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, ...]:
    remaining, collected_poi, dropped_poi = (array.copy() for array in state)
    collected, dropped = np.zeros_like(collect_s), np.zeros_like(collect_s)
    for uv in range(core.n_uvs):
        collected[:, uv], dropped[:, uv], _ = physics.collect_one_uv(
            core.uv_position_m[:, uv], collect_s[:, uv], active[:, uv], core.scene.poi_position_m, remaining,
            collected_poi, dropped_poi, core.params)
    return collected, dropped, remaining, collected_poi, dropped_poi


def test_all_uvs_at_once_equals_uv_by_uv_collection() -> None:
    scene = load_scene("city-earthquake")
    core = SimCore(scene, scene.sim_params(), n_envs=16)
    rng = np.random.default_rng(2)
    shared_seen = unshared_seen = 0
    for _ in range(150):
        core.step(random_actions(rng, 16, core.n_uvs, 0.4).reshape(16, core.n_uvs, 3))
        collect_s = rng.uniform(10.0, 20.0, size=(16, core.n_uvs))
        active = rng.random((16, core.n_uvs)) < 0.9
        state = (core.poi_remaining_mbit, core.poi_collected_mbit, core.poi_dropped_mbit)
        expected = collect_sequentially(core, collect_s, active, state)
        holding = (core.poi_remaining_mbit > 0)[:, None, :] & active[:, :, None]
        nearest, served = physics.nearest_holding(
            physics.squared_distance_m2(core.uv_position_m, scene.poi_position_m.T), holding,
            core.params.n_serviced)
        shared = physics.shared_service(nearest, served)
        shared_seen += int(shared.sum())
        unshared_seen += int((~shared).sum())
        remaining, collected_poi, dropped_poi = (array.copy() for array in state)
        got = physics.collect_all_uvs(core.uv_position_m, collect_s, active, scene.poi_position_m, remaining,
                                      collected_poi, dropped_poi, core.params)
        for fast, slow in zip((*got, remaining, collected_poi, dropped_poi), expected, strict=True):
            np.testing.assert_array_equal(fast, slow)
    assert shared_seen > 100 and unshared_seen > 100  # both the fast and the sequential branch ran


def masked_slab_reference(start: np.ndarray, end: np.ndarray, box_min: np.ndarray,
                          box_max: np.ndarray) -> np.ndarray:
    """The slab method with explicit masks for the axes a segment does not move along."""
    origin = start[..., None, :]
    delta = (end - start)[..., None, :]
    moving = delta != 0.0
    safe = np.where(moving, delta, 1.0)
    t_low, t_high = (box_min - origin) / safe, (box_max - origin) / safe
    t_enter = np.where(moving, np.minimum(t_low, t_high), -np.inf).max(axis=-1)
    t_exit = np.where(moving, np.maximum(t_low, t_high), np.inf).min(axis=-1)
    static_inside = np.all(moving | ((origin > box_min) & (origin < box_max)), axis=-1)
    return np.any(static_inside & (t_enter < t_exit) & (t_exit > 0.0) & (t_enter < 1.0), axis=-1)


@pytest.mark.parametrize("scene_name", ["city-earthquake", "tiny"])
def test_obstacle_columns_and_slab_test_equal_the_masked_reference(scene_name: str) -> None:
    scene = load_scene(scene_name)
    params = scene.sim_params()
    displacement, length = physics.move_table(params)
    columns = physics.ObstacleColumns.build(scene.obstacle_min_m, scene.obstacle_max_m, scene.workzone_m,
                                            float(length.max()) + 1.0)
    rng = np.random.default_rng(7)
    hits = 0
    for _ in range(60):
        start = rng.uniform(-30.0, scene.workzone_m + 30.0, size=(64, 2, 3))
        start[:32] = np.round(start[:32] / 10.0) * 10.0  # on box faces and edges
        corners = rng.integers(0, scene.obstacle_min_m.shape[0], size=16)
        start[32:48, 0] = scene.obstacle_min_m[corners]  # exactly on a box corner
        end = start + displacement[rng.integers(0, len(displacement), size=(64, 2))]
        expected = masked_slab_reference(start, end, scene.obstacle_min_m, scene.obstacle_max_m)
        np.testing.assert_array_equal(
            physics.segment_hits_boxes(start, end, scene.obstacle_min_m, scene.obstacle_max_m), expected)
        np.testing.assert_array_equal(columns.hits(start, end), expected)
        hits += int(expected.sum())
    assert hits > 100


def test_cached_kappa_equals_eq_6_recomputed() -> None:
    sim = BatchedDisasterSim("tiny", n_envs=4, T=30)
    rng = np.random.default_rng(3)
    sim.reset(seed=0)
    for _ in range(80):  # crosses autoresets, which zero kappa for the reset rows
        sim.step(random_actions(rng, 4, sim.n_uvs, 0.2))
        core = sim.core
        expected = physics.jain_index(core.poi_collected_mbit / core.scene.poi_data_mbit)
        np.testing.assert_array_equal(core.metrics().kappa, expected)

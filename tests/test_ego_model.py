"""The egocentric network reads each UV's position from the observation and crops around it correctly."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from disastervc.common.algos.config import make_algo_config
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.models.ego import MASKED_LOGIT, crop_around, uv_cube_coordinates
from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.sim.observation import cube_index
from disastervc.common.sim.physics import canonical_moves

SMALL = {"conv_channels": (8, 8), "fc_width": 32, "use_pc": False}


@pytest.fixture(scope="module")
def played() -> tuple[BatchedDisasterSim, list[tuple[np.ndarray, np.ndarray]]]:
    """(observation, UV positions) pairs of 8 city-earthquake envs over 12 random slots."""
    envs = BatchedDisasterSim("city-earthquake", n_envs=8)
    obs = envs.reset(seed=3)
    states = [(obs, envs.core.uv_position_m.copy())]
    for _ in range(12):
        obs, *_ = envs.step(envs.sample_actions())
        states.append((obs, envs.core.uv_position_m.copy()))
    return envs, states


def test_every_uvs_cube_is_read_back_from_the_markers(played):
    envs, states = played
    z, x, y = envs.core.observation.shape_zxy
    for obs, positions in states:
        cubes = uv_cube_coordinates(torch.from_numpy(obs), envs.n_uvs).numpy()
        flat = (cubes[..., 0] * x + cubes[..., 1]) * y + cubes[..., 2]
        np.testing.assert_array_equal(flat, cube_index(positions, (z, x, y)))


def test_a_crop_is_the_zero_padded_window_around_its_centre():
    rng = np.random.default_rng(0)
    maps = rng.random((2, 3, 9, 7)).astype(np.float32)
    centre_x, centre_y = np.array([[0, 8], [4, 2]]), np.array([[6, 0], [3, 3]])
    crops = crop_around(torch.from_numpy(maps), torch.from_numpy(centre_x), torch.from_numpy(centre_y), 2).numpy()
    padded = np.pad(maps, ((0, 0), (0, 0), (2, 2), (2, 2)))
    for b in range(2):
        for u in range(2):
            cx, cy = centre_x[b, u] + 2, centre_y[b, u] + 2
            np.testing.assert_array_equal(crops[b, u], padded[b, :, cx - 2:cx + 3, cy - 2:cy + 3])


def test_the_local_view_marks_the_uv_at_its_centre_and_the_other_uv_where_it_is(played):
    envs, _ = played
    config = make_algo_config("drl-disastervc", **SMALL)
    policy = ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, config)
    envs.reset(seed=0)
    core = envs.core
    core.uv_position_m[0] = [[410.0, 410.0, 30.0], [450.0, 390.0, 70.0]]  # 2 cubes along x, 1 back along y
    obs = np.zeros((1, *envs.obs_shape), np.float32)
    core.observation.write_dense(obs, core.uv_position_m[:1], np.ones((1, 2)), core.poi_remaining_mbit[:1])
    local, _ = policy.model._views(torch.from_numpy(obs))
    z_cubes, r = envs.obs_shape[1], config.ego_radius_cubes
    itself = local[0, 2 * z_cubes:3 * z_cubes]  # UV 0's crop, its own channel
    others = local[0, 3 * z_cubes:]
    assert itself.sum() == 1 and itself[1, r, r] == 1  # z = 30 m is height cube 1
    assert others.sum() == 1 and others[3, r + 2, r - 1] == 1  # UV 1 at cube (3, 22, 19) from UV 0's (1, 20, 20)


def test_the_policy_only_draws_distinct_moves_and_scores_them_consistently(played):
    envs, states = played
    config = make_algo_config("drl-disastervc", **SMALL)
    policy = ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, config)
    obs = states[-1][0]
    logits = policy.model(torch.from_numpy(obs), compute_pc=False).logits
    canonical = canonical_moves(envs.params)
    duplicate = torch.from_numpy(canonical != np.arange(canonical.size))
    assert int((~duplicate).sum()) == 105
    assert (logits[..., duplicate] < MASKED_LOGIT / 2).all()
    actions, logp = policy.act(obs, np.random.default_rng(0))
    rows = envs.core.action_index(actions.reshape(len(obs), envs.n_uvs, 3))
    assert (canonical[rows] == rows).all()
    log_probs = torch.log_softmax(logits, dim=-1).gather(-1, torch.from_numpy(rows)[..., None]).squeeze(-1)
    np.testing.assert_allclose(logp, log_probs.sum(-1).numpy(), rtol=1e-5)

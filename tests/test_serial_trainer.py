"""The serial trainer feeds the learner as Algorithm 2 does: through an RER that really holds b_M batches,
each replayed b_K times in scrolling order, with the return normaliser fed once per batch."""

from __future__ import annotations

import pytest

from disastervc.common.training.config import TrainConfig
from disastervc.common.training.serial import SerialTrainer

SMALL_MODEL = {"conv_channels": (4, 8), "fc_width": 16, "use_pc": False, "use_mhra": False}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def recording_trainer(tmp_path, **overrides):
    config = TrainConfig(algo="drl-disastervc", scene="tiny", total_env_steps=10_000, run_dir=str(tmp_path),
                         actors=2, envs_per_actor=2, eval_episodes=0,
                         algo_overrides={**SMALL_MODEL, "batch_size": 30, **overrides})
    trainer = SerialTrainer(config, show_progress=False)
    used: list[tuple[int, bool]] = []  # (id of the batch, first use) per update
    alive: list = []  # every batch stays referenced, so that no two share an id()
    update = trainer.learner.update

    def record(batch, first_use=True):
        alive.append(batch)
        used.append((id(batch), first_use))
        return update(batch, first_use=first_use)

    trainer.learner.update = record  # type: ignore[method-assign]
    return trainer, used


def test_the_rer_fills_to_b_m_and_serves_each_batch_b_k_times_in_scrolling_order(tmp_path):
    trainer, used = recording_trainer(tmp_path, b_M=4, b_K=3)
    for _ in range(8):  # 16 batches from 2 workers
        trainer.train_round()
    stats = trainer.replay.stats()
    assert stats.added_total == 16
    assert trainer.replay.occupancy == 4  # it holds b_M batches, not one
    assert stats.dropped_batches == 0  # none evicted before its b_K-th use
    assert stats.served_total == len(used) == 3 * stats.retired_total + sum(
        uses for uses in trainer.replay.per_item_uses if uses is not None)
    assert len(used) >= 3 * (16 - 4)
    # scrolling: consecutive updates are on different batches (the indicator moves to (m + 1) mod b_M)
    assert all(first != second for (first, _), (second, _) in zip(used, used[1:], strict=False))
    per_batch: dict[int, int] = {}
    for batch_id, _ in used:
        per_batch[batch_id] = per_batch.get(batch_id, 0) + 1
    assert max(per_batch.values()) == 3


def test_the_return_normaliser_counts_each_batch_once(tmp_path):
    trainer, used = recording_trainer(tmp_path, b_M=4, b_K=3)
    for _ in range(6):
        trainer.train_round()
    first_uses = [batch_id for batch_id, first in used if first]
    assert len(first_uses) == len(set(first_uses)) == len({batch_id for batch_id, _ in used})
    assert trainer.learner.return_scale.batches == len(first_uses) < len(used)


def test_without_rer_every_batch_is_used_once_and_at_once(tmp_path):
    trainer, used = recording_trainer(tmp_path, use_rer=False, b_M=1, b_K=1)
    for _ in range(3):
        trainer.train_round()
    assert len(used) == 6 and len({batch_id for batch_id, _ in used}) == 6
    assert all(first for _, first in used)
    assert trainer.replay.occupancy == 0 and trainer.replay.stats().dropped_batches == 0


def test_truncated_episodes_bootstrap_from_their_final_state():
    import numpy as np

    from disastervc.common.algos.config import make_algo_config
    from disastervc.common.algos.policy import ActorPolicy
    from disastervc.common.sim import DisasterSimEnv
    from disastervc.common.sim.batched import BatchedDisasterSim
    from disastervc.common.training.rollout import RolloutWorker

    envs = BatchedDisasterSim("tiny", n_envs=3, T=4)
    config = make_algo_config("drl-disastervc", **SMALL_MODEL)
    policy = ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, config)
    policy.model.return_scale.fill_(3.0)  # as published by a learner whose rewards were divided by 3
    seen = []  # (env rewards, truncated rows, final observations, actions) per step
    step = envs.step

    def recording_step(actions, distances=False):
        obs, rewards, terminated, truncated, info = step(actions, distances=distances)
        seen.append((rewards.copy(), info.truncated_rows.copy(), info.truncated_obs, actions.copy()))
        return obs, rewards, terminated, truncated, info

    envs.step = recording_step  # type: ignore[method-assign]
    batch, _, _ = RolloutWorker(envs, policy, unroll_length=6, seed=0).collect()
    assert [rows.tolist() for _, rows, _, _ in seen] == [[], [], [], [0, 1, 2], [], []]
    env_rewards = np.stack([rewards for rewards, *_ in seen])
    bootstrap = np.zeros_like(env_rewards)
    bootstrap[3] = config.gamma * policy.value_in_reward_units(seen[3][2])
    assert np.abs(bootstrap[3]).min() > 0
    np.testing.assert_allclose(batch.rewards, env_rewards + bootstrap, rtol=1e-5)  # float32 sums
    assert batch.dones[3].all() and not batch.dones[[0, 1, 2, 4, 5]].any()
    # the final observation is the one a single env shows after its last slot
    single = DisasterSimEnv("tiny", T=4)
    single.reset(seed=0)
    for _, _, _, actions in seen[:4]:
        last, *_ = single.step(actions[1])
    np.testing.assert_array_equal(seen[3][2][1], last)


def test_shaping_adds_gamma_phi_next_minus_phi_with_phi_zero_at_a_termination():
    import numpy as np

    from disastervc.common.algos.config import make_algo_config
    from disastervc.common.algos.policy import ActorPolicy
    from disastervc.common.sim import physics
    from disastervc.common.sim.batched import BatchedDisasterSim
    from disastervc.common.training.rollout import RolloutWorker

    # 2 envs, T = 3, and so little energy that env 1's UVs are depleted (terminated) on some slot
    envs = BatchedDisasterSim("tiny", n_envs=2, T=3, e0_kj=2.0)
    config = make_algo_config("drl-disastervc", **SMALL_MODEL, shaping_weight=2.0)
    policy = ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, config)
    start = envs.data_distance_m()
    seen = []
    step = envs.step

    def recording_step(actions, distances=False):
        out = step(actions, distances=distances)
        seen.append((out[1].copy(), out[2].copy(), out[3].copy(), out[4].final_data_distance_m.copy(),
                     envs.data_distance_m().copy()))
        return out

    envs.step = recording_step  # type: ignore[method-assign]
    batch, _, _ = RolloutWorker(envs, policy, unroll_length=5, seed=0).collect()

    def phi(distance):
        return -2.0 * distance.mean(axis=1) / envs.params.l_max_m

    before = phi(start)
    for t, (rewards, terminated, truncated, final, now) in enumerate(seen):
        shaped = config.gamma * np.where(terminated, 0.0, phi(final)) - before
        np.testing.assert_allclose(batch.rewards[t], rewards + shaped, rtol=1e-5, atol=1e-6)
        before = np.where(terminated | truncated, phi(now), phi(final))
    assert any(terminated.any() for _, terminated, *_ in seen)
    assert np.abs(batch.rewards - np.stack([r for r, *_ in seen])).max() > 1e-3  # shaping did something
    # the distance itself, by hand: one UV 30 m above a PoI, the other 40 m beside it; none holding: 0
    uv = np.array([[[0.0, 0.0, 30.0], [40.0, 0.0, 0.0]]])
    poi_axes = np.array([[0.0, 500.0], [0.0, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(physics.nearest_data_distance_m(uv, poi_axes, np.array([[True, True]])), [[30, 40]])
    assert physics.nearest_data_distance_m(uv, poi_axes, np.array([[False, False]])).tolist() == [[0.0, 0.0]]

"""AlgoConfig, TrajectoryBatch, Learner and ActorPolicy on batches rolled out in the real tiny scene."""

import copy
import dataclasses
import io
import os
import threading
import warnings

import numpy as np
import pytest
import torch

from disastervc.common.algos.batch import TrajectoryBatch
from disastervc.common.algos.config import ALGO_NAMES, AlgoConfig, make_algo_config
from disastervc.common.algos.learner import Learner, overlaps_target_pass
from disastervc.common.algos.policy import ActorPolicy
from disastervc.common.sim import DisasterSimEnv
from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.training.rollout import RolloutWorker

UNROLL, SEQUENCES = 5, 2
SMALL = {"unroll_length": UNROLL, "batch_size": UNROLL * SEQUENCES, "t_tar": 2, "t_sync": 3,
         "conv_channels": (8, 16), "fc_width": 32, "pc_channels": 8, "lr": 1e-3}
CASES = [("drl-disastervc", {}), ("impala", {}), ("impact", {}), ("ca2c", {}),
         ("drl-disastervc", {"use_pc": False}), ("drl-disastervc", {"use_mhra": False}),
         ("drl-disastervc", {"use_pc": False, "use_mhra": False}), ("drl-disastervc", {"heads": 1, "b_K": 1}),
         ("drl-disastervc", {"use_target": False}), ("drl-disastervc", {"optimizer": "rmsprop"}),
         ("drl-disastervc", {"conv_channels": (32, 64), "fc_width": 256, "pc_channels": 32})]  # default widths


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def env_shapes(env: DisasterSimEnv) -> tuple[tuple[int, ...], int, tuple[int, int, int]]:
    n_uvs = env.core.n_uvs
    dims = tuple(int(d) for d in env.action_space.nvec[:3])
    return env.observation_space.shape, n_uvs, dims  # type: ignore[return-value]


def rollout(policy: ActorPolicy, envs: list[DisasterSimEnv], obs: list[np.ndarray], rng: np.random.Generator
            ) -> TrajectoryBatch:
    """UNROLL steps of each env (one sequence per env), resetting at episode ends."""
    steps = {name: [] for name in ("obs", "actions", "rewards", "behaviour_logp", "dones")}
    for _ in range(UNROLL):
        actions, logp = policy.act(np.stack(obs), rng)
        steps["obs"].append(np.stack(obs))
        steps["actions"].append(actions)
        steps["behaviour_logp"].append(logp)
        rewards, dones = [], []
        for i, env in enumerate(envs):
            next_obs, reward, terminated, truncated, _ = env.step(actions[i])
            if terminated or truncated:
                next_obs, _ = env.reset()
            obs[i] = next_obs
            rewards.append(reward)
            dones.append(terminated or truncated)
        steps["rewards"].append(np.array(rewards, dtype=np.float32))
        steps["dones"].append(np.array(dones))
    steps["obs"].append(np.stack(obs))
    arrays = {name: np.stack(values) for name, values in steps.items()}
    arrays["weight_version"] = np.full(len(envs), policy.version, dtype=np.int64)
    return TrajectoryBatch.from_arrays(arrays)


@pytest.fixture(scope="module")
def tiny_envs():
    envs = [DisasterSimEnv("tiny", T=4), DisasterSimEnv("tiny", T=7)]  # short episodes: ends mid-sequence
    obs = [env.reset(seed=i)[0] for i, env in enumerate(envs)]
    return envs, obs


def make_learner(name: str, overrides: dict, envs) -> tuple[Learner, ActorPolicy]:
    torch.manual_seed(0)
    config = make_algo_config(name, **{**SMALL, **overrides})
    obs_shape, n_uvs, dims = env_shapes(envs[0])
    learner = Learner(config, obs_shape, n_uvs, dims)
    policy = ActorPolicy(obs_shape, n_uvs, dims, config)
    policy.load_weights(*learner.publish_weights())
    return learner, policy


def parameters_of(module: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in module.parameters()]


@pytest.mark.parametrize(("name", "overrides"), CASES)
def test_learner_updates_every_algorithm(name, overrides, tiny_envs):
    envs, obs = tiny_envs
    learner, policy = make_learner(name, overrides, envs)
    rng = np.random.default_rng(0)
    batch = rollout(policy, envs, obs, rng)
    assert batch.dones.any(), "the short episodes should end inside the batch"
    before = parameters_of(learner.model)
    version_before = learner.weight_version
    for update in range(1, 7):
        if update > 1 and learner.config.surrogate == "nstep":
            batch = rollout(policy, envs, obs, rng)  # CA2C learns from fresh on-policy batches
        stats = learner.update(batch)
        values = stats.as_dict()
        assert all(np.isfinite(v) for v in values.values()), values
        assert stats.transitions == UNROLL * SEQUENCES
        assert (stats.pc_loss > 0) == learner.config.use_pc
        assert learner.updates == update
        if learner.target_model is not None:
            target_equal = all(torch.equal(a, b) for a, b in zip(learner.target_model.parameters(),
                                                                 learner.model.parameters(), strict=True))
            assert target_equal == (update % learner.config.t_tar == 0)
            assert learner.target_synced_at == update - update % learner.config.t_tar
        if learner.should_publish():
            assert update % learner.config.t_sync == 0
            version, weights = learner.publish_weights()
            policy.load_weights(version, weights)
            assert not learner.should_publish()
        else:
            assert update % learner.config.t_sync != 0
    assert learner.weight_version == version_before + 2  # published after updates 3 and 6
    assert policy.version == learner.weight_version
    after = parameters_of(learner.model)
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))
    assert (learner.target_model is None) == (not learner.config.use_target)


def test_first_update_on_fresh_batch_is_on_policy(tiny_envs):
    envs, obs = tiny_envs
    learner, policy = make_learner("drl-disastervc", {}, envs)
    batch = rollout(policy, envs, obs, np.random.default_rng(1))
    stats = learner.update(batch)
    assert stats.mean_ratio == pytest.approx(1.0, abs=1e-4)  # acting weights == learner == target
    assert stats.clip_fraction == 0.0
    assert stats.policy_lag == 0.0  # acted with the version the learner last published
    learner.publish_weights()
    replayed = learner.update(batch)  # the second use of the batch in an RER
    assert replayed.policy_lag == 1.0
    assert replayed.mean_ratio != pytest.approx(1.0, abs=1e-6)  # the learner moved after the first update


def test_update_on_a_read_only_batch_reads_it_in_place(tiny_envs):
    # the learner service hands Learner.update observations that are read-only views of ZeroMQ frames
    envs, obs = tiny_envs
    learner, policy = make_learner("drl-disastervc", {}, envs)
    twin = copy.deepcopy(learner)
    batch = rollout(policy, envs, obs, np.random.default_rng(4))
    frozen = TrajectoryBatch.from_arrays({name: np.frombuffer(array.tobytes(), array.dtype).reshape(array.shape)
                                          for name, array in batch.arrays().items()})
    assert not frozen.obs.flags.writeable
    pristine = {name: array.copy() for name, array in frozen.arrays().items()}
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch's "not writable" warning is handled, not leaked
        stats = learner.update(frozen)
    assert stats.as_dict() == twin.update(batch).as_dict()
    assert all(np.array_equal(frozen.arrays()[name], pristine[name]) for name in pristine)


def test_rollout_worker_batches_continue_the_episodes_and_own_their_observations():
    envs = BatchedDisasterSim("tiny", n_envs=2, T=4)
    config = make_algo_config("impact", **SMALL)
    policy = ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, config)
    worker = RolloutWorker(envs, policy, unroll_length=3, seed=0)
    first, _, _ = worker.collect()
    kept = first.obs.copy()
    second, _, _ = worker.collect()
    assert np.array_equal(first.obs, kept)  # the next unroll wrote elsewhere
    assert not np.shares_memory(first.obs, second.obs)
    np.testing.assert_array_equal(second.obs[0], first.obs[-1])  # the same episodes go on
    for batch in (first, second):
        batch.validate(envs.obs_shape, envs.n_uvs * 3, envs.action_dims)
    assert worker.env_steps == 2 * 3 * 2


def save_and_load(state: dict) -> dict:
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    return torch.load(buffer, weights_only=True)


@pytest.mark.parametrize("name", ["drl-disastervc", "impala"])
def test_checkpoint_round_trips_through_weights_only_load(name, tiny_envs):
    envs, obs = tiny_envs
    learner, policy = make_learner(name, {}, envs)
    rng = np.random.default_rng(2)
    batch = rollout(policy, envs, obs, rng)
    for _ in range(3):
        learner.update(batch)
    state = save_and_load(learner.state_dict())
    fresh, _ = make_learner(name, {}, envs)
    torch.manual_seed(123)  # a different init must not matter after loading
    fresh.load_state_dict(state)
    assert (fresh.updates, fresh.weight_version, fresh.target_synced_at) == \
        (learner.updates, learner.weight_version, learner.target_synced_at)
    probe = torch.from_numpy(batch.obs[0])
    with torch.no_grad():
        for a, b in zip(learner.model(probe), fresh.model(probe), strict=True):
            assert (a is None and b is None) or torch.equal(a, b)
    next_batch = rollout(policy, envs, obs, rng)
    assert learner.update(next_batch) == fresh.update(next_batch)  # optimizer state came along too
    rebuilt = Learner.from_state_dict(state)
    assert rebuilt.config == learner.config
    evaluator = ActorPolicy.from_learner_state(state)
    assert evaluator.version == state["counters"]["weight_version"]
    greedy_a, _ = evaluator.act(batch.obs[0], greedy=True)
    reference = ActorPolicy(learner.obs_shape, learner.n_uvs, learner.action_dims, learner.config)
    reference.load_weights(0, {k: v.numpy() for k, v in state["model"].items()})
    np.testing.assert_array_equal(greedy_a, reference.act(batch.obs[0], greedy=True)[0])


def test_checkpoint_of_another_algorithm_is_refused(tiny_envs):
    envs, _ = tiny_envs
    learner, _ = make_learner("impala", {}, envs)
    other, _ = make_learner("ca2c", {}, envs)
    with pytest.raises(ValueError, match="config_name"):
        other.load_state_dict(learner.state_dict())


def test_checkpoints_of_the_first_observation_encoding_are_refused(tiny_envs):
    envs, _ = tiny_envs
    plain, _ = make_learner("impact", {}, envs)
    for old_format in (1, 2):
        old = {**plain.state_dict(), "format": old_format}
        with pytest.raises(ValueError, match="first observation encoding"):
            make_learner("impact", {}, envs)[0].load_state_dict(old)
        with pytest.raises(ValueError, match="first observation encoding"):
            ActorPolicy.from_learner_state(old)
    assert ActorPolicy.from_learner_state(plain.state_dict()).version == plain.weight_version
    with pytest.raises(ValueError, match="format 7"):
        ActorPolicy.from_learner_state({**plain.state_dict(), "format": 7})


def test_policy_acts_reproducibly_and_validates_weights(tiny_envs):
    envs, obs = tiny_envs
    _, policy = make_learner("drl-disastervc", {}, envs)
    batch_obs = np.stack(obs * 8)
    actions, logp = policy.act(batch_obs, np.random.default_rng(5))
    again, logp_again = policy.act(batch_obs, np.random.default_rng(5))
    assert actions.dtype == np.int64 and actions.shape == (16, 6) and logp.dtype == np.float32
    np.testing.assert_array_equal(actions, again)
    np.testing.assert_array_equal(logp, logp_again)
    assert (actions.reshape(16, 2, 3) < np.array([5, 8, 5])).all() and (logp < 0).all()
    weights = {name: t.numpy().copy() for name, t in policy.model.state_dict().items()}
    missing = dict(weights)
    missing.pop("value.weight")
    with pytest.raises(ValueError, match="missing \\['value.weight'\\]"):
        policy.load_weights(9, missing)
    wrong = dict(weights, **{"value.bias": np.zeros(3, dtype=np.float32)})
    with pytest.raises(ValueError, match="value.bias"):
        policy.load_weights(9, wrong)
    assert policy.version == 1
    with pytest.raises(ValueError, match="expected observations"):
        policy.act(np.zeros((1, 2, 10, 50, 50), dtype=np.float32))


def test_batch_validation_names_the_field(tiny_envs):
    envs, obs = tiny_envs
    _, policy = make_learner("impala", {}, envs)
    batch = rollout(policy, envs, obs, np.random.default_rng(3))
    obs_shape = envs[0].observation_space.shape
    batch.validate(obs_shape, 6)
    assert batch.n_transitions == UNROLL * SEQUENCES
    bad_dtype = dataclasses.replace(batch, rewards=batch.rewards.astype(np.float64))
    with pytest.raises(ValueError, match="rewards must have dtype float32"):
        bad_dtype.validate(obs_shape, 6)
    bad_shape = dataclasses.replace(batch, dones=batch.dones[:-1])
    with pytest.raises(ValueError, match="dones has shape"):
        bad_shape.validate(obs_shape, 6)
    bad_value = dataclasses.replace(batch, behaviour_logp=np.full_like(batch.behaviour_logp, np.nan))
    with pytest.raises(ValueError, match="behaviour_logp holds non-finite"):
        bad_value.validate(obs_shape, 6)
    bad_value.validate(obs_shape, 6, check_finite=False)  # where the wire's decode already looked
    with pytest.raises(ValueError, match="obs has shape"):
        batch.validate((2, 10, 50, 50), 6)
    joined = TrajectoryBatch.concat([batch, batch])
    assert joined.n_sequences == 2 * SEQUENCES and joined.weight_version.shape == (2 * SEQUENCES,)
    joined.validate(obs_shape, 6)
    round_trip = TrajectoryBatch.from_arrays(batch.arrays())
    assert all(np.array_equal(a, b) for a, b in zip(round_trip.arrays().values(), batch.arrays().values(),
                                                    strict=True))
    with pytest.raises(ValueError, match="missing \\['dones'\\]"):
        TrajectoryBatch.from_arrays({k: v for k, v in batch.arrays().items() if k != "dones"})


def test_presets_and_overrides():
    assert ALGO_NAMES == ("drl-disastervc", "impala", "impact", "ca2c")
    full = make_algo_config("drl-disastervc")
    assert (full.lr, full.gamma, full.batch_size, full.unroll_length, full.rho_bar, full.lam, full.epsilon,
            full.b_M, full.b_K, full.heads) == (7e-4, 0.99, 150, 15, 2.0, 0.995, 0.3, 8, 3, 4)
    assert full.use_rer and full.use_target and full.use_mhra and full.use_pc and full.sequences_per_batch == 10
    impala = make_algo_config("impala")
    assert impala.surrogate == "vtrace" and not (impala.use_rer or impala.use_target or impala.use_mhra
                                                 or impala.use_pc)
    impact = make_algo_config("impact")
    assert impact.use_rer and impact.use_target and not impact.use_mhra and not impact.use_pc
    assert make_algo_config("ca2c").surrogate == "nstep"
    assert make_algo_config("drl-disastervc", heads=8, b_K=2).heads == 8
    assert AlgoConfig.from_dict(full.to_dict()) == full


@pytest.mark.parametrize(("name", "overrides", "message"), [
    ("ppo", {}, "valid names"),
    ("impala", {"learning_rate": 1.0}, "unknown AlgoConfig overrides"),
    ("drl-disastervc", {"surrogate": "ppo"}, "surrogate must be one of"),
    ("drl-disastervc", {"gamma": 1.5}, "gamma must be in"),
    ("drl-disastervc", {"batch_size": 100}, "multiple of unroll_length"),
    ("impala", {"b_K": 3}, "use_rer=True"),
    ("drl-disastervc", {"heads": 0}, "heads must be an integer"),
    ("drl-disastervc", {"attention_grid": (5, 5)}, "attention_grid"),
])
def test_invalid_configs_are_explained(name, overrides, message):
    with pytest.raises(ValueError, match=message):
        make_algo_config(name, **overrides)


def test_the_target_pass_in_its_own_thread_gives_the_serial_updates(tiny_envs):
    envs, obs = tiny_envs
    learner, policy = make_learner("drl-disastervc", {}, envs)
    twin = copy.deepcopy(learner)
    learner.overlap_target_pass, twin.overlap_target_pass = True, False
    passes = []
    target_outputs = learner._target_outputs

    def recorded(*args):  # noqa: ANN002, ANN202
        passes.append(threading.current_thread().name)
        return target_outputs(*args)

    learner._target_outputs = recorded
    batch = rollout(policy, envs, obs, np.random.default_rng(5))
    for _ in range(3):  # the target network moves every t_tar = 2 updates
        assert learner.update(batch).as_dict() == twin.update(batch).as_dict()
    assert len(passes) == 3 and all(name.startswith("target-pass") for name in passes)  # really beside it
    for (name, ours), theirs in zip(learner.model.state_dict().items(), twin.model.state_dict().values(),
                                    strict=True):
        assert torch.equal(ours, theirs), name


def test_the_target_pass_overlaps_only_on_a_cpu_with_a_core_beside_the_torch_threads(monkeypatch):
    cpu = torch.device("cpu")
    monkeypatch.setattr(os, "cpu_count", lambda: torch.get_num_threads() + 1)
    assert overlaps_target_pass(cpu, target_network=True)
    assert not overlaps_target_pass(cpu, target_network=False)  # nothing to overlap
    assert not overlaps_target_pass(torch.device("cuda"), target_network=True)  # one stream runs both anyway
    monkeypatch.setattr(os, "cpu_count", lambda: torch.get_num_threads())
    assert not overlaps_target_pass(cpu, target_network=True)  # every core is in the torch pool already
    assert not Learner(make_algo_config("impala", **SMALL), (2, 3, 4, 4), 1, (2, 2, 2)).overlap_target_pass


def test_rollout_envs_that_hand_out_their_buffer_give_the_same_batches():
    config = make_algo_config("impact", **SMALL)
    batches = []
    for copy_obs in (True, False):
        envs = BatchedDisasterSim("tiny", n_envs=2, T=4, copy=copy_obs)
        torch.manual_seed(0)
        worker = RolloutWorker(envs, ActorPolicy(envs.obs_shape, envs.n_uvs, envs.action_dims, config), 3, seed=0)
        batches.append([worker.collect()[0] for _ in range(3)])  # across an episode's end (T = 4)
    for copied, handed in zip(*batches, strict=True):
        for name, array in copied.arrays().items():
            np.testing.assert_array_equal(array, handed.arrays()[name], err_msg=name)

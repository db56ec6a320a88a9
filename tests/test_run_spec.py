"""The run spec resolved once: EnvSpec derived without an env equals what an env has, and the
ResolvedRun hands the same typed settings to every component."""

from __future__ import annotations

import pytest

from disastervc.common.algos.config import make_algo_config
from disastervc.common.config.loader import ConfigError
from disastervc.common.sim.batched import BatchedDisasterSim
from disastervc.common.sim.params import SimParams
from disastervc.common.sim.scene import bundled_scene_names, load_scene
from disastervc.common.sim.spec import EnvSpec
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.run_spec import ResolvedRun


@pytest.mark.parametrize("name", bundled_scene_names())
def test_env_spec_matches_a_built_env(name: str) -> None:
    scene = load_scene(name)
    params = scene.sim_params(n_polar=3, n_azimuth=4, n_distance=2)
    envs = BatchedDisasterSim(scene, n_envs=2, n_polar=3, n_azimuth=4, n_distance=2)
    spec = EnvSpec.of(scene, params)
    assert spec == envs.env_spec
    assert spec.obs_shape == envs.reset(seed=0).shape[1:] == envs.obs_shape
    assert (spec.n_uvs, spec.action_dims) == (envs.n_uvs, envs.action_dims) == (scene.n_uvs, (3, 4, 2))
    assert spec.n_action_components == envs.action_space.shape[0] == 3 * scene.n_uvs


def test_resolved_run_types_the_overrides_once() -> None:
    train = TrainConfig(scene="tiny", algo="impact", envs_per_actor=0,
                        algo_overrides={"heads": 2, "conv_channels": [8, 16]}, sim_params={"snr0_db": 13, "T": 40.0})
    run = ResolvedRun.resolve(train)
    assert run.algo == make_algo_config("impact", heads=2, conv_channels=(8, 16))
    assert isinstance(run.params, SimParams) and run.params.snr0_db == 13.0 and run.params.T == 40
    assert isinstance(run.params.T, int)  # 40.0 from a JSON file is the integer 40
    assert run.envs_per_actor == run.algo.sequences_per_batch
    envs = run.make_envs(3)
    assert envs.n_envs == 3 and envs.params == run.params and envs.env_spec == run.env
    assert run.config_record()["sim"]["service_radius_m"] == pytest.approx(run.params.resolved_service_radius_m)


def test_a_wrongly_typed_setting_is_named() -> None:
    with pytest.raises(ConfigError, match=r"params\.snr0_db: expected float, got str"):
        ResolvedRun.resolve(TrainConfig(scene="tiny", sim_params={"snr0_db": "loud"}))
    with pytest.raises(ConfigError, match=r"algo\.heads: expected int, got str"):
        ResolvedRun.resolve(TrainConfig(scene="tiny", algo_overrides={"heads": "four"}))

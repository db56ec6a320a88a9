"""The evaluation loop, its JSON, the policy registry and the Markdown report."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from disastervc.common.evaluation import (
    METRIC_NAMES,
    POLICY_FACTORIES,
    EvalResult,
    Policy,
    PolicyError,
    evaluate,
    make_policy_factory,
    markdown_table,
    metrics_table,
    register_policy,
    write_json,
)
from disastervc.common.planners import RandomPolicy, SPGAConfig, SPGAPolicy
from disastervc.common.sim import DisasterSimEnv

SMALL_GA = SPGAConfig(population_size=20, generations=30)


class CirclingPolicy:
    """A fake: UV u flies azimuth (slot + u) mod n_azimuth horizontally, 25 m to 100 m by seed, so
    episodes differ through the seed given to reset only."""

    def __init__(self) -> None:
        self.resets: list[int] = []
        self._slot = 0

    def reset(self, scene, params, seed):
        self.resets.append(seed)
        self._slot = seed % 3
        self._distance = 1 + seed % 4
        self._params, self._n_uvs = params, scene.n_uvs

    def act(self, obs, env):
        self._slot += 1
        azimuths = [(self._slot + u) % self._params.n_azimuth for u in range(self._n_uvs)]
        return np.array([[2, azimuth, self._distance] for azimuth in azimuths]).reshape(-1)


@pytest.fixture
def restore_registry():
    saved = dict(POLICY_FACTORIES)
    yield
    POLICY_FACTORIES.clear()
    POLICY_FACTORIES.update(saved)


def _by_hand(policy, scene: str, seed: int, **params) -> dict:
    env = DisasterSimEnv(scene, **params)
    obs, info = env.reset(seed=seed)
    policy.reset(env.scene, env.params, seed)
    done, slots = False, 0
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.act(obs, env))
        done, slots = terminated or truncated, slots + 1
    return {**info, "slots": slots, "trajectory": np.asarray(env.trajectory_m),
            "poi_collected": env.core.poi_collected_mbit[0].copy()}


def test_policies_satisfy_the_protocol():
    assert isinstance(RandomPolicy(), Policy) and isinstance(SPGAPolicy(), Policy)
    assert isinstance(CirclingPolicy(), Policy)


def test_evaluate_agrees_with_the_env_and_summarises_correctly():
    fake = CirclingPolicy()
    result = evaluate(lambda: fake, "tiny", episodes=4, seed=10, params={"T": 30}, progress=False,
                      algo="circling")
    assert fake.resets == [10, 11, 12, 13]
    assert [e.seed for e in result.episodes] == [10, 11, 12, 13]
    assert {e.slots for e in result.episodes} == {30}
    for episode in (result.episodes[0], result.episodes[2]):
        manual = _by_hand(CirclingPolicy(), "tiny", episode.seed, T=30)
        for name in METRIC_NAMES:
            assert getattr(episode, name) == manual[name]
        assert episode.collected_mbit == manual["collected_mbit"]
    values = {name: [getattr(e, name) for e in result.episodes] for name in METRIC_NAMES}
    assert len(set(values["energy_kj"])) > 1  # the fake's episodes differ, so std is exercised
    for name in METRIC_NAMES:
        summary = result.summary(name)
        assert summary.mean == pytest.approx(sum(values[name]) / 4, rel=1e-12)
        mean = sum(values[name]) / 4
        variance = sum((v - mean) ** 2 for v in values[name]) / 4
        assert summary.std == pytest.approx(variance ** 0.5, abs=1e-12)


def test_json_is_complete_and_strict(tmp_path: Path):
    result = evaluate(lambda: SPGAPolicy(SMALL_GA), "tiny", episodes=2, seed=3, progress=False, algo="sp-ga")
    path = write_json(result, tmp_path / "sub" / "out.json")
    data = json.loads(path.read_text())
    assert data == result.to_json_dict()
    for name in ("zeta", "sigma", "kappa", "xi", "energy_kj"):
        assert set(data[name]) == {"mean", "std"}
        assert data[name]["mean"] == pytest.approx(np.mean([e[name] for e in data["per_episode"]]))
        assert data[name]["std"] == pytest.approx(np.std([e[name] for e in data["per_episode"]]))
    header = (data["episodes"], data["algo"], data["scene"], data["seed"], data["T"])
    assert header == (2, "sp-ga", "tiny", 3, 60)
    assert [e["seed"] for e in data["per_episode"]] == [3, 4]
    assert data["params"]["e0_kj"] == 300.0
    manual = _by_hand(SPGAPolicy(SMALL_GA), "tiny", 4)
    assert data["per_episode"][1]["xi"] == manual["xi"]
    assert data["per_episode"][1]["refused_moves"] == 0


def test_first_trajectory_is_kept_only_when_asked():
    result = evaluate(RandomPolicy, "tiny", episodes=2, seed=0, progress=False, keep_first_trajectory=True)
    first, second = result.episodes
    manual = _by_hand(RandomPolicy(), "tiny", 0)
    assert first.trajectory_m is not None and first.trajectory_m.shape == (61, 2, 3)
    np.testing.assert_array_equal(first.trajectory_m, manual["trajectory"])
    np.testing.assert_array_equal(first.poi_collected_mbit, manual["poi_collected"])
    assert second.trajectory_m is None


def test_evaluate_draws_a_progress_bar_on_stderr(capsys):
    evaluate(RandomPolicy, "tiny", episodes=2, seed=0, params={"T": 5}, progress=True, algo="random")
    captured = capsys.readouterr()
    assert "eval random on tiny" in captured.err and captured.out == ""


def test_evaluate_rejects_bad_episode_counts():
    for bad in (0, -1, 2.5, True):
        with pytest.raises(ValueError, match="episodes"):
            evaluate(RandomPolicy, "tiny", episodes=bad, progress=False)


def test_registry_builds_planners_and_checks_checkpoints(tmp_path: Path, restore_registry):
    assert {"random", "sp-ga"} <= set(POLICY_FACTORIES)
    policy = make_policy_factory("sp-ga", options={"generations": 3, "population_size": 4})()
    assert isinstance(policy, SPGAPolicy) and policy.config.generations == 3
    with pytest.raises(PolicyError, match="unknown algorithm 'nope'.*random"):
        make_policy_factory("nope")
    with pytest.raises(PolicyError, match="takes no checkpoint"):
        make_policy_factory("random", checkpoint=tmp_path / "x.pt")
    with pytest.raises(PolicyError, match="unknown option"):
        make_policy_factory("sp-ga", options={"generationz": 3})
    with pytest.raises(PolicyError, match="population_size"):
        make_policy_factory("sp-ga", options={"population_size": 1})

    seen = []

    def build(checkpoint, device, options):
        seen.append((checkpoint, device, dict(options)))
        return CirclingPolicy()

    register_policy("fake-learned", build, needs_checkpoint=True, description="test")
    with pytest.raises(ValueError, match="already registered"):
        register_policy("fake-learned", build)
    with pytest.raises(PolicyError, match="give its checkpoint"):
        make_policy_factory("fake-learned")
    with pytest.raises(PolicyError, match="no such file"):
        make_policy_factory("fake-learned", checkpoint=tmp_path / "missing.pt")
    checkpoint = tmp_path / "model.pt"
    checkpoint.write_bytes(b"weights")
    factory = make_policy_factory("fake-learned", checkpoint=checkpoint, device="cpu",
                                  options={"greedy": True})
    assert isinstance(factory(), CirclingPolicy) and isinstance(factory(), CirclingPolicy)
    assert seen == [(checkpoint, "cpu", {"greedy": True})] * 2
    with pytest.raises(ValueError, match="policy name"):
        register_policy("bad name!", build)


def test_markdown_table_pads_and_aligns():
    table = markdown_table(["metric", "mean"], [["xi", "1.5000"], ["energy", "12.0"]],
                           align_right=[False, True])
    lines = table.splitlines()
    assert lines[0] == "| metric |   mean |"
    assert lines[1] == "|--------|-------:|"
    assert lines[2] == "| xi     | 1.5000 |"
    assert len({len(line) for line in lines}) == 1
    with pytest.raises(ValueError, match="cells"):
        markdown_table(["a", "b"], [["1"]])


def test_metrics_table_shows_every_metric_with_mean_and_std():
    result = evaluate(RandomPolicy, "tiny", episodes=2, seed=0, params={"T": 10}, progress=False,
                      algo="random")
    assert isinstance(result, EvalResult)
    text = metrics_table(result)
    assert "random on tiny: 2 episode(s) of T = 10 slots, seeds 0..1" in text
    for name in ("zeta", "sigma", "kappa", "xi", "energy"):
        assert name in text
    zeta = result.summary("zeta")
    assert f"{zeta.mean:.4f} | {zeta.std:.4f}" in text
    with pytest.raises(KeyError, match="unknown metric"):
        result.summary("speed")


def test_format_number_keeps_tiny_values_visible():
    from disastervc.common.evaluation.report import format_number

    assert format_number(1.23456) == "1.2346"
    assert format_number(0.0) == "0.0000"
    assert format_number(0.00002345) == "2.35e-05"
    assert format_number(0.00088, digits=3) == "8.8e-04" and format_number(0.0123, digits=3) == "0.012"
    assert format_number(2360.84, digits=1) == "2360.8"
    assert format_number(float("nan")) == "nan"

"""Random-action episodes against final metrics recorded from the NumPy simulator.

The compiled step (kernels.step_envs) replaced a vectorised NumPy step; these literals are what that
NumPy step gave, so they pin the physics across the change and any later one. They were made at commit
0055ca0 (before the compiled kernels) by playing, for each (seed, hover share) below, one whole
episode of a raw DisasterSimEnv(scene) reset with ``seed``, whose actions come from
``np.random.default_rng(seed)``: per step ``rng.integers(0, nvec)``, then all zeros (every UV hovers)
when ``rng.random() < hover_share``, exactly as :func:`play` does; the values are ``repr`` of the
final info's zeta, sigma, kappa, xi, energy_kj and dropped_mbit, then the sum of the rewards.
The hovering episodes keep both UVs together, so they serve common PoIs (the in-order rule of eq 3).
"""

from __future__ import annotations

import numpy as np
import pytest

from disastervc.common.sim import BatchedDisasterSim, DisasterSimEnv

KEYS = ("zeta", "sigma", "kappa", "xi", "energy_kj", "dropped_mbit")
REFERENCE = {  # scene: [(seed, hover share, (zeta, sigma, kappa, xi, energy_kj, dropped_mbit, return))]
    "city-earthquake": [
        (0, 0.0, (0.264, 0.2826086956521739, 0.264, 0.053808256289951, 2323.03125, 260.0, 10.186896116015038)),
        (1, 0.5, (0.148, 0.4307692307692308, 0.148, 0.02151073864135907, 1449.09375, 280.0, 3.5183061489984078)),
        (2, 0.0, (0.22, 0.40860215053763443, 0.22, 0.029856349963079124, 2396.78125, 380.0, 6.888447958415013)),
        (3, 0.5, (0.132, 0.5352112676056338, 0.132, 0.014061079734767667, 1439.875, 380.0, 2.0312317946413994)),
    ],
    "small-city": [
        (0, 0.0, (0.0, 0.0, 0.0, 0.0, 377.125, 0.0, 0.0)),
        (1, 0.5, (0.0, 0.0, 0.0, 0.0, 227.78125, 0.0, 0.0)),
        (2, 0.0, (0.0, 0.0, 0.0, 0.0, 384.5, 0.0, 0.0)),
        (3, 0.5, (0.05, 0.8333333333333334, 0.05, 0.00031932303516544916, 260.96875, 50.0, 0.05970149253731343)),
        (4, 0.0, (0.05, 0.0, 0.05, 0.0013797861331493618, 362.375, 0.0, 0.031746031746031744)),
        (5, 0.5, (0.05, 0.0, 0.05, 0.0025694555965954714, 194.59375, 0.0, 0.04145077720207254)),
    ],
}
RELATIVE = 1e-9


def episode_actions(scene: str, seed: int, hover_share: float, nvec: np.ndarray, slots: int) -> np.ndarray:
    """(slots, U*3): the actions :func:`play` draws, drawn ahead (every reference episode runs T slots)."""
    rng = np.random.default_rng(seed)
    actions = np.empty((slots, len(nvec)), dtype=np.int64)
    for slot in range(slots):
        actions[slot] = rng.integers(0, nvec)
        if rng.random() < hover_share:
            actions[slot] = 0
    return actions


def play(scene: str, seed: int, hover_share: float) -> tuple[float, ...]:
    env = DisasterSimEnv(scene)
    env.reset(seed=seed)
    actions = episode_actions(scene, seed, hover_share, env.action_space.nvec, env.params.T)
    episode_return = 0.0
    for slot, action in enumerate(actions):
        _, reward, terminated, truncated, info = env.step(action)
        episode_return += reward
        assert terminated is False and truncated is (slot == len(actions) - 1)
    return (*(info[key] for key in KEYS), episode_return)


def assert_close(got: tuple[float, ...], expected: tuple[float, ...]) -> None:
    for name, value, reference in zip((*KEYS, "return"), got, expected, strict=True):
        assert value == pytest.approx(reference, rel=RELATIVE, abs=0.0), name


@pytest.mark.parametrize("scene", sorted(REFERENCE))
def test_single_env_episodes_give_the_recorded_metrics(scene: str) -> None:
    for seed, hover_share, expected in REFERENCE[scene]:
        assert_close(play(scene, seed, hover_share), expected)


@pytest.mark.parametrize("scene", sorted(REFERENCE))
def test_the_same_episodes_side_by_side_in_one_batch_give_the_recorded_metrics(scene: str) -> None:
    cases = REFERENCE[scene]
    sim = BatchedDisasterSim(scene, n_envs=len(cases))
    sim.reset(seed=0)
    nvec = sim.action_space.nvec
    actions = np.stack([episode_actions(scene, seed, hover, nvec, sim.params.T) for seed, hover, _ in cases], axis=1)
    returns = np.zeros(len(cases))
    for slot_actions in actions:
        _, rewards, _, _, info = sim.step(slot_actions)
        returns += rewards
    assert [finished.env_index for finished in info.finished] == list(range(len(cases)))
    for finished, episode_return, (_, _, expected) in zip(info.finished, returns, cases, strict=True):
        assert_close((*(getattr(finished, key) for key in KEYS), episode_return), expected)

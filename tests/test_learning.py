"""End-to-end learning: a few minutes of SerialTrainer must collect far more than uniform random actions
and than the same network untrained.

This is the test that the learner learns, not only that it runs. It trains DRL-DisasterVC's learner
(RER with b_M = 8 and b_K = 3, target network, GAE-V-trace with the clipped target surrogate) on the
egocentric network without MHRA and pixel control (their cost per step would triple the test's time;
tests/test_learner.py runs them) on the bundled small-city scene: 20 PoIs over a 1 km city, T = 60,
where SP (GA) collects everything (zeta 1.0, xi 0.61) and uniform random actions 3% (zeta 0.028, xi
8.2e-04). The tiny scene is no test of learning under the in-range serviced set: its 12 PoIs lie within
a few moves of the start, and the untrained egocentric policy already collects 65% there (uniform
random: 49%), while 30k steps of training moved it by less than the episode-to-episode spread.

Measured on the 2-core machine with these settings (seed 0, sampled evaluation over the training
episodes): zeta rose from 0.05 to about 0.22-0.25 by 60k env steps and xi from 0.002 to 0.02-0.03.
"""

import numpy as np
import pytest

from disastervc.common.evaluation.evaluate import evaluate
from disastervc.common.planners.random_policy import RandomPolicy
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.learned_policies import evaluate_actor_policy
from disastervc.common.training.serial import SerialTrainer

SCENE = "small-city"
EVAL_EPISODES = 16
STEPS = 60_000
OVERRIDES = {"use_mhra": False, "use_pc": False}

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def random_baseline() -> dict[str, float]:
    result = evaluate(RandomPolicy, SCENE, episodes=32, seed=0, progress=False)
    return {name: result.summary(name).mean for name in ("zeta", "xi")}


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_training_collects_far_more_than_random_and_than_its_start(random_baseline, tmp_path):
    config = TrainConfig(algo="drl-disastervc", scene=SCENE, total_env_steps=STEPS, run_dir=str(tmp_path),
                         seed=0, eval_episodes=0, algo_overrides=OVERRIDES)
    trainer = SerialTrainer(config, show_progress=False)
    untrained = evaluate_actor_policy(trainer.workers[0].policy, trainer.scene, EVAL_EPISODES, {}, seed=1).means()
    summary = trainer.run()
    assert summary.env_steps >= STEPS and summary.updates > 0
    ours = evaluate_actor_policy(trainer.workers[0].policy, trainer.scene, EVAL_EPISODES, {}, seed=1).means()
    report = (f"zeta {ours['zeta']:.3f} xi {ours['xi']:.5f} after {STEPS} steps; untrained zeta "
              f"{untrained['zeta']:.3f} xi {untrained['xi']:.5f}; random zeta {random_baseline['zeta']:.3f} "
              f"xi {random_baseline['xi']:.5f}")
    print(report)
    assert ours["zeta"] > max(random_baseline["zeta"], untrained["zeta"]) + 0.08, report
    assert ours["xi"] > 4.0 * max(random_baseline["xi"], untrained["xi"]), report
    assert np.isfinite(summary.training_episodes["episode_return"])

"""End-to-end learning on the tiny scene: a few minutes of SerialTrainer must beat uniform random actions.

This is the test that the learners learn, not only that they run: after training with a fixed seed,
the policy's own (sampled, fixed-seed) evaluation must collect clearly more data (zeta, eq 4) and be
clearly more energy-efficient (xi, eq 7) than the random baseline of section 6.3 on the same scene.

The refused-move penalty is 0 here (``penalty=0``, the env's default, pinned so that the test keeps
its meaning). With rho = 1 a random policy earns about -0.8 a slot from refused moves, while collecting earns 0.001 to
0.1 a slot (eq 9's d/e is multiplied by 1 - drop share, near 0.1 while most PoIs hold data, and by
kappa_t); every algorithm then learns within minutes that hovering over the start (return 0.09,
zeta 1/12) beats moving, and the state-dependent avoidance that would beat hovering (SP-GA's return
is 2.9) takes far longer than a test can train. The penalty only changes the reward, not the metrics
asserted here, which come from the same physics for every policy.
"""

import numpy as np
import pytest

from disastervc.common.evaluation.evaluate import evaluate
from disastervc.common.planners.random_policy import RandomPolicy
from disastervc.common.training.config import TrainConfig
from disastervc.common.training.evaluation import evaluate_policy
from disastervc.common.training.serial import SerialTrainer

SIM_PARAMS = {"penalty": 0.0}
EVAL_EPISODES = 16
# per algorithm: env steps and AlgoConfig overrides, sized to train in about 1 (CA2C) and 5
# (DRL-DisasterVC) minutes on one core of this 2-core machine. lr 2e-3 (the paper's 7e-4 learns the
# same, about twice as slowly). DRL-DisasterVC is the whole model and learner (MHRA with H = 4, pixel
# control, RER with b_K = 3, target network, GAE-V-trace with the clipped target surrogate) on
# narrower layers, with entropy weight 0.003: at 0.01 the full model ended at zeta 0.59 and 0.64
# (seeds 0/1, sampled), its entropy at 9.2-9.5 nats of the uniform 10.6 over the last updates against
# 8.6-9.1 at 0.003. Measured at 120k steps, seeds 0/1/2, zeta and xi:
# 0.73/0.67/0.64 and 0.0049/0.0036/0.0033; the plain 3D CNN (use_mhra=False) gets 0.74/0.83 and
# 0.0053/0.0091 at seeds 0/1, at a third of the cost per step.
RUNS = {
    "ca2c": (100_000, {"lr": 2e-3}),
    "drl-disastervc": (120_000, {"lr": 2e-3, "conv_channels": (16, 32), "fc_width": 128, "pc_channels": 16,
                                 "entropy_weight": 0.003}),
}


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def random_baseline() -> dict[str, float]:
    result = evaluate(RandomPolicy, "tiny", episodes=32, seed=0, params=SIM_PARAMS, progress=False)
    return {name: result.summary(name).mean for name in ("zeta", "xi")}


@pytest.mark.slow
@pytest.mark.timeout(900)
@pytest.mark.parametrize("algo", list(RUNS))
def test_training_beats_random_on_tiny(algo, random_baseline, tmp_path):
    steps, overrides = RUNS[algo]
    config = TrainConfig(algo=algo, scene="tiny", total_env_steps=steps, run_dir=str(tmp_path), seed=0,
                         eval_episodes=0, algo_overrides=overrides, sim_params=SIM_PARAMS)
    trainer = SerialTrainer(config, show_progress=False)
    summary = trainer.run()
    assert summary.env_steps >= steps and summary.updates > 0
    ours = evaluate_policy(trainer.workers[0].policy, trainer.scene, EVAL_EPISODES, SIM_PARAMS, seed=1)
    report = (f"{algo}: zeta {ours['zeta']:.3f} xi {ours['xi']:.5f} vs random zeta "
              f"{random_baseline['zeta']:.3f} xi {random_baseline['xi']:.5f} after {steps} steps")
    print(report)
    assert ours["zeta"] > random_baseline["zeta"] + 0.1, report
    assert ours["xi"] > 2.0 * random_baseline["xi"], report
    assert np.isfinite(summary.training_episodes["episode_return"])

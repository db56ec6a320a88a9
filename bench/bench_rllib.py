"""RLlib APPO (its IMPACT) on DisasterSim with our network: env steps/s trained, and wall time to a fixed xi.

Runs only in the separate benchmark environment (``make bench-rllib-env`` makes ``bench/.venv-rllib``
with ray[rllib] beside the project), never in the project's own: RLlib is a point of comparison, not a
dependency. ``bench/run_all.py`` starts it there and puts its figures beside ours.

The comparison is made fair by construction:

* the same env (``DisasterSimEnv`` of the same scene, a Gymnasium env with a ``MultiDiscrete`` action
  space of U x (polar, azimuth, distance));
* the same network: RLlib's module wraps our ``DisasterVCNet`` built from our ``impact`` preset (3D CNN
  and two fully connected layers; no MHRA and no pixel control, which APPO has no loss for), with the
  same factorised categorical (RLlib's ``TorchMultiCategorical`` over the same logits);
* the same batch settings as our ``impact`` preset: 150-transition learner batches of 15-step
  fragments, 2 env runners of 10 envs (our 2 actors of 10 envs), a circular buffer of 8 batches each
  used 3 times (b_M, b_K), target network every 10 updates, epsilon 0.3, lr 7e-4, gamma 0.99, grad
  clip 40, value weight 0.5, entropy 0.01;
* the same machine and the same run as ours (``run_all.py`` runs both, one after the other).

Run: ``bench/.venv-rllib/bin/python bench/bench_rllib.py [--seconds 120] [--scene city-earthquake]``;
writes bench/results_rllib.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

try:
    import ray
    from ray.rllib.algorithms.appo import APPOConfig
    from ray.rllib.callbacks.callbacks import RLlibCallback
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.learner.utils import make_target_network
    from ray.rllib.core.rl_module.apis import TARGET_NETWORK_ACTION_DIST_INPUTS, TargetNetworkAPI, ValueFunctionAPI
    from ray.rllib.core.rl_module.rl_module import RLModuleSpec
    from ray.rllib.core.rl_module.torch import TorchRLModule
    from ray.rllib.models.torch.torch_distributions import TorchMultiCategorical
    from ray.tune.registry import register_env
except ImportError as exc:  # the project's venv has no ray, on purpose
    raise SystemExit(f"bench_rllib.py needs the benchmark environment with ray[rllib] ({exc}); "
                     "make it with `make bench-rllib-env` and run bench/.venv-rllib/bin/python") from exc

from disastervc.common.algos.config import make_algo_config
from disastervc.common.models.network import build_model
from disastervc.common.sim.env import DisasterSimEnv

RESULTS_PATH = Path(__file__).with_name("results_rllib.json")
ENV_NAME = "disastervc-bench"
XI_WINDOW = 10
"""Finished episodes averaged for the time-to-xi criterion (the same on our side, bench_cluster.py)."""


class DisasterVCAPPOModule(TorchRLModule, ValueFunctionAPI, TargetNetworkAPI):
    """Our ``DisasterVCNet`` (``model_config["algo_overrides"]`` on the ``impact`` preset) as an RLlib
    module: logits for a ``TorchMultiCategorical`` of the env's nvec, V(s), and a target copy."""

    def setup(self) -> None:
        nvec = [int(n) for n in self.action_space.nvec]
        # the paper's 3D CNN: its factorised logits are what TorchMultiCategorical takes
        overrides = {"architecture": "paper", **self.model_config.get("algo_overrides", {})}
        config = make_algo_config("impact", **overrides)
        self.net = build_model(tuple(self.observation_space.shape), len(nvec) // 3, tuple(nvec[:3]), config)
        self.action_dist_cls = TorchMultiCategorical.get_partial_dist_cls(input_lens=nvec)

    def _forward(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        out = self.net(batch[Columns.OBS], compute_pc=False)
        # per UV (polar, azimuth, distance) logits side by side: the order of the env's nvec
        return {Columns.ACTION_DIST_INPUTS: out.logits.flatten(1), Columns.EMBEDDINGS: out.value}

    def compute_values(self, batch: dict[str, Any], embeddings: Any = None) -> Any:
        if embeddings is not None:  # _forward's V(s), computed with the logits
            return embeddings
        return self.net(batch[Columns.OBS], compute_pc=False).value

    def make_target_networks(self) -> None:
        self._target_net = make_target_network(self.net)

    def get_target_network_pairs(self) -> list:
        return [(self.net, self._target_net)]

    def forward_target(self, batch: dict[str, Any], **kwargs: Any) -> dict[str, Any]:
        logits = self._target_net(batch[Columns.OBS], compute_pc=False).logits.flatten(1)
        return {TARGET_NETWORK_ACTION_DIST_INPUTS: logits}

    def get_non_inference_attributes(self) -> list[str]:
        return ["_target_net"]


class EpisodeMetrics(RLlibCallback):
    """Logs each finished episode's eq 4-7 metrics (the env's last ``info``) as RLlib custom metrics."""

    def on_episode_end(self, *, episode: Any, metrics_logger: Any = None, **kwargs: Any) -> None:
        info = episode.get_infos(-1)
        for name in ("zeta", "xi"):
            if name in info:
                metrics_logger.log_value(f"dvc_{name}", float(info[name]), reduce="mean", window=XI_WINDOW)
        metrics_logger.log_value("dvc_episodes", 1, reduce="sum")


def appo_config(scene: str, env_runners: int, envs_per_runner: int, seed: int) -> APPOConfig:
    """APPO with our impact preset's settings (see the module docstring)."""
    algo = make_algo_config("impact")
    return (
        APPOConfig()
        .environment(ENV_NAME, env_config={"scene": scene})
        .framework("torch")
        .env_runners(num_env_runners=env_runners, num_envs_per_env_runner=envs_per_runner,
                     rollout_fragment_length=algo.unroll_length, num_cpus_per_env_runner=1)
        .learners(num_learners=0)
        .training(train_batch_size_per_learner=algo.batch_size, lr=algo.lr, gamma=algo.gamma,
                  clip_param=algo.epsilon, vtrace=True, use_kl_loss=False, grad_clip=algo.max_grad_norm,
                  vf_loss_coeff=algo.value_loss_weight, entropy_coeff=algo.entropy_weight,
                  circular_buffer_num_batches=algo.b_M, circular_buffer_iterations_per_batch=algo.b_K,
                  target_network_update_freq=algo.t_tar, lambda_=algo.lam)
        .rl_module(rl_module_spec=RLModuleSpec(module_class=DisasterVCAPPOModule, model_config={}))
        .callbacks(EpisodeMetrics)
        .reporting(min_time_s_per_iteration=1)
        .debugging(seed=seed, log_level="ERROR")
    )


def counters(result: dict[str, Any]) -> tuple[float, float, float]:
    """(env steps sampled, env steps trained, env steps dropped by the learner group) so far.

    Trained counts every use of a replayed batch (b_K per batch) and RLlib's extra bootstrap step per
    fragment, as our ``dvc_learner_transitions_total`` counts every use; sampled counts new env steps."""
    learners = result.get("learners", {}).get("__all_modules__", {})
    sampled = float(result.get("env_runners", {}).get("num_env_steps_sampled_lifetime", 0) or 0)
    trained = float(learners.get("num_env_steps_trained_lifetime", 0) or 0)
    dropped = float(result.get("learner_group", {}).get("learner_group_ts_dropped_lifetime", 0) or 0)
    return sampled, trained, dropped


def train_for(scene: str, seconds: float, env_runners: int, envs_per_runner: int, seed: int,
              xi_target: float | None = None) -> dict[str, Any]:
    """Build APPO, train for ``seconds`` (or until the mean xi of the last XI_WINDOW episodes reaches
    ``xi_target``), and return the throughput figures and the xi curve. The rates are those of the
    second half of the time from the first trained batch to the end, as on our side (bench_cluster.py's
    ``steady_rates``); env steps learned from = sampled - dropped by the learner group. Time to xi
    counts from the end of the build (Ray and the env runners started), as ours counts from the
    coordinator's start (processes not yet started)."""
    started = time.perf_counter()
    algo = appo_config(scene, env_runners, envs_per_runner, seed).build_algo()
    built_s = time.perf_counter() - started
    curve: list[list[float]] = []
    history: list[tuple[float, float, float, float]] = []  # (time, sampled, trained, dropped) per iteration
    reached_s = None
    sampled = trained = dropped = 0.0
    t0 = time.perf_counter()
    try:
        while time.perf_counter() - t0 < seconds:
            result = algo.train()
            now = time.perf_counter() - t0
            sampled, trained, dropped = counters(result)
            if trained > 0:
                history.append((now, sampled, trained, dropped))
            xi = result.get("env_runners", {}).get("dvc_xi")
            if xi is not None and np.isfinite(xi):
                curve.append([round(now, 2), sampled, float(xi)])
                if xi_target is not None and xi >= xi_target:  # the mean of the last XI_WINDOW episodes
                    reached_s = now
                    break
    finally:
        algo.stop()
    wall = time.perf_counter() - t0
    rates = {"sampled_env_steps_per_s": 0.0, "trained_env_steps_per_s": 0.0, "steady_window_s": 0.0}
    if len(history) >= 2:
        middle = (history[0][0] + history[-1][0]) / 2
        start = next(entry for entry in history if entry[0] >= middle)
        end = history[-1]
        span = end[0] - start[0]
        if span > 0:
            rates = {"sampled_env_steps_per_s": ((end[1] - start[1]) - (end[3] - start[3])) / span,
                     "trained_env_steps_per_s": (end[2] - start[2]) / span, "steady_window_s": span}
    return {"build_s": round(built_s, 1), "wall_s": round(wall, 1), "env_steps_sampled": sampled,
            "env_steps_trained": trained, "env_steps_dropped": dropped, **rates,
            "xi_curve": curve, "xi_target": xi_target, "seconds_cap": seconds, "seconds_to_xi": reached_s}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="city-earthquake")
    parser.add_argument("--seconds", type=float, default=120.0, help="training time of the throughput run")
    parser.add_argument("--env-runners", type=int, default=2)
    parser.add_argument("--envs-per-runner", type=int, default=10)
    parser.add_argument("--xi-scene", default="tiny")
    parser.add_argument("--xi-target", type=float, default=None,
                        help="run a second training on --xi-scene until the smoothed xi reaches this")
    parser.add_argument("--xi-seconds", type=float, default=300.0, help="time cap of the xi run")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, default=RESULTS_PATH)
    args = parser.parse_args()

    register_env(ENV_NAME, lambda cfg: DisasterSimEnv(scene=cfg["scene"]))
    # a logical CPU for the driver (the local learner) beside one per env runner, as our cluster has
    ray.init(num_cpus=args.env_runners + 1, include_dashboard=False, log_to_driver=False,
             configure_logging=True, logging_level="ERROR")
    try:
        results: dict[str, Any] = {
            "ray": ray.__version__, "python": platform.python_version(), "cores": os.cpu_count(),
            "settings": {"env_runners": args.env_runners, "envs_per_runner": args.envs_per_runner,
                         "algo_preset": "impact", "scene": args.scene},
        }
        print(f"RLlib {ray.__version__} APPO on {args.scene} for {args.seconds:.0f} s", flush=True)
        results["throughput"] = train_for(args.scene, args.seconds, args.env_runners, args.envs_per_runner,
                                          args.seed)
        if args.xi_target is not None:
            print(f"RLlib APPO on {args.xi_scene} until xi >= {args.xi_target:.5f} "
                  f"(at most {args.xi_seconds:.0f} s)", flush=True)
            results["time_to_xi"] = {"scene": args.xi_scene, **train_for(
                args.xi_scene, args.xi_seconds, args.env_runners, args.envs_per_runner, args.seed, args.xi_target)}
    finally:
        ray.shutdown()
    args.output.write_text(json.dumps(results, indent=1) + "\n")
    figures = results["throughput"]
    print(f"APPO: {figures['sampled_env_steps_per_s']:,.0f} env steps/s learned from (steady), "
          f"{figures['trained_env_steps_per_s']:,.0f} trained (every use of a replayed batch), "
          f"{figures['env_steps_sampled']:,.0f} sampled in {figures['wall_s']:.0f} s after a "
          f"{figures['build_s']:.0f} s build")
    if "time_to_xi" in results:
        reached = results["time_to_xi"]["seconds_to_xi"]
        print("APPO time to xi: " + (f"{reached:.0f} s" if reached is not None else "not reached"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

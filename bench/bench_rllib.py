"""RLlib APPO (its IMPACT) on DisasterSim with our network: env steps/s trained, and wall time to a fixed xi.

Runs only in the separate benchmark environment (``make bench-rllib-env`` makes ``bench/.venv-rllib``
with ray[rllib] beside the project), never in the project's own: RLlib is a point of comparison, not a
dependency. ``bench/run_all.py`` starts it there and puts its figures beside ours.

The comparison is made fair by construction, set as an RLlib user tuning it for 2 cores would:

* the same simulator cost: each env runner steps one ``VectorDisasterSim`` (bench/vector_env.py: the
  batched core our actors step, as a gymnasium vector env with infos only at an episode's end), not 10
  separate envs each with a Python step and an info dict per step;
* the same network: RLlib's module wraps our ``DisasterVCNet`` built from our ``impact`` preset (3D CNN
  and two fully connected layers; no MHRA and no pixel control, which APPO has no loss for), with the
  same factorised categorical (RLlib's ``TorchMultiCategorical`` over the same logits);
* the same batch settings as our ``impact`` preset: 150-transition learner batches of 15-step
  fragments, 2 env runners of 10 envs (our 2 actors of 10 envs), a circular buffer of 8 batches each
  used 3 times (b_M, b_K), epsilon 0.3, lr, gamma 0.99, grad clip 40, entropy weight;
* the same loss weights and clips, where RLlib's units differ from ours: the target network every
  t_tar = 10 updates (RLlib counts ``target_network_update_freq`` in units of N x K x train batch of
  trained env steps, fragments' bootstrap step included, so 10 updates is 10 / (N K) x 16 / 15 units,
  not 10 units: that would be ~36,000 trained env steps), the value loss at our weight (RLlib's is
  already 0.5 * delta^2, ours mean delta^2, so its coefficient is twice ours), V-trace's rho-bar at our
  2 (RLlib's default is 1);
* threads, priorities and polling as on our side: one torch thread in every process that builds the
  module (the driver and its learner, each env runner), Ray's workers at the driver's priority (Ray
  starts them at nice 15 by default, ``RAY_worker_niceness``), and a sampler timeout that waits
  instead of spinning (RLlib's default 0.0 polls); num_learners 0 (the learner in the driver) or 1
  (``--num-learners``);
* the same machine and the same run as ours (``run_all.py`` alternates the two).

Matched the other way: our learner's running return normalisation and advantage normalisation have no
APPO option, so our side of the race runs without them (bench_cluster.RACE_ALGO_SETTINGS).

What is counted: every process's CPU seconds (read from /proc, the driver and every Ray process), and
the circular buffer's puts and gets (instrumented in the learner's process) beside RLlib's own
counters, so that "trained" is checked to count reuse.

Run: ``bench/.venv-rllib/bin/python bench/bench_rllib.py [--seconds 120] [--scene city-earthquake]
[--num-learners 0]``; writes bench/results_rllib.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

try:
    import ray
    import torch
    from ray.rllib.algorithms.appo import APPOConfig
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

import gymnasium as gym
from vector_env import VectorDisasterSim  # bench/, beside this script
from xi_race import XI_WINDOW, read_episode_lines, seconds_to_xi, xi_curve

from disastervc.common.algos.config import make_algo_config
from disastervc.common.models.network import build_model
from disastervc.common.sim.env import DisasterSimEnv

RESULTS_PATH = Path(__file__).with_name("results_rllib.json")
ENV_NAME = "disastervc-bench"


def make_env(config: dict[str, Any]) -> gym.Env | VectorDisasterSim:
    """The env runners' vector env (RLlib passes ``num_envs``); a single env where RLlib asks for one."""
    if "num_envs" in config:
        return VectorDisasterSim(config["scene"], int(config["num_envs"]), episode_log=config.get("episode_log"))
    return DisasterSimEnv(scene=config["scene"])


SAMPLER_TIMEOUT_S = 0.05
"""How long the driver waits for env runners' results per call (RLlib's default 0.0 busy-polls)."""


class DisasterVCAPPOModule(TorchRLModule, ValueFunctionAPI, TargetNetworkAPI):
    """Our ``DisasterVCNet`` (``model_config["algo_overrides"]`` on the ``impact`` preset) as an RLlib
    module: logits for a ``TorchMultiCategorical`` of the env's nvec, V(s), and a target copy."""

    def setup(self) -> None:
        torch.set_num_threads(1)  # every process that builds the module: the learner's and each env runner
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


def target_update_freq(t_tar: int, b_m: int, b_k: int, unroll_length: int) -> float:
    """RLlib's ``target_network_update_freq`` that syncs every ``t_tar`` updates, as ours does: RLlib
    syncs after freq x N x K x train batch trained env steps, and counts a 15-step fragment as 16 (its
    bootstrap step), so one update of a 150-transition batch counts 160."""
    return t_tar * (unroll_length + 1) / unroll_length / (b_m * b_k)


def appo_config(scene: str, env_runners: int, envs_per_runner: int, seed: int,
                episode_log: str | None = None, num_learners: int = 0) -> APPOConfig:
    """APPO with our impact preset's settings (see the module docstring)."""
    algo = make_algo_config("impact")
    return (
        APPOConfig()
        .environment(ENV_NAME, env_config={"scene": scene, "episode_log": episode_log})
        .framework("torch")
        .env_runners(num_env_runners=env_runners, num_envs_per_env_runner=envs_per_runner,
                     rollout_fragment_length=algo.unroll_length, num_cpus_per_env_runner=1,
                     gym_env_vectorize_mode="vector_entry_point")
        .learners(num_learners=num_learners)
        .training(train_batch_size_per_learner=algo.batch_size, lr=algo.lr, gamma=algo.gamma,
                  clip_param=algo.epsilon, vtrace=True, use_kl_loss=False, grad_clip=algo.max_grad_norm,
                  vf_loss_coeff=2 * algo.value_loss_weight, entropy_coeff=algo.entropy_weight,
                  vtrace_clip_rho_threshold=algo.rho_bar, vtrace_clip_pg_rho_threshold=algo.rho_bar,
                  circular_buffer_num_batches=algo.b_M, circular_buffer_iterations_per_batch=algo.b_K,
                  target_network_update_freq=target_update_freq(algo.t_tar, algo.b_M, algo.b_K,
                                                                algo.unroll_length),
                  lambda_=algo.lam, timeout_s_sampler_manager=SAMPLER_TIMEOUT_S)
        .rl_module(rl_module_spec=RLModuleSpec(module_class=DisasterVCAPPOModule, model_config={}))
        .reporting(min_time_s_per_iteration=1)
        .debugging(seed=seed, log_level="ERROR")
    )


def process_cpu_seconds() -> dict[str, float]:
    """CPU seconds (user + system) of this driver and of every Ray process on the machine (its workers,
    ``ray::...``, and its daemons), by ``name[pid]``, from /proc (Linux)."""
    ticks = os.sysconf("SC_CLK_TCK")
    figures = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = (entry / "cmdline").read_bytes().split(b"\0")
            stat = (entry / "stat").read_text()
        except OSError:  # gone meanwhile
            continue
        command = argv[0].decode(errors="replace") if argv else ""
        words = b" ".join(argv).decode(errors="replace")
        driver = int(entry.name) == os.getpid()
        if not (driver or command.startswith("ray::") or command.rsplit("/", 1)[-1] in ("raylet", "gcs_server")
                or "/ray/" in words):
            continue
        fields = stat[stat.rindex(")") + 2:].split()
        name = "driver" if driver else command.rsplit("/", 1)[-1][:40]
        figures[f"{name}[{entry.name}]"] = (int(fields[11]) + int(fields[12])) / ticks
    return figures


def instrument_buffer(learner: Any) -> bool:
    """Count, in the learner's process, how often each batch put in its circular buffer is got for an
    update (a tag on the batch, so nothing is kept alive): ``learner._dvc_uses`` holds one count per
    batch put. False where this RLlib's learner has no such buffer."""
    buffer = getattr(learner, "_learner_thread_in_queue", None)
    if buffer is None or not hasattr(buffer, "get"):
        return False
    if hasattr(learner, "_dvc_uses"):
        return True
    uses: list[int] = []
    original_put, original_get = buffer.put, buffer.get

    def put(item: Any, *args: Any, **kwargs: Any) -> Any:
        batch = item[0] if isinstance(item, tuple) else item
        try:
            batch._dvc_seq = len(uses)
            uses.append(0)
        except AttributeError:  # a batch that takes no attribute goes uncounted (reported as unused)
            pass
        return original_put(item, *args, **kwargs)

    def get(*args: Any, **kwargs: Any) -> Any:
        item = original_get(*args, **kwargs)
        batch = item[0] if isinstance(item, tuple) else item
        seq = getattr(batch, "_dvc_seq", None)
        if seq is not None:
            uses[seq] += 1
        return item

    buffer.put, buffer.get = put, get
    learner._dvc_uses = uses
    return True


def buffer_uses(learner: Any) -> dict[str, int] | None:
    """Batches put in the instrumented buffer, those got at least once, and all gets; None without one."""
    uses = getattr(learner, "_dvc_uses", None)
    if uses is None:
        return None
    counts = list(uses)
    return {"batches_put": len(counts), "batches_used": sum(1 for c in counts if c > 0), "gets": sum(counts)}


def on_learners(algo: Any, func: Any) -> list[Any]:
    """``func(learner)`` on every learner, local (num_learners = 0) or remote, its results in a list."""
    return [result.get() for result in algo.learner_group.foreach_learner(func)]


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
              xi_target: float | None = None, episode_log: Path | None = None, num_learners: int = 0
              ) -> dict[str, Any]:
    """Build APPO, train for ``seconds`` (or, with ``xi_target``, until the mean xi of the last XI_WINDOW
    finished episodes in ``episode_log`` reaches it: xi_race.seconds_to_xi, the criterion our side is
    read by), and return the throughput figures and the per-episode xi curve. The rates are those of the
    second half of the time from the first trained batch to the end, as on our side (bench_cluster.py's
    ``steady_rates``); env steps learned from = sampled - dropped by the learner group. Time to xi
    counts from the start of the build (Ray already up, the env runners not yet started), as ours counts
    from the coordinator's launch (processes not yet started)."""
    if xi_target is not None and episode_log is None:
        raise ValueError("a time-to-xi run needs episode_log (the file its episodes are read from)")
    started_epoch, started = time.time(), time.perf_counter()
    algo = appo_config(scene, env_runners, envs_per_runner, seed,
                       str(episode_log) if episode_log else None, num_learners).build_algo()
    built_s = time.perf_counter() - started
    instrumented = all(on_learners(algo, instrument_buffer))
    uses: list[Any] = []
    history: list[tuple[float, float, float, float]] = []  # (time, sampled, trained, dropped) per iteration
    reached_s = None
    lines: list[dict[str, Any]] = []
    sampled = trained = dropped = 0.0
    t0 = time.perf_counter()
    clock = started if xi_target is not None else t0  # the race's cap includes the build, as ours its launch
    try:
        while time.perf_counter() - clock < seconds:
            result = algo.train()
            now = time.perf_counter() - t0
            sampled, trained, dropped = counters(result)
            if trained > 0:
                history.append((now, sampled, trained, dropped))
            if xi_target is not None and episode_log is not None:
                lines = read_episode_lines([episode_log])
                reached_s = seconds_to_xi(lines, started_epoch, xi_target)
                if reached_s is not None:
                    break
        uses = on_learners(algo, buffer_uses) if instrumented else []
        cpu_s = process_cpu_seconds()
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
    if reached_s is not None and reached_s > seconds:
        reached_s = None
    return {"build_s": round(built_s, 1), "wall_s": round(wall, 1), "env_steps_sampled": sampled,
            "env_steps_trained": trained, "env_steps_dropped": dropped, **rates, "seed": seed,
            "xi_target": xi_target, "seconds_cap": seconds, "seconds_to_xi": reached_s, "episodes": len(lines),
            "xi_window": XI_WINDOW, "num_learners": num_learners, "buffer": _sum_uses(uses),
            "process_cpu_s": cpu_s, "xi_curve": xi_curve(lines, started_epoch)}


def _sum_uses(uses: list[dict[str, int] | None]) -> dict[str, int] | None:
    """The learners' buffer counts added up; None where a learner was not instrumented."""
    if not uses or any(one is None for one in uses):
        return None
    return {key: sum(one[key] for one in uses if one) for key in ("batches_put", "batches_used", "gets")}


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
    parser.add_argument("--xi-only", action="store_true", help="only the time-to-xi run (needs --xi-target)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num-learners", type=int, default=0, choices=(0, 1),
                        help="0: the learner in the driver process; 1: a learner actor of its own")
    parser.add_argument("--output", type=Path, default=RESULTS_PATH)
    args = parser.parse_args()
    if args.xi_only and args.xi_target is None:
        parser.error("--xi-only needs --xi-target")

    register_env(ENV_NAME, make_env)
    # a logical CPU for the driver (the local learner) beside one per env runner, as our cluster has
    torch.set_num_threads(1)
    # Ray starts its workers at nice 15 unless told otherwise: on 2 busy cores the env runners would then
    # yield to the driver's learner, where our actors and learner all run at the same priority
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(num_cpus=args.env_runners + 1 + args.num_learners, include_dashboard=False, log_to_driver=False,
             configure_logging=True, logging_level="ERROR")
    try:
        results: dict[str, Any] = {
            "ray": ray.__version__, "python": platform.python_version(), "cores": os.cpu_count(),
            "settings": {"env_runners": args.env_runners, "envs_per_runner": args.envs_per_runner,
                         "algo_preset": "impact", "scene": args.scene, "num_learners": args.num_learners,
                         "sampler_timeout_s": SAMPLER_TIMEOUT_S},
        }
        if not args.xi_only:
            print(f"RLlib {ray.__version__} APPO on {args.scene} for {args.seconds:.0f} s", flush=True)
            results["throughput"] = train_for(args.scene, args.seconds, args.env_runners, args.envs_per_runner,
                                              args.seed, num_learners=args.num_learners)
        if args.xi_target is not None:
            print(f"RLlib APPO on {args.xi_scene} until xi >= {args.xi_target:.5f} "
                  f"(at most {args.xi_seconds:.0f} s, seed {args.seed})", flush=True)
            with tempfile.TemporaryDirectory(prefix="dvc-bench-xi-") as folder:
                results["time_to_xi"] = {"scene": args.xi_scene, **train_for(
                    args.xi_scene, args.xi_seconds, args.env_runners, args.envs_per_runner, args.seed,
                    args.xi_target, Path(folder) / "episodes.jsonl", args.num_learners)}
    finally:
        ray.shutdown()
    args.output.write_text(json.dumps(results, indent=1) + "\n")
    figures = results.get("throughput")
    if figures:
        print(f"APPO: {figures['sampled_env_steps_per_s']:,.0f} env steps/s learned from (steady), "
              f"{figures['trained_env_steps_per_s']:,.0f} trained (every use of a replayed batch), "
              f"{figures['env_steps_sampled']:,.0f} sampled in {figures['wall_s']:.0f} s after a "
              f"{figures['build_s']:.0f} s build")
        buffer = figures.get("buffer")
        if buffer and buffer["batches_put"]:
            counted = figures["env_steps_trained"] / max(figures["env_steps_sampled"], 1)
            print(f"APPO circular buffer: {buffer['batches_put']} batches put, {buffer['batches_used']} used at "
                  f"least once, {buffer['gets'] / buffer['batches_put']:.2f} uses per batch put; RLlib's "
                  f"trained / sampled counters: {counted:.2f}")
    if "time_to_xi" in results:
        entry = results["time_to_xi"]
        reached = entry["seconds_to_xi"]
        print(f"APPO time to xi ({entry['episodes']} episodes read): "
              + (f"{reached:.0f} s" if reached is not None else "not reached"))
    return 0


if __name__ == "__main__":
    sys.exit(main())

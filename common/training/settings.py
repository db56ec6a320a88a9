"""From a config file and command-line flags to a validated TrainConfig.

A config file (TOML, JSON or YAML) has up to three tables::

    [train]            # fields of TrainConfig
    algo = "drl-disastervc"
    total_env_steps = 100000
    [algo]             # overrides of the algorithm preset (AlgoConfig fields)
    heads = 4
    [sim]              # DisasterSim parameters (SimParams fields)
    snr0_db = 15.0

Flags given on the command line win over the file; a flag left unset keeps the file's value.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from disastervc.common.algos.config import make_algo_config
from disastervc.common.config.loader import ConfigError, load_config_file
from disastervc.common.sim.params import check_param_names
from disastervc.common.training.config import TrainConfig

SECTIONS = ("train", "algo", "sim")


def parse_assignments(pairs: tuple[str, ...] | list[str], flag: str) -> dict[str, Any]:
    """``["heads=8", "use_pc=false"]`` -> {"heads": 8, "use_pc": False}; values are read as JSON when
    they parse (numbers, true/false, lists), else kept as strings."""
    values: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{flag} {pair!r}: expected KEY=VALUE")
        try:
            values[key.strip()] = json.loads(text)
        except json.JSONDecodeError:
            values[key.strip()] = text
    return values


def resolve_train_config(config_file: Path | None, train_flags: dict[str, Any],
                         algo_flags: dict[str, Any], sim_flags: dict[str, Any]) -> TrainConfig:
    """File values, then flags (None means unset), validated into a TrainConfig."""
    document: dict[str, Any] = load_config_file(config_file) if config_file else {}
    where = str(config_file) if config_file else "flags"
    unknown = sorted(set(document) - set(SECTIONS) - {"cluster"})
    if unknown:
        raise ConfigError(f"{where}: unknown section {unknown}; valid: {list(SECTIONS) + ['cluster']}")
    train = dict(document.get("train", {}))
    train.update({k: v for k, v in train_flags.items() if v is not None})
    algo_overrides = {**document.get("algo", {}), **algo_flags}
    sim_params = {**document.get("sim", {}), **sim_flags}
    valid = {f.name for f in dataclasses.fields(TrainConfig)} - {"algo_overrides", "sim_params"}
    bad = sorted(set(train) - valid)
    if bad:
        raise ConfigError(f"{where}: [train] unknown key {bad}; valid: {sorted(valid)}")
    try:
        check_param_names(sim_params, where=f"{where}: [sim]")
        config = TrainConfig(**train, algo_overrides=algo_overrides, sim_params=sim_params)
        make_algo_config(config.algo, **algo_overrides)  # fail now, not after the envs are built
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    return config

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
import difflib
import json
from pathlib import Path
from typing import Any

import torch

from disastervc.common.algos.config import AlgoConfig, make_algo_config
from disastervc.common.config.loader import ConfigError, load_config_file
from disastervc.common.sim.params import SimParams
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
                         algo_flags: dict[str, Any], sim_flags: dict[str, Any],
                         document: dict[str, Any] | None = None) -> TrainConfig:
    """File values, then flags (None means unset), validated into a TrainConfig. ``document``: the
    file's contents if the caller already parsed it (a file is parsed once)."""
    if document is None:
        document = load_config_file(config_file) if config_file else {}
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
    check_sim_names(document.get("sim", {}), f"{where}: [sim]")
    check_sim_names(sim_flags, "--param")
    try:
        config = TrainConfig(**train, algo_overrides=algo_overrides, sim_params=sim_params)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    check_algo_values(config.algo, document.get("algo", {}), f"{where}: [algo]")
    check_algo_values(config.algo, algo_flags, "--set")
    try:
        make_algo_config(config.algo, **algo_overrides)  # fail now, not after the envs are built
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    check_device(config.device)
    return config


def check_sim_names(values: dict[str, Any], source: str) -> None:
    """ConfigError naming ``source`` and the nearest known name for a parameter SimParams lacks."""
    known = SimParams.field_names()
    for name in sorted(set(values) - set(known)):
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"did you mean {close[0]}? " if close else ""
        raise ConfigError(f"{source} {name}: no such simulator parameter; {hint}known: {', '.join(known)}")


def check_algo_values(algo: str, overrides: dict[str, Any], source: str) -> None:
    """ConfigError naming ``source`` for an unknown name or a value of the wrong type (``--set lr=abc``),
    before AlgoConfig compares it with numbers."""
    if not overrides:
        return
    known = sorted(f.name for f in dataclasses.fields(AlgoConfig) if f.name != "name")
    for name in sorted(set(overrides) - set(known)):
        close = difflib.get_close_matches(name, known, n=1)
        hint = f"did you mean {close[0]}? " if close else ""
        raise ConfigError(f"{source} {name}: no such algorithm setting; {hint}known: {', '.join(known)}")
    try:
        make_algo_config(algo, **overrides)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def check_device(device: str) -> None:
    """ConfigError unless torch can use ``device``: checked before anything starts, not when the
    learner first moves a tensor (a CPU build of torch fails there with an AssertionError)."""
    if device == "cpu":
        return
    if device != "cuda" and not device.removeprefix("cuda:").isdigit():
        raise ConfigError(f"--device {device}: expected cpu, cuda or cuda:N (N a GPU index)")
    if not torch.cuda.is_available():
        why = "this torch is a CPU-only build" if torch.version.cuda is None else "no CUDA GPU is visible"
        raise ConfigError(f"--device {device}: {why} (torch {torch.__version__}): use --device cpu, "
                          f"or install a CUDA build of torch")
    index = int(device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise ConfigError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                          f"cuda:0 to cuda:{torch.cuda.device_count() - 1}")

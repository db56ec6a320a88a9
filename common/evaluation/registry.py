"""Policies :func:`~disastervc.common.evaluation.evaluate.evaluate` can run by name (``dvc-eval --algo``).

The planners are registered here; learned algorithms add themselves with :func:`register_policy`, as
:mod:`disastervc.common.training.learned_policies` does::

    def build_impala(checkpoint: Path | None, device: str, options: Mapping[str, Any]) -> Policy:
        return load_learned_policy("impala", checkpoint, device, greedy=bool(options.get("greedy")))

    register_policy("impala", build_impala, needs_checkpoint=True, description="IMPALA (section 6.3)")

A builder receives the checkpoint (always a Path when ``needs_checkpoint``, always None otherwise), a
device string (``"auto"`` means CUDA when available, else CPU; planners ignore it) and the
``--policy-option KEY=VALUE`` options (values already parsed as JSON where possible). It raises
:class:`PolicyError` (or ValueError) with a message a person can act on for a bad option or checkpoint.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from disastervc.common.evaluation.evaluate import Policy, PolicyFactory
from disastervc.common.planners.random_policy import RandomPolicy
from disastervc.common.planners.sp_ga import SPGAConfig, SPGAPolicy

PolicyBuilder = Callable[[Path | None, str, Mapping[str, Any]], Policy]


class PolicyError(ValueError):
    """A policy cannot be built as asked: unknown name, checkpoint missing or not expected, bad option."""


@dataclass(frozen=True)
class RegisteredPolicy:
    """A registry entry; calling it builds the policy."""

    name: str
    build: PolicyBuilder
    needs_checkpoint: bool
    description: str

    def __call__(self, checkpoint: Path | None = None, device: str = "auto",
                 options: Mapping[str, Any] | None = None) -> Policy:
        return self.build(checkpoint, device, dict(options or {}))


POLICY_FACTORIES: dict[str, RegisteredPolicy] = {}


def register_policy(name: str, factory: PolicyBuilder, *, needs_checkpoint: bool = False,
                    description: str = "", replace: bool = False) -> None:
    """Make ``factory`` available as ``name``; registering a taken name needs ``replace=True``."""
    if not name or not name.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"policy name must be letters, digits, '-' or '_', got {name!r}")
    if name in POLICY_FACTORIES and not replace:
        raise ValueError(f"policy {name!r} is already registered (pass replace=True to override it)")
    POLICY_FACTORIES[name] = RegisteredPolicy(name, factory, needs_checkpoint, description)


def make_policy_factory(name: str, checkpoint: str | Path | None = None, device: str = "auto",
                        options: Mapping[str, Any] | None = None) -> PolicyFactory:
    """A zero-argument factory for :func:`evaluate`, after checking name, checkpoint and options by
    building the policy once (so errors surface before any episode runs)."""
    entry = POLICY_FACTORIES.get(name)
    if entry is None:
        raise PolicyError(f"unknown algorithm {name!r}; known: {', '.join(sorted(POLICY_FACTORIES))}")
    if entry.needs_checkpoint and checkpoint is None:
        raise PolicyError(f"algorithm {name!r} is learned: give its checkpoint file")
    if not entry.needs_checkpoint and checkpoint is not None:
        raise PolicyError(f"algorithm {name!r} is a planner and takes no checkpoint")
    path = Path(checkpoint) if checkpoint is not None else None
    if path is not None and not path.is_file():
        raise PolicyError(f"checkpoint {str(path)!r}: no such file")
    frozen_options = dict(options or {})
    first = entry(path, device, frozen_options)
    built = [first]

    def factory() -> Policy:
        return built.pop() if built else entry(path, device, frozen_options)

    return factory


def _build_random(checkpoint: Path | None, device: str, options: Mapping[str, Any]) -> Policy:
    del checkpoint, device
    if options:
        raise PolicyError(f"algorithm 'random' takes no options, got {', '.join(sorted(options))}")
    return RandomPolicy()


def _build_sp_ga(checkpoint: Path | None, device: str, options: Mapping[str, Any]) -> Policy:
    """Options are :class:`SPGAConfig` fields (``population_size``, ``generations``, ``seed``, ...)."""
    del checkpoint, device
    known = {f.name for f in dataclasses.fields(SPGAConfig)} - {"flight"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise PolicyError(f"algorithm 'sp-ga': unknown option {', '.join(unknown)}; "
                          f"known: {', '.join(sorted(known))}")
    try:
        return SPGAPolicy(SPGAConfig(**options))
    except (TypeError, ValueError) as exc:
        raise PolicyError(f"algorithm 'sp-ga': {exc}") from None


register_policy("random", _build_random, description="uniform random actions (section 6.3, baseline 5)")
register_policy("sp-ga", _build_sp_ga,
                description="shortest path by genetic algorithm, flown greedily (section 6.3, baseline 4)")

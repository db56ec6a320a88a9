"""Config files into dataclasses: every format, every error path, overrides."""

from __future__ import annotations

import enum
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest

from disastervc.common.config.loader import ConfigError, build_dataclass, load_config_file, merge_overrides
from disastervc.common.wire.sockets import SocketConfig


@dataclass
class OptimConfig:
    lr: float = 1e-3
    """Learning rate."""
    betas: tuple[float, float] = (0.9, 0.999)

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr}")


class Mode(enum.Enum):
    SERIAL = "serial"
    DISTRIBUTED = "distributed"


@dataclass
class LearnerConfig:
    batch_size: int
    optim: OptimConfig = field(default_factory=OptimConfig)
    checkpoint_dir: Path | None = None
    mode: Mode = Mode.SERIAL
    algorithm: Literal["drl-disastervc", "impala"] = "drl-disastervc"
    loss_weights: dict[str, float] = field(default_factory=dict)
    milestones: list[int] = field(default_factory=list)
    use_pixel_control: bool = True


@dataclass
class RunConfig:
    learner: LearnerConfig
    seed: int = 0


TOML = """seed = 7

[learner]
batch_size = 32
checkpoint_dir = "runs/ckpt"
mode = "distributed"
loss_weights = { value = 1, entropy = 0.01 }
milestones = [100, 200]

[learner.optim]
lr = 1
betas = [0.5, 0.9]
"""

EXPECTED = {"seed": 7, "learner": {
    "batch_size": 32, "checkpoint_dir": "runs/ckpt", "mode": "distributed",
    "loss_weights": {"value": 1, "entropy": 0.01}, "milestones": [100, 200],
    "optim": {"lr": 1, "betas": [0.5, 0.9]}}}


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def config_error(values: dict[str, Any], cls: type = RunConfig, where: str = "") -> str:
    with pytest.raises(ConfigError) as info:
        build_dataclass(cls, values, where)
    return str(info.value)


# --- load_config_file -----------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["run.toml", "run.json", "run.yaml", "run.yml"])
def test_every_format_loads_the_same_values(tmp_path: Path, name: str) -> None:
    if name.endswith(".toml"):
        text = TOML
    elif name.endswith(".json"):
        text = json.dumps(EXPECTED)
    else:
        import yaml
        text = yaml.safe_dump(EXPECTED)
    assert load_config_file(write(tmp_path, name, text)) == EXPECTED


@pytest.mark.parametrize(("name", "text", "where"), [
    ("bad.toml", "seed = 1\n[learner]\nbatch_size = = 3\n", "line 3"),
    ("bad.json", '{\n  "seed": 1,\n  "learner": {,}\n}', "bad.json:3:"),
    ("bad.yaml", "learner:\n  batch_size: [1, 2\nseed: 3\n", "bad.yaml:3:"),
])
def test_parse_errors_name_the_file_and_line(tmp_path: Path, name: str, text: str, where: str) -> None:
    path = write(tmp_path, name, text)
    with pytest.raises(ConfigError) as info:
        load_config_file(path)
    assert str(path) in str(info.value) and where in str(info.value)


def test_file_level_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="not found"):
        load_config_file(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="unsupported config format '.ini'"):
        load_config_file(write(tmp_path, "run.ini", "[x]"))
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        load_config_file(write(tmp_path, "list.json", "[1, 2]"))
    with pytest.raises(ConfigError, match="key 1 in learner must be a string"):
        load_config_file(write(tmp_path, "keys.yaml", "learner:\n  1: x\n"))
    assert load_config_file(write(tmp_path, "empty.yaml", "")) == {}


# --- build_dataclass ------------------------------------------------------------------------------

def test_builds_nested_dataclasses_with_coercion(tmp_path: Path) -> None:
    config = build_dataclass(RunConfig, load_config_file(write(tmp_path, "run.toml", TOML)))
    learner = config.learner
    assert config.seed == 7 and learner.batch_size == 32
    assert isinstance(learner.optim.lr, float) and learner.optim.lr == 1.0
    assert learner.optim.betas == (0.5, 0.9)
    assert learner.checkpoint_dir == Path("runs/ckpt") and learner.mode is Mode.DISTRIBUTED
    assert learner.loss_weights == {"value": 1.0, "entropy": 0.01}
    assert isinstance(learner.loss_weights["value"], float)
    assert learner.milestones == [100, 200] and learner.use_pixel_control is True
    assert build_dataclass(LearnerConfig, {"batch_size": 1, "checkpoint_dir": None}).checkpoint_dir is None


def test_unknown_keys_list_the_valid_ones_with_the_path() -> None:
    message = config_error({"learner": {"batch_size": 1, "optim": {"lrr": 0.1}}})
    assert "learner.optim.lrr" in message and "valid keys of learner.optim: betas, lr" in message
    top = config_error({"learner": {"batch_size": 1}, "sead": 1})
    assert "sead" in top and "learner, seed" in top


def test_missing_required_fields_are_named() -> None:
    assert "learner.batch_size" in config_error({"learner": {}})
    assert "missing required config key(s) learner" in config_error({})


@pytest.mark.parametrize(("learner", "expected"), [
    ({"batch_size": "32"}, "learner.batch_size: expected int, got str '32'"),
    ({"batch_size": 3.5}, "learner.batch_size: expected int, got float"),
    ({"batch_size": True}, "learner.batch_size: expected int, got a boolean"),
    ({"batch_size": 1, "use_pixel_control": 1}, "learner.use_pixel_control: expected true or false"),
    ({"batch_size": 1, "optim": {"lr": True}}, "learner.optim.lr: expected float, got a boolean"),
    ({"batch_size": 1, "optim": {"betas": [0.9]}}, "learner.optim.betas: expected 2 items, got 1"),
    ({"batch_size": 1, "optim": 0.1}, "learner.optim: expected a mapping of fields"),
    ({"batch_size": 1, "milestones": [1, "two"]}, "learner.milestones[1]: expected int"),
    ({"batch_size": 1, "milestones": 5}, "learner.milestones: expected a list"),
    ({"batch_size": 1, "loss_weights": {"value": "x"}}, "learner.loss_weights.value: expected float"),
    ({"batch_size": 1, "mode": "parallel"}, "learner.mode: 'parallel' is not one of 'serial', 'distributed'"),
    ({"batch_size": 1, "algorithm": "ppo"}, "learner.algorithm: 'ppo' is not one of"),
    ({"batch_size": 1, "checkpoint_dir": 5}, "learner.checkpoint_dir: expected Path, got int"),
])
def test_type_errors_name_the_path(learner: dict[str, Any], expected: str) -> None:
    assert expected in config_error({"learner": learner})


def test_post_init_errors_propagate_with_the_path_prefixed() -> None:
    with pytest.raises(ConfigError) as info:
        build_dataclass(RunConfig, {"learner": {"batch_size": 1, "optim": {"lr": -1}}})
    assert str(info.value) == "learner.optim: lr must be positive, got -1.0"
    assert isinstance(info.value.__cause__, ValueError)
    socket_message = config_error({"send_hwm": -3}, SocketConfig, "replay.socket")
    assert socket_message.startswith("replay.socket: SocketConfig.send_hwm must be an int >= 0")


def test_config_error_is_a_value_error_and_non_dataclasses_are_refused() -> None:
    assert issubclass(ConfigError, ValueError)
    with pytest.raises(TypeError, match="dataclass"):
        build_dataclass(dict, {})
    with pytest.raises(ConfigError, match="learner: expected a mapping"):
        build_dataclass(LearnerConfig, [1], "learner")  # type: ignore[arg-type,unused-ignore]


# --- merge_overrides ------------------------------------------------------------------------------

def test_overrides_win_skip_none_and_merge_nested_sections() -> None:
    base: dict[str, Any] = {"seed": 1, "learner": {"batch_size": 8, "optim": {"lr": 0.1, "betas": [0.9, 0.99]}}}
    merged = merge_overrides(base, {"seed": None, "learner.optim.lr": 0.5, "learner": {"batch_size": 16},
                                    "actor.n_envs": 4})
    assert merged == {"seed": 1, "learner": {"batch_size": 16, "optim": {"lr": 0.5, "betas": [0.9, 0.99]}},
                      "actor": {"n_envs": 4}}
    assert base["learner"]["optim"]["lr"] == 0.1  # the base is not changed
    del merged["actor"]
    assert build_dataclass(RunConfig, merged).learner.optim.lr == 0.5


def test_overriding_through_a_value_is_an_error() -> None:
    with pytest.raises(ConfigError, match="'seed.x': seed is not a section"):
        merge_overrides({"seed": 1}, {"seed.x": 2})


@pytest.mark.parametrize(("name", "text"), [("deep.json", "[" * 100_000 + "]" * 100_000),
                                            ("deep.toml", "x = " + "[" * 100_000 + "]" * 100_000),
                                            ("deep.yaml", "x: " + "[" * 100_000 + "]" * 100_000)])
def test_a_deeply_nested_config_is_a_config_error(tmp_path: Path, name: str, text: str) -> None:
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(ConfigError, match="nested too deeply to be a config"):
        load_config_file(path)


def test_an_integral_float_fills_an_int_field() -> None:
    """JSON has one number type: 3.0 in a JSON file is the integer 3, in every dataclass alike."""
    config = build_dataclass(RunConfig, {"learner": {"batch_size": 3.0}})
    assert config.learner.batch_size == 3 and isinstance(config.learner.batch_size, int)

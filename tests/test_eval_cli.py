"""``dvc-eval`` through click's CliRunner: outputs, files, and user errors without tracebacks."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from disastervc.common.evaluation import POLICY_FACTORIES, register_policy
from disastervc.common.evaluation.report import format_number
from disastervc.common.planners import RandomPolicy
from disastervc.common.sim import load_scene
from disastervc.services.evaluator.cli import main, parse_options


@pytest.fixture
def restore_registry():
    saved = dict(POLICY_FACTORIES)
    yield
    POLICY_FACTORIES.clear()
    POLICY_FACTORIES.update(saved)


def _invoke(*args: str):
    return CliRunner().invoke(main, list(args))


def _assert_user_error(result, *fragments: str) -> None:
    assert result.exit_code == 2, result.output
    assert isinstance(result.exception, SystemExit)
    assert "Traceback" not in result.output
    for fragment in fragments:
        assert fragment in result.output


def test_eval_prints_the_table_and_writes_json(tmp_path: Path):
    out = tmp_path / "sp.json"
    result = _invoke("--algo", "sp-ga", "--scene", "tiny", "--episodes", "2", "--seed", "5",
                     "--json", str(out), "--no-progress",
                     "--policy-option", "population_size=10", "--policy-option", "generations=5")
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert (data["algo"], data["scene"], data["episodes"], data["seed"]) == ("sp-ga", "tiny", 2, 5)
    assert [e["seed"] for e in data["per_episode"]] == [5, 6]
    for name, label in (("zeta", "zeta"), ("sigma", "sigma"), ("kappa", "kappa"), ("xi", "xi")):
        line = next(row for row in result.output.splitlines() if row.startswith(f"| {label}"))
        assert format_number(data[name]["mean"]) in line and format_number(data[name]["std"]) in line
    energy = next(row for row in result.output.splitlines() if row.startswith("| energy"))
    assert format_number(data["energy_kj"]["mean"], digits=1) in energy


def test_params_reach_the_simulator(tmp_path: Path):
    out = tmp_path / "r.json"
    result = _invoke("--algo", "random", "--scene", "tiny", "--episodes", "1", "--param", "T=7",
                     "--param", "snr0_db=17", "--json", str(out), "--no-progress")
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert data["T"] == 7 and data["per_episode"][0]["slots"] == 7 and data["params"]["snr0_db"] == 17.0
    assert "T = 7 slots" in result.output


def test_render_writes_pictures_of_the_first_episode(tmp_path: Path):
    folder = tmp_path / "pics"
    result = _invoke("--algo", "random", "--scene", "tiny", "--episodes", "2", "--param", "T=8",
                     "--render", str(folder), "--no-progress")
    assert result.exit_code == 0, result.output
    png, html = folder / "random-tiny-seed0.png", folder / "random-tiny-seed0.html"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 1000
    assert "<html" in html.read_text()[:2000].lower()
    assert f"wrote {png}" in result.output and f"wrote {html}" in result.output


def test_learned_algorithms_get_their_checkpoint_device_and_options(tmp_path: Path, restore_registry):
    seen = []

    def build(checkpoint, device, options):
        seen.append((checkpoint, device, dict(options)))
        return RandomPolicy()

    register_policy("fake-learned", build, needs_checkpoint=True)
    checkpoint = tmp_path / "final.pt"
    checkpoint.write_bytes(b"not really weights")
    result = _invoke("--algo", "fake-learned", "--checkpoint", str(checkpoint), "--scene", "tiny",
                     "--episodes", "1", "--param", "T=3", "--device", "cpu",
                     "--policy-option", "greedy=true", "--no-progress")
    assert result.exit_code == 0, result.output
    assert seen[0] == (checkpoint, "cpu", {"greedy": True})
    _assert_user_error(_invoke("--algo", "fake-learned", "--scene", "tiny"), "give its checkpoint")


@pytest.mark.parametrize("args, fragments", [
    (["--algo", "nope", "--scene", "tiny"], ["unknown algorithm 'nope'", "random", "sp-ga"]),
    (["--algo", "sp-ga", "--scene", "no-such-scene"], ["--scene", "not a bundled scene"]),
    (["--algo", "random", "--scene", "tiny", "--param", "warp=9"], ["--param warp: no such simulator parameter"]),
    (["--algo", "random", "--scene", "tiny", "--param", "snr0=9"], ["--param snr0", "did you mean snr0_db?"]),
    (["--algo", "random", "--scene", "tiny", "--param", "T=0"], ["--param", "T must be at least 1"]),
    (["--algo", "random", "--scene", "tiny", "--param", "T"], ["expected KEY=VALUE"]),
    (["--algo", "sp-ga", "--scene", "tiny", "--policy-option", "generations=-2"], ["generations"]),
    (["--algo", "random", "--scene", "tiny", "--episodes", "0"], ["--episodes"]),
    (["--scene", "tiny"], ["Missing option '--algo'"]),
])
def test_user_errors_are_clear_and_exit_2(args, fragments):
    _assert_user_error(_invoke(*args), *fragments)


def test_checkpoint_errors(tmp_path: Path):
    missing = str(tmp_path / "gone.pt")
    _assert_user_error(_invoke("--algo", "sp-ga", "--scene", "tiny", "--checkpoint", missing),
                       "--checkpoint", "does not exist")
    present = tmp_path / "model.pt"
    present.write_bytes(b"x")
    _assert_user_error(_invoke("--algo", "sp-ga", "--scene", "tiny", "--checkpoint", str(present)),
                       "planner and takes no checkpoint")


def test_bad_scene_file_is_a_clear_error(tmp_path: Path):
    broken = tmp_path / "broken.json"
    broken.write_text('{"format": "disastervc-scene/1", "workzone_m": [1, 1]}')
    _assert_user_error(_invoke("--algo", "random", "--scene", str(broken)), "--scene", "pois: missing")


def test_scene_file_path_works(tmp_path: Path):
    path = tmp_path / "copy.json"
    load_scene("tiny").save(path)
    out = tmp_path / "o.json"
    result = _invoke("--algo", "random", "--scene", str(path), "--episodes", "1", "--param", "T=4",
                     "--json", str(out), "--no-progress")
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["scene"] == "tiny"


def test_parse_options_reads_json_values():
    assert parse_options(("a=1", "b=2.5", "c=true", "d=text", "e= spaced=x"), "--x") == {
        "a": 1, "b": 2.5, "c": True, "d": "text", "e": " spaced=x"}
    assert np.isclose(parse_options(("snr0_db=1e1",), "--param")["snr0_db"], 10.0)


def test_output_paths_are_checked_before_any_episode_runs(tmp_path: Path):
    missing = tmp_path / "no" / "such"
    _assert_user_error(_invoke("--algo", "random", "--scene", "tiny", "--json", str(missing / "x.json")),
                       "--json", f"folder {missing} does not exist", "create it first")
    assert not missing.exists()
    _assert_user_error(_invoke("--algo", "random", "--scene", "tiny", "--render", str(missing / "pics")),
                       "--render", f"folder {missing} does not exist")
    a_file = tmp_path / "file"
    a_file.write_text("x")
    _assert_user_error(_invoke("--algo", "random", "--scene", "tiny", "--render", str(a_file)),
                       "--render", "is a file")


def test_cuda_without_cuda_fails_before_anything_starts(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    _assert_user_error(_invoke("--algo", "random", "--scene", "tiny", "--device", "cuda"),
                       "--device cuda", "use --device cpu")

"""dvc-scene through click's CliRunner: generate, show, validate, and clean errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from disastervc.common.sim import DisasterSimEnv, load_scene
from disastervc.services.scene_tool.cli import main


def _generate(tmp_path: Path, filename: str, *extra: str) -> Path:
    out = tmp_path / filename
    result = CliRunner().invoke(main, ["generate", "--out", str(out), *extra])
    assert result.exit_code == 0, result.output
    return out


def test_generated_scene_loads_and_runs(tmp_path: Path) -> None:
    out = _generate(tmp_path, "city.json", "--pois", "180", "--uvs", "3", "--seed", "7", "--name", "mine")
    scene = load_scene(out)
    assert (scene.name, scene.n_pois, scene.n_uvs) == ("mine", 180, 3)
    assert set(scene.obstacle_kinds) == {"building", "collapsed", "ruin"}
    env = DisasterSimEnv(out)
    observation, _ = env.reset()
    assert observation.shape == (2, 10, 50, 50)
    assert env.action_space.shape == (9,)


def test_same_seed_same_file_other_seed_other_file(tmp_path: Path) -> None:
    first = _generate(tmp_path, "a.json", "--seed", "3", "--pois", "200")
    again = _generate(tmp_path, "b.json", "--seed", "3", "--pois", "200")
    other = _generate(tmp_path, "c.json", "--seed", "4", "--pois", "200")
    assert first.read_bytes() == again.read_bytes()
    assert first.read_bytes() != other.read_bytes()
    a, c = json.loads(first.read_text()), json.loads(other.read_text())
    assert a["pois"] != c["pois"] and a["obstacles"] != c["obstacles"]


def test_generate_prints_a_summary(tmp_path: Path) -> None:
    result = CliRunner().invoke(main, ["generate", "--out", str(tmp_path / "s.json"), "--pois", "175"])
    assert result.exit_code == 0
    assert "PoIs       175, 1750 Mbit in total" in result.output
    assert "obstacles  60 (" in result.output


def test_generate_refuses_zero_pois_and_unwritable_paths(tmp_path: Path) -> None:
    runner = CliRunner()
    zero = runner.invoke(main, ["generate", "--pois", "0", "--out", str(tmp_path / "x.json")])
    assert zero.exit_code == 2 and "--pois" in zero.output
    missing_dir = runner.invoke(main, ["generate", "--out", str(tmp_path / "no" / "such" / "x.json")])
    assert missing_dir.exit_code == 1 and "Error: cannot write" in missing_dir.output
    assert missing_dir.exception is None or isinstance(missing_dir.exception, SystemExit)


def test_validate_ok_and_bad_files(tmp_path: Path) -> None:
    runner = CliRunner()
    good = _generate(tmp_path, "good.json", "--pois", "175")
    ok = runner.invoke(main, ["validate", str(good)])
    assert ok.exit_code == 0 and ok.output.startswith("OK: city-p175-u2-s0 (175 PoIs, 2 UVs")
    broken = json.loads(good.read_text())
    broken["pois"][3]["data_mbit"] = -1.0
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(broken))
    result = runner.invoke(main, ["validate", str(bad)])
    assert result.exit_code == 1
    assert "Error: " in result.output and "pois[3].data_mbit: must be positive" in result.output
    assert "Traceback" not in result.output and isinstance(result.exception, SystemExit)


@pytest.mark.parametrize(("content", "message"), [
    ("{not json", "not valid JSON"),
    ('{"format": "other/1"}', "format"),
    (None, "no such file"),
])
def test_validate_reports_unreadable_files_cleanly(tmp_path: Path, content: str | None, message: str) -> None:
    path = tmp_path / "scene.json"
    if content is not None:
        path.write_text(content)
    result = CliRunner().invoke(main, ["validate", str(path)])
    assert result.exit_code == 1 and message in result.output
    assert isinstance(result.exception, SystemExit)


def test_show_summarises_and_draws(tmp_path: Path) -> None:
    png, html = tmp_path / "tiny.png", tmp_path / "tiny.html"
    result = CliRunner().invoke(main, ["show", "tiny", "--out", str(png), "--html", str(html)])
    assert result.exit_code == 0, result.output
    assert "scene      tiny" in result.output
    assert "obstacles  2 (1 building, 1 collapsed)" in result.output
    assert "PoIs       12, 120 Mbit in total" in result.output
    assert "params     T=60, e0_kj=300.0" in result.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "Plotly.newPlot" in html.read_text()


def test_show_without_pictures_writes_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(main, ["show", "city-earthquake"])
    assert result.exit_code == 0 and "PoIs       250" in result.output
    assert list(tmp_path.iterdir()) == []


def test_show_bad_scene_is_a_clean_error() -> None:
    result = CliRunner().invoke(main, ["show", "no-such-scene"])
    assert result.exit_code == 1
    assert "not a bundled scene" in result.output and "Traceback" not in result.output

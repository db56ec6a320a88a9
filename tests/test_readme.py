"""The README's first steps hold in a fresh shell: the commands it shows exist with the flags it uses,
it says how to reach them, and the help texts and Makefile agree with what it says."""

from __future__ import annotations

import re
import shlex
import tomllib
from pathlib import Path

from click.testing import CliRunner
from test_cli_polish import COMMANDS

from disastervc.services.coordinator.cli import RunResult, report_and_exit

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()


def _bash_commands() -> list[list[str]]:
    """Each dvc-* command line of the README's bash blocks, continuation lines joined."""
    commands = []
    for block in re.findall(r"```bash\n(.*?)```", README, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            for part in line.split("&&"):
                words = shlex.split(part.split("#")[0])
                if words and words[0].startswith("dvc-"):
                    commands.append(words)
    return commands


def test_every_command_and_flag_the_readme_shows_exists():
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    commands = _bash_commands()
    assert len(commands) >= 8
    for words in commands:
        assert words[0] in scripts, words
        path = [words[1]] if words[0] in ("dvc-cluster", "dvc-scene") else []
        help_text = CliRunner().invoke(COMMANDS[words[0]], [*path, "--help"]).output
        for flag in (w.split("=")[0] for w in words if w.startswith("--")):
            assert f"{flag} " in help_text or f"{flag}," in help_text or f"{flag}\n" in help_text, (flag, words)


def test_the_readme_says_how_to_reach_the_commands_before_using_them_bare():
    first_bare = README.index("\ndvc-")
    assert README.index("source .venv/bin/activate") < first_bare
    assert "`.venv/bin/dvc-eval`" in README


def test_make_run_replaces_its_run_dir_as_the_readme_says():
    recipe = re.search(r"^run: install\n\t(.*)$", (ROOT / "Makefile").read_text(), flags=re.M).group(1)
    assert "--run-dir runs/main --overwrite" in recipe
    assert "Each `make run` replaces the previous `runs/main`" in README


def test_the_lines_make_run_ends_with_are_the_readmes(capsys):
    summary = {"env_steps": 100020, "updates": 80, "episodes": 240, "weight_version": 41, "wall_s": 420.0,
               "failed": [], "stopped_by": "budget", "zeta": 0.3, "sigma": 0.2, "kappa": 0.3, "xi": 0.0004,
               "energy_kj": 2000.0,
               "evaluation_greedy": {"zeta": 0.1, "sigma": 0.2, "kappa": 0.1, "xi": 0.0001, "energy_kj": 500.0}}
    try:
        report_and_exit(RunResult(summary=summary, run_dir=ROOT / "runs" / "main", interrupted=False))
    except SystemExit as exit_:
        assert exit_.code == 0
    printed = capsys.readouterr().out.splitlines()
    shown = re.search(r"ends with four lines:\n\n```\n(.*?)```", README, flags=re.S).group(1).splitlines()
    assert [line.split(" ")[0:2] for line in printed] == [line.split(" ")[0:2] for line in shown]


def test_help_texts_agree_with_the_readme():
    for command, path in (("dvc-train", []), ("dvc-cluster", ["up"])):
        text = " ".join(CliRunner().invoke(COMMANDS[command], [*path, "--help"]).output.split())
        assert "--eval-episodes INTEGER RANGE Episodes scored at the end" in text and "sampled" in text
        assert "Greedy" not in text
    experiment = " ".join(CliRunner().invoke(COMMANDS["dvc-experiment"], ["--help"]).output.split())
    assert "up to about 2 h by estimate" in experiment and "up to about 2 h by estimate" in README

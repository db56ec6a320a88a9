"""The progress line: one env-step rate, xi in significant digits, logs above the bar, no overshoot;
labelled lines instead of a bar for runs that share a terminal."""

from __future__ import annotations

import logging
import sys

from disastervc.common.training.progress import Progress, ProgressLines, progress_line, progress_postfix


def test_the_postfix_has_no_second_rate_and_shows_a_small_xi():
    text = progress_postfix(1.5, 3, {"zeta": 0.25, "sigma": 0.5, "kappa": 0.125, "xi": 0.00041})
    assert text == "1.50 upd/s | ep 3 | zeta 0.250 | sigma 0.500 | kappa 0.125 | xi 4.1e-04"
    assert "steps/s" not in text
    assert progress_postfix(0.0, 0, {}) == "0.00 upd/s | ep 0"


def test_log_lines_go_above_the_bar_not_onto_it(capsys):
    handler = logging.StreamHandler(sys.stderr)  # sys.stderr as capsys has it during the test
    handler.setFormatter(logging.Formatter("LOG %(message)s"))
    logging.getLogger().addHandler(handler)
    try:
        _log_around_a_bar(capsys)
    finally:
        logging.getLogger().removeHandler(handler)


def _log_around_a_bar(capsys) -> None:
    with Progress(1000) as progress:
        progress.update(100, 1, 0, {})
        logging.getLogger("disastervc.test").warning("hello from a service")
        progress.update(200, 2, 0, {})
    err = capsys.readouterr().err
    lines = [line for line in err.split("\n") if "hello from a service" in line]
    assert len(lines) == 1
    assert lines[0].split("\r")[-1].strip() == "LOG hello from a service", repr(lines[0])
    logging.getLogger("disastervc.test").warning("after")
    assert capsys.readouterr().err == "LOG after\n"  # the handler has its own stream back


def test_overshooting_the_budget_keeps_the_percentage(capsys):
    with Progress(1000) as progress:
        progress.update(1250, 5, 1, {"xi": 0.002})
        assert progress._bar.n == 1000
    assert "100%" in capsys.readouterr().err


def test_a_progress_line_has_the_steps_the_rate_and_the_eta():
    line = progress_line("[2/6] H=4", 120_000, 350_000, 200.0, "ep 5")
    assert line == "[2/6] H=4: 120,000/350,000 env steps (34%) | 200 steps/s | ETA 19:10 | ep 5"
    assert progress_line("x", 400, 100, 0.0, "ep 0") == "x: 100/100 env steps (100%) | 0 steps/s | ETA ? | ep 0"


def test_lines_mode_writes_labelled_lines_and_no_bar(capsys):
    with Progress(1000, initial=100, lines=ProgressLines("[1/2] run", every_s=0.0)) as progress:
        progress.update(300, 1, 0, {})
        progress.update(600, 2, 1, {"xi": 0.25})
    err = capsys.readouterr().err
    assert err.split("\n")[0].startswith("[1/2] run: 300/1,000 env steps (30%) | ")
    assert err.split("\n")[1].startswith("[1/2] run: 600/1,000 env steps (60%) | ")
    assert "xi 0.250" in err.split("\n")[1] and err.count("\n") == 2  # nothing left over for the close
    assert "\r" not in err and "it/s" not in err and "step/s" not in err  # no tqdm bar drawn


def test_lines_mode_between_intervals_writes_only_the_last_line_at_the_end(capsys):
    with Progress(1000, lines=ProgressLines("run", every_s=3600.0)) as progress:
        for steps in (100, 200, 300):
            progress.update(steps, 1, 0, {})
        assert capsys.readouterr().err == ""
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("run: 300/1,000 env steps (30%) | ")
    with Progress(1000, lines=ProgressLines("quiet", every_s=0.0), enabled=False) as progress:
        progress.update(500, 1, 0, {})
    assert capsys.readouterr().err == ""

"""The progress line: one env-step rate, xi in significant digits, logs above the bar, no overshoot."""

from __future__ import annotations

import logging
import sys

from disastervc.common.training.progress import Progress, progress_postfix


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

"""Plain-text reports of evaluations: a Markdown table of the metrics and the JSON file."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from disastervc.common.evaluation.evaluate import METRIC_NAMES, EvalResult

METRIC_LABELS = {
    "zeta": "zeta (collection, eq 4)",
    "sigma": "sigma (dropout, eq 5)",
    "kappa": "kappa (fairness, eq 6)",
    "xi": "xi (efficiency, eq 7)",
    "energy_kj": "energy e_T (kJ)",
}


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[str]],
                   align_right: Sequence[bool] | None = None) -> str:
    """A GitHub-style Markdown table, columns padded so it also reads as plain text."""
    if any(len(row) != len(headers) for row in rows):
        raise ValueError(f"every row needs {len(headers)} cells")
    right = list(align_right) if align_right is not None else [False] * len(headers)
    widths = [max(len(str(cell)) for cell in column) for column in zip(headers, *rows, strict=True)]
    widths = [max(width, 3) for width in widths]

    def line(cells: Sequence[str]) -> str:
        padded = [str(cell).rjust(width) if is_right else str(cell).ljust(width)
                  for cell, width, is_right in zip(cells, widths, right, strict=True)]
        return "| " + " | ".join(padded) + " |"

    rule = "|" + "|".join("-" * (width + 1) + ":" if is_right else "-" * (width + 2)
                          for width, is_right in zip(widths, right, strict=True))
    return "\n".join([line(headers), rule + "|", *(line(row) for row in rows)])


def format_number(value: float, digits: int = 4) -> str:
    """Fixed point, except values that would show fewer than two significant digits in ``digits``
    decimals, which get an exponent (xi of a poor policy is often 1e-4 to 1e-3 and must neither read
    as 0 nor lose the digit that tells two runs apart)."""
    if not math.isfinite(value):
        return str(value)
    if value != 0.0 and abs(value) < 10.0 ** (1 - digits):
        return f"{value:.{max(digits - 2, 1)}e}"
    return f"{value:.{digits}f}"


def metrics_table(result: EvalResult) -> str:
    """One row per metric (zeta, sigma, kappa, xi, total energy) with mean and std over the episodes."""
    rows = []
    for name in METRIC_NAMES:
        summary = result.summary(name)
        digits = 1 if name == "energy_kj" else 4
        rows.append([METRIC_LABELS[name], format_number(summary.mean, digits),
                     format_number(summary.std, digits)])
    title = (f"{result.algo} on {result.scene}: {len(result.episodes)} episode(s) of T = {result.params.T} "
             f"slots, seeds {result.seed}..{result.seed + len(result.episodes) - 1}, serviced radius "
             f"{result.params.resolved_service_radius_m:.1f} m")
    return title + "\n\n" + markdown_table(["metric", "mean", "std"], rows, align_right=[False, True, True])


def write_json(result: EvalResult, path: str | Path) -> Path:
    """Write :meth:`EvalResult.to_json_dict` (strict JSON: no NaN) and return the path."""
    target = Path(path)
    if target.parent and not target.parent.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(json.dumps(result.to_json_dict(), indent=1, allow_nan=False) + "\n")
    return target

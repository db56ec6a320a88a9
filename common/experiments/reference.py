"""The paper's numbers (``data/reference_results.json``, a copy of the reference file) and how a run's
setting is matched to them.

Table 1 (ablation) and Table 2 (H x b_K) hold full rows; the sweeps of Figs 4-6 are plots, so only
the numbers the text quotes (``text_figures``) can be set beside ours. A text figure's ``setting`` reads
like ``"P=475, U=2, snr0=15"`` (a point) or ``"U in [2,25], P=250"`` (a claim over a range).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from typing import Any

from disastervc.common.experiments.plans import PAPER_DEFAULT_SETTING

PAPER_T = 400
"""Episode length of every number in the paper (section 6.2)."""
_POINT = re.compile(r"(\w+)\s*=\s*(-?\d+(?:\.\d+)?)")
_RANGE = re.compile(r"(\w+)\s+in\s+\[\s*(-?\d+(?:\.\d+)?)\s*,\s*(-?\d+(?:\.\d+)?)\s*\]")
_METRIC_KEYS = {"zeta": "zeta", "sigma": "sigma", "kappa": "kappa", "xi": "xi", "energy_kJ": "energy_kj"}
_NON_ALGORITHM_KEYS = {"setting", "metric", "note", "over"}


@lru_cache(maxsize=1)
def _reference_text() -> str:
    return (resources.files("disastervc.common.experiments") / "data" / "reference_results.json").read_text()


def load_reference() -> dict[str, Any]:
    """A fresh copy of the reference file's content."""
    return json.loads(_reference_text())


@dataclass(frozen=True)
class TextFigure:
    """One number (or claim) the paper's text quotes, parsed."""

    setting_text: str
    metric_text: str
    metric: str | None
    """Our metric name (``zeta`` ... ``energy_kj``), or None for a claim that is not a plain metric."""
    fixed: dict[str, float]
    ranges: dict[str, tuple[float, float]]
    values: dict[str, float]
    """Algorithm (the paper's name) -> value, e.g. {"DRL-DisasterVC(3D)": 2.07}; ``SP_max`` is a maximum."""
    improvement_over: dict[str, float]
    """For "xi improvement" claims: baseline -> fraction (0.16 is 16%)."""
    note: str

    @property
    def is_point(self) -> bool:
        return not self.ranges

    def concerns(self, variable: str) -> bool:
        """True when the figure is about varying ``variable`` (P, U or snr0)."""
        if variable in self.ranges:
            return True
        return variable in self.fixed and self.fixed[variable] != PAPER_DEFAULT_SETTING[variable]

    def matches(self, setting: dict[str, float]) -> bool:
        """A point figure whose P, U, snr0 (defaults where unstated) equal the run's."""
        if not self.is_point:
            return False
        wanted = {**PAPER_DEFAULT_SETTING, **self.fixed}
        return all(key in setting and float(setting[key]) == float(value) for key, value in wanted.items())


def parse_text_figure(raw: dict[str, Any]) -> TextFigure:
    setting = str(raw["setting"])
    ranges = {m.group(1): (float(m.group(2)), float(m.group(3))) for m in _RANGE.finditer(setting)}
    fixed = {m.group(1): float(m.group(2)) for m in _POINT.finditer(setting)}
    values = {k: float(v) for k, v in raw.items() if k not in _NON_ALGORITHM_KEYS and isinstance(v, int | float)}
    metric_text = str(raw["metric"])
    return TextFigure(setting_text=setting, metric_text=metric_text, metric=_METRIC_KEYS.get(metric_text),
                      fixed=fixed, ranges=ranges, values=values,
                      improvement_over={k: float(v) for k, v in dict(raw.get("over", {})).items()},
                      note=str(raw.get("note", "")))


def text_figures(variable: str | None = None) -> list[TextFigure]:
    """Every text figure, or those about varying ``variable``."""
    figures = [parse_text_figure(raw) for raw in load_reference()["text_figures"]]
    return [f for f in figures if variable is None or f.concerns(variable)]


def table1_row(label: str) -> dict[str, float] | None:
    """Table 1's zeta, sigma, kappa, xi of an ablation variant (our labels are the file's keys)."""
    table = load_reference()["table1_ablation"]
    if label not in table:
        return None
    return dict(zip(table["columns"], table[label], strict=True))


def table2_cell(heads: int, b_k: int) -> dict[str, float] | None:
    """Table 2's zeta, sigma, kappa, xi at H = ``heads``, b_K = ``b_k`` (None outside its grid)."""
    table = load_reference()["table2_xi_by_bK_and_H"]
    key = f"b_K={b_k}"
    if key not in table or heads not in table["H"]:
        return None
    column = table["H"].index(heads)
    return {metric: float(values[column]) for metric, values in table[key].items()}


def setting_is_papers(setting: dict[str, float], T: int) -> bool:
    """Whether a run used the paper's default task (P = 250, U = 2, snr0 = 15 dB, T = 400)."""
    return T == PAPER_T and all(float(setting.get(k, -1)) == float(v) for k, v in PAPER_DEFAULT_SETTING.items())
